"""BlazePose pipeline: geometry units, parity with the original tflite models, tracking on a built video."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from physhmr.runtime.blazepose_geometry import (
    NUM_ANCHORS,
    Detection,
    Roi,
    refine_from_heatmap,
    roi_from_alignment,
    ssd_anchors,
    weighted_nms,
)
from physhmr.runtime.pose import (
    LANDMARK_INDEX,
    MIRROR_PERMUTATION,
    OneEuroFilter,
    PoseConfig,
    PoseEstimator,
)

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("PHYSHMR_SHARED", REPO / ".." / "shared"))
VIDEO = SHARED / "video"
TFLITE_DIR = Path(os.environ.get("PHYSHMR_BLAZEPOSE_TFLITE", Path.home() / ".cache/physhmr/blazepose_tflite"))
BODY = [LANDMARK_INDEX[n] for n in ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
                                     "left_wrist", "right_wrist", "left_hip", "right_hip", "left_knee",
                                     "right_knee", "left_ankle", "right_ankle")]


def shared_image(name: str) -> np.ndarray:
    path = VIDEO / name
    if not path.is_file():
        pytest.skip(f"shared test image {path} absent (set PHYSHMR_SHARED)")
    img = cv2.imread(str(path))
    assert img is not None, f"{path} exists but cannot be decoded"
    return img


@pytest.fixture(scope="module")
def estimator() -> PoseEstimator:
    return PoseEstimator(PoseConfig(threads=2))


def converge(pe: PoseEstimator, img: np.ndarray, frames: int = 4):
    """Run a still image for a few frames so the ROI reaches its tracking fixed point."""
    pe.reset()
    results = [pe.process(img, i / 30) for i in range(frames)]
    return results[-1], results


# ---------------------------------------------------------------- geometry units


def test_anchors_match_mediapipe_layout():
    a = ssd_anchors()
    assert a.shape == (NUM_ANCHORS, 2)
    # stride 8: 28 x 28 locations x 2 anchors, stride 16: 14 x 14 x 2, stride 32 (3 layers): 7 x 7 x 6
    assert 28 * 28 * 2 + 14 * 14 * 2 + 7 * 7 * 6 == NUM_ANCHORS
    np.testing.assert_allclose(a[0], [0.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(a[1], a[0])  # two anchors per location
    np.testing.assert_allclose(a[2], [1.5 / 28, 0.5 / 28])
    np.testing.assert_allclose(a[1568], [0.5 / 14, 0.5 / 14])
    np.testing.assert_allclose(a[1568 + 392: 1568 + 392 + 6], np.full((6, 2), 0.5 / 7))
    np.testing.assert_allclose(a[-1], [6.5 / 7, 6.5 / 7])


def test_weighted_nms_hand_computed():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60]], float)
    kps = np.zeros((3, 4, 2))
    kps[:, 0, 0] = [2, 4, 55]
    scores = np.array([0.9, 0.6, 0.7])
    out = weighted_nms(boxes, kps, scores, 0.3)
    assert len(out) == 2
    score, box, kp = out[0]
    assert score == pytest.approx(0.9)
    # IoU(box0, box1) = 90 / 110 > 0.3 -> merged with weights 0.6 and 0.4
    np.testing.assert_allclose(box, [0.4, 0, 10.4, 10])
    assert kp[0, 0] == pytest.approx(0.6 * 2 + 0.4 * 4)
    assert out[1][0] == pytest.approx(0.7)
    np.testing.assert_allclose(out[1][1], boxes[2])


def test_roi_from_alignment_points():
    upright = roi_from_alignment(np.array([100.0, 200.0]), np.array([100.0, 120.0]))
    assert upright.angle == pytest.approx(0.0)
    assert upright.size == pytest.approx(2 * 80 * 1.25)
    # body lying to the right (head at +x): the crop must turn by -90 deg to stand it up
    lying = roi_from_alignment(np.array([100.0, 200.0]), np.array([180.0, 200.0]))
    assert lying.angle == pytest.approx(math.pi / 2)
    # crop "up" (0, -1) must map onto the hip->head direction (+x) in the image
    a = lying.crop_to_image(256)
    up = a[:, :2] @ np.array([0.0, -1.0])
    np.testing.assert_allclose(up / np.linalg.norm(up), [1.0, 0.0], atol=1e-12)


def test_crop_affine_maps_centre_and_corners():
    roi = Roi(cx=320.0, cy=240.0, size=200.0, angle=0.3)
    a = roi.crop_to_image(256)
    # MediaPipe's map: crop (128, 128) is the ROI centre, crop (0, 0) and (256, 256) its corners
    np.testing.assert_allclose(a @ [128.0, 128.0, 1.0], [320.0, 240.0], atol=1e-9)
    np.testing.assert_allclose(a @ [0.0, 0.0, 1.0], roi.corners()[0], atol=1e-9)
    np.testing.assert_allclose(a @ [256.0, 256.0, 1.0], roi.corners()[2], atol=1e-9)


def test_heatmap_refinement_moves_to_peak_and_respects_confidence():
    hm = np.full((64, 64, 2), -20.0)
    hm[30, 40, 0] = 5.0  # landmark 0: confident peak at (col 40, row 30)
    hm[10, 10, 1] = -1.0  # landmark 1: weak peak (sigmoid 0.27 < 0.5): untouched
    xy = np.array([[41.2 / 64, 31.7 / 64], [11.0 / 64, 11.0 / 64]])
    out = refine_from_heatmap(xy, hm)
    assert out[0, 0] == pytest.approx(40 / 64, abs=1e-6)
    assert out[0, 1] == pytest.approx(30 / 64, abs=1e-6)
    np.testing.assert_allclose(out[1], xy[1])


def test_one_euro_filter_steadies_noise_and_follows_steps():
    rng = np.random.default_rng(0)
    f = OneEuroFilter(min_cutoff_hz=1.5, beta=0.05)
    noisy = [100.0 + rng.normal(0, 1.0, 4) for _ in range(60)]
    out = np.array([f(x, k / 30) for k, x in enumerate(noisy)])
    assert out[20:].std(0).mean() < 0.5 * np.array(noisy)[20:].std(0).mean()
    # a 50-unit step is followed (speed raises the cutoff): within 1 unit after 10 frames
    out2 = [f(np.full(4, 150.0), (60 + k) / 30) for k in range(10)]
    assert np.abs(out2[-1] - 150.0).max() < 1.0
    assert np.abs(out2[0] - 150.0).min() > 5.0  # but not instantly
    with pytest.raises(ValueError, match="cutoffs must be > 0"):
        OneEuroFilter(0.0, 0.1)


def test_mirror_permutation_swaps_sides():
    p = MIRROR_PERMUTATION
    np.testing.assert_array_equal(p[p], np.arange(33))
    assert p[LANDMARK_INDEX["nose"]] == LANDMARK_INDEX["nose"]
    assert p[LANDMARK_INDEX["left_wrist"]] == LANDMARK_INDEX["right_wrist"]
    assert p[LANDMARK_INDEX["right_eye_outer"]] == LANDMARK_INDEX["left_eye_outer"]
    assert p[LANDMARK_INDEX["mouth_left"]] == LANDMARK_INDEX["mouth_right"]


def test_identity_prefers_detection_continuing_the_track(estimator):
    estimator.reset()
    # keypoint 0 = hip centre, keypoint 1 = full-body circle point (radius 30)
    a = Detection(0.95, np.array([20, 0, 30, 10], np.float32), np.array([[25, 25], [25, -5], [0, 0], [0, 0]], np.float32))
    b = Detection(0.80, np.array([325, 300, 335, 310], np.float32), np.array([[330, 330], [330, 300], [0, 0], [0, 0]], np.float32))
    np.testing.assert_allclose(b.body_box(), [300, 300, 360, 360])
    assert estimator._choose([a, b], now=0.0) is a  # no track: best score
    estimator._last_box, estimator._last_seen = np.array([290, 310, 350, 370], np.float32), 0.0
    assert estimator._choose([a, b], now=0.5) is b  # continuing the track wins over the score
    assert estimator._choose([a, b], now=5.0) is a  # memory expired
    estimator.reset()


def test_bad_input_is_named(estimator, tmp_path):
    with pytest.raises(ValueError, match="BGR uint8"):
        estimator.process(np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="float32"):
        estimator.process(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        PoseEstimator(PoseConfig(model_dir=tmp_path / "nowhere"))


def test_empty_frame_finds_nobody(estimator):
    estimator.reset()
    r = estimator.process(np.full((240, 320, 3), 127, np.uint8), 0.0)
    assert not r.found and r.detected and r.roi is None


# ---------------------------------------------------------------- real photos and video


@pytest.mark.parametrize("name", ["messi5.jpg", "basketball1.png"])
def test_person_on_shared_photos(estimator, name):
    img = shared_image(name)
    r, results = converge(estimator, img, frames=10)
    assert r.found and r.score > 0.9
    assert results[0].detected and not any(x.detected for x in results[1:])
    # every landmark lies inside the rotated ROI the landmark model saw
    poly = r.roi.corners().astype(np.float32)
    assert all(cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0 for x, y in r.landmarks_px)
    assert np.all(r.box[:2] <= r.landmarks_px.min(0)) and np.all(r.box[2:] >= r.landmarks_px.max(0))
    i = LANDMARK_INDEX
    ankles, hips = [i["left_ankle"], i["right_ankle"]], [i["left_hip"], i["right_hip"]]
    assert r.landmarks_px[ankles, 1].mean() > r.landmarks_px[hips, 1].mean() + 25  # messi5 kicks: mean
    assert r.world[ankles, 1].mean() > r.world[hips, 1].mean() + 0.15  # y down, metres
    hip_centre = r.world[[i["left_hip"], i["right_hip"]]].mean(0)
    assert np.linalg.norm(hip_centre) < 0.05  # world landmarks are hip-centred
    # static-frame jitter once the ROI has settled
    pts = np.stack([x.landmarks_px[BODY] for x in results[4:]])
    jitter = float(np.linalg.norm(pts - pts.mean(0), axis=-1).mean())
    print(f"\n{name}: static-frame jitter {jitter:.3f} px (mean over 12 body landmarks, frames 4-9)")
    assert jitter < 2.0


def test_smoothing_reduces_static_jitter(estimator):
    img = shared_image("messi5.jpg")
    _, raw = converge(estimator, img, frames=12)
    smooth = PoseEstimator(PoseConfig(smoothing=True), models=(estimator.detector, estimator.landmarker))
    _, sm = converge(smooth, img, frames=12)

    def jitter(rs):
        pts = np.stack([x.landmarks_px[BODY] for x in rs[6:]])
        return float(np.linalg.norm(pts - pts.mean(0), axis=-1).mean())

    print(f"\nmessi5 static jitter: raw {jitter(raw):.3f} px, one-euro {jitter(sm):.3f} px")
    assert jitter(sm) < jitter(raw)


def test_mirror_flips_coordinates_and_labels(estimator):
    img = shared_image("messi5.jpg")
    plain, _ = converge(estimator, img)
    pm = PoseEstimator(PoseConfig(mirror=True), models=(estimator.detector, estimator.landmarker))
    mirrored, _ = converge(pm, img)
    w = img.shape[1]
    i = LANDMARK_INDEX
    # labels stay anatomical: the person's left wrist is reported at the flipped plain left wrist
    expect = plain.landmarks_px[[i["left_wrist"], i["right_wrist"], i["left_ankle"], i["right_ankle"]]].copy()
    expect[:, 0] = w - 1 - expect[:, 0]
    got = mirrored.landmarks_px[[i["left_wrist"], i["right_wrist"], i["left_ankle"], i["right_ankle"]]]
    # the network is not exactly flip-equivariant (about 10 px here); swapped labels would be > 100 px off
    assert np.abs(got - expect).max() < 20.0
    assert np.abs(got[[1, 0, 3, 2]] - expect).max() > 100.0


def test_tennis_video_person_and_jitter(estimator):
    path = VIDEO / "tennis.mp4"
    if not path.is_file():
        pytest.skip(f"shared video {path} absent (set PHYSHMR_SHARED)")
    cap = cv2.VideoCapture(str(path))
    frames = []
    while len(frames) < 30:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    assert len(frames) == 30, f"could only read {len(frames)} frames from {path}"
    estimator.reset()
    rs = [estimator.process(f, k / 30) for k, f in enumerate(frames)]
    assert sum(r.found for r in rs) >= 28
    i = LANDMARK_INDEX
    for r in rs:
        if r.found:
            assert r.landmarks_px[[i["left_ankle"], i["right_ankle"]], 1].mean() > \
                r.landmarks_px[[i["left_hip"], i["right_hip"]], 1].mean()
    assert sum(r.detected for r in rs) <= 2  # tracking, not re-detecting every frame
    _, still = converge(estimator, frames[0], frames=10)
    pts = np.stack([x.landmarks_px[BODY] for x in still[4:]])
    jitter = float(np.linalg.norm(pts - pts.mean(0), axis=-1).mean())
    print(f"\ntennis.mp4 frame 0 repeated: static-frame jitter {jitter:.3f} px")
    assert jitter < 2.0


# ---------------------------------------------------------------- parity with the tflite originals


class LiteRT:
    """The original tflite model on ai-edge-litert, called like OnnxModel."""

    def __init__(self, path: Path):
        from ai_edge_litert.interpreter import Interpreter

        self.it = Interpreter(model_path=str(path), num_threads=2)
        self.it.allocate_tensors()
        self.inp = self.it.get_input_details()[0]["index"]
        self.outs = self.it.get_output_details()

    def __call__(self, x):
        self.it.set_tensor(self.inp, x)
        self.it.invoke()
        return {d["name"]: self.it.get_tensor(d["index"]) for d in self.outs}


@pytest.fixture(scope="module")
def litert_models():
    pytest.importorskip("ai_edge_litert", reason="ai-edge-litert (dev-only) not installed")
    det, lm = TFLITE_DIR / "pose_detection.tflite", TFLITE_DIR / "pose_landmark_full.tflite"
    if not (det.is_file() and lm.is_file()):
        pytest.skip(f"original tflite models absent in {TFLITE_DIR}; extract them with "
                    "`python tools/convert_blazepose.py --wheel mediapipe-0.10.21-*.whl --extract-tflite DIR` "
                    "and set PHYSHMR_BLAZEPOSE_TFLITE=DIR")
    return LiteRT(det), LiteRT(lm)


@pytest.mark.parametrize("name", ["messi5.jpg", "basketball1.png"])
def test_parity_with_tflite(estimator, litert_models, name):
    img = shared_image(name)
    ref = PoseEstimator(PoseConfig(), models=litert_models)
    dets_o, dets_t = estimator.detect(img), ref.detect(img)
    assert len(dets_o) == len(dets_t) >= 1
    np.testing.assert_allclose(dets_o[0].keypoints, dets_t[0].keypoints, atol=1.0)
    _, ro = converge(estimator, img, frames=3)
    _, rt = converge(ref, img, frames=3)
    for a, b in zip(ro, rt):
        assert a.found and b.found
        err = np.linalg.norm(a.landmarks_px - b.landmarks_px, axis=1)
        print(f"\n{name}: onnx vs tflite max landmark difference {err.max():.3f} px")
        assert err.max() < 2.0
        np.testing.assert_allclose(a.world, b.world, atol=0.02)  # metres
        np.testing.assert_allclose(a.confidence, b.confidence, atol=0.02)


# ---------------------------------------------------------------- tracking on a built video


LIMBS = [("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_shoulder", "right_elbow"),
         ("right_elbow", "right_wrist"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
         ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("left_ankle", "left_foot_index"),
         ("right_ankle", "right_foot_index"), ("left_wrist", "left_index"), ("right_wrist", "right_index")]


def _cutout(pe: PoseEstimator, img: np.ndarray) -> np.ndarray:
    """Soft person mask (H, W) drawn from the converged landmarks: thick limbs, torso, head."""
    r, _ = converge(pe, img)
    assert r.found
    i, p = LANDMARK_INDEX, r.landmarks_px
    size = np.linalg.norm(p[i["left_shoulder"]] - p[i["left_hip"]]) + np.linalg.norm(p[i["right_shoulder"]] - p[i["right_hip"]])
    mask = np.zeros(img.shape[:2], np.uint8)
    for a, b in LIMBS:
        cv2.line(mask, tuple(map(int, p[i[a]])), tuple(map(int, p[i[b]])), 255, max(3, int(0.15 * size)))
    torso = p[[i["left_shoulder"], i["right_shoulder"], i["right_hip"], i["left_hip"]]].astype(np.int32)
    cv2.fillConvexPoly(mask, torso, 255)
    cv2.line(mask, tuple(map(int, (p[i["left_shoulder"]] + p[i["right_shoulder"]]) / 2)), tuple(map(int, p[i["nose"]])),
             255, max(3, int(0.15 * size)))
    head = max(3, int(1.1 * np.linalg.norm(p[i["left_ear"]] - p[i["right_ear"]])))
    cv2.circle(mask, tuple(map(int, p[i["nose"]])), head, 255, -1)
    return cv2.GaussianBlur(mask, (7, 7), 2).astype(np.float32) / 255.0


def _paste(canvas, img, alpha, s, t):
    h, w = canvas.shape[:2]
    m = np.array([[s, 0, t[0]], [0, s, t[1]]], float)
    wi = cv2.warpAffine(img, m, (w, h)).astype(np.float32)
    wa = cv2.warpAffine(alpha, m, (w, h))[..., None]
    return (canvas * (1 - wa) + wi * wa).astype(np.uint8)


def test_tracking_redetection_and_identity(estimator):
    """messi5 moving and scaling; a cut; basketball1's full-body player walking behind him."""
    messi, player = shared_image("messi5.jpg"), shared_image("basketball1.png")
    m_alpha, p_alpha = _cutout(estimator, messi), _cutout(estimator, player)
    bg = np.full((540, 960, 3), 110, np.uint8)
    s0, t0 = 0.85, (200.0, 100.0)
    ref, _ = converge(estimator, _paste(bg, messi, m_alpha, s0, t0), frames=5)
    visible = ref.confidence > 0.5
    ref_orig = (ref.landmarks_px.astype(float) - t0) / s0  # reference landmarks in messi5's own pixels

    def pose_at(k):
        if k < 36:  # smooth motion: 150 px sideways, 30 px up/down, scale 0.75 -> 0.9
            return 0.75 + 0.15 * k / 36, (40 + 150 * math.sin(k / 36 * math.pi), 60 + 30 * math.cos(k / 18 * math.pi))
        return 0.85, (500.0, 230.0)  # the cut at k = 36, then still

    estimator.reset()
    errs, detected = [], []
    n = 36 + 12 + 36
    for k in range(n):
        s, t = pose_at(k)
        canvas = bg
        if k >= 48:  # the second person walks across the whole frame, behind messi
            canvas = _paste(bg, player, p_alpha, 0.7, (-300 + (k - 48) * 38, 110))
        frame = _paste(canvas, messi, m_alpha, s, t)
        r = estimator.process(frame, k / 30)
        assert r.found, f"frame {k}: person lost"
        gt = ref_orig * s + np.array(t)
        errs.append(float(np.linalg.norm(r.landmarks_px - gt, axis=1)[visible].mean()))
        detected.append(r.detected)
    errs = np.array(errs)
    print(f"\ntracking error px: moving {errs[1:36].mean():.2f} (max {errs[1:36].max():.2f}), "
          f"after cut {errs[37:48].mean():.2f}, with passer max {errs[48:].max():.2f}")
    assert detected[0] and not any(detected[1:36]), "tracking should not re-run the detector"
    assert detected[36], "the cut must trigger re-detection on the cut frame"
    # tracking error: mean over the frames (per frame: mean over the visible landmarks) <= 3 px; the
    # ground truth is the still-image result moved and scaled, so it includes the network's own
    # variation with scale, hence the looser per-frame bound
    assert errs[1:36].mean() <= 3.0 and errs[1:36].max() <= 5.0
    assert errs[38:48].mean() <= 3.0 and errs[38:48].max() <= 5.0
    # identity: the passer never captures the track (a switch would put errors at > 100 px) and
    # once the passer has walked on, the track is back to tracking accuracy
    assert errs[48:].max() < 25.0
    assert errs[-6:].mean() <= 3.0
    assert not any(detected[38:])


