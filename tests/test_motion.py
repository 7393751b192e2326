"""MotionClip / MotionLibrary: FK through MuJoCo, velocities, resampling, npz files."""

from __future__ import annotations

import json
import os

import mujoco
import numpy as np
import pytest

from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import HINGE_QPOS, build_model
from physhmr.sim.motion import (MotionClip, MotionError, MotionLibrary, kinematics, local_quat_to_hinges)
from physhmr.sim.procedural import random_motion
from physhmr.sim.retarget import fk_numpy


@pytest.fixture(scope="module")
def clip() -> MotionClip:
    return random_motion(seed=3, duration=1.5, fps=30.0)


def test_mujoco_hinge_composition_is_intrinsic_xyz():
    """Each body's three hinges compose as R = Rx(a) Ry(b) Rz(c) (quat_from_xyz)."""
    model = build_model(fixed_root=True)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    h = rng.uniform(-1.2, 1.2, size=sk.NUM_HINGES)
    data.qpos[:] = h  # fixed root: qpos is the 69 hinges
    mujoco.mj_kinematics(model, data)
    ids = np.array([model.body(n).id for n in sk.BODY_NAMES])
    q_world = data.xquat[ids]
    for j, b in enumerate(sk.JOINT_BODIES, start=1):
        parent = sk.PARENT_INDEX[j]
        local = rot.quat_mul(rot.quat_conj(q_world[parent]), q_world[j])
        expect = rot.quat_from_xyz(h[3 * (j - 1):3 * j])
        assert abs(abs(np.dot(local, expect)) - 1.0) < 1e-10, b


def test_numpy_fk_matches_mujoco(clip):
    pos, R, _ = fk_numpy(clip.root_pos, rot.quat_to_mat(clip.root_quat), clip.hinges)
    assert np.abs(pos - clip.body_pos).max() < 1e-9
    assert np.abs(rot.mat_to_quat(R) - rot.mat_to_quat(rot.quat_to_mat(clip.body_quat))).max() < 1e-9


def test_clip_shapes_and_fk_consistency(clip):
    T = clip.num_frames
    assert clip.root_pos.shape == (T, 3) and clip.root_quat.shape == (T, 4)
    assert clip.hinges.shape == (T, 69) and clip.local_quat.shape == (T, 23, 4)
    assert clip.body_pos.shape == (T, 24, 3) and clip.body_quat.shape == (T, 24, 4)
    assert clip.body_vel.shape == (T, 24, 3) and clip.body_angvel.shape == (T, 24, 3)
    assert clip.dof_vel.shape == (T, 69) and clip.site_pos.shape == (T, 19, 3)
    # body 0 is the pelvis = the root
    assert np.allclose(clip.body_pos[:, 0], clip.root_pos)
    # one frame by hand through MuJoCo
    kin = kinematics()
    d = mujoco.MjData(kin.model)
    t = 17
    d.qpos[:3] = clip.root_pos[t]
    d.qpos[3:7] = clip.root_quat[t]
    d.qpos[HINGE_QPOS] = clip.hinges[t]
    mujoco.mj_kinematics(kin.model, d)
    assert np.allclose(d.site_xpos[kin.sid], clip.site_pos[t])
    assert np.allclose(np.abs(np.sum(d.xquat[kin.bid] * clip.body_quat[t], -1)), 1.0)
    assert np.allclose(clip.local_quat, rot.quat_from_xyz(clip.hinges.reshape(T, 23, 3)))


def test_velocities_are_finite_differences_at_fps(clip):
    dt = 1.0 / clip.fps
    t = 10
    v = (clip.body_pos[t + 1] - clip.body_pos[t - 1]) / (2 * dt)
    assert np.allclose(clip.body_vel[t], v)
    assert np.allclose(clip.dof_vel[t], (clip.hinges[t + 1] - clip.hinges[t - 1]) / (2 * dt))
    # angular velocity: rotating the body by w*dt reproduces the next frame to first order
    b = sk.BODY_INDEX["L_Elbow"]
    dq = rot.axis_angle_to_quat(clip.body_angvel[t, b] * dt)
    pred = rot.quat_mul(dq, clip.body_quat[t, b])
    assert rot.quat_angle(rot.quat_mul(pred, rot.quat_conj(clip.body_quat[t + 1, b]))) < 0.02


