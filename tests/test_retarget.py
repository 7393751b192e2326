"""Retargeting: exact recovery of our own skeleton, joint-map errors, Bandai clips (when present)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.bvh import read_bvh, write_bvh
from physhmr.sim.motion import MotionClip
from physhmr.sim.procedural import random_motion
from physhmr.sim.retarget import (JointMap, RefineOptions, RetargetError, clip_to_bvh, fk_numpy, foot_metrics,
                                  import_many, load_map, refine_positions, retarget, sole_heights)

SHARED = Path(os.environ.get("PHYSHMR_SHARED", Path(__file__).resolve().parents[1] / ".." / "shared"))
BANDAI = SHARED / "mocap" / "bandai-namco"
needs_bandai = pytest.mark.skipif(not BANDAI.is_dir(),
                                  reason=f"Bandai-Namco BVH data not found under {BANDAI} (set PHYSHMR_SHARED)")


@pytest.mark.parametrize("up", ["y", "z"])
def test_exact_recovery_of_our_own_skeleton(tmp_path, up):
    clip = random_motion(seed=7, duration=1.0, amplitude=1.0)
    path = write_bvh(tmp_path / "ours.bvh", clip_to_bvh(clip, up=up, units="cm"))
    motion = read_bvh(path)
    res = retarget(motion, JointMap.identity(up=up, units="cm"), refine=None, height_offset=False)
    assert res.scale == pytest.approx(1.0, abs=1e-12)
    assert np.abs(res.clip.hinges - clip.hinges).max() < 1e-4
    assert np.abs(res.clip.root_pos - clip.root_pos).max() < 1e-6
    assert np.abs(res.clip.body_pos - clip.body_pos).max() < 1e-5
    assert res.error_transfer.max() < 1e-5


def test_exact_recovery_of_independent_random_poses(tmp_path):
    """Random poses (|angle| < 1.2 rad, inside the limits), each its own one-frame BVH."""
    rng = np.random.default_rng(11)
    lo, hi = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]
    jm = JointMap.identity(up="y")
    for i in range(8):
        h = np.clip(rng.uniform(-1.2, 1.2, size=(1, sk.NUM_HINGES)), lo, hi)
        q = rot.axis_angle_to_quat(rng.normal(0, 1.0, size=(1, 3)))
        clip = MotionClip.from_hinges(f"pose{i}", 30.0, rng.normal(0, 1, size=(1, 3)), q, h)
        path = write_bvh(tmp_path / f"pose{i}.bvh", clip_to_bvh(clip))
        res = retarget(read_bvh(path), jm, refine=None, height_offset=False)
        assert np.abs(res.clip.hinges - h).max() < 1e-4
        assert rot.quat_angle(rot.quat_mul(res.clip.root_quat, rot.quat_conj(q))).max() < 1e-6


def test_refinement_pulls_joints_onto_the_targets():
    """From disturbed hinges, the LM refinement moves every mapped joint back onto its target."""
    clip = random_motion(seed=8, duration=0.5, amplitude=0.6)
    rng = np.random.default_rng(0)
    h0 = clip.hinges + rng.normal(0, 0.1, size=clip.hinges.shape)
    kidx = np.arange(sk.NUM_BODIES)
    R0 = rot.quat_to_mat(clip.root_quat)
    before = np.linalg.norm(fk_numpy(clip.root_pos, R0, h0)[0] - clip.body_pos, axis=-1)
    opt = RefineOptions(smooth=0.0, smooth_base=0.0, trunk_prior=RefineOptions().prior)
    rp, R, h = refine_positions(clip.root_pos, R0, h0, kidx, clip.body_pos, np.ones(sk.NUM_BODIES), opt)
    after = np.linalg.norm(fk_numpy(rp, R, h)[0] - clip.body_pos, axis=-1)
    assert before.mean() > 0.03
    assert after.mean() < 0.1 * before.mean() and after.max() < 0.02
    # hinges with no positional effect (the hands' rotations) stay where the prior puts them
    hand = slice(3 * sk.JOINT_BODIES.index("L_Hand"), 3 * sk.JOINT_BODIES.index("L_Hand") + 3)
    assert np.allclose(h[:, hand], h0[:, hand], atol=1e-6)


def test_map_errors_name_the_problem(tmp_path):
    good = load_map()
    base = tmp_path / "m.toml"
    text = Path(good.source_path).read_text()
    base.write_text(text.replace('targets = ["L_Knee"]', 'targets = ["L_Kne"]'))
    with pytest.raises(RetargetError, match=r"m\.toml: \[rotations\.LowerLeg_L\] unknown target body 'L_Kne'"):
        JointMap.from_toml(base)
    jm = JointMap.from_dict({"rotations": {"Pelvis": {"targets": ["Pelvis"]}, "Shin_L": {"targets": ["L_Knee"]}},
                             "positions": {"Pelvis": "Pelvis"}, "source": {"scale": 1.0}}, "mini.toml")
    clip = random_motion(seed=1, duration=0.2)
    with pytest.raises(RetargetError, match=r"mini\.toml: joint 'Shin_L' \(rotations\.Shin_L\) is not in <clip random_1>"):
        retarget(clip_to_bvh(clip), jm)
    base.write_text(text.replace("weights = [0.5, 0.5]", "weights = [0.5, 0.6]"))
    with pytest.raises(RetargetError, match=r"weights \[0.5, 0.6\] must be 2 non-negative numbers summing to 1"):
        JointMap.from_toml(base)
    base.write_text(text.replace('targets = ["Torso", "Spine"]', 'targets = ["Torso", "Chest"]'))
    with pytest.raises(RetargetError, match="'Chest' is not a child of 'Torso'"):
        JointMap.from_toml(base)
    base.write_text("this is = = not toml")
    with pytest.raises(RetargetError, match="invalid TOML"):
        JointMap.from_toml(base)


def test_folder_import_keeps_good_files_and_reports_bad(tmp_path):
    clip = random_motion(seed=2, duration=0.3)
    write_bvh(tmp_path / "good.bvh", clip_to_bvh(clip))
    text = (tmp_path / "good.bvh").read_text().splitlines()
    (tmp_path / "trunc.bvh").write_text("\n".join(text[:-3]) + "\n")
    rep = import_many(sorted(tmp_path.glob("*.bvh")), JointMap.identity(), progress=False)
    assert [r.clip.name for r in rep.results] == ["good"]
    assert len(rep.failures) == 1 and "trunc.bvh" in rep.failures[0][0] and "truncated" in rep.failures[0][1]


def _bandai(name: str) -> Path:
    sub = "dataset-1" if name.startswith("dataset-1") else "dataset-2"
    f = BANDAI / sub / f"{name}.bvh"
    if not f.exists():
        pytest.skip(f"{f} is absent")
    return f


@needs_bandai
@pytest.mark.parametrize("name", ["dataset-2_wave-left-hand_normal_001", "dataset-2_wave-both-hands_active_001",
                                  "dataset-2_raise-up-both-hands_active_001", "dataset-2_raise-up-right-hand_normal_001"])
def test_bandai_wave_and_raise_stay_continuous(name):
    res = retarget(read_bvh(_bandai(name)), load_map())
    jump = np.abs(np.diff(res.clip.hinges, axis=0)).max(axis=0)
    worst = int(np.argmax(jump))
    assert jump[worst] < 0.3, f"{name}: {sk.HINGE_NAMES[worst]} jumps {jump[worst]:.3f} rad in one frame"


@needs_bandai
@pytest.mark.parametrize("name", ["dataset-1_walk_normal_001", "dataset-1_kick_normal_001",
                                  "dataset-2_walk-turn-left_normal_001"])
def test_bandai_feet_do_not_penetrate_and_joints_match(name):
    res = retarget(read_bvh(_bandai(name)), load_map())
    sole = sole_heights(res.clip.body_pos, res.clip.body_quat)
    assert sole.min() >= -0.01, f"{name}: a sole is {-sole.min() * 100:.1f} cm below the floor"
    fm = foot_metrics(res.clip)
    assert fm.max_penetration_mm <= 10.0
    legs = [res.error_bodies.index(b) for b in ("L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe")]
    assert res.error_refined[:, legs].mean() < 0.025, "legs (fitted firmly) do not match the scaled source"
    assert res.error_refined[:, legs].mean() < 0.5 * res.error_transfer[:, legs].mean()
    for b in ("L_Wrist", "R_Wrist"):
        assert res.error_refined[:, res.error_bodies.index(b)].mean() < 0.08, b
    # the spine keeps the source's shape: no folding to make up for the shorter Bandai torso
    h = res.clip.hinges.reshape(-1, sk.NUM_JOINTS, 3)
    for b in ("Torso", "Spine", "Chest"):
        assert np.median(np.abs(h[:, sk.JOINT_BODIES.index(b)])) < 0.3, b
