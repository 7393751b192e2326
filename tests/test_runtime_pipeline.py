"""The streaming runtime: replay determinism, recovery, NaN handling, real-time drops, dying sources."""

from __future__ import annotations

import time

import numpy as np
import pytest

from physhmr.runtime import recording as recmod
from physhmr.runtime.pipeline import Pipeline, PipelineConfig, PipelineError, open_source
from physhmr.runtime.recording import load_recording
from physhmr.runtime.sources import Source, SourceError
from physhmr.sim import procedural
from physhmr.sim import skeleton as sk

from _runtime_helpers import make_teacher_bundle, synthetic


@pytest.fixture(scope="module")
def wave():
    return procedural.wave(1.5)


@pytest.fixture(scope="module")
def teacher0(tmp_path_factory):
    return make_teacher_bundle(tmp_path_factory.mktemp("teacher0"))


def _run(opened, **kw):
    kw.setdefault("progress", False)
    return Pipeline(opened, PipelineConfig(**kw)).run()


def test_replay_is_bit_for_bit_deterministic(tmp_path, wave):
    bundle = make_teacher_bundle(tmp_path / "t", weight_scale=1e-3, seed=3)  # non-trivial actions
    recs = []
    for i in range(2):
        opened, _ = synthetic(wave)
        s = _run(opened, mode="track", teacher=str(bundle), record=str(tmp_path / f"run{i}.npz"))
        assert s.ticks == wave.num_frames and s.error == ""
        recs.append(load_recording(tmp_path / f"run{i}.npz"))
    a, b = recs
    assert len(a) == wave.num_frames and a.summary is not None
    for k in recmod.FIELDS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # the physics really ran (not a kinematic copy of the reference)
    assert np.abs(a["qpos"][:, 7:] - a["kin_hinges"]).max() > 1e-3


def test_no_person_recovery_stands_then_resumes(tmp_path, wave, teacher0):
    opened, src = synthetic(wave)
    inner = opened.pose_stage

    class Occluded:  # the person disappears for frames 10..24
        def process(self, frame):
            r = inner.process(frame)
            if 10 <= frame.source_index < 25:
                r.found = False
                r.confidence[:] = 0
            return r

    opened.pose_stage = Occluded()
    s = _run(opened, mode="track", teacher=str(teacher0), record=str(tmp_path / "r.npz"), no_person_ticks=3)
    rec = load_recording(tmp_path / "r.npz")
    person = rec["person"]
    assert not person[10:25].any() and person[:10].all() and person[26:].all()
    standing = (rec["flags"] & recmod.FLAG_NO_PERSON) > 0
    assert standing[14:25].all() and not standing[:10].any() and not standing[27:].any()
    assert (rec["mode"][14:25] == recmod.MODE_CODES["standing"]).all()
    assert rec["body_pos"][:, sk.BODY_INDEX["Head"], 2].min() > 1.2  # never fell
    assert s.resets == 0
    # resuming is smooth: no hinge jumps more than 0.3 rad between ticks
    assert np.abs(np.diff(rec["qpos"][:, 7:], axis=0)).max() < 0.3


def test_fall_resets_to_kin_pose_and_blends_output(tmp_path, wave):
    bundle = make_teacher_bundle(tmp_path / "collapse", bias=np.where(np.arange(sk.NUM_HINGES) % 3 == 0, 1.0, -1.0),
                                 multiplier=1.0)  # drives every joint hard: the avatar falls
    opened, _ = synthetic(wave)
    s = _run(opened, mode="track", teacher=str(bundle), record=str(tmp_path / "r.npz"), blend_ticks=5)
    rec = load_recording(tmp_path / "r.npz")
    assert s.resets >= 1
    i = int(np.nonzero(rec["flags"] & recmod.FLAG_RESET)[0][0])
    # output blended from the pre-reset pose over the following ticks
    assert (rec["flags"][i + 1:i + 5] & recmod.FLAG_BLENDING).all()
    # reset pose: the Kin pose lifted clear of the floor (sites above 1 cm), upright
    opened2, _ = synthetic(wave)
    p = Pipeline(opened2, PipelineConfig(mode="track", teacher=str(bundle), progress=False))
    from physhmr.runtime.stages import Pose
    p._init_state()
    p.summary = type("S", (), {"resets": 0})()
    p._reset_to(Pose(wave.root_pos[5], wave.root_quat[5], wave.hinges[5]), p._current_pose())
    sites = p.sim.site_pos[0]
    assert sites[:, 2].min() >= 0.012 + 0.03 - 1e-6
    np.testing.assert_allclose(p.sim.hinge_pos[0], np.clip(wave.hinges[5], sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]))


