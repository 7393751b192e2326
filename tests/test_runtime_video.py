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
