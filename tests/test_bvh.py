"""BVH reader/writer: parsing, FK conventions, Euler orders, round trips, and error messages."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import numpy as np
import pytest

from physhmr.sim.bvh import BvhError, axis_rotation, euler_from_matrix, parse_bvh, read_bvh, write_bvh

SHARED = Path(os.environ.get("PHYSHMR_SHARED", Path(__file__).resolve().parents[1] / ".." / "shared"))
BANDAI = SHARED / "mocap" / "bandai-namco"

SMALL = """HIERARCHY
ROOT hip
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 90 2 0 0 0 90 0 0
1 90 2 90 0 0 0 0 0
"""


def test_parse_small_and_fk_conventions():
    m = parse_bvh(SMALL, "small.bvh")
    assert m.names == ["hip", "knee"]
    assert m.joints[0].rotation_order == "ZXY" and m.joints[1].rotation_order == "XYZ"
    assert m.num_frames == 2 and m.fps == 30.0  # 0.0333333 s is a rounded 1/30
    p, R = m.fk(units="cm", up="y")
    # Y-up file (x, y, z) -> ours (z, x, y): hip at file (1, 90, 2) cm -> (0.02, 0.01, 0.90) m
    assert np.allclose(p[:, 0], [0.02, 0.01, 0.90])
    # frame 0: knee bent 90 deg about file x: the shin (file -y) turns to file -z -> our -x
    assert np.allclose(p[0, 1], [0.02, 0.01, 0.50])
    tip = m.end_site_positions(p, R, units="cm", up="y")[1]
    assert np.allclose(tip[0], [0.02 - 0.40, 0.01, 0.50], atol=1e-9)
    # frame 1: hip rotated 90 deg about file z: the leg (file -y) turns to file +x -> our +y
    assert np.allclose(p[1, 1], [0.02, 0.41, 0.90], atol=1e-9)
    # Z-up interpretation keeps the axes
    pz, _ = m.fk(units="m", up="z")
    assert np.allclose(pz[0, 0], [1, 90, 2])


@pytest.mark.parametrize("order", ["".join(p) for p in itertools.permutations("XYZ")])
def test_euler_round_trip_every_order(order):
    rng = np.random.default_rng(1)
    ang = rng.uniform(-1.4, 1.4, size=(50, 3))
    R = np.eye(3)
    R = axis_rotation(order[0], ang[:, 0]) @ axis_rotation(order[1], ang[:, 1]) @ axis_rotation(order[2], ang[:, 2])
    back = euler_from_matrix(R, order)
    assert np.abs(back - ang).max() < 1e-9


def test_write_read_round_trip(tmp_path):
    m = parse_bvh(SMALL, "small.bvh")
    rng = np.random.default_rng(2)
    m.frames = rng.uniform(-170, 170, size=(7, m.frames.shape[1]))
    p = write_bvh(tmp_path / "out.bvh", m)
    back = read_bvh(p)
    assert back.names == m.names
    assert [j.channels for j in back.joints] == [j.channels for j in m.joints]
    assert np.abs(back.frames - m.frames).max() < 1e-6
    assert np.allclose(back.joints[1].end_site, m.joints[1].end_site)
    assert abs(back.frame_time - m.frame_time) < 1e-8


def _bad(tmp_path, text: str) -> Path:
    p = tmp_path / "bad.bvh"
    p.write_text(text)
    return p


def test_truncated_file_names_file_and_line(tmp_path):
    lines = SMALL.splitlines()
    p = _bad(tmp_path, "\n".join(lines[:-1]) + "\n")  # last frame missing
    with pytest.raises(BvhError, match=r"bad\.bvh:\d+: Frames: 2 declared, 1 found \(file truncated\?\)"):
        read_bvh(p)
    p = _bad(tmp_path, "\n".join(lines[:8]))  # cut inside the hierarchy
    with pytest.raises(BvhError, match=r"bad\.bvh:\d+: (unexpected end of HIERARCHY|no MOTION)"):
        read_bvh(p)


def test_channel_count_mismatch(tmp_path):
    p = _bad(tmp_path, SMALL.replace("1 90 2 90 0 0 0 0 0", "1 90 2 90 0 0 0 0"))
    with pytest.raises(BvhError, match=r"bad\.bvh:20: frame 1: 8 values, hierarchy declares 9 channels"):
        read_bvh(p)
    p = _bad(tmp_path, SMALL.replace("CHANNELS 3 Xrotation Yrotation Zrotation", "CHANNELS 3 Xrotation Yrotation"))
    with pytest.raises(BvhError, match=r"bad\.bvh:\d+: joint knee: unknown channel 'End'"):
        read_bvh(p)


def test_nan_frame_names_joint_and_value(tmp_path):
    p = _bad(tmp_path, SMALL.replace("1 90 2 90 0 0 0 0 0", "1 90 2 90 0 0 0 nan 0"))
    with pytest.raises(BvhError, match=r"bad\.bvh:20: frame 1: joint knee Yrotation = 'nan' \(non-finite\)"):
        read_bvh(p)
    p = _bad(tmp_path, SMALL.replace("1 90 2 90 0 0 0 0 0", "1 90 2 90 0 0 0 x 0"))
    with pytest.raises(BvhError, match=r"bad\.bvh:20: frame 1: not a number: 'x'"):
        read_bvh(p)


def test_bad_offset_and_header(tmp_path):
    p = _bad(tmp_path, SMALL.replace("OFFSET 0 -40 0\n    CHANNELS", "OFFSET 0 abc 0\n    CHANNELS"))
    with pytest.raises(BvhError, match=r"bad\.bvh:8: joint knee OFFSET: expected a number, found 'abc'"):
        read_bvh(p)
    p = _bad(tmp_path, SMALL.replace("Frame Time: 0.0333333", "Frame Time: -1"))
    with pytest.raises(BvhError, match="Frame Time must be positive"):
        read_bvh(p)
    with pytest.raises(BvhError, match="cannot read"):
        read_bvh(tmp_path / "missing.bvh")


@pytest.mark.skipif(not BANDAI.is_dir(), reason=f"Bandai-Namco BVH data not found under {BANDAI} (set PHYSHMR_SHARED)")
def test_parse_shared_bandai_clip():
    f = BANDAI / "dataset-1" / "dataset-1_walk_normal_001.bvh"
    if not f.exists():
        pytest.skip(f"{f} is absent")
    m = read_bvh(f)
    assert len(m.joints) == 22 and m.names[:3] == ["joint_Root", "Hips", "Spine"]
    assert all(len(j.channels) == 6 and j.rotation_order == "ZXY" for j in m.joints)
    assert m.fps == 30.0 and m.num_frames > 100
    p, _ = m.fk(units="cm", up="y")
    # a standing adult: head 1.4-1.8 m above the feet, toes near the floor
    head, toe = p[:, m.index("Head"), 2], p[:, m.index("Toes_L"), 2]
    assert 1.3 < np.median(head - toe) < 1.8
    assert abs(np.percentile(toe, 5)) < 0.08