def test_reset_velocities_are_capped_finite_differences():
    from physhmr.runtime.stages import RESET_MAX_HINGE_VEL, RESET_MAX_LINVEL, Pose, reset_velocities
    from physhmr.sim import rotations as rot

    h0 = np.zeros(sk.NUM_HINGES)
    h1 = h0.copy()
    h1[0], h1[1] = 0.02, 1.0  # 0.4 rad/s, and 20 rad/s (capped)
    a = Pose(np.array([0.0, 0.0, 0.9]), np.array([1.0, 0.0, 0.0, 0.0]), h0)
    b = Pose(np.array([0.05, 0.0, 0.9]), rot.quat_from_axis("z", np.array(0.1)), h1)
    v = reset_velocities(a, b, 0.05, 0.5)
    np.testing.assert_allclose(v["root_linvel"], [0.5, 0.0, 0.0], atol=1e-12)  # half of 1 m/s
    np.testing.assert_allclose(v["root_angvel"], [0.0, 0.0, 1.0], atol=1e-9)  # half of 2 rad/s about z
    assert v["hinge_vel"][0] == pytest.approx(0.2) and v["hinge_vel"][1] == RESET_MAX_HINGE_VEL
    fast = Pose(np.array([1.0, 0.0, 0.9]), a.root_quat, h0)  # 20 m/s: capped, direction kept
    np.testing.assert_allclose(reset_velocities(a, fast, 0.05, 1.0)["root_linvel"], [RESET_MAX_LINVEL, 0, 0])
    for share, span in ((0.0, 0.05), (1.0, 0.0)):
        z = reset_velocities(a, b, span, share)
        assert not any(np.any(x) for x in z.values())


def test_fall_reset_starts_with_a_share_of_kins_velocity(wave, teacher0):
    from physhmr.runtime.stages import Pose

    dt = 1.0 / 30.0
    pa = Pose(wave.root_pos[4], wave.root_quat[4], wave.hinges[4])
    pb = Pose(wave.root_pos[4] + [0.03, 0.0, 0.0], wave.root_quat[5], wave.hinges[5])  # + 0.9 m/s forward
    for share, moving in ((1.0, True), (1.0, False), (0.0, True)):
        opened, _ = synthetic(wave)
        p = Pipeline(opened, PipelineConfig(mode="track", teacher=str(teacher0), progress=False,
                                            reset_velocity=share, reset_balance_speed=0.0))
        p._init_state()
        p.summary = type("S", (), {"resets": 0})()
        p._kin_hist = [(4 * dt, pa), (5 * dt, pb)]
        p._reset_to(pb, p._current_pose(), moving=moving)
        vx = float(p.sim.qvel[0, 0])
        want = share * float(pb.root_pos[0] - pa.root_pos[0]) / dt if moving else 0.0
        assert vx == pytest.approx(want, abs=1e-9), (share, moving)
        if moving and share:
            hv = p.sim.hinge_vel[0]
            assert np.abs(hv).max() > 0 and np.abs(hv).max() <= 10.0


