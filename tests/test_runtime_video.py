"""tennis.mp4 end to end through the real perception stack (BlazePose, static camera, Kin)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

SHARED = Path(os.environ.get("PHYSHMR_SHARED", Path(__file__).resolve().parents[1] / ".." / "shared"))
TENNIS = SHARED / "video" / "tennis.mp4"


@pytest.mark.skipif(not TENNIS.is_file(), reason=f"shared data absent: {TENNIS} (set PHYSHMR_SHARED)")
def test_tennis_end_to_end(tmp_path):
    pytest.importorskip("physhmr.runtime.kin", reason="needs the kinematic estimator (issue 5)")
    from physhmr.runtime.pipeline import Pipeline, PipelineConfig, open_source
    from physhmr.runtime.recording import load_recording
    cfg = PipelineConfig(mode="kinematic", max_frames=75, record=str(tmp_path / "t.npz"),
                         telemetry=str(tmp_path / "t.jsonl"), progress=False)
    s = Pipeline(open_source(str(TENNIS), cfg), cfg).run()
    assert s.ticks == 75 and s.error == ""
    assert s.camera.startswith("static estimate")  # the server stands still at the start
    rec = load_recording(tmp_path / "t.npz")
    assert rec["pose_found"].mean() > 0.9
    assert rec["person"][-10:].all()  # tracked once the camera is known
    pelvis = rec["body_pos"][-10:, 0]
    assert np.isfinite(rec["qpos"]).all() and (0.5 < pelvis[:, 2]).all() and (pelvis[:, 2] < 1.3).all()
    # the simulated sites reproject near the detected keypoints (camera + Kin agree with the image)
    from physhmr.sim import skeleton as sk
    from physhmr.sim.rays import project_points
    px, _ = project_points(rec["site_pos"][-1].astype(float), rec["camera_K"][-1], rec["camera_T"][-1])
    kp = rec["keypoints_px"][-1][sk.SITE_BLAZEPOSE]
    ok = rec["keypoints_conf"][-1][sk.SITE_BLAZEPOSE] > 0.5
    height_px = kp[ok, 1].max() - kp[ok, 1].min()
    assert np.median(np.linalg.norm(px[ok] - kp[ok], axis=1)) < 0.1 * height_px


@pytest.mark.skipif(not TENNIS.is_file(), reason=f"shared data absent: {TENNIS} (set PHYSHMR_SHARED)")
def test_tennis_replay_is_deterministic(tmp_path):
    pytest.importorskip("physhmr.runtime.kin", reason="needs the kinematic estimator (issue 5)")
    from physhmr.runtime.pipeline import Pipeline, PipelineConfig, open_source
    from physhmr.runtime.recording import FIELDS, load_recording
    recs = []
    for i in range(2):
        cfg = PipelineConfig(mode="kinematic", max_frames=70, record=str(tmp_path / f"{i}.npz"), progress=False)
        Pipeline(open_source(str(TENNIS), cfg), cfg).run()
        recs.append(load_recording(tmp_path / f"{i}.npz"))
    assert recs[0]["person"].any()
    for k in FIELDS:
        np.testing.assert_array_equal(recs[0][k], recs[1][k], err_msg=k)


@pytest.mark.skipif(not TENNIS.is_file(), reason=f"shared data absent: {TENNIS} (set PHYSHMR_SHARED)")
def test_video_modes_score_every_mode_on_the_live_runs_camera_ticks(tmp_path):
    """The replays know the camera from tick 0, the live run only once its estimate is ready: every mode's
    metrics must cover the live run's ticks, not each its own."""
    pytest.importorskip("physhmr.runtime.kin", reason="needs the kinematic estimator (issue 5)")
    from physhmr.training.bench_policies import camera_ticks, recording_metrics, video_modes
    rows = video_modes(TENNIS, tmp_path, ["kinematic", "track"], max_frames=72)
    live, replay = camera_ticks(tmp_path / "kinematic.npz"), camera_ticks(tmp_path / "track.npz")
    assert 0 < live.sum() < 72 and replay.all() and len(replay) == 72  # the live estimate needs ~60 ticks
    assert rows[0]["ticks"] == rows[1]["ticks"] == live.sum()
    assert rows[1]["resets_scored"] <= rows[1]["resets"]
    assert recording_metrics(tmp_path / "track.npz")["ticks"] == 72  # its own ticks: all of them
    with pytest.raises(ValueError, match="tick mask"):
        recording_metrics(tmp_path / "track.npz", np.ones(5, bool))


