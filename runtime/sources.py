"""Frame sources: video file, webcam, image folder and a synthetic projected-skeleton source.

Every source is iterable and yields :class:`Frame` objects (BGR uint8 image, capture timestamp in
seconds, output index, intrinsics K if known, IMU camera-to-world rotation if known). Sources
resample to ``fps`` (30 by default) by timestamp: output slot k (time t0 + k / fps) gets the first
frame captured in [t_k, t_{k+1}), or repeats the previous frame when none was (``Frame.repeated``);
frames beyond one per slot are dropped. ``fps=None`` passes every frame through.

End of stream and device loss end the iteration and set ``source.end_reason`` (also logged);
unusable input (missing or corrupt file, zero-length video, a frame that cannot be decoded
mid-stream, images of different sizes) raises :class:`SourceError` naming the file and the value.
"""

from __future__ import annotations

import logging
import re
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np

from physhmr.sim.rays import project_points

log = logging.getLogger("physhmr.sources")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
_EPS = 1e-6


class SourceError(RuntimeError):
    """A source cannot deliver (bad file, undecodable frame, inconsistent sizes)."""


@dataclass
class Frame:
    image: np.ndarray
    """BGR uint8 (H, W, 3)."""
    timestamp: float
    """Capture time in seconds (stream time for files, monotonic time since start for devices)."""
    index: int
    """Output frame index (after resampling)."""
    K: np.ndarray | None = None
    """3 x 3 intrinsics if the source knows them."""
    imu_rotation: np.ndarray | None = None
    """3 x 3 camera-to-world rotation (gravity-aligned world, Z-up) from an IMU, if any."""
    source_index: int = 0
    """Index of the frame as the source delivered it (before resampling)."""
    repeated: bool = False
    """True when resampling repeated the previous frame for this slot."""
    keypoints_px: np.ndarray | None = None
    """Synthetic sources: exact 2D keypoints (S, 2) of the named sites."""
    keypoints_visible: np.ndarray | None = None
    """Synthetic sources: (S,) bool, site in front of the camera and inside the image."""
    wall: float | None = None
    """When the source delivered the frame (``time.monotonic()``): for paced files the moment the frame is
    due (or, if decoding ran late, when it was ready), for cameras when the read returned; None otherwise."""


