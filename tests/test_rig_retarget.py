"""Retargeting from the MuJoCo humanoid to the two bundled rigs."""

import math

import mujoco
import numpy as np
import pytest

from physhmr.drivers.retarget import (HumanoidFrame, Retargeter, arm4_fk, arm4_ik, euler_compose, euler_decompose)
from physhmr.drivers.rig import bundled_rig, load_rig
from physhmr.drivers.synthetic import SyntheticMotion
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import HINGE_QPOS, build_model

H = {n: i for i, n in enumerate(sk.HINGE_NAMES)}


@pytest.fixture(scope="module")
def humanoid():
    model = build_model(floor=False)
    return model, mujoco.MjData(model)


def frame_for(humanoid, hinges: dict[str, float]) -> HumanoidFrame:
    model, data = humanoid
    data.qpos[:] = 0.0
    data.qpos[2] = 1.0
    data.qpos[3] = 1.0
    q = np.zeros(sk.NUM_HINGES)
    for k, v in hinges.items():
        q[H[k]] = v
    data.qpos[HINGE_QPOS] = q
    mujoco.mj_kinematics(model, data)
    return HumanoidFrame.from_mujoco(model, data, 0.0)


@pytest.mark.parametrize("order", ["xyz", "yzx", "zxy", "xzy", "zyx", "yxz"])
def test_euler_roundtrip(order):
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = rng.uniform([-3, -1.4, -3], [3, 1.4, 3])
        np.testing.assert_allclose(euler_decompose(euler_compose(a, order), order), a, atol=1e-9)


def test_euler_compose_matches_sim_hinge_convention():
    a = np.array([0.3, -0.5, 0.9])
    np.testing.assert_allclose(euler_compose(a, "xyz"), rot.quat_to_mat(rot.quat_from_xyz(a)), atol=1e-12)


@pytest.mark.parametrize("side", ["left", "right"])
def test_arm4_ik_inverts_fk(side):
    rng = np.random.default_rng(2)
    sgn = 1 if side == "left" else -1
    for _ in range(100):
        q = np.array([rng.uniform(-1.5, 2.8), sgn * rng.uniform(-0.3, 1.4), rng.uniform(-1.5, 1.5), rng.uniform(0.2, 2.4)])
        u, f = arm4_fk(*q, side=side)
        np.testing.assert_allclose(arm4_ik(u, f, side, np.zeros(4)), q, atol=1e-9)


