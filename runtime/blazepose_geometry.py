"""BlazePose pre/post-processing geometry: SSD anchors, box decoding, weighted NMS, rotated ROIs.

Pure numpy/OpenCV, no inference. Constants follow MediaPipe's pose graphs (mediapipe 0.10.21,
``pose_detection_cpu.pbtxt``, ``pose_detection_to_roi.pbtxt``, ``pose_landmarks_to_roi.pbtxt``,
``pose_landmark_by_roi_cpu.pbtxt``); the values are written beside the code that uses them.

Pixel convention: OpenCV's pixel indices (pixel centres at integers), the same numbers as
MediaPipe's normalised coordinates times the image size. Crops are sampled exactly as MediaPipe
samples them (see ``Roi.crop_to_image``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# --- pose_detection: SsdAnchorsCalculator options -------------------------------------------
DETECTOR_INPUT = 224
ANCHOR_STRIDES = (8, 16, 32, 32, 32)
ANCHOR_OFFSET = 0.5
ANCHOR_ASPECT_RATIOS = (1.0,)
ANCHOR_INTERPOLATED_SCALE_ASPECT_RATIO = 1.0  # adds one extra anchor per aspect-ratio set
# fixed_anchor_size: true -> every anchor is 1 x 1 (min_scale 0.1484375 / max_scale 0.75 unused)

# --- pose_detection: TensorsToDetectionsCalculator options -----------------------------------
NUM_ANCHORS = 2254
NUM_COORDS = 12  # box (x_center, y_center, w, h) then 4 keypoints (x, y); reverse_output_order
NUM_DETECTION_KEYPOINTS = 4  # 0 hip centre, 1 full-body circle point, 2 shoulder centre, 3 upper-body point
DETECTION_SCALE = 224.0  # x_scale = y_scale = w_scale = h_scale
SCORE_CLIP = 100.0

# --- ROI from alignment points (detection keypoints 0,1 or auxiliary landmarks 33,34) ---------
ROI_TARGET_ANGLE = math.pi / 2  # 90 degrees
ROI_SCALE = 1.25  # RectTransformationCalculator scale_x = scale_y, square_long: true

LANDMARK_INPUT = 256
HEATMAP_KERNEL = 7  # RefineLandmarksFromHeatmapCalculator kernel_size
HEATMAP_MIN_CONFIDENCE = 0.5  # min_confidence_to_refine


def ssd_anchors(
    input_size: int = DETECTOR_INPUT,
    strides: tuple[int, ...] = ANCHOR_STRIDES,
    offset: float = ANCHOR_OFFSET,
    aspect_ratios: tuple[float, ...] = ANCHOR_ASPECT_RATIOS,
    interpolated_scale_aspect_ratio: float = ANCHOR_INTERPOLATED_SCALE_ASPECT_RATIO,
) -> np.ndarray:
    """Anchor centres (N, 2) in normalised [0, 1] input coordinates, MediaPipe's order.

    Consecutive layers with the same stride share one feature map; every location of it gets
    (len(aspect_ratios) + 1) anchors per merged layer, all at the location's centre.
    """
    centres = []
    layer = 0
    while layer < len(strides):
        last = layer
        per_location = 0
        while last < len(strides) and strides[last] == strides[layer]:
            per_location += len(aspect_ratios) + (1 if interpolated_scale_aspect_ratio > 0 else 0)
            last += 1
        fm = math.ceil(input_size / strides[layer])
        ys, xs = np.meshgrid(np.arange(fm), np.arange(fm), indexing="ij")
        c = np.stack([(xs + offset) / fm, (ys + offset) / fm], axis=-1).reshape(-1, 1, 2)
        centres.append(np.repeat(c, per_location, axis=1).reshape(-1, 2))
        layer = last
    return np.concatenate(centres).astype(np.float32)


@dataclass
class Detection:
    """A pose detection in image pixels (OpenCV pixel-centre convention)."""

    score: float
    box: np.ndarray  # (4,) x0, y0, x1, y1 (the detector's box: around the face)
    keypoints: np.ndarray  # (4, 2)

    def body_box(self) -> np.ndarray:
        """(4,) x0 y0 x1 y1 around the full-body circle (hip centre, radius to keypoint 1)."""
        r = float(np.linalg.norm(self.keypoints[1] - self.keypoints[0]))
        c = self.keypoints[0]
        return np.array([c[0] - r, c[1] - r, c[0] + r, c[1] + r], np.float32)


def decode_detections(raw_boxes: np.ndarray, raw_scores: np.ndarray, anchors: np.ndarray,
                      min_score: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decode SSD outputs to normalised boxes (M, 4: x0 y0 x1 y1), keypoints (M, 4, 2), scores (M,).

    Only anchors whose sigmoid score reaches ``min_score`` are decoded.
    """
    raw_boxes = raw_boxes.reshape(-1, NUM_COORDS)
    logits = np.clip(raw_scores.reshape(-1).astype(np.float64), -SCORE_CLIP, SCORE_CLIP)
    scores = 1.0 / (1.0 + np.exp(-logits))
    keep = np.nonzero(scores >= min_score)[0]
    r = raw_boxes[keep] / DETECTION_SCALE
    a = anchors[keep]
    xc = r[:, 0] + a[:, 0]
    yc = r[:, 1] + a[:, 1]
    w = r[:, 2]
    h = r[:, 3]
    boxes = np.stack([xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2], axis=1)
    kps = r[:, 4:].reshape(-1, NUM_DETECTION_KEYPOINTS, 2) + a[:, None, :]
    return boxes, kps, scores[keep]


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU between boxes a (4,) and b (M, 4), both x0 y0 x1 y1."""
    ix = np.clip(np.minimum(a[2], b[:, 2]) - np.maximum(a[0], b[:, 0]), 0, None)
    iy = np.clip(np.minimum(a[3], b[:, 3]) - np.maximum(a[1], b[:, 1]), 0, None)
    inter = ix * iy
    area_a = max(a[2] - a[0], 0) * max(a[3] - a[1], 0)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def weighted_nms(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray,
                 iou_threshold: float) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """MediaPipe's WEIGHTED non-max suppression.

    Repeatedly take the best remaining detection, gather every remaining detection overlapping it
    by IoU > ``iou_threshold`` (itself included), and output the score-weighted mean box and
    keypoints of that group with the best score.
    """
    order = np.argsort(-scores, kind="stable")
    out = []
    while order.size:
        best = order[0]
        iou = box_iou(boxes[best], boxes[order])
        group = order[iou > iou_threshold]
        w = scores[group] / scores[group].sum()
        out.append((float(scores[best]), (boxes[group] * w[:, None]).sum(0),
                    (keypoints[group] * w[:, None, None]).sum(0)))
        order = order[iou <= iou_threshold]
    return out


@dataclass
class Roi:
    """A square, rotated region of interest in image pixels (OpenCV pixel-centre convention).

    ``angle`` (radians) rotates the crop's axes into the image's (x right, y down): a crop point
    (u, v) relative to the crop centre maps to centre + R(angle) (u, v).
    """

    cx: float
    cy: float
    size: float
    angle: float

    def corners(self) -> np.ndarray:
        """(4, 2) corners: top-left, top-right, bottom-right, bottom-left of the crop."""
        h = self.size / 2
        local = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        return local @ rotation2(self.angle).T + np.array([self.cx, self.cy])

    def crop_to_image(self, out_size: int) -> np.ndarray:
        """2x3 affine from crop coordinates (0..out_size, as the model's outputs) to image pixels.

        MediaPipe's sampling: the ROI's corners map onto the crop's corners (0, 0) ... (out_size,
        out_size) with OpenCV treating both as pixel-index coordinates, and the model's landmark
        coordinates come back through the same map. Matching that matters: half a pixel of input
        shift moves the detector's body keypoint by several image pixels.
        """
        r = rotation2(self.angle) * (self.size / out_size)
        t = np.array([self.cx, self.cy]) - r @ np.array([out_size / 2, out_size / 2])
        return np.hstack([r, t[:, None]])


def rotation2(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def normalize_radians(a: float) -> float:
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def roi_from_alignment(centre: np.ndarray, scale_point: np.ndarray) -> Roi:
    """ROI from two alignment points in pixels (AlignmentPointsRectsCalculator + RectTransformation).

    Box centre = ``centre``; box side = 2 |scale_point - centre| scaled by 1.25; rotation such that
    the vector centre -> scale_point points up in the crop (target angle 90 degrees).
    """
    dx, dy = float(scale_point[0] - centre[0]), float(scale_point[1] - centre[1])
    size = 2.0 * math.hypot(dx, dy) * ROI_SCALE
    angle = normalize_radians(ROI_TARGET_ANGLE - math.atan2(-dy, dx))
    return Roi(float(centre[0]), float(centre[1]), size, angle)


def refine_from_heatmap(xy: np.ndarray, heatmap: np.ndarray,
                        kernel: int = HEATMAP_KERNEL, min_conf: float = HEATMAP_MIN_CONFIDENCE) -> np.ndarray:
    """RefineLandmarksFromHeatmapCalculator: confidence-weighted mean of the heatmap around each landmark.

    ``xy``: (L, 2) landmarks normalised to the crop [0, 1]; ``heatmap``: (H, W, L) logits.
    A landmark is moved only when the window's peak sigmoid reaches ``min_conf``. The window shrinks
    at the heatmap edges; landmarks outside the heatmap are left as they are.
    """
    hh, hw, n = heatmap.shape
    col = np.trunc(xy[:, 0] * hw).astype(np.int64)
    row = np.trunc(xy[:, 1] * hh).astype(np.int64)
    inside = (col >= 0) & (col < hw) & (row >= 0) & (row < hh)
    off = np.arange(kernel) - (kernel - 1) // 2
    rr = row[:, None, None] + off[None, :, None]  # (L, k, 1)
    cc = col[:, None, None] + off[None, None, :]  # (L, 1, k)
    valid = (rr >= 0) & (rr < hh) & (cc >= 0) & (cc < hw)
    rr_c = np.clip(rr, 0, hh - 1)
    cc_c = np.clip(cc, 0, hw - 1)
    lm = np.arange(n)[:, None, None]
    conf = 1.0 / (1.0 + np.exp(-heatmap[rr_c, cc_c, lm]))
    conf = np.where(valid, conf, 0.0)
    total = conf.sum(axis=(1, 2))
    peak = conf.max(axis=(1, 2))
    wc = (conf * cc).sum(axis=(1, 2))
    wr = (conf * rr).sum(axis=(1, 2))
    ok = inside & (peak >= min_conf) & (total > 0)
    out = xy.copy()
    safe = np.where(total > 0, total, 1.0)
    out[ok, 0] = (wc / safe / hw)[ok]
    out[ok, 1] = (wr / safe / hh)[ok]
    return out