def test_fall_reset_is_tipped_over_the_feet_only_when_kin_stands(wave, teacher0):
    import mujoco

    from physhmr.runtime.stages import KinMotion, Pose
    from physhmr.sim.rotations import quat_from_axis

    lean = Pose(np.array([0.0, 0.0, sk.standing_height()]), quat_from_axis("y", np.array(0.15)),
                np.zeros(sk.NUM_HINGES))

    def com_off(sim):
        m, d = sim.model, sim.get_data(0)
        mujoco.mj_comPos(m, d)
        feet = [m.body(n).id for n in ("L_Ankle", "L_Toe", "R_Ankle", "R_Toe")]
        return float(np.linalg.norm(d.subtree_com[m.body("Pelvis").id][:2] - d.xpos[feet].mean(0)[:2]))

    offs = {}
    for gate, speed in ((0.0, 0.0), (0.4, 0.0), (0.4, 1.0)):
        opened, _ = synthetic(wave)
        p = Pipeline(opened, PipelineConfig(mode="track", teacher=str(teacher0), progress=False,
                                            reset_balance_speed=gate, reset_velocity=0.5))
        p._init_state()
        p.summary = type("S", (), {"resets": 0})()
        p._kin_motion = KinMotion()
        for i in range(8):  # Kin's root standing still, or walking at 1 m/s
            p._kin_motion.push(i / 30.0, Pose(np.array([speed * i / 30.0, 0.0, 0.9]), lean.root_quat, lean.hinges))
        moved = Pose(lean.root_pos + [speed / 30.0, 0.0, 0.0], lean.root_quat, lean.hinges)
        p._kin_hist = [(6 / 30.0, lean), (7 / 30.0, moved)]
        p._reset_to(moved, p._current_pose(), moving=True)
        offs[(gate, speed)] = com_off(p.sim)
        # a walker's reset keeps half of Kin's velocity; one tipped over its feet starts at rest
        assert float(p.sim.qvel[0, 0]) == pytest.approx(0.5 * speed if (gate, speed) != (0.4, 0.0) else 0.0)
    assert offs[(0.4, 0.0)] < 0.01  # standing: balanced
    assert offs[(0.0, 0.0)] > 0.1 and offs[(0.4, 1.0)] > 0.1  # gate off, or a walker: Kin's pose as it is
    def at(x, y=0.0):
        return Pose(np.array([x, y, 0.9]), lean.root_quat, lean.hinges)

    s = KinMotion(window_s=0.33)
    assert s.speed() is None and s.velocities(1.0) is None
    for i in range(30):  # a walker at 1 m/s
        s.push(i / 30.0, at(i / 30.0))
    assert s.speed() == pytest.approx(1.0)
    s.push(0.5, at(5.0))  # out of order: ignored
    assert s.speed() == pytest.approx(1.0)
    still = KinMotion()
    for i in range(30):  # standing, +-2 cm of jitter (1.2 m/s frame to frame): well under the gate
        still.push(i / 30.0, at(0.02 * (-1) ** i))
    assert still.speed() < 0.15


def test_nan_policy_output_skips_ticks_and_holds(tmp_path, wave, caplog):
    bundle = make_teacher_bundle(tmp_path / "nan", bias=np.nan)
    opened, _ = synthetic(wave)
    s = _run(opened, mode="track", teacher=str(bundle), record=str(tmp_path / "r.npz"))
    rec = load_recording(tmp_path / "r.npz")
    assert s.nan_skipped == s.ticks == wave.num_frames
    assert ((rec["flags"] & recmod.FLAG_NAN_SKIPPED) > 0).all()
    assert np.isfinite(rec["qpos"]).all()
    # holding the initial standing targets: upright, hardly moving
    assert rec["body_pos"][:, sk.BODY_INDEX["Head"], 2].min() > 1.3
    assert any("teacher policy: non-finite output" in r.message for r in caplog.records)


class SlowPose:
    """An artificially slow pose stage (e.g. an overloaded CPU)."""

    def __init__(self, inner, delay_s):
        self.inner, self.delay_s = inner, delay_s

    def process(self, frame):
        time.sleep(self.delay_s)
        return self.inner.process(frame)


