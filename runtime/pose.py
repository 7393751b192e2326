"""BlazePose (detector + full landmark model) on onnxruntime: one tracked person per frame.

Pipeline, following MediaPipe's pose graphs (see ``blazepose_geometry`` for the constants):

1. *Detect* (only when not tracking): letterbox the frame to 224 x 224 in [-1, 1], run the SSD
   detector, decode 2254 anchors, weighted NMS, pick one person (the one continuing the previous
   track if any, else the best score), ROI from its alignment keypoints.
2. *Landmarks*: warp the rotated square ROI to 256 x 256 in [0, 1], run the landmark model, refine
   x, y from the heatmap, map the 39 landmarks back to image pixels; visibility and presence are
   sigmoids; world landmarks (metres, hip-centred) are rotated back by the ROI angle, so they are
   camera-aligned (x right, y down, z away from the camera).
3. *Track*: the next frame's ROI comes from the auxiliary landmarks 33 (hip centre) and 34 (scale
   point). When the pose score drops below ``min_pose_score`` the track is lost and the detector runs
   again on the same frame.

All inference goes through onnxruntime; ``models=`` accepts any callables with the same
input/output names (the parity tests pass the original tflite models through ai-edge-litert).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import cv2
import numpy as np

from physhmr.runtime.blazepose_geometry import (
    DETECTOR_INPUT,
    LANDMARK_INPUT,
    Detection,
    Roi,
    box_iou,
    decode_detections,
    refine_from_heatmap,
    roi_from_alignment,
    rotation2,
    ssd_anchors,
    weighted_nms,
)

MODEL_DIR = Path(__file__).resolve().parent / "models" / "blazepose"
DETECTOR_FILE = "pose_detection.onnx"
LANDMARK_FILE = "pose_landmark_full.onnx"

NUM_LANDMARKS = 33
NUM_MODEL_LANDMARKS = 39  # 33 body + hip-centre/scale auxiliaries (33, 34) + 4 unused
LANDMARK_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel", "right_heel",
    "left_foot_index", "right_foot_index",
)
LANDMARK_INDEX = {n: i for i, n in enumerate(LANDMARK_NAMES)}


def _left_right_permutation() -> np.ndarray:
    perm = np.arange(NUM_LANDMARKS)
    for i, name in enumerate(LANDMARK_NAMES):
        for a, b in (("left", "right"), ("right", "left")):
            if a in name:
                perm[i] = LANDMARK_INDEX[name.replace(a, b)]
    return perm


MIRROR_PERMUTATION = _left_right_permutation()

InferenceFn = Callable[[np.ndarray], Mapping[str, np.ndarray]]


@dataclass
class PoseConfig:
    """Options of the pose pipeline."""

    model_dir: Path = MODEL_DIR
    """Folder holding pose_detection.onnx and pose_landmark_full.onnx."""
    threads: int = 2
    """onnxruntime intra-op threads per model (spinning is disabled)."""
    min_detection_score: float = 0.5
    """Detector score threshold (MediaPipe's min_score_thresh)."""
    nms_iou: float = 0.3
    """IoU above which detections are merged by weighted NMS."""
    min_pose_score: float = 0.5
    """Landmark model pose-presence score below which the track is lost."""
    refine_heatmap: bool = True
    """Refine landmark x, y from the landmark model's heatmap (as MediaPipe does)."""
    mirror: bool = False
    """Flip each frame horizontally and swap left/right labels (webcam selfie view)."""
    identity_min_iou: float = 0.1
    """On re-detection with a previous track, prefer the detection whose full-body box overlaps the
    track's last landmark box most, if by at least this IoU."""
    track_memory_s: float = 1.0
    """How long a lost track's box is remembered for choosing the same person again."""
    smoothing: bool = False
    """One-euro filter on landmarks_px and world (off: raw positions, no lag)."""
    smoothing_min_cutoff_hz: float = 1.5
    """One-euro minimum cutoff frequency (lower: steadier when still, more lag)."""
    smoothing_beta: float = 0.05
    """One-euro speed coefficient for pixels, 1/px (higher: less lag when moving)."""
    smoothing_beta_world: float = 15.0
    """One-euro speed coefficient for world landmarks, 1/m."""


@dataclass
class PoseResult:
    """One frame's pose. Pixel coordinates use OpenCV's convention (pixel centres at integers)."""

    found: bool
    landmarks_px: np.ndarray  # (33, 2) float32, image pixels (of the mirrored image if mirror)
    landmarks_z: np.ndarray  # (33,) float32, depth relative to the hips, in pixels (MediaPipe's z)
    confidence: np.ndarray  # (33,) float32, visibility (sigmoid)
    presence: np.ndarray  # (33,) float32, presence (sigmoid)
    world: np.ndarray  # (33, 3) float32, metres, hip-centred, camera-aligned (x right, y down)
    box: np.ndarray  # (4,) float32 x0 y0 x1 y1 around the 33 landmarks
    score: float  # pose presence score of the landmark model
    roi: Roi | None
    detected: bool  # whether the detector ran on this frame
    timings_ms: dict[str, float] = field(default_factory=dict)

    @staticmethod
    def empty(timings_ms: dict[str, float], detected: bool) -> "PoseResult":
        z = np.zeros
        return PoseResult(False, z((NUM_LANDMARKS, 2), np.float32), z(NUM_LANDMARKS, np.float32),
                          z(NUM_LANDMARKS, np.float32), z(NUM_LANDMARKS, np.float32),
                          z((NUM_LANDMARKS, 3), np.float32), z(4, np.float32), 0.0, None, detected,
                          timings_ms)


class OnnxModel:
    """An onnxruntime session with deliberate threading: ``threads`` intra-op, no spinning."""

    def __init__(self, path: Path, threads: int):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"BlazePose model not found: {path} (see runtime/models/blazepose/NOTICE.md)")
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
        self.input_name = self.session.get_inputs()[0].name
        self.output_names = [o.name for o in self.session.get_outputs()]

    def __call__(self, x: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(self.output_names, self.session.run(None, {self.input_name: x})))