def test_kin_view_copy_is_an_exact_view_of_the_live_avatar(tmp_path):
    """``video_modes``' ``MODE@kin-view`` input: the live avatar's sites seen through the live camera, the
    detector's other landmarks and the camera-less ticks as recorded; scored against the live keypoints."""
    import dataclasses

    from _runtime_helpers import synthetic
    from physhmr.runtime.pipeline import Pipeline, PipelineConfig
    from physhmr.runtime.recording import FIELDS, Recorder, load_recording
    from physhmr.sim import procedural
    from physhmr.sim import skeleton as sk
    from physhmr.sim.rays import project_points
    from physhmr.training.bench_policies import kin_view_recording, recording_metrics, video_modes

    wave = procedural.wave(duration=2.0)
    opened, _ = synthetic(wave)
    cfg = PipelineConfig(mode="kinematic", record=str(tmp_path / "a.npz"), progress=False)
    Pipeline(opened, cfg).run()
    a = load_recording(tmp_path / "a.npz")
    # a "detector" that disagrees with the avatar: keypoints 20 px off, world landmarks 1.3 x, no camera
    # model for the first 10 ticks (as a live run before its estimate)
    live = Recorder(tmp_path / "live.npz", {"source": "test"}, fps=30.0)
    for i in range(len(a["tick"])):
        row = {k: a[k][i] for k in FIELDS}
        row["keypoints_px"] = row["keypoints_px"] + np.float32(20.0)
        row["keypoints_world"] = row["keypoints_world"] * np.float32(1.3)
        if i < 10:
            row["camera_K"] = np.full((3, 3), np.nan)
            row["camera_T"] = np.full((4, 4), np.nan)
        if 20 <= i < 23:  # the detector lost the person: no view there either
            row["pose_found"] = False
        live.append(**row)
    live.close()
    live = load_recording(tmp_path / "live.npz")
    view = load_recording(kin_view_recording(live, tmp_path / "view.npz"))
    ids = sk.SITE_BLAZEPOSE
    other = np.setdiff1d(np.arange(33), ids)
    cam = (np.arange(len(live["tick"])) >= 10) & live["pose_found"]
    assert (~live["pose_found"]).sum() == 3
    pr, _ = project_points(np.asarray(live["site_pos"][cam], np.float64), live["camera_K"][cam], live["camera_T"][cam])
    np.testing.assert_allclose(view["keypoints_px"][cam][:, ids], pr, atol=1e-2)
    np.testing.assert_array_equal(view["keypoints_px"][~cam], live["keypoints_px"][~cam])
    np.testing.assert_array_equal(view["pose_found"], live["pose_found"])
    np.testing.assert_array_equal(view["keypoints_px"][:, other], live["keypoints_px"][:, other])
    np.testing.assert_array_equal(view["qpos"], live["qpos"])
    assert view.summary["world_scale"] == pytest.approx(1.3, rel=0.02)  # the detector's scale, kept
    hip = 0.5 * (live["site_pos"][cam][:, sk.SITE_INDEX["left_hip"]] + live["site_pos"][cam][:, sk.SITE_INDEX["right_hip"]])
    spread = np.linalg.norm(view["keypoints_world"][cam][:, ids], axis=-1).mean()
    assert spread == pytest.approx(1.3 * np.linalg.norm(live["site_pos"][cam] - hip[:, None], axis=-1).mean(), rel=0.02)
    # the avatar reprojects exactly onto the view, and 20 px (x and y) off the live keypoints
    found = np.asarray(live["pose_found"], bool)
    assert recording_metrics(live, found, keypoints_of=view)["reprojection_px"] < 0.05
    assert recording_metrics(live, found)["reprojection_px"] == pytest.approx(20.0 * np.sqrt(2.0), abs=1.0)
    assert recording_metrics(live, keypoints_of=view)["reprojection_px"] > 0.5  # the 3 lost ticks: as recorded
    with pytest.raises(ValueError, match="keypoints' recording has"):
        recording_metrics(live, keypoints_of=dataclasses.replace(a, data={k: v[:5] for k, v in a.data.items()}))
    with pytest.raises(ValueError, match="unknown input 'foo'"):
        video_modes(tmp_path / "none.mp4", tmp_path / "o", ["kinematic", "v2a@foo"])
    with pytest.raises(ValueError, match="a live mode must come first"):
        video_modes(tmp_path / "none.mp4", tmp_path / "o", ["v2a@kin-view"])


@pytest.mark.skipif(not TENNIS.is_file(), reason=f"shared data absent: {TENNIS} (set PHYSHMR_SHARED)")
def test_video_modes_use_the_fov_guess_given(tmp_path):
    """``bench quality --video-modes --hfov H`` runs the pipeline with that guess (it was the default's, 60
    degrees, whatever was asked, until session 24)."""
    pytest.importorskip("physhmr.runtime.kin", reason="needs the kinematic estimator (issue 5)")
    from physhmr.runtime.recording import load_recording
    from physhmr.training.bench_policies import video_modes
    for h in (40.0, 60.0):
        video_modes(TENNIS, tmp_path / f"h{h:g}", ["kinematic", "track"], max_frames=66, hfov_deg=h)
        rec = load_recording(tmp_path / f"h{h:g}" / "track.npz").data
        K, w = rec["camera_K"][0], rec["image_size"][0][0]
        assert np.isclose(K[0, 0], (w / 2) / np.tan(np.radians(h) / 2)), (h, K[0, 0])


def test_video_modes_table_per_fov_and_over_them():
    from physhmr.training.bench_quality import parse_hfovs, video_modes_table
    assert parse_hfovs("50, 60,70") == [50.0, 60.0, 70.0] and parse_hfovs(60.0) == [60.0]
    for bad in ("", "abc", "0", "200"):
        with pytest.raises(SystemExit, match="--hfov"):
            parse_hfovs(bad)
    row = dict(ticks=10, resets_scored=0, fs=1.0, hv=2.0, penetration=0.0, jitter=3.0)
    runs = {50.0: [{**row, "mode": "kinematic", "resets": 0, "reprojection_px": 10.0},
                   {**row, "mode": "v2a", "resets": 4, "reprojection_px": 30.0}],
            60.0: [{**row, "mode": "kinematic", "resets": 0, "reprojection_px": 20.0},
                   {**row, "mode": "v2a", "resets": 8, "reprojection_px": 20.0}]}
    md = video_modes_table("clip.mp4", runs)
    assert "| v2a | 50.0 | 10 | 4 | 0 | 30.0 |" in md and "| 3.00 |" in md and "| 1.00 |" in md  # x_kin per run
    assert "| v2a | 6.0 ± 2.0 (4.0-8.0) |" in md  # resets over the guesses
    assert "2.00 ± 1.00 (1.00-3.00)" in md  # x_kin over the guesses
    one = video_modes_table("clip.mp4", {60.0: runs[60.0]})
    assert "Over the" not in one
