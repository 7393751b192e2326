"""Frame sources on videos, folders and synthetic skeletons the tests make themselves."""

from __future__ import annotations

import logging
import os
import time

import cv2
import numpy as np
import pytest

from physhmr.runtime.sources import (
    Frame,
    ImageFolderSource,
    SourceError,
    SyntheticSource,
    VideoFileSource,
    VirtualCamera,
    WebcamSource,
    resample,
)
from physhmr.sim.rays import project_points


def write_video(path, n, fps=30.0, size=(64, 48), codec="MJPG"):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, size)
    assert w.isOpened(), f"cannot write {codec} video {path}"
    for i in range(n):
        img = np.zeros((size[1], size[0], 3), np.uint8)
        img[:, : (i * 3) % size[0] + 1] = 200  # a bar whose length encodes the frame index
        w.write(img)
    w.release()
    return path


def bar_index(img) -> int:
    return int((img[img.shape[0] // 2, :, 1] > 100).sum()) - 1


@pytest.mark.parametrize("codec,ext", [("MJPG", "avi"), ("mp4v", "mp4")])
def test_video_file_reads_all_frames_in_order(tmp_path, codec, ext):
    path = write_video(tmp_path / f"v.{ext}", 12, codec=codec)
    src = VideoFileSource(path)
    frames = list(src)
    assert len(frames) == 12
    assert [f.index for f in frames] == list(range(12))
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(12) / 30, atol=1e-9)
    assert [abs(bar_index(f.image) - 3 * i) <= 1 for i, f in enumerate(frames)] == [True] * 12
    assert frames[0].image.dtype == np.uint8 and frames[0].image.shape == (48, 64, 3)
    assert "end of video after 12 frames" in src.end_reason


def test_video_resampled_from_60_and_15_fps(tmp_path):
    fast = list(VideoFileSource(write_video(tmp_path / "f.avi", 20, fps=60.0)))
    assert len(fast) == 10 and [f.source_index for f in fast] == list(range(0, 20, 2))
    assert not any(f.repeated for f in fast)
    slow = list(VideoFileSource(write_video(tmp_path / "s.avi", 6, fps=15.0)))
    # slots 0..10 (the last frame is at 5/15 s = slot 10); odd slots repeat the previous frame
    assert [f.source_index for f in slow] == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5]
    assert [f.repeated for f in slow] == [False, True] * 5 + [False]
    raw = list(VideoFileSource(write_video(tmp_path / "r.avi", 6, fps=15.0), fps=None))
    assert len(raw) == 6


def test_resample_irregular_timestamps_and_backwards():
    img = np.zeros((4, 4, 3), np.uint8)
    ts = [0.0, 0.010, 0.040, 0.041, 0.139, 0.150]
    out = list(resample(iter(Frame(img, t, i, source_index=i) for i, t in enumerate(ts)), 30.0))
    # slots [0,33) [33,67) [67,100) [100,133) [133,167) ms
    assert [(f.index, f.source_index, f.repeated) for f in out] == \
        [(0, 0, False), (1, 2, False), (2, 3, True), (3, 3, True), (4, 4, False)]
    back = [Frame(img, 0.0, 0, source_index=0), Frame(img, 0.5, 1, source_index=1), Frame(img, 0.2, 2, source_index=2)]
    with pytest.raises(SourceError, match="backwards: frame 2"):
        list(resample(iter(back), 30.0))


def test_realtime_pacing(tmp_path):
    src = VideoFileSource(write_video(tmp_path / "p.avi", 9), realtime=True)
    t0 = time.monotonic()
    walls = []
    for f in src:
        walls.append(f.wall)
        assert f.wall <= time.monotonic()  # stamped when delivered (due), never later than it is handed over
    elapsed = time.monotonic() - t0
    assert len(walls) == 9
    assert 8 / 30 - 0.01 <= elapsed < 8 / 30 + 0.5  # paced, not free-running (and CI may be loaded)
    # the delivery stamps are the frames' due times (or later, where decoding ran late)
    due = walls[0] + np.arange(9) / src.source_fps
    assert np.all(np.diff(walls) >= 0) and np.all(np.asarray(walls) >= due - 1e-6), (walls, due)


def test_bad_video_inputs_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.mp4"):
        VideoFileSource(tmp_path / "missing.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(SourceError, match="junk.mp4: cannot be opened"):
        VideoFileSource(junk)
    empty = tmp_path / "empty.avi"
    cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48)).release()
    with pytest.raises(SourceError, match=r"empty.avi: no frame could be decoded \(zero-length"):
        list(VideoFileSource(empty))
    # corrupt the middle of an MJPG file: the decoder stops early -> named error, not a short clip
    good = write_video(tmp_path / "good.avi", 20)
    data = bytearray(good.read_bytes())
    a, b = int(len(data) * 0.6), int(len(data) * 0.7)
    data[a:b] = np.random.default_rng(0).integers(0, 256, b - a, dtype=np.uint8).tobytes()
    bad = tmp_path / "corrupt.avi"
    bad.write_bytes(bytes(data))
    with pytest.raises(SourceError, match=r"corrupt.avi: frame \d+ of 20 cannot be decoded"):
        list(VideoFileSource(bad))
    truncated = tmp_path / "trunc.mp4"
    truncated.write_bytes(write_video(tmp_path / "t.mp4", 20, codec="mp4v").read_bytes()[:900])
    with pytest.raises(SourceError, match="trunc.mp4"):
        VideoFileSource(truncated)


