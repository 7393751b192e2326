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


def test_fit_points_offset_in_the_transferred_frame(tmp_path):
    """A fit point = a source joint + an offset turned by another joint's transferred rotation: on
    our own skeleton, 'L_Ankle + the L_Toe offset in the L_Ankle frame' is exactly our toe joint."""
    clip = random_motion(seed=4, duration=0.5, amplitude=0.8)
    motion = read_bvh(write_bvh(tmp_path / "ours.bvh", clip_to_bvh(clip)))
    base = JointMap.identity()
    jm = JointMap(base.name, base.units, base.up, base.scale, base.rotations, base.positions,
                  fit_points={"L_Toe": ("L_Ankle", "L_Ankle", tuple(sk.OFFSETS[sk.BODY_INDEX["L_Toe"]])),
                              "R_Ankle": ("R_Toe", "R_Ankle", tuple(-sk.OFFSETS[sk.BODY_INDEX["R_Toe"]]))})
    res = retarget(motion, jm, refine=None, height_offset=False)
    assert res.error_fit.max() < 1e-5 and res.error_refined.max() < 1e-5


def test_fit_points_errors_name_the_problem(tmp_path):
    text = Path(load_map().source_path).read_text()
    m = tmp_path / "m.toml"
    m.write_text(text.replace('offset = "-L_Toe"', 'offset = "-L_Tow"'))
    with pytest.raises(RetargetError, match=r"m\.toml: \[fit_points\.L_Ankle\]: offset '-L_Tow' names no body"):
        JointMap.from_toml(m)
    m.write_text(text.replace('frame = "Foot_L"', 'frame = "Fot_L"'))
    with pytest.raises(RetargetError, match=r"\[fit_points\.L_Ankle\]: frame joint 'Fot_L' has no \[rotations\.Fot_L\]"):
        JointMap.from_toml(m)
    m.write_text(text.replace('offset = "-R_Toe"', 'offset = [1.0, "a", 2]'))
    with pytest.raises(RetargetError, match=r"\[fit_points\.R_Ankle\]: offset must be"):
        JointMap.from_toml(m)


def test_trunk_free_band_bounds_the_spine():
    """Targets that need the spine bent 0.3 rad: a stiff trunk (trunk_free = 0) keeps it near the
    rotation transfer; a band lets it bend up to the band's edge and no further."""
    clip = random_motion(seed=9, duration=0.3, amplitude=0.3)
    i = 3 * sk.JOINT_BODIES.index("Torso") + 1                 # Torso about y (forward bend)
    h_tgt = clip.hinges.copy()
    h_tgt[:, i] += 0.3
    R0 = rot.quat_to_mat(clip.root_quat)
    kidx = np.arange(sk.NUM_BODIES)
    target = fk_numpy(clip.root_pos, R0, h_tgt)[0]
    trunk = [3 * sk.JOINT_BODIES.index(b) + a for b in ("Torso", "Spine", "Chest", "Neck", "Head") for a in range(3)]
    devs, errs = {}, {}
    for band in (0.0, 0.15):
        opt = RefineOptions(smooth=0.0, smooth_base=0.0, trunk_free=band, iterations=15)
        rp, R, h = refine_positions(clip.root_pos, R0, clip.hinges, kidx, target, np.ones(sk.NUM_BODIES), opt)
        devs[band] = np.abs(h - clip.hinges)[:, trunk].max()
        errs[band] = np.linalg.norm(fk_numpy(rp, R, h)[0] - target, axis=-1).mean()
    assert devs[0.0] < 0.05
    assert 0.1 < devs[0.15] < 0.15 + 0.03
    assert errs[0.15] < errs[0.0]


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


LEGS = ("L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe")
FEET = ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")
TRUNK = ("Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "R_Thorax")


@needs_bandai
@pytest.mark.parametrize("name", ["dataset-1_walk_normal_001", "dataset-1_kick_normal_001",
                                  "dataset-2_walk-turn-left_normal_001"])
def test_bandai_feet_do_not_penetrate_and_joints_match(name):
    from physhmr.sim.metrics import contact_mask, foot_sliding

    res = retarget(read_bvh(_bandai(name)), load_map())
    sole = sole_heights(res.clip.body_pos, res.clip.body_quat)
    assert sole.min() >= -0.01, f"{name}: a sole is {-sole.min() * 100:.1f} cm below the floor"
    fm = foot_metrics(res.clip)
    assert fm.max_penetration_mm <= 10.0
    e = res.error_refined
    assert len(res.error_bodies) == 19

    def idx(names):
        return [res.error_bodies.index(b) for b in names]

    # every mapped joint is fitted: all 19 well below the rotation transfer's error
    assert e.mean() < 0.05, f"{name}: all-joint mean {e.mean() * 100:.2f} cm"
    assert e.mean() < 0.8 * res.error_transfer.mean()
    # toes on Bandai's toes; ankles on their flat-foot points (Bandai's ankle stands 5 cm higher)
    assert e[:, idx(("L_Toe", "R_Toe"))].mean() < 0.01
    assert res.error_fit[:, idx(("L_Ankle", "R_Ankle"))].mean() < 0.02
    assert e[:, idx(LEGS)].mean() < 0.05
    for b in ("L_Wrist", "R_Wrist"):
        assert e[:, res.error_bodies.index(b)].mean() < 0.04, b
    # stance feet stay near flat (the zero ankle pose is a flat foot, as is the rotation transfer's)
    c = res.clip
    pitch = []
    for side in "LR":
        ai, ti = sk.BODY_INDEX[f"{side}_Ankle"], sk.BODY_INDEX[f"{side}_Toe"]
        feet = c.body_pos[:, [ai, ti]]
        stance = contact_mask(feet)[:, 1] & contact_mask(feet, height=0.12)[:, 0]
        R = rot.quat_to_mat(c.body_quat[stance, ai])
        pitch.append(np.degrees(np.arcsin(np.clip(-R[:, 2, 0], -1, 1))))
    pitch = np.concatenate(pitch)
    assert pitch.size > 10 and np.median(np.abs(pitch)) < 8.0, f"{name}: stance foot pitch {np.median(pitch):.1f} deg"
    # no foot sliding added: the retargeted feet slide about as much as the (scaled) source's
    src_feet = res.target_positions[:, idx(FEET)]
    fs_src = foot_sliding(src_feet, contact_mask(src_feet))
    assert fm.sliding_mm_per_frame < 1.25 * fs_src + 0.2, f"{name}: FS {fm.sliding_mm_per_frame:.2f} vs source {fs_src:.2f}"
    # the spine keeps the source's shape: no folding to make up for the shorter Bandai torso
    h = res.clip.hinges.reshape(-1, sk.NUM_JOINTS, 3)
    for b in ("Torso", "Spine", "Chest"):
        assert np.median(np.abs(h[:, sk.JOINT_BODIES.index(b)])) < 0.3, b
    ti = np.concatenate([3 * sk.JOINT_BODIES.index(b) + np.arange(3) for b in TRUNK])
    dev = np.abs(res.clip.hinges[:, ti] - res.transfer_hinges[:, ti]).max(axis=1)
    assert np.median(dev) < 0.1, f"{name}: trunk hinges moved {np.median(dev):.3f} rad from the rotation transfer"