def test_arm4_hand_checked_directions():
    # arm forward (pitch 90 deg), elbow bent 90 deg with zero yaw: forearm points up
    u, f = arm4_fk(math.pi / 2, 0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(u, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f, [0, 0, 1], atol=1e-12)
    # left arm abducted 90 deg points to +y; right arm to -y
    np.testing.assert_allclose(arm4_fk(0, math.pi / 2, 0, 0, "left")[0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(arm4_fk(0, -math.pi / 2, 0, 0, "right")[0], [0, -1, 0], atol=1e-12)


def test_dynamixel_rig_arms_match_humanoid_directions(humanoid):
    rig = load_rig(bundled_rig("upper_body_dynamixel"))
    rt = Retargeter(rig)
    motion = SyntheticMotion()
    idx = {n: i for i, n in enumerate(rig.joint_names)}
    bi = sk.BODY_INDEX
    for t in np.linspace(0.0, 4.0, 25):
        fr = motion.frame(float(t))
        q = rt(fr)
        assert not rt.clamped.any(), [rig.joint_names[i] for i in np.nonzero(rt.clamped)[0]]
        r_chest = rot.quat_to_mat(fr.body_quat[bi["Chest"]])
        for side, p in (("left", "L"), ("right", "R")):
            s = side[0]
            u_h = r_chest.T @ (fr.body_pos[bi[f"{p}_Elbow"]] - fr.body_pos[bi[f"{p}_Shoulder"]])
            f_h = r_chest.T @ (fr.body_pos[bi[f"{p}_Wrist"]] - fr.body_pos[bi[f"{p}_Elbow"]])
            angles = [q[idx[f"{s}_{d}"]] for d in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow")]
            u_r, f_r = arm4_fk(*angles, side=side)
            np.testing.assert_allclose(u_r, u_h / np.linalg.norm(u_h), atol=1e-9)
            np.testing.assert_allclose(f_r, f_h / np.linalg.norm(f_h), atol=1e-9)


def test_neck_maps_head_rotation_relative_to_chest(humanoid):
    rig = load_rig(bundled_rig("upper_body_dynamixel"))
    idx = {n: i for i, n in enumerate(rig.joint_names)}
    q = Retargeter(rig)(frame_for(humanoid, {"Neck_z": 0.2, "Head_z": 0.1}))
    assert q[idx["neck_yaw"]] == pytest.approx(0.3, abs=1e-9)
    assert q[idx["neck_pitch"]] == pytest.approx(0.0, abs=1e-9)
    q = Retargeter(rig)(frame_for(humanoid, {"Head_y": 0.25}))
    assert q[idx["neck_pitch"]] == pytest.approx(0.25, abs=1e-9)
    assert q[idx["neck_yaw"]] == pytest.approx(0.0, abs=1e-9)


def test_leg_rig_reproduces_hip_rotation_and_knee(humanoid):
    rig = load_rig(bundled_rig("legs_can_mit"))
    idx = {n: i for i, n in enumerate(rig.joint_names)}
    hips = {"L_Hip_x": 0.2, "L_Hip_y": -0.6, "L_Hip_z": 0.15, "L_Knee_y": 0.9, "L_Ankle_y": -0.3, "L_Ankle_x": 0.1}
    q = Retargeter(rig)(frame_for(humanoid, hips))
    # the rig's yaw-roll-pitch hip composes to exactly the humanoid's hip rotation Rx Ry Rz
    r_rig = euler_compose([q[idx["l_hip_yaw"]], q[idx["l_hip_roll"]], q[idx["l_hip_pitch"]]], "zxy")
    r_hum = euler_compose([0.2, -0.6, 0.15], "xyz")
    np.testing.assert_allclose(r_rig, r_hum, atol=1e-9)
    assert q[idx["l_knee"]] == pytest.approx(0.9)
    # ankle: pure pitch-roll about y then x; the humanoid's is Rx(0.1) Ry(-0.3), re-decomposed y-x-z
    yxz = euler_decompose(euler_compose([0.1, -0.3, 0.0], "xyz"), "yxz")
    assert q[idx["l_ankle_pitch"]] == pytest.approx(yxz[0], abs=1e-9)
    assert q[idx["l_ankle_roll"]] == pytest.approx(yxz[1], abs=1e-9)
    # right side untouched
    assert abs(q[idx["r_hip_pitch"]]) < 1e-9 and abs(q[idx["r_knee"]]) < 1e-9


def test_limits_hold_by_construction(humanoid):
    rng = np.random.default_rng(3)
    for name in ("upper_body_dynamixel", "legs_can_mit"):
        rig = load_rig(bundled_rig(name))
        rt = Retargeter(rig)
        lo = np.array([j.lower for j in rig.joints])
        hi = np.array([j.upper for j in rig.joints])
        any_clamped = False
        for _ in range(30):
            hinges = {n: rng.uniform(*sk.HINGE_LIMITS[i]) for i, n in enumerate(sk.HINGE_NAMES)}
            q = rt(frame_for(humanoid, hinges))
            assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
            any_clamped |= bool(rt.clamped.any())
        assert any_clamped  # random full-range poses do hit the rig's tighter limits


def test_singularities_keep_previous_angle():
    prev = np.array([0.4, 0.3, -0.7, 1.0])
    # left arm exactly along +y (roll 90 deg: pitch undefined), straight elbow (yaw undefined)
    q = arm4_ik(np.array([0.0, 1.0, 0.0]), np.array([0.0, 1.0, 0.0]), "left", prev)
    np.testing.assert_allclose(q, [0.4, math.pi / 2, -0.7, 0.0], atol=1e-9)
    # right arm mirrored
    q = arm4_ik(np.array([0.0, -1.0, 0.0]), np.array([0.0, -1.0, 0.0]), "right", prev * [1, -1, -1, 1])
    np.testing.assert_allclose(q, [0.4, -math.pi / 2, 0.7, 0.0], atol=1e-9)
    # just outside the singular band the angles are defined again and exact
    u, f = arm4_fk(0.4, 1.2, -0.7, 1.0)
    np.testing.assert_allclose(arm4_ik(u, f, "left", np.zeros(4)), [0.4, 1.2, -0.7, 1.0], atol=1e-9)


def test_humanoid_frame_validates_shapes():
    with pytest.raises(ValueError):
        HumanoidFrame(np.zeros(68), np.zeros((24, 3)), np.zeros((24, 4)), 0.0)
    f = HumanoidFrame(np.zeros(69), np.zeros((24, 3)), np.tile([1.0, 0, 0, 0], (24, 1)), 0.0)
    assert f.finite()
    f.hinges[3] = np.nan
    assert not f.finite()