def test_realtime_slow_pose_drops_frames_latency_bounded(wave):
    opened, src = synthetic(wave, realtime=True)
    opened.pose_stage = SlowPose(opened.pose_stage, 0.09)
    pipe = Pipeline(opened, PipelineConfig(mode="kinematic", realtime=True, progress=False))
    s = pipe.run()
    n = wave.num_frames
    assert s.frames < n  # the pose stage could not keep up: frames were dropped ...
    assert s.drops_capture > 0 and s.drops_capture + s.frames >= n - 2
    c2c = s.capture_to_command_ms
    assert c2c["p99"] < 600  # ... while latency stays bounded (0.09 s pose + one tick, generous margin)
    # latency does not grow over the run: the last results are no older than the first ones
    c = np.asarray(pipe.c2c)
    k = max(1, len(c) // 3)
    assert np.median(c[-k:]) < np.median(c[:k]) + 100.0
    # the control loop kept ticking at ~30 Hz of wall time meanwhile (generous: loaded machine)
    assert s.ticks >= 0.5 * n and s.error == ""


class DyingSource(Source):
    """Delivers ``n`` synthetic frames, then the device fails."""

    def __init__(self, inner, n):
        super().__init__(fps=None)
        self.inner, self.n = inner, n

    def _raw(self):
        for i, f in enumerate(self.inner):
            if i == self.n:
                raise SourceError("webcam 0: device unplugged")
            yield f


def test_source_dies_mid_stream_clean_exit_readable_recording(tmp_path, wave):
    opened, src = synthetic(wave)
    opened.source = DyingSource(src, 20)
    s = _run(opened, mode="kinematic", record=str(tmp_path / "r.npz"), telemetry=str(tmp_path / "t.jsonl"))
    assert "device unplugged" in s.error
    rec = load_recording(tmp_path / "r.npz")
    assert len(rec) == 20 and rec.summary is not None and "device unplugged" in rec.summary["error"]
    lines = (tmp_path / "t.jsonl").read_text().splitlines()
    assert len(lines) == 21 and '"summary"' in lines[-1]
    import json
    first, last = json.loads(lines[5]), json.loads(lines[-1])["summary"]
    assert {"pose", "camera", "kin", "policy", "sim", "output", "tick"} <= set(first["lat_ms"])
    assert first["age_ms"] >= 0 and first["person"] and {"capture", "pose", "render"} <= set(first["drops"])
    assert set(first["plaus"]) == {"fs_mm", "hv_mm2", "pen_mm"} and first["plaus"]["pen_mm"] is not None
    assert last["ticks"] == 20 and last["latency_ms"]["tick"]["n"] == 20 and last["capture_to_command_ms"]["p99"] > 0


def test_recording_survives_a_crash(tmp_path):
    """Rows flushed each second are readable without close(); a damaged directory is recovered."""
    path = tmp_path / "crash.npz"
    r = recmod.Recorder(path, {"source": "test"}, fps=30.0)
    row = {k: np.zeros(shape, dtype) for k, (shape, dtype) in recmod.FIELDS.items()}
    for t in range(75):
        row["tick"] = t
        r.append(**row)
    # the process dies here: no close()
    rec = load_recording(path)
    assert rec.summary is None and len(rec) == 60  # lost < 1 s (15 rows)
    np.testing.assert_array_equal(rec["tick"], np.arange(60))
    raw = path.read_bytes()
    path.write_bytes(raw[:-40])  # crash while appending: central directory cut
    rec2 = load_recording(path)
    assert rec2.recovered and len(rec2) == 60


def test_recording_background_writer(tmp_path):
    """Real time writes chunks from a writer thread (an fsync never holds up a tick): the same file."""
    rows = []
    for background in (False, True):
        path = tmp_path / f"bg{background}.npz"
        r = recmod.Recorder(path, {"source": "test"}, fps=30.0, background=background)
        row = {k: np.zeros(shape, dtype) for k, (shape, dtype) in recmod.FIELDS.items()}
        for t in range(75):
            row["tick"] = t
            r.append(**row)
        r.drain()
        assert len(load_recording(path)) == 60  # flushed chunks are on disk before close
        r.close({"ticks": 75})
        rec = load_recording(path)
        assert rec.summary == {"ticks": 75}
        rows.append(rec["tick"])
    np.testing.assert_array_equal(rows[0], np.arange(75))
    np.testing.assert_array_equal(rows[1], rows[0])


def test_replay_of_a_recording_through_the_loop(tmp_path, wave):
    opened, _ = synthetic(wave)
    _run(opened, mode="kinematic", record=str(tmp_path / "a.npz"))
    cfg = PipelineConfig(mode="kinematic", record=str(tmp_path / "b.npz"), progress=False)
    re = open_source(str(tmp_path / "a.npz"), cfg)
    assert re.frames == wave.num_frames and re.camera is not None
    from physhmr.runtime.stages import ReferenceKin
    re.kin = ReferenceKin(wave)
    s = Pipeline(re, cfg).run()
    a, b = load_recording(tmp_path / "a.npz"), load_recording(tmp_path / "b.npz")
    assert s.ticks == len(a)
    np.testing.assert_array_equal(a["keypoints_px"], b["keypoints_px"])
    np.testing.assert_array_equal(a["qpos"], b["qpos"])


def test_bad_inputs_name_themselves(tmp_path, wave):
    cfg = PipelineConfig(progress=False)
    with pytest.raises(PipelineError, match="unknown source 'nosuch://x'"):
        open_source("nosuch://x", cfg)
    with pytest.raises(PipelineError, match="webcam 97: cannot be opened"):
        open_source("webcam:97", cfg)
    with pytest.raises(PipelineError, match="webcam index must be a number"):
        open_source("webcam:x", cfg)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(PipelineError, match="not a physhmr run recording"):
        open_source(str(tmp_path / "bad.npz"), cfg)
    opened, _ = synthetic(wave)
    with pytest.raises(PipelineError, match="fall_head_drop -0.1 / fall_head_ticks 2"):
        Pipeline(opened, PipelineConfig(mode="track", fall_head_drop=-0.1, progress=False))
    with pytest.raises(PipelineError, match="fall_head_ticks 0"):
        Pipeline(opened, PipelineConfig(mode="track", fall_head_ticks=0, progress=False))
    with pytest.raises(PipelineError, match="bundle .*none: not a folder"):
        Pipeline(opened, PipelineConfig(mode="track", teacher=str(tmp_path / "none"), progress=False))
    with pytest.raises(PipelineError, match="bundle .*no manifest.json"):
        (tmp_path / "empty").mkdir()
        Pipeline(opened, PipelineConfig(mode="track", teacher=str(tmp_path / "empty"), progress=False))
    b = make_teacher_bundle(tmp_path / "old")
    import json
    m = json.loads((b / "manifest.json").read_text())
    m["obs_spec_version"] = 0
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(PipelineError, match="obs_spec_version"):
        Pipeline(opened, PipelineConfig(mode="track", teacher=str(b), progress=False))
    (tmp_path / "calib.toml").write_text("[intrinsics]\nwidth = 'x'\n")
    with pytest.raises(PipelineError, match="unreadable calibration file"):
        Pipeline(opened, PipelineConfig(mode="kinematic", calib=str(tmp_path / "calib.toml"), progress=False))
    with pytest.raises(PipelineError, match="mode 'fly'"):
        Pipeline(opened, PipelineConfig(mode="fly", progress=False))
    with pytest.raises(PipelineError, match="source 'oak': no OAK device found"):
        open_source("oak", cfg)


def test_ctrl_c_closes_recording_and_puts_the_rig_in_its_safe_state(tmp_path, wave):
    from physhmr.drivers.controller import RigController
    from pathlib import Path
    # fake MIT motors on python-can's in-process virtual bus
    rig_file = Path(__file__).resolve().parents[1] / "drivers" / "rigs" / "legs_can_mit.toml"
    rig = RigController.from_file(rig_file, fake=True)
    st = rig.start()
    assert st.ok, st.summary()
    opened, _ = synthetic(wave)
    inner = opened.kin

    class Interrupting:  # the user presses Ctrl-C at frame 15 (KeyboardInterrupt in the loop's thread)
        name = "reference"

        def update(self, pose, t, enc=None):
            if round(t * 30) == 15:
                raise KeyboardInterrupt
            return inner.update(pose, t, enc)

    opened.kin = Interrupting()
    p = Pipeline(opened, PipelineConfig(mode="kinematic", record=str(tmp_path / "r.npz"), progress=False), rig=rig)
    with pytest.raises(KeyboardInterrupt):
        p.run()
    rec = load_recording(tmp_path / "r.npz")
    assert len(rec) == 15 and rec.summary["end_reason"] == "interrupted (Ctrl-C)"
    status = rig.status()
    assert status.state == "idle" and rig.fake is None  # torque off, bus released, fakes stopped
    assert status.cycles > 0  # the rig had been driven by the loop


def test_realtime_rendering_is_dropped_first(tmp_path, wave):
    """With an overlay whose avatar render does not fit a tick, renders are dropped, ticks are not."""
    opened, _ = synthetic(wave, realtime=True)

    class SlowRenderer:  # an avatar render that takes longer than a tick
        def __init__(self, *a, **kw):
            pass

        def render(self, data):
            time.sleep(0.05)
            return np.zeros((120, 120, 3), np.uint8)

        def close(self):
            pass

    import physhmr.runtime.render as render
    orig = render.AvatarRenderer
    render.AvatarRenderer = SlowRenderer
    try:
        s = _run(opened, mode="kinematic", realtime=True, out=str(tmp_path / "o.mp4"), render_height=120)
    finally:
        render.AvatarRenderer = orig
    assert s.drops_render > 0.3 * s.ticks  # most renders dropped ...
    assert s.ticks >= 0.6 * wave.num_frames  # ... while the loop kept its rate
    import cv2
    cap = cv2.VideoCapture(str(tmp_path / "o.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == s.ticks  # the video keeps its timing
    cap.release()


def test_toml_config(tmp_path):
    from physhmr.runtime.pipeline import load_config
    (tmp_path / "run.toml").write_text('[run]\nmode = "track"\nblend_ticks = 4\nrealtime = true\n')
    cfg = load_config(tmp_path / "run.toml")
    assert (cfg.mode, cfg.blend_ticks, cfg.realtime) == ("track", 4, True)
    (tmp_path / "bad.toml").write_text('[run]\nmode = "track"\nblend = 4\n')
    with pytest.raises(PipelineError, match=r"bad.toml: \[run\]: unknown field 'blend'"):
        load_config(tmp_path / "bad.toml")
    (tmp_path / "bad2.toml").write_text('[run]\nblend_ticks = "four"\n')
    with pytest.raises(PipelineError, match=r"\[run\].blend_ticks: expected a number, got 'four'"):
        load_config(tmp_path / "bad2.toml")
    with pytest.raises(PipelineError, match="config file not found"):
        load_config(tmp_path / "none.toml")
    # the shipped example lists every field at its default
    from pathlib import Path
    shipped = Path(__file__).resolve().parents[1] / "configs" / "run.toml"
    assert load_config(shipped) == PipelineConfig()


def test_open_source_kinds(tmp_path):
    import cv2
    img = np.full((48, 64, 3), 90, np.uint8)
    (tmp_path / "imgs").mkdir()
    for i in range(3):
        cv2.imwrite(str(tmp_path / "imgs" / f"f{i}.png"), img)
    w = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for _ in range(5):
        w.write(img)
    w.release()
    cfg = PipelineConfig(progress=False)
    o = open_source(str(tmp_path / "imgs"), cfg)
    assert o.frames == 3 and o.description.startswith("images") and not o.live
    o = open_source(str(tmp_path / "v.avi"), cfg)
    assert o.description.startswith("video") and len(list(o.source)) == 5
    cfg.realtime = True
    assert open_source(str(tmp_path / "v.avi"), cfg).source.realtime  # files are paced in real time


def test_person_found_far_away_teleports_instead_of_walking(tmp_path, wave, teacher0):
    far = wave.with_root_offset([2.0, 1.0, 0.0])  # the person stands 2.2 m from the avatar's start
    opened, _ = synthetic(far)
    s = _run(opened, mode="track", teacher=str(teacher0), record=str(tmp_path / "r.npz"), blend_ticks=4)
    rec = load_recording(tmp_path / "r.npz")
    assert s.resets == 1 and rec["flags"][0] & recmod.FLAG_RESET
    # the simulated avatar is at the person from the first tick; only the output blends over
    assert (rec["flags"][1:4] & recmod.FLAG_BLENDING).all()
    d = np.linalg.norm(rec["body_pos"][6:, 0, :2] - far.root_pos[6:rec["body_pos"].shape[0], :2], axis=1)
    assert d.max() < 0.1


class FixedPose:
    """A pose stage taking a fixed time."""

    def __init__(self, inner, delay_s):
        self.inner, self.delay_s = inner, delay_s

    def process(self, frame):
        t_end = time.perf_counter() + self.delay_s
        r = self.inner.process(frame)
        time.sleep(max(0.0, t_end - time.perf_counter()))
        return r


@pytest.mark.parametrize("rate,fps", [(28.0, 30.0), (31.0, None)])
def test_realtime_ticks_follow_results_of_a_drifting_source(wave, rate, fps):
    """A source slower (28 Hz) or faster (31 Hz) than the 30 Hz loop: pose results do not wait for a fixed
    slot (on a rigid 30 Hz schedule the waits sweep 0..33 ms, median ~16 ms), while the loop keeps its rate."""
    from physhmr.runtime.sources import SyntheticSource
    opened, src = synthetic(wave, realtime=True)
    opened.source = SyntheticSource(src.site_positions, src.site_names, src.camera, rate=rate, fps=fps, realtime=True)
    opened.pose_stage = FixedPose(opened.pose_stage, 0.008)
    opened.pose_stage.inner.source = opened.source
    s = _run(opened, mode="kinematic", realtime=True)
    wait = s.latency_ms["wait"]
    assert wait["p50"] < 5.0, wait  # generous: a loaded machine delays wake-ups by a few ms
    duration = wave.num_frames / rate
    assert s.ticks >= 0.8 * 30 * duration and s.ticks <= 30 * duration + 3 and s.error == ""


def test_kin_motion_velocities_are_least_squares_over_the_window():
    from physhmr.runtime.stages import RESET_MAX_LINVEL, KinMotion, Pose
    from physhmr.sim import rotations as rot

    rng = np.random.default_rng(0)
    m = KinMotion(window_s=0.33)
    h = np.zeros(sk.NUM_HINGES)
    for i in range(20):  # 1.2 m/s along x, 0.6 rad/s about z, hinge 0 at 0.5 rad/s; +-3 cm of root jitter
        t = i / 30.0
        m.push(t, Pose(np.array([1.2 * t, 0.0, 0.9]) + rng.normal(0, 0.03, 3) * [1, 1, 0],
                       rot.quat_from_axis("z", np.array(0.6 * t)), h + np.eye(sk.NUM_HINGES)[0] * 0.5 * t))
    v = m.velocities(1.0)
    assert v["root_linvel"][0] == pytest.approx(1.2, abs=0.25)  # Kin's frame-to-frame jitter: +-1.8 m/s
    np.testing.assert_allclose(v["root_angvel"], [0, 0, 0.6], atol=1e-6)
    assert v["hinge_vel"][0] == pytest.approx(0.5) and not v["hinge_vel"][1:].any()
    half = m.velocities(0.5)
    np.testing.assert_allclose(half["root_linvel"], 0.5 * v["root_linvel"])
    fast = KinMotion()
    for i in range(5):
        fast.push(i / 30.0, Pose(np.array([0.5 * i, 0.0, 0.9]), np.array([1.0, 0, 0, 0]), h))  # 15 m/s
    assert np.linalg.norm(fast.velocities(1.0)["root_linvel"]) == pytest.approx(RESET_MAX_LINVEL)


def test_start_plan_waits_then_moves_a_walker_and_leaves_a_stander():
    from physhmr.runtime.stages import START_SETTLE_S, KinMotion, Pose, start_plan

    walk, wave = procedural.walk(1.0, speed=1.2), procedural.wave(1.0)
    cases = (("walker", walk, 0.0, True), ("stander", wave, 0.0, False),
             ("stander whose Kin root drifts at 1 m/s", wave, 1.0, False))
    for what, clip, drift, moves in cases:
        m = KinMotion()

        def push(i):
            m.push(i / 30.0, Pose(clip.root_pos[i] + [drift * i / 30.0, 0.0, 0.0], clip.root_quat[i], clip.hinges[i]))

        push(0)
        assert start_plan(m, 0.0, 0.4, 1.0) == "wait", what  # just acquired: speed unknown
        i = 1
        while i / 30.0 < START_SETTLE_S - 1e-9:
            push(i)
            assert start_plan(m, 0.0, 0.4, 1.0) == "wait", what
            i += 1
        push(i)
        plan = start_plan(m, 0.0, 0.4, 1.0)
        if not moves:
            assert plan is None, what  # it keeps its start at rest
            continue
        assert m.feet_travel() > 0.2 and plan["balance"] is False
        assert plan["root_linvel"][0] == pytest.approx(1.2, abs=0.3)
        assert start_plan(m, 0.0, 0.4, 0.0) is None  # share 0: the moving start is off
        assert start_plan(m, 0.0, 2.0, 1.0) is None  # slower than the gate


def test_walker_found_far_away_gets_a_moving_start(tmp_path, teacher0):
    from physhmr.runtime.stages import START_SETTLE_S

    walker = procedural.walk(2.0, speed=1.2).with_root_offset([2.0, 1.0, 0.0])
    s, rec = {}, {}
    for share in (1.0, 0.0):
        opened, _ = synthetic(walker)
        s[share] = _run(opened, mode="track", teacher=str(teacher0), record=str(tmp_path / f"r{share}.npz"),
                        start_velocity=share, blend_ticks=1)
        rec[share] = load_recording(tmp_path / f"r{share}.npz")
        assert rec[share]["flags"][0] & recmod.FLAG_RESET  # found 2.2 m away: put down there at rest
    moved = np.nonzero(rec[1.0]["flags"] & recmod.FLAG_MOVING_START)[0]
    assert s[1.0].moving_starts == 1 and len(moved) == 1
    assert s[0.0].moving_starts == 0 and not (rec[0.0]["flags"] & recmod.FLAG_MOVING_START).any()
    i = int(moved[0])
    assert START_SETTLE_S * 30 <= i <= START_SETTLE_S * 30 + 2  # decided once 0.3 s of Kin estimates are in
    assert not (rec[0.0]["flags"][1:i + 2] & recmod.FLAG_RESET).any()
    # re-placed at the walker, who has walked on 0.36 m; without it the avatar is still where it was put
    gap = {k: float(np.linalg.norm(r["qpos"][i + 1, :2] - walker.root_pos[i + 1, :2])) for k, r in rec.items()}
    assert gap[1.0] < 0.1 < 0.25 < gap[0.0]
    still = procedural.wave(1.5).with_root_offset([2.0, 1.0, 0.0])
    opened, _ = synthetic(still)
    assert _run(opened, mode="track", teacher=str(teacher0), start_velocity=1.0).moving_starts == 0


def test_fall_watch_needs_the_head_far_below_kins_for_consecutive_ticks():
    from physhmr.runtime.stages import FallWatch, Pose
    from physhmr.sim.motion import Kinematics

    stand = procedural.stand(0.2)
    fk = Kinematics()
    head = sk.BODY_INDEX["Head"]

    def pose(c, i):
        return Pose(c.root_pos[i], c.root_quat[i], c.hinges[i])

    def bodies(c, i):
        return fk(c.root_pos[i:i + 1], c.root_quat[i:i + 1], c.hinges[i:i + 1])[0][0]

    up = bodies(stand, 0)
    assert FallWatch.head_drop(up, pose(stand, 0)) == pytest.approx(0.0, abs=1e-9)
    low = up.copy()
    low[:, 2] -= 0.35  # the avatar 0.35 m lower than Kin's standing pose
    w = FallWatch(0.3, 2)
    assert not w.update(low, pose(stand, 0))  # one tick is not enough
    assert not w.update(up, pose(stand, 0))  # and the count starts over
    assert not w.update(low, pose(stand, 0))
    assert w.update(low, pose(stand, 0))  # two in a row
    assert w.count == 0
    # the person bows deeply (Kin's head low): an avatar bowing with them is no fall
    bowed = pose(stand, 0)
    bowed.hinges = bowed.hinges.copy()
    for name in ("Torso_y", "Spine_y", "Chest_y"):
        bowed.hinges[sk.HINGE_NAMES.index(name)] = 0.5
    deep = fk(bowed.root_pos[None], bowed.root_quat[None], bowed.hinges[None])[0][0]
    assert up[head, 2] - deep[head, 2] > 0.3
    w2 = FallWatch(0.3, 1)
    assert not any(w2.update(deep, bowed) for _ in range(5))
    assert w2.update(low, pose(stand, 0))
    off = FallWatch(0.0)
    assert not any(off.update(low, pose(stand, 0)) for _ in range(5))
    with pytest.raises(ValueError, match="drop"):
        FallWatch(-0.1)
    with pytest.raises(ValueError, match="ticks"):
        FallWatch(0.3, 0)


def test_early_fall_test_resets_a_collapsing_avatar_before_it_lies_on_the_floor(tmp_path, wave):
    bias = np.zeros(sk.NUM_HINGES)
    for name in ("L_Hip_x", "R_Hip_x", "L_Knee_x", "R_Knee_x"):
        bias[sk.HINGE_NAMES.index(name)] = -1.0
    bundle = make_teacher_bundle(tmp_path / "buckle", bias=bias, multiplier=1.0)  # the legs buckle: it goes down
    first, s, rec = {}, {}, {}
    for drop in (0.3, 0.0):
        opened, _ = synthetic(wave)
        s[drop] = _run(opened, mode="track", teacher=str(bundle), record=str(tmp_path / f"r{drop}.npz"),
                       fall_head_drop=drop)
        rec[drop] = load_recording(tmp_path / f"r{drop}.npz")
        first[drop] = int(np.nonzero(rec[drop]["flags"] & recmod.FLAG_RESET)[0][0])
    assert s[0.3].early_falls >= 1 and s[0.0].early_falls == 0
    assert not (rec[0.0]["flags"] & recmod.FLAG_FALLING).any()
    flagged = np.nonzero(rec[0.3]["flags"] & recmod.FLAG_FALLING)[0]
    assert len(flagged) == s[0.3].early_falls and (rec[0.3]["flags"][flagged] & recmod.FLAG_RESET).all()
    assert first[0.3] < first[0.0]  # caught on the way down, not once on the floor
    assert "early fall test" in s[0.3].describe()