class Source(ABC):
    """Common iteration, resampling and real-time pacing; subclasses implement :meth:`_raw`."""

    def __init__(self, fps: float | None = 30.0, realtime: bool = False):
        if fps is not None and not fps > 0:
            raise ValueError(f"fps must be positive or None, got {fps}")
        self.fps = fps
        self.realtime = realtime
        self.end_reason: str | None = None

    @abstractmethod
    def _raw(self) -> Iterator[Frame]:
        """Frames as captured, with capture timestamps; ends at end of stream / device loss."""

    def close(self) -> None:
        """Release the device or file (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _end(self, reason: str, level: int = logging.INFO) -> None:
        self.end_reason = reason
        log.log(level, reason)

    def __iter__(self) -> Iterator[Frame]:
        frames = self._raw() if self.fps is None else resample(self._raw(), self.fps)
        if not self.realtime:
            yield from frames
            return
        start_wall = None
        for f in frames:
            now = time.monotonic()
            if start_wall is None:  # the schedule starts when the first frame is ready: it is due then, exactly
                start_wall, start_ts = now, f.timestamp
            due = start_wall + (f.timestamp - start_ts)
            if due > now:
                time.sleep(due - now)
            # delivered when due, or when it was ready if decoding ran late (a repeat is due with its original)
            f.wall = max(due, now)
            yield f


def resample(frames: Iterator[Frame], fps: float) -> Iterator[Frame]:
    """Causal resampling to ``fps`` by capture timestamp (see the module docstring)."""
    period = 1.0 / fps
    prev: Frame | None = None
    t0 = 0.0
    slot = 0  # next slot to serve
    for f in frames:
        if prev is None:
            t0 = f.timestamp
        elif f.timestamp < prev.timestamp - _EPS:
            raise SourceError(f"timestamps go backwards: frame {f.source_index} at {f.timestamp:.6f} s "
                              f"after {prev.timestamp:.6f} s")
        k = int(np.floor((f.timestamp - t0) / period + 1e-3))  # the slot this frame falls in
        while slot < k:  # slots no frame fell in: repeat the previous frame
            yield _slot(prev, slot, repeated=True)
            slot += 1
        if k == slot:
            yield _slot(f, slot, repeated=False)
            slot += 1
        prev = f  # k < slot: the slot is already served, the frame is dropped


def _slot(f: Frame, slot: int, repeated: bool) -> Frame:
    return Frame(f.image, f.timestamp, slot, f.K, f.imu_rotation, f.source_index, repeated,
                 f.keypoints_px, f.keypoints_visible, f.wall)


def _check_image(img: np.ndarray | None, what: str, size: tuple[int, int] | None) -> np.ndarray:
    if img is None:
        raise SourceError(f"{what}: cannot be decoded as an image")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype != np.uint8:
        raise SourceError(f"{what}: pixel type {img.dtype}, expected 8-bit")
    if size is not None and (img.shape[1], img.shape[0]) != size:
        raise SourceError(f"{what}: size {img.shape[1]}x{img.shape[0]} differs from the first frame's "
                          f"{size[0]}x{size[1]}")
    return img


class VideoFileSource(Source):
    """A video file read with OpenCV; timestamps are frame index / container fps."""

    def __init__(self, path: str | Path, fps: float | None = 30.0, realtime: bool = False,
                 K: np.ndarray | None = None):
        super().__init__(fps, realtime)
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"video file not found: {self.path}")
        self.K = K
        self._cap = cv2.VideoCapture(str(self.path))
        if not self._cap.isOpened():
            raise SourceError(f"{self.path}: cannot be opened as a video (corrupt or unsupported format)")
        self.frame_count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.source_fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        # frame_count is the container's claim: 0 for an empty file, but unknown (<= 0) for some
        # streamable formats, so emptiness is decided by the first read
        if not (self.source_fps > 0 and np.isfinite(self.source_fps)):
            self.close()
            raise SourceError(f"{self.path}: container frame rate {self.source_fps} is not usable")
        self.size = (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _raw(self) -> Iterator[Frame]:
        if self._cap is None:
            raise SourceError(f"{self.path}: source already closed")
        i = 0
        size = None
        try:
            while True:
                ok, img = self._cap.read()
                if not ok:
                    if i == 0:
                        raise SourceError(f"{self.path}: no frame could be decoded (zero-length or corrupt video; "
                                          f"container claims {self.frame_count} frames)")
                    if self.frame_count > 0 and i < self.frame_count:
                        raise SourceError(f"{self.path}: frame {i} of {self.frame_count} cannot be decoded "
                                          "(corrupt or truncated video)")
                    self._end(f"{self.path}: end of video after {i} frames")
                    return
                img = _check_image(img, f"{self.path} frame {i}", size)
                size = (img.shape[1], img.shape[0])
                yield Frame(img, i / self.source_fps, i, self.K, None, source_index=i)
                i += 1
        finally:
            self.close()


class WebcamSource(Source):
    """A camera by OpenCV index; timestamps are monotonic seconds since the first frame.

    A read failure after the stream has started is device loss: the iteration ends with
    ``end_reason`` set. ``capture_factory`` opens the device (``cv2.VideoCapture`` by default).
    """

    def __init__(self, index: int = 0, fps: float | None = 30.0, size: tuple[int, int] | None = None,
                 K: np.ndarray | None = None, capture_factory: Callable[[int], object] = cv2.VideoCapture):
        super().__init__(fps, realtime=False)
        self.index = index
        self.K = K
        self._cap = capture_factory(index)
        if not self._cap.isOpened():
            raise SourceError(f"webcam {index}: cannot be opened (no such device or busy)")
        if size is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _raw(self) -> Iterator[Frame]:
        if self._cap is None:
            raise SourceError(f"webcam {self.index}: source already closed")
        i = 0
        t_start = None
        size = None
        try:
            while True:
                ok, img = self._cap.read()
                now = time.monotonic()
                if not ok:
                    if i == 0:
                        raise SourceError(f"webcam {self.index}: opened but delivered no frame")
                    self._end(f"webcam {self.index}: device stopped delivering frames after {i} frames "
                              "(unplugged or lost)", logging.WARNING)
                    return
                if t_start is None:
                    t_start = now
                img = _check_image(img, f"webcam {self.index} frame {i}", size)
                size = (img.shape[1], img.shape[0])
                yield Frame(img, now - t_start, i, self.K, None, source_index=i, wall=now)
                i += 1
        finally:
            self.close()


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


class ImageFolderSource(Source):
    """Images of a folder in natural name order (frame2 before frame10); timestamps index / rate."""

    def __init__(self, folder: str | Path, rate: float = 30.0, fps: float | None = 30.0,
                 realtime: bool = False, K: np.ndarray | None = None):
        super().__init__(fps, realtime)
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"image folder not found: {self.folder}")
        if not rate > 0:
            raise ValueError(f"rate must be positive, got {rate}")
        self.rate = rate
        self.K = K
        self.files = sorted((p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                            key=_natural_key)
        if not self.files:
            raise SourceError(f"{self.folder}: no images ({', '.join(IMAGE_SUFFIXES)})")

    def _raw(self) -> Iterator[Frame]:
        size = None
        for i, p in enumerate(self.files):
            img = _check_image(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), str(p), size)
            size = (img.shape[1], img.shape[0])
            yield Frame(img, i / self.rate, i, self.K, None, source_index=i)
        self._end(f"{self.folder}: end of images after {len(self.files)} frames")


# BlazePose-style stick connections, by landmark name; pairs whose sites are absent are skipped.
STICKS: tuple[tuple[str, str], ...] = (
    ("left_shoulder", "right_shoulder"), ("left_hip", "right_hip"),
    ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"),
    ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("left_hip", "left_knee"), ("left_knee", "left_ankle"), ("right_hip", "right_knee"),
    ("right_knee", "right_ankle"), ("left_ankle", "left_heel"), ("left_heel", "left_foot_index"),
    ("left_ankle", "left_foot_index"), ("right_ankle", "right_heel"), ("right_heel", "right_foot_index"),
    ("right_ankle", "right_foot_index"), ("left_ear", "nose"), ("right_ear", "nose"),
)


@dataclass
class VirtualCamera:
    """A pinhole camera: intrinsics K (3 x 3), camera-to-world T_c2w (4 x 4, OpenCV axes), image size."""

    K: np.ndarray
    T_c2w: np.ndarray
    size: tuple[int, int]  # (width, height)

    def __post_init__(self):
        self.K = np.asarray(self.K, float)
        self.T_c2w = np.asarray(self.T_c2w, float)
        if self.K.shape != (3, 3):
            raise ValueError(f"VirtualCamera.K must be 3x3, got shape {self.K.shape}")
        if self.T_c2w.shape != (4, 4):
            raise ValueError(f"VirtualCamera.T_c2w must be 4x4, got shape {self.T_c2w.shape}")
        if len(self.size) != 2 or min(self.size) <= 0:
            raise ValueError(f"VirtualCamera.size must be (width, height) > 0, got {self.size}")

    @classmethod
    def looking_at(cls, eye, target, size: tuple[int, int] = (640, 480), hfov_deg: float = 60.0) -> "VirtualCamera":
        """A level-horizon camera at ``eye`` looking at ``target`` (world Z-up), square pixels."""
        eye, target = np.asarray(eye, float), np.asarray(target, float)
        z = target - eye
        if np.linalg.norm(z) < 1e-9:
            raise ValueError("VirtualCamera.looking_at: eye and target coincide")
        z = z / np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        if np.linalg.norm(x) < 1e-6:
            raise ValueError("VirtualCamera.looking_at: looking straight up or down")
        x = x / np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        T[:3, 3] = eye
        w, h = size
        f = (w / 2) / np.tan(np.radians(hfov_deg) / 2)
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
        return cls(K, T, size)


@dataclass
class SyntheticSource(Source):
    """Projects world site positions (T, S, 3) through a virtual camera and draws sticks on grey.

    ``site_names`` name the S sites (BlazePose landmark names, e.g. ``sim.skeleton.SITE_NAMES``);
    frames carry the exact projected ``keypoints_px`` and their visibility. ``rate`` is the rate of the
    positions (a MotionClip's fps), resampled to ``fps`` like any source.
    """

    site_positions: np.ndarray
    site_names: Sequence[str]
    camera: VirtualCamera
    rate: float = 30.0
    fps: float | None = 30.0
    realtime: bool = False
    background: int = 128
    provide_K: bool = True
    imu_rotation: bool = False
    end_reason: str | None = field(default=None, init=False)

    def __post_init__(self):
        Source.__init__(self, self.fps, self.realtime)
        pos = np.asarray(self.site_positions, float)
        if pos.ndim != 3 or pos.shape[-1] != 3:
            raise ValueError(f"site_positions must be (T, S, 3), got shape {pos.shape}")
        if pos.shape[0] == 0:
            raise ValueError("site_positions has no frames (T = 0)")
        if len(self.site_names) != pos.shape[1]:
            raise ValueError(f"{len(self.site_names)} site_names for {pos.shape[1]} sites")
        if not np.all(np.isfinite(pos)):
            bad = np.argwhere(~np.isfinite(pos))[0]
            raise ValueError(f"site_positions not finite at frame {bad[0]}, site {self.site_names[bad[1]]!r}")
        self.site_positions = pos
        self.keypoints, depth = project_points(pos, self.camera.K, self.camera.T_c2w)
        w, h = self.camera.size
        k = self.keypoints
        self.visible = (depth > 1e-6) & (k[..., 0] >= 0) & (k[..., 0] <= w - 1) & (k[..., 1] >= 0) & (k[..., 1] <= h - 1)
        index = {n: i for i, n in enumerate(self.site_names)}
        self._sticks = [(index[a], index[b]) for a, b in STICKS if a in index and b in index]

    @classmethod
    def from_motion_clip(cls, clip, camera: VirtualCamera, **kwargs) -> "SyntheticSource":
        """A source seeing a ``sim.motion.MotionClip``'s keypoint sites (``skeleton.SITE_NAMES``)."""
        from physhmr.sim import skeleton

        return cls(clip.site_pos, skeleton.SITE_NAMES, camera, rate=clip.fps, **kwargs)

    def render(self, t: int) -> np.ndarray:
        w, h = self.camera.size
        img = np.full((h, w, 3), self.background, np.uint8)
        k = self.keypoints[t]
        vis = self.visible[t]
        scale = max(2, int(round(min(w, h) / 160)))
        for a, b in self._sticks:
            if vis[a] and vis[b]:
                cv2.line(img, _pt(k[a]), _pt(k[b]), (40, 40, 200) if "left" in self.site_names[a] else (200, 60, 40),
                         scale, cv2.LINE_AA, shift=4)
        for i in np.nonzero(vis)[0]:
            cv2.circle(img, _pt(k[i]), (scale + 1) * 16, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
        return img

    def _raw(self) -> Iterator[Frame]:
        K = self.camera.K.copy() if self.provide_K else None
        R = self.camera.T_c2w[:3, :3].copy() if self.imu_rotation else None
        for t in range(self.site_positions.shape[0]):
            yield Frame(self.render(t), t / self.rate, t, K, R, source_index=t,
                        keypoints_px=self.keypoints[t].astype(np.float32), keypoints_visible=self.visible[t])
        self._end(f"synthetic source: end after {self.site_positions.shape[0]} frames")


def _pt(p: np.ndarray) -> tuple[int, int]:
    """Sub-pixel point for OpenCV drawing with shift=4 (pixel-centre convention)."""
    return int(round(p[0] * 16)), int(round(p[1] * 16))