def test_bad_primary_arrays_are_named():
    T = 5
    h = np.zeros((T, 69))
    h[3, sk.HINGE_NAMES.index("L_Knee_y")] = np.nan
    q = np.tile([1.0, 0, 0, 0], (T, 1))
    with pytest.raises(MotionError, match=r"hinges frame 3 L_Knee_y"):
        MotionClip.from_hinges("bad", 30.0, np.zeros((T, 3)), q, h)
    with pytest.raises(MotionError, match=r"root_pos has shape \(4, 3\)"):
        MotionClip.from_hinges("bad", 30.0, np.zeros((4, 3)), q, np.zeros((T, 69)))
    with pytest.raises(MotionError, match="fps"):
        MotionClip.from_hinges("bad", 0.0, np.zeros((T, 3)), q, np.zeros((T, 69)))


def test_npz_round_trip(clip, tmp_path):
    clip.meta["content"] = "test"
    path = clip.save(tmp_path / "c.npz")
    back = MotionClip.load(path)
    assert back.name == clip.name and back.fps == clip.fps and back.meta == clip.meta
    for k, v in clip.arrays().items():
        assert np.array_equal(getattr(back, k), v), k
    # no pickle inside
    z = np.load(path, allow_pickle=False)
    assert json.loads(str(z["header"]))["format"] == "physhmr.motion_clip"


def test_load_rejects_foreign_npz(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, a=np.zeros(3))
    with pytest.raises(MotionError, match="no 'header'"):
        MotionClip.load(p)
    with pytest.raises(MotionError, match="cannot read"):
        MotionClip.load(tmp_path / "missing.npz")


def test_library_round_trip_and_split(tmp_path):
    clips = [random_motion(seed=s, duration=0.5 + 0.1 * s, name=f"dataset-2_walk_normal_00{s}") for s in range(3)]
    lib = MotionLibrary(clips)
    assert len(lib) == 3 and lib.total_frames == sum(c.num_frames for c in clips)
    p = lib.save(tmp_path / "lib.npz")
    back = MotionLibrary.load(p)
    assert back.names == lib.names
    for a, b in zip(lib, back):
        assert a.num_frames == b.num_frames
        assert np.array_equal(a.body_vel, b.body_vel) and np.array_equal(a.hinges, b.hinges)
    assert back["dataset-2_walk_normal_001"].num_frames == clips[1].num_frames
    split = tmp_path / "test_split.txt"
    split.write_text("dataset-2/dataset-2_walk_normal_002.bvh\n")
    train, test = back.split_names(split)
    assert test == ["dataset-2_walk_normal_002"] and len(train) == 2
    with pytest.raises(MotionError, match="duplicate clip name"):
        MotionLibrary([clips[0], clips[0]])
    with pytest.raises(KeyError, match="no clip named"):
        back["nope"]


def test_resample_keeps_motion_and_branch(clip):
    up = clip.resample(60.0)
    assert up.fps == 60.0
    assert up.num_frames == 2 * (clip.num_frames - 1) + 1
    # every other frame of the 60 fps clip is an original frame
    assert np.abs(up.hinges[::2] - clip.hinges).max() < 1e-9
    assert np.abs(up.body_pos[::2] - clip.body_pos).max() < 1e-9
    # in-between frames lie between their neighbours (smooth motion, no branch jump)
    assert np.abs(np.diff(up.hinges, axis=0)).max() <= np.abs(np.diff(clip.hinges, axis=0)).max() * 0.6 + 1e-9
    down = clip.resample(20.0)
    assert down.num_frames == int(np.floor(clip.duration * 20 + 1e-6)) + 1
    assert np.abs(down.hinges[::2] - clip.hinges[::3]).max() < 1e-9


def test_local_quat_to_hinges_picks_small_branch_and_stays_continuous():
    t = np.linspace(0, 1, 40)
    h = np.zeros((40, 23, 3))
    h[:, 2, 1] = np.linspace(0.2, 2.6, 40)         # a joint bending past 90 degrees about y
    h[:, 5, 0] = np.linspace(-3.0, 3.0, 40)        # a full turn about x
    h[:, 7, 2] = 0.4 * np.sin(6 * t)
    back = local_quat_to_hinges(rot.quat_from_xyz(h))
    assert np.abs(back - h.reshape(40, 69)).max() < 1e-8