class OneEuroFilter:
    """The one-euro filter (Casiez et al., CHI 2012) on arrays, elementwise, with explicit timestamps.

    Low-pass with a cutoff that rises with the signal's speed: fc = min_cutoff + beta |dx/dt|.
    ``beta`` is in 1/(signal unit), so it is set separately for pixels and metres.
    """

    def __init__(self, min_cutoff_hz: float, beta: float, d_cutoff_hz: float = 1.0):
        if min_cutoff_hz <= 0 or d_cutoff_hz <= 0 or beta < 0:
            raise ValueError(f"one-euro filter: cutoffs must be > 0 and beta >= 0, got {min_cutoff_hz}, "
                             f"{d_cutoff_hz}, {beta}")
        self.min_cutoff, self.beta, self.d_cutoff = min_cutoff_hz, beta, d_cutoff_hz
        self.reset()

    def reset(self) -> None:
        self._x = self._dx = None
        self._t = 0.0

    @staticmethod
    def _alpha(cutoff, dt):
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau / dt)

    def __call__(self, x: np.ndarray, t: float) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if self._x is None or self._x.shape != x.shape or t <= self._t:
            self._x, self._dx, self._t = x.copy(), np.zeros_like(x), t
            return x.copy()
        dt = t - self._t
        dx = (x - self._x) / dt
        a_d = self._alpha(self.d_cutoff, dt)
        self._dx = self._dx + a_d * (dx - self._dx)
        cutoff = self.min_cutoff + self.beta * np.abs(self._dx)
        a = self._alpha(cutoff, dt)
        self._x = self._x + a * (x - self._x)
        self._t = t
        return self._x.copy()


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class PoseEstimator:
    """BlazePose with single-person tracking. Call :meth:`process` on consecutive BGR frames."""

    def __init__(self, config: PoseConfig | None = None,
                 models: tuple[InferenceFn, InferenceFn] | None = None):
        self.config = config or PoseConfig()
        if models is None:
            d = Path(self.config.model_dir)
            models = (OnnxModel(d / DETECTOR_FILE, self.config.threads),
                      OnnxModel(d / LANDMARK_FILE, self.config.threads))
        self.detector, self.landmarker = models
        self.anchors = ssd_anchors()
        c = self.config
        self._smooth_px = OneEuroFilter(c.smoothing_min_cutoff_hz, c.smoothing_beta)
        self._smooth_world = OneEuroFilter(c.smoothing_min_cutoff_hz, c.smoothing_beta_world)
        self._det_buf = np.empty((1, DETECTOR_INPUT, DETECTOR_INPUT, 3), np.float32)
        self._lm_buf = np.empty((1, LANDMARK_INPUT, LANDMARK_INPUT, 3), np.float32)
        self.reset()

    def reset(self) -> None:
        """Forget the track (next frame runs the detector)."""
        self._roi: Roi | None = None
        self._last_box: np.ndarray | None = None
        self._last_seen: float = -math.inf
        self._frame_shape: tuple[int, int] | None = None
        self._smooth_px.reset()
        self._smooth_world.reset()

    # ----- detection ------------------------------------------------------------------------
    def detect(self, image_bgr: np.ndarray) -> list[Detection]:
        """All persons the detector finds in the frame (after NMS), best score first."""
        h, w = image_bgr.shape[:2]
        s = DETECTOR_INPUT / max(h, w)
        pad_x = (DETECTOR_INPUT - w * s) / 2
        pad_y = (DETECTOR_INPUT - h * s) / 2
        # image pixels -> input pixels, letterboxed (MediaPipe's sampling: no half-pixel terms)
        m = np.array([[s, 0, pad_x], [0, s, pad_y]])
        crop = cv2.warpAffine(image_bgr, m, (DETECTOR_INPUT, DETECTOR_INPUT), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        x = self._det_buf
        x[0] = crop[..., ::-1]
        x *= 1.0 / 127.5
        x -= 1.0
        out = self.detector(x)
        boxes, kps, scores = decode_detections(out["Identity"], out["Identity_1"], self.anchors,
                                               self.config.min_detection_score)
        dets = []
        for score, box, kp in weighted_nms(boxes, kps, scores, self.config.nms_iou):
            # normalised input coords -> image pixels
            bx = (box.reshape(2, 2) * DETECTOR_INPUT - [pad_x, pad_y]) / s
            kx = (kp * DETECTOR_INPUT - [pad_x, pad_y]) / s
            dets.append(Detection(score, bx.reshape(4).astype(np.float32), kx.astype(np.float32)))
        return dets

    def _choose(self, dets: list[Detection], now: float) -> Detection | None:
        if not dets:
            return None
        if self._last_box is not None and now - self._last_seen <= self.config.track_memory_s and len(dets) > 1:
            ious = box_iou(self._last_box, np.stack([d.body_box() for d in dets]))
            best = int(np.argmax(ious))
            if ious[best] >= self.config.identity_min_iou:
                return dets[best]
        return dets[0]

    # ----- landmarks ------------------------------------------------------------------------
    def landmarks(self, image_bgr: np.ndarray, roi: Roi) -> dict[str, np.ndarray]:
        """Run the landmark model on ``roi``; returns the 39 landmarks in image pixels and more."""
        a = roi.crop_to_image(LANDMARK_INPUT)
        crop = cv2.warpAffine(image_bgr, a, (LANDMARK_INPUT, LANDMARK_INPUT),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        x = self._lm_buf
        x[0] = crop[..., ::-1]
        x *= 1.0 / 255.0
        out = self.landmarker(x)
        raw = out["Identity"].reshape(NUM_MODEL_LANDMARKS, 5)
        score = float(np.asarray(out["Identity_1"]).reshape(-1)[0])
        xy = raw[:, :2] / LANDMARK_INPUT
        if self.config.refine_heatmap:
            xy = refine_from_heatmap(xy, out["Identity_3"][0])
        px = (xy * LANDMARK_INPUT) @ a[:, :2].T + a[:, 2]
        world = out["Identity_4"].reshape(NUM_MODEL_LANDMARKS, 3)[:NUM_LANDMARKS].copy()
        world[:, :2] = world[:, :2] @ rotation2(roi.angle).T
        sig = lambda v: 1.0 / (1.0 + np.exp(-v))  # noqa: E731
        return {"px": px, "z": raw[:, 2] / LANDMARK_INPUT * roi.size, "visibility": sig(raw[:, 3]),
                "presence": sig(raw[:, 4]), "world": world, "score": score}

    # ----- frame ------------------------------------------------------------------------------
    def process(self, image_bgr: np.ndarray, timestamp: float | None = None) -> PoseResult:
        """Pose of the tracked person in one BGR uint8 frame (H, W, 3)."""
        if not isinstance(image_bgr, np.ndarray) or image_bgr.ndim != 3 or image_bgr.shape[2] != 3 \
                or image_bgr.dtype != np.uint8:
            desc = (f"{image_bgr.dtype} {image_bgr.shape}" if isinstance(image_bgr, np.ndarray)
                    else type(image_bgr).__name__)
            raise ValueError(f"PoseEstimator.process expects a BGR uint8 image (H, W, 3), got {desc}")
        t_start = time.perf_counter()
        now = time.monotonic() if timestamp is None else float(timestamp)
        if self.config.mirror:
            image_bgr = cv2.flip(image_bgr, 1)
        shape = image_bgr.shape[:2]
        if self._frame_shape is not None and shape != self._frame_shape:
            self.reset()  # a new stream / resolution: tracking state is meaningless
        self._frame_shape = shape
        timings = {"detector": 0.0, "landmark": 0.0}
        detected = False
        lm = None
        for _ in range(2):  # track, and re-detect once on this frame if the track is lost
            if self._roi is None:
                t0 = time.perf_counter()
                det = self._choose(self.detect(image_bgr), now)
                timings["detector"] += _ms(t0)
                detected = True
                if det is None:
                    break
                self._roi = roi_from_alignment(det.keypoints[0], det.keypoints[1])
            t0 = time.perf_counter()
            lm = self.landmarks(image_bgr, self._roi)
            timings["landmark"] += _ms(t0)
            if lm["score"] >= self.config.min_pose_score:
                break
            lm = None
            self._roi = None  # lost: re-detect on this same frame, once
            if detected:
                break
        if lm is None:
            self._smooth_px.reset()
            self._smooth_world.reset()
            timings["total"] = _ms(t_start)
            return PoseResult.empty(timings, detected)
        roi = self._roi
        self._roi = roi_from_alignment(lm["px"][33], lm["px"][34])
        n = NUM_LANDMARKS
        px, z, vis, pres, world = lm["px"][:n], lm["z"][:n], lm["visibility"][:n], lm["presence"][:n], lm["world"]
        box = np.concatenate([px.min(0), px.max(0)])
        self._last_box, self._last_seen = box, now
        if self.config.smoothing:
            if detected:  # a new track: do not blend it with the old one
                self._smooth_px.reset()
                self._smooth_world.reset()
            px = self._smooth_px(px, now)
            world = self._smooth_world(world, now)
        if self.config.mirror:
            p = MIRROR_PERMUTATION
            px, z, vis, pres, world = px[p], z[p], vis[p], pres[p], world[p]
        timings["total"] = _ms(t_start)
        f32 = np.float32
        return PoseResult(True, px.astype(f32), z.astype(f32), vis.astype(f32), pres.astype(f32),
                          world.astype(f32), box.astype(f32), lm["score"], roi, detected, timings)


# ------------------------------------------------------------------------------------ CLI

SKELETON_EDGES = (
    (11, 12), (11, 23), (12, 24), (23, 24), (11, 13), (13, 15), (12, 14), (14, 16), (23, 25), (25, 27),
    (24, 26), (26, 28), (27, 29), (29, 31), (27, 31), (28, 30), (30, 32), (28, 32), (0, 7), (0, 8),
)


def draw_pose(image_bgr: np.ndarray, result: PoseResult, min_confidence: float = 0.5) -> np.ndarray:
    """A copy of the frame with the skeleton (left blue-ish, right orange) and the ROI drawn."""
    out = image_bgr.copy()
    if not result.found:
        cv2.putText(out, "no person", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 255), 2, cv2.LINE_AA)
        return out
    p = np.round(result.landmarks_px * 16).astype(np.int64)
    ok = result.confidence >= min_confidence
    for a, b in SKELETON_EDGES:
        if ok[a] and ok[b]:
            colour = (230, 120, 40) if "left" in LANDMARK_NAMES[b] else (40, 140, 250)
            cv2.line(out, tuple(map(int, p[a])), tuple(map(int, p[b])), colour, 2, cv2.LINE_AA, shift=4)
    for i in np.nonzero(ok)[0]:
        cv2.circle(out, tuple(map(int, p[i])), 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
    if result.roi is not None:
        cv2.polylines(out, [np.round(result.roi.corners()).astype(np.int32)], True, (0, 200, 0), 1, cv2.LINE_AA)
    return out


def _run_cli(args) -> int:
    import json

    from tqdm import tqdm

    from physhmr.runtime.cli import CLIError
    from physhmr.runtime.sources import ImageFolderSource, SourceError, VideoFileSource, WebcamSource

    try:
        if args.webcam is not None:
            source = WebcamSource(args.webcam)
        elif args.input is None:
            raise CLIError("give a video file or image folder, or --webcam INDEX")
        elif Path(args.input).is_dir():
            source = ImageFolderSource(args.input)
        else:
            source = VideoFileSource(args.input, realtime=args.realtime)
        estimator = PoseEstimator(PoseConfig(threads=args.threads, mirror=args.mirror, smoothing=args.smooth))
    except (SourceError, FileNotFoundError, ValueError) as exc:
        raise CLIError(str(exc)) from exc
    writer = None
    jsonl = open(args.jsonl, "w") if args.jsonl else None
    found = detections = n = 0
    total_ms = []
    try:
        for frame in tqdm(source, desc="pose", unit="frame"):
            r = estimator.process(frame.image, frame.timestamp)
            n += 1
            found += r.found
            detections += r.detected
            total_ms.append(r.timings_ms["total"])
            if args.out:
                vis = draw_pose(cv2.flip(frame.image, 1) if args.mirror else frame.image, r)
                if writer is None:
                    fourcc = "MJPG" if str(args.out).lower().endswith(".avi") else "mp4v"
                    writer = cv2.VideoWriter(str(args.out), cv2.VideoWriter_fourcc(*fourcc), source.fps or 30.0,
                                             (vis.shape[1], vis.shape[0]))
                    if not writer.isOpened():
                        raise CLIError(f"cannot write video {args.out}")
                writer.write(vis)
            if jsonl:
                jsonl.write(json.dumps({"index": frame.index, "t": frame.timestamp, "found": r.found,
                                        "px": np.round(r.landmarks_px.astype(float), 2).tolist(),
                                        "conf": np.round(r.confidence.astype(float), 3).tolist(),
                                        "world": np.round(r.world.astype(float), 4).tolist()}) + "\n")
            if args.max_frames and n >= args.max_frames:
                break
    except SourceError as exc:
        raise CLIError(str(exc)) from exc
    finally:
        source.close()
        if writer is not None:
            writer.release()
        if jsonl:
            jsonl.close()
    if n == 0:
        raise CLIError("the source delivered no frames")
    print(f"{n} frames, person found in {found} ({100 * found / n:.0f} %), detector ran on {detections}; "
          f"median {np.median(total_ms):.1f} ms/frame")
    if source.end_reason:
        print(source.end_reason)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("pose", help="run BlazePose on a video, image folder or webcam",
                              description="BlazePose on onnxruntime with single-person tracking; "
                                          "optional overlay video and landmark JSON lines.")
    p.add_argument("input", nargs="?", help="video file or folder of images")
    p.add_argument("--webcam", type=int, help="camera index instead of a file")
    p.add_argument("--mirror", action="store_true", help="selfie view: flip frames and swap left/right")
    p.add_argument("--smooth", action="store_true", help="one-euro smoothing of the landmarks")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads per model")
    p.add_argument("--out", type=Path, help="overlay video to write (.mp4 or .avi)")
    p.add_argument("--jsonl", type=Path, help="landmarks per frame as JSON lines")
    p.add_argument("--realtime", action="store_true", help="pace a video file at its frame rate")
    p.add_argument("--max-frames", type=int, default=0, help="stop after N frames (0: all)")
    p.set_defaults(func=_run_cli)
