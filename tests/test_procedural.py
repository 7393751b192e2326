"""Procedural motions: plausible as references (planted feet, no penetration, requested speed)."""

from __future__ import annotations

import numpy as np
import pytest

from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.procedural import random_motion, stand, turn, walk, wave
from physhmr.sim.retarget import sole_heights


def _stance_slip(clip, side: str) -> tuple[np.ndarray, np.ndarray]:
    """(stance mask (T-1,), horizontal ankle displacement per frame (T-1,)) for one foot."""
    sole = sole_heights(clip.body_pos, clip.body_quat)[:, 0 if side == "L" else 1]
    a = clip.body_pos[:, sk.BODY_INDEX[f"{side}_Ankle"], :2]
    stance = (sole[1:] < 1e-3) & (sole[:-1] < 1e-3)
    return stance, np.linalg.norm(np.diff(a, axis=0), axis=-1)


@pytest.fixture(scope="module")
def walk_clip():
    return walk(duration=3.0)


def test_walk_speed_and_feet(walk_clip):
    c = walk_clip
    v = np.linalg.norm(np.diff(c.root_pos[:, :2], axis=0), axis=-1) * c.fps
    assert v.mean() == pytest.approx(1.2, rel=0.03)
    sole = sole_heights(c.body_pos, c.body_quat)
    assert sole.min() > -1e-3, "a sole goes below the floor"
    for side in "LR":
        stance, slip = _stance_slip(c, side)
        assert 0.35 < stance.mean() < 0.7, f"{side} stance fraction {stance.mean():.2f}"
        assert slip[stance].max() < 1e-3, f"{side} foot slides {slip[stance].max() * 1000:.1f} mm in stance"
    # feet alternate: a frame with both feet in the air is rare (walking, not running)
    airborne = (sole > 1e-3).all(axis=1)
    assert airborne.mean() < 0.05
    # the swing foot clears the floor
    assert sole.max() > 0.04


def test_walk_hinges_smooth_and_in_limits(walk_clip):
    h = walk_clip.hinges
    assert np.abs(np.diff(h, axis=0)).max() < 0.35
    lo, hi = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]
    assert (h >= lo - 0.01).all() and (h <= hi + 0.01).all()
    # knees bend more in swing than in stance and never hyperextend much
    k = h[:, sk.HINGE_NAMES.index("L_Knee_y")]
    assert k.max() > 0.6 and k.min() > -0.15


def test_turn_changes_heading():
    c = turn(duration=3.0, turn_rate=0.8)
    yaw = np.unwrap(rot.heading_angle(c.root_quat))
    assert yaw[-1] - yaw[0] == pytest.approx(0.8 * 3.0, rel=0.02)
    for side in "LR":
        stance, slip = _stance_slip(c, side)
        assert stance.any() and slip[stance].max() < 1e-3
    assert sole_heights(c.body_pos, c.body_quat).min() > -1e-3


def test_stand_is_still_on_the_floor():
    c = stand(duration=1.0)
    sole = sole_heights(c.body_pos, c.body_quat)
    # the zero-shape SMPL feet differ by 0.8 mm in height: the lower one touches the floor
    assert sole.min() == pytest.approx(0.0, abs=1e-9) and sole.max() < 1e-3
    assert np.abs(c.body_vel).max() < 1e-9
    sway = stand(duration=4.0, sway=0.05)
    s2 = sole_heights(sway.body_pos, sway.body_quat)
    assert np.abs(s2).max() < 2e-3
    assert np.ptp(sway.body_pos[:, sk.BODY_INDEX["Head"], 0]) > 0.05


def test_wave_raises_and_waves_the_hand():
    c = wave(duration=4.0, side="R")
    t = np.arange(c.num_frames) / c.fps
    mid = (t > 1.0) & (t < 3.0)
    wrist = c.body_pos[:, sk.BODY_INDEX["R_Wrist"]]
    shoulder = c.body_pos[:, sk.BODY_INDEX["R_Shoulder"]]
    assert (wrist[mid, 2] > shoulder[mid, 2] + 0.15).all(), "hand not raised above the shoulder"
    assert np.ptp(wrist[mid, 1]) > 0.1, "hand does not wave side to side"
    assert wrist[0, 2] < shoulder[0, 2] - 0.3 and wrist[-1, 2] < shoulder[-1, 2] - 0.3
    sole = sole_heights(c.body_pos, c.body_quat)
    assert sole.min() == pytest.approx(0.0, abs=1e-9) and sole.max() < 1e-3
    assert np.abs(np.diff(c.hinges, axis=0)).max() < 0.3
    left = wave(duration=2.0, side="L")
    assert left.body_pos[30, sk.BODY_INDEX["L_Wrist"], 2] > left.body_pos[30, sk.BODY_INDEX["L_Shoulder"], 2]
    with pytest.raises(ValueError, match="side"):
        wave(side="X")


def test_random_motion_deterministic_and_in_limits():
    a, b = random_motion(seed=5), random_motion(seed=5)
    assert np.array_equal(a.hinges, b.hinges)
    assert not np.array_equal(a.hinges, random_motion(seed=6).hinges)
    lo, hi = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]
    assert (a.hinges >= lo).all() and (a.hinges <= hi).all()


def test_welded_pd_tracks_the_procedural_walk_within_5deg(walk_clip):
    """The walk is a usable PD reference: with the root welded, PHC gains track it within 5 deg RMS."""
    import mujoco

    from physhmr.sim import humanoid
    from physhmr.sim.physics_spec import PHYSICS_SPEC
    from physhmr.sim.shadow import pd_targets_for_trajectory

    m = humanoid.build_model(fixed_root=True, floor=False)
    d = mujoco.MjData(m)
    ref = walk_clip.hinges
    d.qpos[:] = ref[0]
    targets = pd_targets_for_trajectory(ref, walk_clip.fps)
    got = np.empty_like(ref)
    got[0] = d.qpos
    for t in range(len(ref) - 1):
        d.ctrl[:] = targets[t]
        for _ in range(PHYSICS_SPEC.steps_per_control):
            mujoco.mj_step(m, d)
        got[t + 1] = d.qpos
    rms = np.rad2deg(np.sqrt(np.mean((got - ref) ** 2, axis=0)))
    assert rms.max() < 5.0, dict(zip(np.array(sk.HINGE_NAMES)[np.argsort(-rms)[:3]], np.sort(rms)[::-1][:3]))