# --- command line -------------------------------------------------------------------------------

def test_cli_import_export_and_info(tmp_path, capsys):
    from physhmr.runtime.cli import main
    from physhmr.sim.bvh import write_bvh
    from physhmr.sim.retarget import clip_to_bvh

    folder = tmp_path / "bvh"
    for s in (1, 2):
        write_bvh(folder / f"clip{s}.bvh", clip_to_bvh(random_motion(seed=s, duration=0.4)))
    good = (folder / "clip1.bvh").read_text().splitlines()
    (folder / "broken.bvh").write_text("\n".join(good[:-2]) + "\n")
    split = tmp_path / "split.txt"
    split.write_text("bvh/clip2.bvh\n")
    out = tmp_path / "lib.npz"
    rc = main(["motion", "import", str(folder), "--map", "identity", "--out", str(out), "--quiet",
               "--split", str(split), "--exclude-split", "--no-refine"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "skipped" in err and "broken.bvh" in err and "truncated" in err
    lib = MotionLibrary.load(out)
    assert lib.names == ["clip1"]
    assert np.abs(lib["clip1"].hinges - random_motion(seed=1, duration=0.4).hinges).max() < 1e-4
    assert main(["motion", "info", str(out), "--list"]) == 0
    assert "clip1" in capsys.readouterr().out
    bvh = tmp_path / "back.bvh"
    assert main(["motion", "export-bvh", str(out), "--clip", "clip1", "--out", str(bvh)]) == 0
    assert bvh.read_text().startswith("HIERARCHY")
    # errors are one line, no traceback
    assert main(["motion", "render", str(out), "--clip", "nope", "--out", str(tmp_path / "x.mp4")]) == 2
    assert "no clip named 'nope'" in capsys.readouterr().err
    assert main(["motion", "import", str(tmp_path / "missing"), "--out", str(out)]) == 2
    # units / up overrides of the map's [source] (a Z-up file in metres)
    z = tmp_path / "z.bvh"
    write_bvh(z, clip_to_bvh(random_motion(seed=1, duration=0.2), up="z", units="m"))
    out_z = tmp_path / "z.npz"
    assert main(["motion", "import", str(z), "--map", "identity", "--up", "z", "--units", "m", "--no-refine",
                 "--quiet", "--out", str(out_z)]) == 0
    assert np.abs(MotionLibrary.load(out_z)["z"].hinges - random_motion(seed=1, duration=0.2).hinges).max() < 1e-4


def _gl_backend() -> str | None:
    import subprocess
    import sys
    probe = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\".1\"/>"
             "</worldbody></mujoco>'); r = mujoco.Renderer(m, 16, 16)")
    for gl in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=gl)
        try:
            if subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, timeout=60).returncode == 0:
                return gl
        except subprocess.TimeoutExpired:
            continue
    return None


