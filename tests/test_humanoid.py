"""The MuJoCo humanoid and ShadowSim: structure, stability, tracking, vectorisation."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from physhmr.sim import humanoid, skeleton as sk
from physhmr.sim.physics_spec import PHYSICS_SPEC, PhysicsSpec
from physhmr.sim.rotations import quat_from_xyz, quat_mul
from physhmr.sim.shadow import ShadowSim, VecShadowSim, pd_targets_for_trajectory


@pytest.fixture(scope="module")
def model():
    return humanoid.build_model()


def test_structure(model):
    assert model.nbody == 25  # world + 24
    assert [model.body(i).name for i in range(1, 25)] == list(sk.BODY_NAMES)
    assert model.nu == 69 and model.njnt == 1 + 69
    assert model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert [model.actuator(i).name for i in range(69)] == list(sk.HINGE_NAMES)
    assert sorted(model.site(i).name for i in range(model.nsite)) == sorted(sk.SITE_NAMES)
    assert [model.site(i).name for i in humanoid.site_ids(model)] == list(sk.SITE_NAMES)
    assert model.nsite == 19
    # gains, torque limits, armature straight from the table
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], sk.HINGE_KP)
    np.testing.assert_allclose(-model.actuator_biasprm[:, 2], sk.HINGE_KD)
    np.testing.assert_allclose(model.actuator_forcerange[:, 1], sk.HINGE_TORQUE)
    np.testing.assert_allclose(model.dof_armature[6:], PHYSICS_SPEC.armature)
    np.testing.assert_allclose(model.jnt_range[1:], sk.HINGE_LIMITS)
    assert abs(model.body_mass.sum() - 72.0) < 1.0
    assert abs(model.opt.timestep - PHYSICS_SPEC.timestep) < 1e-12
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST


def test_every_body_collides_with_floor_not_itself(model):
    floor = model.geom("floor").id
    for g in range(model.ngeom):
        if g == floor:
            continue
        assert model.geom_contype[g] & model.geom_conaffinity[floor]
        assert not (model.geom_contype[g] & model.geom_conaffinity[g])  # self-collision off


def test_self_collision_option():
    m = humanoid.build_model(PhysicsSpec(self_collision=True))
    assert all(m.geom_conaffinity[g] for g in range(m.ngeom))


def test_mujoco_hinge_composition_matches_intrinsic_xyz(model):
    d = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    h = rng.uniform(-0.8, 0.8, 69)
    d.qpos[7:] = h
    mujoco.mj_kinematics(model, d)
    lq = quat_from_xyz(h.reshape(23, 3))
    for j, b in enumerate(sk.JOINT_BODIES):
        bid = model.body(b).id
        parent = model.body_parentid[bid]
        want = quat_mul(d.xquat[parent], lq[j])
        got = d.xquat[bid]
        assert min(np.abs(got - want).max(), np.abs(got + want).max()) < 1e-9, b


def test_zero_shape_offsets_are_design_numbers(model):
    # L_Knee offset from DESIGN.md, SMPL (0.0343, -0.3752, -0.0045) -> Z-up (-0.0045, 0.0343, -0.3752)
    np.testing.assert_allclose(model.body_pos[model.body("L_Knee").id], [-0.0045, 0.0343, -0.3752])
    np.testing.assert_allclose(model.body_pos[model.body("R_Elbow").id], [-0.0214, -0.2537, -0.0133])


def test_standing_pose_holds_10s_and_no_applied_forces():
    sim = ShadowSim()
    sim.standing()
    start = sim.root_pos[0].copy()
    for _ in range(300):
        assert not sim.step1(np.zeros(69))
        assert sim.applied_forces_max == 0.0
        assert not sim.fallen()[0]
    end = sim.root_pos[0]
    assert end[2] > 0.85
    assert np.linalg.norm(end[:2] - start[:2]) < 0.1


def test_drop_from_1m_lands_finite():
    sim = ShadowSim()
    sim.reset_pose([0, 0, sk.standing_height() + 1.0], [1, 0, 0, 0], np.zeros(69))
    zmin = 10.0
    for _ in range(150):
        assert not sim.step1(np.zeros(69))
        zmin = min(zmin, float(sim.body_pos[0, :, 2].min()))
    assert np.all(np.isfinite(sim.qpos))
    assert zmin > -0.03  # nothing sinks through the floor
    assert np.linalg.norm(sim.qvel[0]) < 5.0  # settled, not exploding


def _deepest_contact(d: mujoco.MjData) -> float:
    """How far (m) the deepest floor contact of ``d`` is below the floor (0 without contacts)."""
    return max(0.0, -min(c.dist for c in d.contact[:d.ncon])) if d.ncon else 0.0


def _landing_sink(physics: PhysicsSpec, speed: float = 1.5) -> float:
    """Deepest floor contact (m, positive = below) of the standing pose landing feet first at ``speed``."""
    m = humanoid.build_model(physics)
    d = mujoco.MjData(m)
    d.qpos[2] += 0.01
    d.qvel[2] = -speed
    deepest = 0.0
    for _ in range(120):
        mujoco.mj_step(m, d)
        deepest = max(deepest, _deepest_contact(d))
    return deepest


def test_feet_land_without_sinking_into_the_floor():
    """Version 2's contact time constant: MuJoCo's 0.02 s default let a landing foot sink ~12 mm (the walk
    HV came from it); 0.01 s keeps it under 6 mm.  The static sink stays below 1 mm."""
    assert PHYSICS_SPEC.contact_solref[0] >= 2 * PHYSICS_SPEC.timestep  # MuJoCo's stable minimum
    assert _landing_sink(PHYSICS_SPEC) < 0.006
    assert _landing_sink(PhysicsSpec(contact_solref=(0.02, 1.0))) > 0.009
    m = humanoid.build_model()
    d = mujoco.MjData(m)
    for _ in range(480):
        mujoco.mj_step(m, d)
    assert d.ncon and _deepest_contact(d) < 0.001


def _settle_time(y, dt, target, band=0.02):
    err = np.abs(y - target) > band * abs(target)
    idx = np.nonzero(err)[0]
    return (idx[-1] + 1) * dt if len(idx) else 0.0


_CLASSES = ["L_Hip_y", "L_Knee_y", "L_Ankle_y", "L_Toe_y", "Torso_y", "Neck_y", "Head_y", "L_Thorax_z",
            "L_Shoulder_z", "L_Elbow_z", "L_Wrist_z", "L_Hand_z"]


def _step_response(physics: PhysicsSpec, hinge: str, T=1.5, step=0.3):
    m = humanoid.build_model(physics, fixed_root=True, floor=False)
    m.opt.gravity[:] = 0.0
    d = mujoco.MjData(m)
    j = sk.HINGE_NAMES.index(hinge)
    d.ctrl[j] = step
    n = int(round(T / m.opt.timestep))
    ys = np.empty(n)
    for i in range(n):
        mujoco.mj_step(m, d)
        ys[i] = d.qpos[j]
    return ys, m.opt.timestep


@pytest.mark.parametrize("hinge", _CLASSES)
def test_step_response_matches_continuous_pd(hinge):
    ys, dt = _step_response(PHYSICS_SPEC, hinge)
    # "continuous" PD: the design's model (armature 0.01) integrated with RK4 at 1e-4 s
    ref_spec = PhysicsSpec(substeps=int(round(1.0 / (60 * 1e-4))), integrator="rk4", armature=sk.ARMATURE)
    yr, dtr = _step_response(ref_spec, hinge)
    ts, tr = _settle_time(ys, dt, 0.3), _settle_time(yr, dtr, 0.3)
    assert tr > 0.0
    assert abs(ts - tr) <= 0.2 * tr, (hinge, ts, tr)
    assert abs(ys[-1] - 0.3) < 0.006


def _walk_hinges(T: int, fps: float = 30.0) -> np.ndarray:
    """A walking-like hinge trajectory (1 Hz gait) for the welded-root tracking test."""
    t = np.arange(T) / fps
    h = np.zeros((T, 69))
    w = 2 * np.pi * 1.0

    def set_(name, v):
        h[:, sk.HINGE_NAMES.index(name)] = v

    set_("L_Hip_y", -0.45 * np.sin(w * t))
    set_("R_Hip_y", 0.45 * np.sin(w * t))
    set_("L_Knee_y", 0.55 * np.clip(np.sin(w * t + 1.2), 0, None) + 0.1)
    set_("R_Knee_y", 0.55 * np.clip(np.sin(w * t + 1.2 + np.pi), 0, None) + 0.1)
    set_("L_Ankle_y", 0.2 * np.sin(w * t + 0.5))
    set_("R_Ankle_y", -0.2 * np.sin(w * t + 0.5))
    set_("L_Shoulder_x", -1.2 * np.ones(T))  # arms down from the T-pose
    set_("R_Shoulder_x", 1.2 * np.ones(T))
    set_("L_Shoulder_y", 0.35 * np.sin(w * t))
    set_("R_Shoulder_y", -0.35 * np.sin(w * t))
    set_("L_Elbow_z", 0.4 + 0.2 * np.sin(w * t))
    set_("R_Elbow_z", -0.4 - 0.2 * np.sin(w * t))
    set_("Torso_z", 0.08 * np.sin(w * t))
    return h


def test_welded_walk_tracks_hinges_within_5deg():
    m = humanoid.build_model(fixed_root=True, floor=False)
    d = mujoco.MjData(m)
    ref = _walk_hinges(150)
    d.qpos[:] = ref[0]
    nsub = PHYSICS_SPEC.steps_per_control
    targets = pd_targets_for_trajectory(ref, 30.0)
    got = np.empty_like(ref)
    got[0] = d.qpos
    for t in range(len(ref) - 1):
        d.ctrl[:] = targets[t]  # aims at frame t + 1
        for _ in range(nsub):
            mujoco.mj_step(m, d)
        got[t + 1] = d.qpos
    rms = np.sqrt(np.mean((got - ref) ** 2, axis=0))
    moving = np.ptp(ref, axis=0) > 0
    assert np.rad2deg(rms[moving]).max() < 5.0, dict(zip(np.array(sk.HINGE_NAMES)[moving], np.rad2deg(rms[moving]).round(2)))


def test_vectorised_equals_single_and_is_deterministic():
    rng = np.random.default_rng(3)
    n = 4
    root = np.array([[0, 0, sk.standing_height() + 0.05]] * n)
    quat = np.array([[1.0, 0, 0, 0]] * n)
    h0 = rng.uniform(-0.2, 0.2, (n, 69))
    acts = rng.uniform(-0.3, 0.3, (20, n, 69))
    v = VecShadowSim(n, nthread=2)
    v.reset(None, root, quat, h0)
    for a in acts:
        v.step_actions(a)
    singles = []
    for i in range(n):
        s = ShadowSim()
        s.reset_pose(root[i], quat[i], h0[i])
        for a in acts:
            s.step_actions(a[i:i + 1])
        singles.append(s.qpos[0])
    np.testing.assert_array_equal(v.qpos, np.stack(singles))
    v2 = VecShadowSim(n, nthread=1)
    v2.reset(None, root, quat, h0)
    for a in acts:
        v2.step_actions(a)
    np.testing.assert_array_equal(v.qpos, v2.qpos)
    np.testing.assert_array_equal(v.body_vel, v2.body_vel)


def test_partial_step_and_reset_ids():
    v = VecShadowSim(3)
    v.reset(None, [0, 0, sk.standing_height()], [1, 0, 0, 0], np.zeros(69))
    q0 = v.qpos
    v.step(np.full((1, 69), 0.1), ids=[1])
    q1 = v.qpos
    np.testing.assert_array_equal(q1[0], q0[0])
    assert not np.array_equal(q1[1], q0[1])
    with pytest.raises(ValueError, match="targets shape"):
        v.step(np.zeros((2, 69)), ids=[1])
    with pytest.raises(ValueError, match="non-finite"):
        v.step(np.full((3, 69), np.nan))


def test_divergence_is_reported():
    v = VecShadowSim(2)
    t = np.zeros((2, 69))
    t[0] = 1e9
    div = v.step(t)
    assert div.tolist() == [True, False]
    # the contract: the caller resets a diverged simulation to a pose of its choice; then it steps clean
    v.reset([0], [0, 0, sk.standing_height()], [1, 0, 0, 0], np.zeros(69))
    assert v.step(np.zeros((2, 69))).tolist() == [False, False]


def test_a_blow_up_mujoco_does_not_flag_is_reported():
    from physhmr.sim.shadow import BLOWUP_SPEED

    v = VecShadowSim(3)
    h = np.zeros((3, 69))
    v.reset(None, [[0, 0, 3.0]] * 3, [[1, 0, 0, 0]] * 3, h,
            root_linvel=[[0, 0, 0], [0.6 * BLOWUP_SPEED, 0, 0], [0, 3 * BLOWUP_SPEED, 0]])
    assert v.step(h).tolist() == [False, False, True]  # in the air, no contact: only the speed tells
    assert v._warning_counts().sum() == 0  # MuJoCo itself saw nothing wrong


def test_a_limb_blowing_up_under_a_slow_root_is_reported():
    from physhmr.sim.shadow import HINGE_BLOWUP_SPEED

    v = VecShadowSim(2)
    h = np.zeros((2, 69))
    hv = np.zeros((2, 69))
    hv[1, sk.HINGE_NAMES.index("L_Elbow_y")] = 4 * HINGE_BLOWUP_SPEED  # still ~380 rad/s a step later
    v.reset(None, [[0, 0, 3.0]] * 2, [[1, 0, 0, 0]] * 2, h, hinge_vel=hv)
    assert v.step(h).tolist() == [False, True]
    assert np.linalg.norm(v.qvel[1, :3]) < 5.0 and v._warning_counts().sum() == 0  # root slow, MuJoCo silent


def test_body_velocity_sensors_match_finite_differences():
    sim = ShadowSim()
    sim.reset_pose([0, 0, 1.5], [1, 0, 0, 0], np.zeros(69))
    tgt = np.zeros((1, 69))
    tgt[0, sk.HINGE_NAMES.index("L_Shoulder_y")] = 0.8
    p0 = sim.body_pos
    sim.step(tgt)
    p1 = sim.body_pos
    v1 = sim.body_vel
    sim.step(tgt)
    p2 = sim.body_pos
    fd = (p2 - p0) / (2 * sim.dt)
    assert np.abs(fd - v1).max() < 0.15 * max(1.0, np.abs(v1).max())


def test_random_targets_never_diverge():
    """Exploration-like abuse: random ±0.3 action-unit targets re-drawn every control step."""
    rng = np.random.default_rng(0)
    v = VecShadowSim(16, nthread=2)
    for ep in range(2):
        v.reset(None, [0, 0, sk.standing_height()], [1, 0, 0, 0], np.zeros(69))
        for _ in range(40):
            assert not v.step_actions(rng.uniform(-0.3, 0.3, (16, 69))).any()
    assert np.all(np.isfinite(v.qpos))


def test_fall_detection():
    from physhmr.sim.rotations import quat_from_axis
    v = VecShadowSim(2)
    lying = quat_from_axis("y", np.pi / 2)  # pitched forward 90°: lying on the floor
    v.reset(None, [[0, 0, sk.standing_height()], [0, 0, 0.15]], [[1, 0, 0, 0], lying], np.zeros((2, 69)))
    assert v.fallen().tolist() == [False, True]


def _com_over_feet(model, pos, quat, hinges):
    d = mujoco.MjData(model)
    d.qpos[:3], d.qpos[3:7], d.qpos[7:] = pos, quat, hinges
    mujoco.mj_kinematics(model, d)
    mujoco.mj_comPos(model, d)
    feet = [model.body(n).id for n in ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")]
    return d.subtree_com[model.body("Pelvis").id][:2] - d.xpos[feet].mean(0)[:2]


def test_balanced_root_tips_a_leaning_pose_over_its_feet_and_stands(model):
    from physhmr.sim.rotations import quat_from_axis
    from physhmr.sim.shadow import BALANCE_MAX_ANGLE, balanced_root

    h = np.zeros(sk.NUM_HINGES)
    up = np.array([0.0, 0.0, sk.standing_height()])
    lean = quat_mul(quat_from_axis("z", np.array(0.7)), quat_from_axis("y", np.array(0.15)))  # 8.6 deg, any heading
    assert np.linalg.norm(_com_over_feet(model, up, lean, h)) > 0.1
    pos, quat = balanced_root(model, up, lean, h)
    assert np.linalg.norm(_com_over_feet(model, pos, quat, h)) < 2e-3
    # already balanced: unchanged; the tip is capped; a pose lying on the floor is left alone
    pos2, quat2 = balanced_root(model, pos, quat, h)
    np.testing.assert_allclose(pos2, pos, atol=1e-3)
    far = quat_from_axis("y", np.array(0.8))
    _, q3 = balanced_root(model, up, far, h)
    tip = 2 * np.arccos(np.clip(abs(quat_mul(q3, far * [1, -1, -1, -1])[0]), 0, 1))
    assert tip == pytest.approx(BALANCE_MAX_ANGLE, abs=1e-6)
    lying = quat_from_axis("y", np.array(np.pi / 2))
    p4, q4 = balanced_root(model, [0.0, 0.0, 0.15], lying, h)
    np.testing.assert_allclose(q4, lying) and np.testing.assert_allclose(p4, [0.0, 0.0, 0.15])
    # reset there (ShadowSim.place) and held by its PD targets, the leaning pose topples; balanced, it stands
    heads = {}
    for balance in (False, True):
        sim = ShadowSim(model=model)
        sim.place(up, lean, h, balance=balance)
        for _ in range(60):
            sim.step1(h)
        heads[balance] = float(sim.body_pos[0, sk.BODY_INDEX["Head"], 2])
    assert heads[True] > 1.4 > heads[False]