def test_pose_cli_writes_overlay_and_landmarks(tmp_path, capsys):
    import json

    from physhmr.runtime.cli import main as cli_main

    img = shared_image("basketball1.png")
    video = tmp_path / "still.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (img.shape[1], img.shape[0]))
    for _ in range(6):
        w.write(img)
    w.release()
    out, jl = tmp_path / "overlay.avi", tmp_path / "lm.jsonl"
    assert cli_main(["pose", str(video), "--out", str(out), "--jsonl", str(jl), "--threads", "1"]) == 0
    assert "6 frames, person found in 6 (100 %), detector ran on 1" in capsys.readouterr().out
    rows = [json.loads(line) for line in jl.read_text().splitlines()]
    assert len(rows) == 6 and all(r["found"] for r in rows) and len(rows[0]["px"]) == 33
    cap = cv2.VideoCapture(str(out))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    cap.release()
    assert cli_main(["pose", str(tmp_path / "absent.mp4")]) == 2
    assert "video file not found" in capsys.readouterr().err


def test_redetection_returns_to_the_same_person(estimator):
    """Lost for a frame, then two people: the one the track had wins over a higher-scoring one."""
    crop = cv2.resize(shared_image("basketball1.png")[:, :250], None, fx=0.9, fy=0.9)
    h, w = crop.shape[:2]
    alone = np.full((480, 640, 3), 110, np.uint8)
    alone[480 - h:, :w] = crop
    both = alone.copy()
    both[480 - h:, w + 140: 2 * w + 140] = crop
    dets = estimator.detect(both)
    assert len(dets) == 2 and dets[0].keypoints[0, 0] > w, "setup: the right-hand copy must score higher"
    fresh = PoseEstimator(PoseConfig(), models=(estimator.detector, estimator.landmarker))
    assert fresh.process(both, 0.0).landmarks_px[:, 0].mean() > w  # no memory: best score, the right one
    estimator.reset()
    for k in range(3):
        assert estimator.process(alone, k / 30).found
    assert not estimator.process(np.full_like(alone, 110), 3 / 30).found  # lost
    r = estimator.process(both, 4 / 30)
    assert r.found and r.detected
    assert r.landmarks_px[:, 0].mean() < w, "re-detection switched to the other person"
    # after the memory expires the best-scoring person is taken again
    estimator.process(np.full_like(alone, 110), 5 / 30)
    assert estimator.process(both, 5 / 30 + 2.0).landmarks_px[:, 0].mean() > w