def test_cli_render_writes_an_mp4(tmp_path):
    import subprocess
    import sys
    gl = _gl_backend()
    if gl is None:
        pytest.skip("no offscreen OpenGL backend works here (tried MUJOCO_GL=egl and osmesa)")
    from physhmr.sim.procedural import walk
    clip = walk(duration=0.5).save(tmp_path / "walk.npz")
    out = tmp_path / "walk.mp4"
    r = subprocess.run([sys.executable, "-m", "physhmr.runtime.cli", "motion", "render", str(clip), "--out", str(out),
                        "--width", "160", "--height", "120"], env=dict(os.environ, MUJOCO_GL=gl),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import cv2
    cap = cv2.VideoCapture(str(out))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 16
    ok, frame = cap.read()
    assert ok and frame.shape == (120, 160, 3) and frame.std() > 5  # not a blank image
    sheet = tmp_path / "walk.png"
    r = subprocess.run([sys.executable, "-m", "physhmr.runtime.cli", "motion", "render", str(clip), "--out", str(sheet),
                        "--width", "80", "--height", "100", "--sheet", "3"], env=dict(os.environ, MUJOCO_GL=gl),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert cv2.imread(str(sheet)).shape == (100, 240, 3)


def test_graft_arms_takes_the_donors_arms_and_keeps_the_rest():
    from physhmr.sim.motion import ARM_HINGES, graft_arms, ping_pong
    from physhmr.sim.procedural import walk, wave

    assert list(ping_pong(np.arange(9), 4)) == [0, 1, 2, 3, 2, 1, 0, 1, 2]  # back and forth, no jump
    base, donor = walk(duration=2.0), wave(duration=1.0)  # the donor is shorter than the base
    g = graft_arms(base, donor, start=5)
    arms = list(ARM_HINGES)
    names = [sk.HINGE_NAMES[i] for i in arms]
    assert len(arms) == 30 and all(n.startswith(("L_", "R_")) for n in names) and "L_Hip_x" not in names
    legs = [i for i in range(sk.NUM_HINGES) if i not in ARM_HINGES]
    np.testing.assert_array_equal(g.hinges[:, legs], base.hinges[:, legs])
    np.testing.assert_array_equal(g.root_pos, base.root_pos)
    idx = ping_pong(5 + np.arange(base.num_frames), donor.num_frames)
    np.testing.assert_array_equal(g.hinges[:, arms], donor.hinges[idx][:, arms])
    assert np.abs(np.diff(g.hinges[:, arms], axis=0)).max() <= np.abs(np.diff(donor.hinges[:, arms], axis=0)).max() + 1e-12
    # FK recomputed: the wrists follow the donor's pose, the feet stay the base's
    wr = sk.BODY_NAMES.index("R_Wrist")
    ft = [sk.BODY_NAMES.index(n) for n in ("L_Ankle", "R_Ankle")]
    np.testing.assert_allclose(g.body_pos[:, ft], base.body_pos[:, ft], atol=1e-9)
    assert np.abs(g.body_pos[:, wr] - base.body_pos[:, wr]).max() > 0.05
    assert g.meta["graft_arms"] == donor.name and g.name == f"{base.name}+arms-{donor.name}-5"
    with pytest.raises(MotionError, match="start 99 outside donor"):
        graft_arms(base, donor, start=99)
    with pytest.raises(MotionError, match="fps.*resample one first"):
        graft_arms(base, donor.resample(60.0))


def test_motion_graft_cli_writes_grafts_their_bases_and_a_split(tmp_path, capsys):
    from dataclasses import replace

    from physhmr.runtime.cli import build_parser
    from physhmr.sim.procedural import walk, wave

    clips = [replace(walk(duration=1.0), name="d_walk_calm_001", meta={"content": "walk", "style": "calm"}),
             replace(walk(duration=1.0, speed=0.8), name="d_walk_calm_002", meta={"content": "walk", "style": "calm"}),
             replace(wave(duration=1.0), name="d_wave_calm_001", meta={"content": "wave", "style": "calm"})]
    MotionLibrary(clips).save(tmp_path / "lib.npz")
    (tmp_path / "split.txt").write_text("d_walk_calm_002\n")  # a test clip: never a base
    a = build_parser().parse_args(["motion", "graft", str(tmp_path / "lib.npz"), "--split-file", str(tmp_path / "split.txt"),
                                   "--count", "2", "--with-bases", "--sides", "--mirror", "0.5", "--out", str(tmp_path / "g.npz")])
    assert a.func(a) == 0
    g = MotionLibrary.load(tmp_path / "g.npz")
    grafts = [c for c in g if "graft_base" in c.meta]
    assert grafts and all(c.name.startswith("d_walk_calm_001+L-d_wave_calm_001-") and "+R-d_wave_calm_001-" in c.name
                          for c in grafts)
    assert all(c.meta["style"] == "calm+arms" for c in grafts) and "d_walk_calm_001" in g.names
    assert (tmp_path / "g.split.txt").read_text().split() == g.names
    a = build_parser().parse_args(["motion", "graft", str(tmp_path / "lib.npz"), "--donors", "kick", "--out",
                                   str(tmp_path / "x.npz")])
    with pytest.raises(Exception, match=r"no clips of the donor contents \['kick'\]"):
        a.func(a)


def test_mirrored_and_two_donor_grafts():
    """A mirrored arm is the other arm's reflection through the sagittal plane (to the model's own few-mm
    asymmetry; unmirrored it is tens of cm off); ``right=`` takes the right arm from another donor."""
    from physhmr.sim.motion import ARM_HINGES, graft_arms, grafted_clips, mirror_arm

    T = 4
    rng = np.random.default_rng(0)
    h = np.zeros((T, sk.NUM_HINGES))
    h[:, list(ARM_HINGES)] = rng.uniform(-0.8, 0.8, (T, len(ARM_HINGES)))
    root_p, root_q = np.tile([0.0, 0.0, 1.0], (T, 1)), np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    a = MotionClip.from_hinges("a", 30.0, root_p, root_q, h)
    m = graft_arms(a, a, 0, mirror=True)
    names = list(sk.BODY_NAMES)
    for j in ("Elbow", "Wrist", "Hand"):
        reflected = a.body_pos[:, names.index("R_" + j)] * [1.0, -1.0, 1.0]
        assert np.abs(m.body_pos[:, names.index("L_" + j)] - reflected).max() < 0.02
        assert np.abs(a.body_pos[:, names.index("L_" + j)] - reflected).max() > 0.1
    np.testing.assert_array_equal(mirror_arm(m.hinges, "R"), h[:, [i for i in ARM_HINGES if sk.HINGE_NAMES[i][0] == "R"]])
    assert m.meta["graft_mirror"] == "LR" and m.name.endswith("-0m")
    b = MotionClip.from_hinges("b", 30.0, root_p, root_q, -h)
    two = graft_arms(a, a, 1, right=(b, 2, False))
    lh = [i for i in ARM_HINGES if sk.HINGE_NAMES[i].startswith("L_")]
    rh = [i for i in ARM_HINGES if sk.HINGE_NAMES[i].startswith("R_")]
    np.testing.assert_array_equal(two.hinges[:, lh], h[[1, 2, 3, 2]][:, lh])
    np.testing.assert_array_equal(two.hinges[:, rh], -h[[2, 3, 2, 1]][:, rh])
    assert two.name == "a+L-a-1+R-b-2" and two.meta["graft_right"] == "b" and two.meta["graft_base"] == "a"
    walks = [replace_meta(a, "w1", "walk"), replace_meta(b, "w2", "walk")]
    donors = [replace_meta(a, "g1", "wave"), replace_meta(b, "g2", "wave")]
    g = grafted_clips(walks + donors, 6, ["walk"], ["wave"], 3, sides=True, mirror=0.5)
    assert g and all("+L-g" in c.name and "+R-g" in c.name for c in g)
    assert grafted_clips(walks + donors, 6, ["walk"], ["wave"], 3, sides=True, mirror=0.5)[0].name == g[0].name
    with pytest.raises(MotionError, match="mirror 2.0 is a probability"):
        grafted_clips(walks + donors, 1, ["walk"], ["wave"], 0, mirror=2.0)


def replace_meta(clip, name, content):
    return MotionClip.from_hinges(name, clip.fps, clip.root_pos, clip.root_quat, clip.hinges, {"content": content})


def test_mirror_clip_reflects_the_body_turns_the_other_way_and_mirrors_back():
    """The mirror image of a turning walk: every body is the other side's reflected through the x-z plane (to
    the model's own ~1 cm left / right asymmetry; the clip itself is tens of cm off it), the turn goes the other
    way, the content's side is swapped, the joint limits hold, the feet stay on the floor, and mirroring again
    gives the clip back."""
    from physhmr.sim import rotations as rot
    from physhmr.sim.motion import MIRROR_SUFFIX, mirror_clip, mirror_content, mirrored_clips
    from physhmr.sim.procedural import walk

    base = walk(duration=2.0, speed=1.0)
    T = base.num_frames
    yaw = np.linspace(0.0, 0.8, T)  # turning left, 0.8 rad over the clip
    turn = np.stack([np.cos(yaw / 2), np.zeros(T), np.zeros(T), np.sin(yaw / 2)], axis=1)
    root_q = rot.quat_mul(turn, base.root_quat)
    h = base.hinges.copy()
    h[:, sk.HINGE_NAMES.index("L_Shoulder_x")] = 0.9  # the left arm raised, the right one down
    c = MotionClip.from_hinges("d_walk-turn-left_calm_001", 30.0, base.root_pos, root_q, h,
                               {"content": "walk-turn-left", "style": "calm"})
    m = mirror_clip(c)
    assert m.name == c.name + MIRROR_SUFFIX and m.meta["mirror_of"] == c.name
    assert m.meta["content"] == "walk-turn-right" and m.meta["style"] == "calm"
    assert mirror_content("raise-up-left-hand") == "raise-up-right-hand" and mirror_content("walk-back") == "walk-back"
    names = list(sk.BODY_NAMES)
    other = [names.index({"L": "R", "R": "L"}[n[0]] + n[1:]) if n[:2] in ("L_", "R_") else i for i, n in enumerate(names)]
    reflected = c.body_pos[:, other] * [1.0, -1.0, 1.0]
    assert np.abs(m.body_pos - reflected).max() < 0.02
    assert np.abs(c.body_pos - reflected).max() > 0.2
    lw, rw = names.index("L_Wrist"), names.index("R_Wrist")
    assert np.abs(c.body_pos[:, lw, 2] - c.body_pos[:, rw, 2]).mean() > 0.1  # the arms at other heights ...
    assert np.abs(m.body_pos[:, rw, 2] - c.body_pos[:, lw, 2]).max() < 0.02  # ... and the right arm now the left's
    # the heading turns right: the pelvis's forward axis in the world, its yaw rate the other sign
    fwd = lambda q: rot.quat_rotate(q, np.tile([1.0, 0.0, 0.0], (len(q), 1)))  # noqa: E731
    yaw_of = lambda clip: np.unwrap(np.arctan2(fwd(clip.root_quat)[:, 1], fwd(clip.root_quat)[:, 0]))  # noqa: E731
    assert yaw_of(c)[-1] - yaw_of(c)[0] > 0.7 and yaw_of(m)[-1] - yaw_of(m)[0] < -0.7
    lim = sk.HINGE_LIMITS
    inside = lambda x: (x >= lim[:, 0] - 1e-9) & (x <= lim[:, 1] + 1e-9)  # noqa: E731
    np.testing.assert_array_equal(inside(m.hinges), inside(c.hinges)[:, [sk.HINGE_NAMES.index(
        ({"L": "R", "R": "L"}[n[0]] + n[1:]) if n[:2] in ("L_", "R_") else n) for n in sk.HINGE_NAMES]])
    feet = [sk.BODY_INDEX[n] for n in sk.FOOT_BODIES]
    assert abs(np.median(m.body_pos[:, feet, 2].min(1)) - np.median(c.body_pos[:, feet, 2].min(1))) < 1e-6
    back = mirror_clip(m)
    assert back.name == c.name and "mirror_of" not in back.meta and back.meta["content"] == "walk-turn-left"
    np.testing.assert_allclose(back.hinges, c.hinges, atol=1e-12)
    np.testing.assert_allclose(back.body_pos, c.body_pos, atol=1e-6)
    assert [x.name for x in mirrored_clips([c, back])] == [m.name, m.name]


def test_motion_mirror_cli_writes_the_mirrors_under_their_names_or_suffixed(tmp_path):
    from dataclasses import replace

    from physhmr.runtime.cli import build_parser
    from physhmr.sim.motion import MIRROR_SUFFIX
    from physhmr.sim.procedural import walk, wave

    clips = [replace(walk(duration=1.0), name="d_walk-left_calm_001", meta={"content": "walk-left"}),
             replace(wave(duration=1.0), name="d_wave-right-hand_calm_001", meta={"content": "wave-right-hand"})]
    MotionLibrary(clips).save(tmp_path / "lib.npz")
    a = build_parser().parse_args(["motion", "mirror", str(tmp_path / "lib.npz"), "--keep-names", "--out", str(tmp_path / "m.npz")])
    assert a.func(a) == 0
    m = MotionLibrary.load(tmp_path / "m.npz")
    assert m.names == [c.name for c in clips] and [m[n].meta["content"] for n in m.names] == ["walk-right", "wave-left-hand"]
    assert all(m[n].meta["mirror_of"] == n for n in m.names)
    np.testing.assert_allclose(m["d_walk-left_calm_001"].root_pos[:, 1], -clips[0].root_pos[:, 1])
    a = build_parser().parse_args(["motion", "mirror", str(tmp_path / "lib.npz"), "--contents", "wave", "--out", str(tmp_path / "w.npz")])
    assert a.func(a) == 0
    assert MotionLibrary.load(tmp_path / "w.npz").names == ["d_wave-right-hand_calm_001" + MIRROR_SUFFIX]
    a = build_parser().parse_args(["motion", "mirror", str(tmp_path / "lib.npz"), "--contents", "kick", "--out", str(tmp_path / "k.npz")])
    with pytest.raises(Exception, match="no clip's content starts with 'kick'"):
        a.func(a)