def test_image_folder_natural_order_and_errors(tmp_path):
    for i in (1, 2, 10):
        img = np.full((20, 30, 3), i, np.uint8)
        cv2.imwrite(str(tmp_path / f"frame{i}.png"), img)
    (tmp_path / "notes.txt").write_text("not an image")
    frames = list(ImageFolderSource(tmp_path))
    assert [int(f.image[0, 0, 0]) for f in frames] == [1, 2, 10]
    cv2.imwrite(str(tmp_path / "frame11.png"), np.zeros((21, 30, 3), np.uint8))
    with pytest.raises(SourceError, match=r"frame11.png: size 30x21 differs from the first frame's 30x20"):
        list(ImageFolderSource(tmp_path))
    (tmp_path / "frame11.png").unlink()
    (tmp_path / "frame12.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    with pytest.raises(SourceError, match="frame12.jpg: cannot be decoded"):
        list(ImageFolderSource(tmp_path))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SourceError, match="no images"):
        ImageFolderSource(empty)
    with pytest.raises(FileNotFoundError, match="nope"):
        ImageFolderSource(tmp_path / "nope")


def test_webcam_device_loss_ends_cleanly(tmp_path, caplog):
    clip = write_video(tmp_path / "cam.avi", 5)
    # a real cv2.VideoCapture on a file stands in for a device that stops delivering after 5 frames
    src = WebcamSource(0, fps=None, capture_factory=lambda _i: cv2.VideoCapture(str(clip)))
    with caplog.at_level(logging.WARNING, logger="physhmr.sources"):
        frames = list(src)
    assert len(frames) == 5
    assert all(b.timestamp >= a.timestamp for a, b in zip(frames, frames[1:]))
    assert "webcam 0: device stopped delivering frames after 5 frames" in src.end_reason
    assert "device stopped" in caplog.text
    with pytest.raises(SourceError, match="webcam 7: cannot be opened"):
        WebcamSource(7, capture_factory=lambda _i: cv2.VideoCapture(str(tmp_path / "absent.avi")))


def _camera():
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # columns: camera x, y, z in the world
    T[:3, 3] = [-3.0, 0.0, 1.0]
    return VirtualCamera(K, T, (320, 240))


def test_synthetic_source_projects_sites_and_draws_them():
    names = ["left_shoulder", "right_shoulder", "left_hip", "right_hip", "left_ankle", "behind"]
    base = np.array([[0, 0.2, 1.4], [0, -0.2, 1.4], [0, 0.1, 0.9], [0, -0.1, 0.9], [0, 0.1, 0.1], [-4.0, 0, 1]])
    pos = np.stack([base + [0, 0.02 * t, 0] for t in range(6)])
    pos[:, -1] = [-4.0, 0, 1]  # behind the camera: never visible
    cam = _camera()
    src = SyntheticSource(pos, names, cam, rate=60.0, imu_rotation=True)
    frames = list(src)
    assert len(frames) == 3 and [f.source_index for f in frames] == [0, 2, 4]
    f = frames[1]
    expect, _ = project_points(pos[2], cam.K, cam.T_c2w)
    np.testing.assert_allclose(f.keypoints_px, expect, atol=1e-4)
    assert list(f.keypoints_visible) == [True] * 5 + [False]
    np.testing.assert_array_equal(f.K, cam.K)
    np.testing.assert_array_equal(f.imu_rotation, cam.T_c2w[:3, :3])
    # the person's left is world +y, which this camera sees on the image's left (smaller u)
    assert f.keypoints_px[0, 0] < f.keypoints_px[1, 0]
    # a drawn joint marker is white at the exact keypoint; the background stays grey
    for u, v in f.keypoints_px[:5]:
        assert f.image[int(round(v)), int(round(u))].min() > 200
    assert (f.image == 128).all(axis=-1).mean() > 0.9


def test_synthetic_source_bad_input():
    cam = _camera()
    with pytest.raises(ValueError, match=r"\(T, S, 3\)"):
        SyntheticSource(np.zeros((4, 3)), ["a"] * 4, cam)
    with pytest.raises(ValueError, match="2 site_names for 3 sites"):
        SyntheticSource(np.zeros((4, 3, 3)), ["a", "b"], cam)
    pos = np.zeros((2, 2, 3))
    pos[1, 1, 0] = np.nan
    with pytest.raises(ValueError, match="frame 1, site 'b'"):
        SyntheticSource(pos, ["a", "b"], cam)
    with pytest.raises(ValueError, match="3x3"):
        VirtualCamera(np.eye(4), np.eye(4), (10, 10))


def test_perception_modules_do_not_import_torch():
    import subprocess
    import sys

    code = ("import sys; import physhmr.runtime.pose, physhmr.runtime.camera, physhmr.runtime.sources, "
            "physhmr.runtime.calibrate, physhmr.sim.rays; "
            "print(sorted(m for m in ('torch', 'tensorflow', 'ai_edge_litert', 'mediapipe') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_synthetic_source_from_motion_clip_feeds_zero_rays():
    from physhmr.sim import procedural, skeleton
    from physhmr.sim.rays import ray_displacements

    clip = procedural.walk(duration=1.0, fps=30.0)
    cam = VirtualCamera.looking_at([0.5, -4.0, 1.3], [0.5, 0.0, 0.9], size=(640, 480))
    frames = list(SyntheticSource.from_motion_clip(clip, cam))
    assert len(frames) == clip.site_pos.shape[0]
    assert all(f.keypoints_visible.all() for f in frames)
    ray = skeleton.RAY_SITE_INDEX
    kp = np.stack([f.keypoints_px[ray] for f in frames])
    obs = ray_displacements(kp, np.ones(kp.shape[:2]), frames[0].K, cam.T_c2w, clip.site_pos[:, ray], clip.root_quat)
    np.testing.assert_allclose(obs[..., :3], 0.0, atol=1e-4)  # float32 keypoints
    # the walker moves across the image (camera looks along +y, walk goes along +x)
    assert frames[-1].keypoints_px[:, 0].mean() - frames[0].keypoints_px[:, 0].mean() > 50
    with pytest.raises(ValueError, match="straight up or down"):
        VirtualCamera.looking_at([0, 0, 3], [0, 0, 0])
