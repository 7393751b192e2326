"""Camera model: intrinsics (calibration file or field-of-view guess) and camera-to-world for a
static camera (PhysHMR appendix A), with the person-scale correction of appendix B.

Conventions: camera axes are OpenCV's (x right, y down, z forward); the world is gravity-aligned,
Z-up, floor at z = 0. ``T_c2w`` (4 x 4) maps camera coordinates to world coordinates.

Intrinsics file (TOML, or JSON with the same keys), as written by ``physhmr calibrate``::

    [intrinsics]
    width = 1280            # image size the values refer to (pixels)
    height = 720
    fx = 910.2              # focal lengths and principal point (pixels, OpenCV convention)
    fy = 909.8
    cx = 641.3
    cy = 358.9
    distortion = [k1, k2, p1, p2, k3]   # OpenCV model, optional (default zeros)
    rms_px = 0.31           # reprojection RMS of the calibration, optional
    source = "board.mp4"    # optional

Static camera estimate (the person stands still for the first ~2 s):

* *gravity*: the standing body axis — the rotation that best fits the humanoid's standing
  template (legs, hips, shoulders, head, feet; not the arms) onto the person's landmarks in camera
  space, refined on the 2D keypoints by PnP of the same template (BlazePose's world landmarks are
  good in shape, less so in their pitch towards the camera), applied to the template's up axis and
  averaged over frames. An IMU rotation, when the source
  has one, replaces this.
* *placement*: per frame the person's translation t solves ``K (W_i + t) ~ u_i`` (linear least
  squares over the confident landmarks), putting the metric-ish landmarks in camera space; the
  floor is the plane with the gravity normal through the feet (heels and toes, less their height
  above the sole).
* *scale*: the person's size (bone lengths in the world landmarks) over the humanoid's gives
  ``person_scale``; ``T̂_c2w`` divides the translation by it, so the world is in humanoid units —
  the simulated humanoid is always zero-shape. With a known camera height the world is in metres
  instead (``T_c2w``), and ``T̂_c2w`` is still the humanoid-unit transform the rays need.
* world origin: on the floor below the person's mean foot position; world +x is the camera's
  viewing direction on the floor (a person facing the camera faces -x).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from physhmr.runtime.pose import LANDMARK_INDEX

STAND_STILL_PROMPT = "Stand still, facing the camera, for 2 seconds: estimating the floor and camera tilt..."
DEFAULT_HFOV_DEG = 60.0


# ------------------------------------------------------------------------------- intrinsics


@dataclass
class Intrinsics:
    """Pinhole intrinsics with OpenCV distortion, for images of ``width`` x ``height``."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))
    rms_px: float | None = None
    source: str = ""

    def __post_init__(self):
        self.distortion = np.asarray(self.distortion, float).reshape(-1)
        for name in ("width", "height", "fx", "fy"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"intrinsics {name} must be a positive number, got {v!r}")
        if self.distortion.size not in (4, 5, 8, 12, 14):
            raise ValueError(f"intrinsics distortion must have 4, 5, 8, 12 or 14 values, got {self.distortion.size}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled_to(self, width: int, height: int) -> "Intrinsics":
        """The same camera at another resolution of the same aspect ratio."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise ValueError(f"calibration is for {self.width}x{self.height}; frames are {width}x{height} "
                             "(different aspect ratio: recalibrate at this resolution)")
        # pixel-centre convention: centre coordinates scale about -0.5
        return Intrinsics(width, height, self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5,
                          (self.cy + 0.5) * sy - 0.5, self.distortion.copy(), self.rms_px, self.source)

    def undistort_points(self, px: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) to ideal pinhole pixels under the same K."""
        import cv2

        px = np.asarray(px, np.float64)
        if not np.any(self.distortion):
            return px.copy()
        flat = px.reshape(-1, 1, 2)
        und = cv2.undistortPoints(flat, self.K, self.distortion, P=self.K)
        return und.reshape(px.shape)

    def to_dict(self) -> dict:
        d = {"width": int(self.width), "height": int(self.height), "fx": float(self.fx), "fy": float(self.fy),
             "cx": float(self.cx), "cy": float(self.cy), "distortion": [float(v) for v in self.distortion]}
        if self.rms_px is not None:
            d["rms_px"] = float(self.rms_px)
        if self.source:
            d["source"] = self.source
        return d


def intrinsics_from_fov(width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG) -> Intrinsics:
    """A guess: square pixels, centred principal point, horizontal field of view ``hfov_deg``."""
    if not 1.0 < hfov_deg < 179.0:
        raise ValueError(f"horizontal field of view must be in (1, 179) degrees, got {hfov_deg}")
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(width, height, f, f, (width - 1) / 2, (height - 1) / 2, source=f"fov guess {hfov_deg:g} deg")


def save_intrinsics(intr: Intrinsics, path: str | Path) -> Path:
    """Write TOML (``.toml``) or JSON (``.json``)."""
    path = Path(path)
    d = intr.to_dict()
    if path.suffix.lower() == ".json":
        text = json.dumps({"intrinsics": d}, indent=2) + "\n"
    elif path.suffix.lower() == ".toml":
        lines = ["# camera intrinsics (physhmr calibrate); OpenCV pinhole + distortion", "[intrinsics]"]
        for k, v in d.items():
            if isinstance(v, str):
                lines.append(f"{k} = {json.dumps(v)}")
            elif isinstance(v, list):
                lines.append(f"{k} = [{', '.join(repr(x) for x in v)}]")
            else:
                lines.append(f"{k} = {v!r}")
        text = "\n".join(lines) + "\n"
    else:
        raise ValueError(f"{path}: calibration file must end in .toml or .json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read a calibration file; errors name the file and the field."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path}")
    try:
        if path.suffix.lower() == ".json":
            data = json.loads(path.read_text())
        elif path.suffix.lower() == ".toml":
            data = tomllib.loads(path.read_text())
        else:
            raise ValueError(f"{path}: calibration file must end in .toml or .json")
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: not valid {path.suffix[1:].upper()}: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("intrinsics"), dict):
        raise ValueError(f"{path}: missing [intrinsics] table")
    d = data["intrinsics"]
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
    if missing:
        raise ValueError(f"{path}: [intrinsics] lacks {', '.join(missing)}")
    unknown = set(d) - {"width", "height", "fx", "fy", "cx", "cy", "distortion", "rms_px", "source"}
    if unknown:
        raise ValueError(f"{path}: [intrinsics] has unknown keys {sorted(unknown)}")
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        if isinstance(d[k], bool) or not isinstance(d[k], (int, float)):
            raise ValueError(f"{path}: intrinsics {k} must be a number, got {d[k]!r}")
    try:
        return Intrinsics(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]),
                          float(d["cy"]), np.asarray(d.get("distortion", np.zeros(5)), float),
                          d.get("rms_px"), str(d.get("source", path.name)))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc


def resolve_intrinsics(width: int, height: int, calibration: str | Path | None = None,
                       hfov_deg: float = DEFAULT_HFOV_DEG, known_K: np.ndarray | None = None) -> Intrinsics:
    """Intrinsics for frames of this size: the source's K, else the calibration file, else a FOV guess."""
    if known_K is not None:
        K = np.asarray(known_K, float)
        return Intrinsics(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], source="source")
    if calibration is not None:
        return load_intrinsics(calibration).scaled_to(width, height)
    return intrinsics_from_fov(width, height, hfov_deg)


# ------------------------------------------------------------------------- static camera pose

# Landmarks that define the standing body axis (no arms: they may be anywhere).
AXIS_LANDMARKS = ("left_ankle", "right_ankle", "left_knee", "right_knee", "left_hip", "right_hip",
                  "left_shoulder", "right_shoulder", "left_ear", "right_ear", "nose")
FOOT_LANDMARKS = ("left_heel", "right_heel", "left_foot_index", "right_foot_index")
# Height of the heel / toe sites above the sole on the humanoid (tests check it against the model).
FOOT_SITE_HEIGHT = 0.012
# Rotation-invariant bone lengths that measure a person's size.
SIZE_BONES = (("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"), ("left_hip", "left_knee"),
              ("right_hip", "right_knee"), ("left_knee", "left_ankle"), ("right_knee", "right_ankle"),
              ("left_hip", "right_hip"), ("left_shoulder", "right_shoulder"))


@lru_cache(maxsize=1)
def humanoid_standing_sites() -> dict[str, np.ndarray]:
    """World positions of the humanoid's keypoint sites standing in the zero pose (feet on z = 0)."""
    import mujoco

    from physhmr.sim import humanoid, skeleton

    model = humanoid.build_model()
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    data.qpos[2] = skeleton.standing_height()
    data.qpos[3] = 1.0
    mujoco.mj_forward(model, data)
    pos = data.site_xpos[humanoid.site_ids(model)].copy()
    return {n: pos[i] for i, n in enumerate(skeleton.SITE_NAMES)}


def body_size(points: dict[str, np.ndarray] | np.ndarray, mask: np.ndarray | None = None) -> float:
    """Sum of the SIZE_BONES lengths; ``points`` is a name dict or (33, 3) BlazePose-ordered."""
    total = 0.0
    for a, b in SIZE_BONES:
        if isinstance(points, dict):
            pa, pb = points[a], points[b]
        else:
            ia, ib = LANDMARK_INDEX[a], LANDMARK_INDEX[b]
            if mask is not None and not (mask[ia] and mask[ib]):
                return math.nan
            pa, pb = points[ia], points[ib]
        total += float(np.linalg.norm(np.asarray(pa) - np.asarray(pb)))
    return total


@dataclass
class StaticCameraConfig:
    """Options of the static-camera estimator."""

    min_confidence: float = 0.5
    """Landmarks below this visibility are ignored."""
    duration_s: float = 2.0
    """Seconds of standing still used (frames beyond are ignored by :meth:`StaticCameraEstimator.ready`)."""
    min_frames: int = 10
    """Frames needed before an estimate is made."""
    camera_height_m: float | None = None
    """Known camera height above the floor (metres): the world is then metric."""
    refine_with_2d: bool = True
    """Refine each frame's body orientation on the 2D keypoints (PnP of the humanoid template,
    started from the 3D world-landmark fit). Off: the world landmarks' orientation alone."""


@dataclass
class CameraPose:
    """Result of the static-camera estimate."""

    T_c2w: np.ndarray
    """4 x 4 camera-to-world in ``units``."""
    T_hat_c2w: np.ndarray
    """4 x 4 camera-to-world in humanoid units (what the pixel-as-ray observation uses)."""
    units: str
    """"humanoid" or "metre"."""
    person_scale: float
    """Person size / humanoid size (in metres when a camera height was given, else relative to the
    world landmarks' own scale)."""
    camera_height: float
    """Camera height above the floor, in ``units``."""
    gravity_cam: np.ndarray
    """World up (unit) in camera coordinates."""
    frames: int
    from_imu: bool
    sway: float
    """RMS motion of the person's hips over the frames used, in humanoid units (standing-still check)."""

    def tilt_deg(self) -> float:
        """Angle between the optical axis and the horizontal (positive: looking down)."""
        return float(math.degrees(math.asin(float(np.clip(-self.gravity_cam[2], -1.0, 1.0)))))

    def roll_deg(self) -> float:
        g = self.gravity_cam
        return float(math.degrees(math.atan2(g[0], -g[1])))

    def describe(self) -> str:
        src = "IMU" if self.from_imu else "standing body axis"
        return (f"camera: height {self.camera_height:.2f} {'m' if self.units == 'metre' else 'humanoid units'}, "
                f"tilt {self.tilt_deg():+.1f} deg (down +), roll {self.roll_deg():+.1f} deg, "
                f"person scale {self.person_scale:.3f}, gravity from {src}, {self.frames} frames, "
                f"sway {100 * self.sway:.1f} cm")


def _rays(K: np.ndarray, px: np.ndarray) -> np.ndarray:
    pix = np.concatenate([px, np.ones((len(px), 1))], axis=1)
    return pix @ np.linalg.inv(K).T


def person_translation(K: np.ndarray, px: np.ndarray, world: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """t (3,) such that K (world_i + t) projects onto px_i (least squares over ``mask``)."""
    r = _rays(K, px[mask])  # (a, b, 1)
    w = world[mask]
    a, b = r[:, 0], r[:, 1]
    n = len(a)
    A = np.zeros((2 * n, 3))
    y = np.zeros(2 * n)
    A[:n, 0], A[:n, 2], y[:n] = 1.0, -a, a * w[:, 2] - w[:, 0]
    A[n:, 1], A[n:, 2], y[n:] = 1.0, -b, b * w[:, 2] - w[:, 1]
    t, *_ = np.linalg.lstsq(A, y, rcond=None)
    return t


def _template_rotation(points: np.ndarray, template: np.ndarray) -> np.ndarray:
    """Rotation (template frame -> points' frame) of the best similarity fit (Umeyama / Kabsch)."""
    a = template - template.mean(0)
    b = points - points.mean(0)
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _refine_rotation_2d(K: np.ndarray, px: np.ndarray, template: np.ndarray, R0: np.ndarray,
                        t0: np.ndarray) -> np.ndarray:
    """Refine the template's rotation on the 2D keypoints (iterative PnP from the 3D fit)."""
    import cv2

    rvec, _ = cv2.Rodrigues(R0)
    ok, rvec, tvec = cv2.solvePnP(template.astype(np.float64), px.astype(np.float64), K, None,
                                  rvec=rvec, tvec=t0.reshape(3, 1).astype(np.float64), useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return R0
    R, _ = cv2.Rodrigues(rvec)
    return R


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class StaticCameraEstimator:
    """Accumulates standing frames; :meth:`estimate` gives the :class:`CameraPose`."""

    def __init__(self, K: np.ndarray, config: StaticCameraConfig | None = None):
        self.K = np.asarray(K, float)
        if self.K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {self.K.shape}")
        self.config = config or StaticCameraConfig()
        self._axes: list[np.ndarray] = []
        self._feet: list[np.ndarray] = []
        self._hips: list[np.ndarray] = []
        self._sizes: list[float] = []
        self._imu: list[np.ndarray] = []
        self._t0: float | None = None
        self._last_t: float = 0.0
        ref = humanoid_standing_sites()
        self._humanoid_size = body_size(ref)
        self._template = np.full((33, 3), np.nan)
        for name, pos in ref.items():
            self._template[LANDMARK_INDEX[name]] = pos

    @property
    def frames(self) -> int:
        return len(self._feet)

    def ready(self) -> bool:
        """Enough frames and ``duration_s`` of them."""
        return self.frames >= self.config.min_frames and self._t0 is not None and \
            self._last_t - self._t0 >= self.config.duration_s - 1e-6

    def add(self, keypoints_px: np.ndarray, confidence: np.ndarray, world: np.ndarray,
            timestamp: float, imu_rotation: np.ndarray | None = None) -> bool:
        """Add one frame (BlazePose order, 33 landmarks). Returns False if the frame was unusable."""
        px = np.asarray(keypoints_px, float)
        conf = np.asarray(confidence, float)
        w = np.asarray(world, float)
        if px.shape != (33, 2) or conf.shape != (33,) or w.shape != (33, 3):
            raise ValueError(f"expected keypoints (33, 2), confidence (33,), world (33, 3); got "
                             f"{px.shape}, {conf.shape}, {w.shape}")
        mask = (conf >= self.config.min_confidence) & np.all(np.isfinite(px), 1) & np.all(np.isfinite(w), 1)
        idx = LANDMARK_INDEX
        axis_ids = [idx[n] for n in AXIS_LANDMARKS if mask[idx[n]]]
        foot_ids = [idx[n] for n in FOOT_LANDMARKS if mask[idx[n]]]
        size = body_size(w, mask)
        if len(axis_ids) < 6 or not foot_ids or not math.isfinite(size) or mask.sum() < 8:
            return False
        if self._t0 is None:
            self._t0 = float(timestamp)
        self._last_t = float(timestamp)
        t = person_translation(self.K, px, w, mask)
        p = w + t  # landmarks in camera coordinates
        # standing up-vector: rotation of the humanoid's standing template onto the person (Umeyama
        # similarity over the axis and foot landmarks), applied to the template's up (0, 0, 1)
        ids = axis_ids + foot_ids
        R0 = _template_rotation(p[ids], self._template[ids])
        if self.config.refine_with_2d:
            R0 = _refine_rotation_2d(self.K, px[ids], self._template[ids] * (size / self._humanoid_size), R0,
                                     p[ids].mean(0) - R0 @ (self._template[ids] * (size / self._humanoid_size)).mean(0))
        up = R0[:, 2]
        self._axes.append(_unit(up))
        self._feet.append(p[foot_ids])
        self._hips.append(p[[idx["left_hip"], idx["right_hip"]]].mean(0))
        self._sizes.append(size)
        if imu_rotation is not None:
            R = np.asarray(imu_rotation, float)
            if R.shape != (3, 3):
                raise ValueError(f"imu_rotation must be 3x3, got shape {R.shape}")
            self._imu.append(R)
        return True

    def estimate(self) -> CameraPose:
        if self.frames < self.config.min_frames:
            raise RuntimeError(f"static camera estimate needs {self.config.min_frames} usable frames of a standing "
                               f"person, got {self.frames}")
        from_imu = len(self._imu) > 0
        if from_imu:
            g = _unit(np.mean([R.T @ [0.0, 0.0, 1.0] for R in self._imu], axis=0))
        else:
            g = _unit(np.mean(self._axes, axis=0))
        # floor: the feet's height along g, per frame the lowest foot point, median over frames
        lows = np.array([np.min(f @ g) for f in self._feet])
        scale_w = float(np.median(self._sizes)) / self._humanoid_size  # world-landmark units per humanoid unit
        floor = float(np.median(lows)) - FOOT_SITE_HEIGHT * scale_w
        height_w = -floor  # camera centre (origin) above the floor plane g.x = floor
        if height_w <= 0:
            raise RuntimeError(f"estimated floor is not below the camera (height {height_w:.3f}); "
                               "is the person standing with feet visible?")
        fwd = np.array([0.0, 0.0, 1.0])
        x_w = fwd - (fwd @ g) * g
        if np.linalg.norm(x_w) < 1e-6:
            raise RuntimeError("camera looks straight up or down: world x axis undefined")
        x_w = _unit(x_w)
        y_w = np.cross(g, x_w)
        R_w2c = np.stack([x_w, y_w, g], axis=1)  # world axes in camera coordinates
        R_c2w = R_w2c.T
        feet = np.concatenate(self._feet)
        origin = feet.mean(0)
        origin = origin - (origin @ g - floor) * g  # onto the floor
        t_w = -R_c2w @ origin  # camera centre in world (world-landmark units)
        T_w = np.eye(4)
        T_w[:3, :3], T_w[:3, 3] = R_c2w, t_w
        T_hat = T_w.copy()
        T_hat[:3, 3] = t_w / scale_w
        hips = np.array(self._hips)
        sway = float(np.sqrt(((hips - hips.mean(0)) ** 2).sum(1).mean())) / scale_w
        if self.config.camera_height_m is not None:
            m = self.config.camera_height_m / height_w  # metres per world-landmark unit
            T = T_w.copy()
            T[:3, 3] = t_w * m
            return CameraPose(T, T_hat, "metre", scale_w * m, self.config.camera_height_m, g, self.frames,
                              from_imu, sway)
        return CameraPose(T_hat.copy(), T_hat, "humanoid", scale_w, height_w / scale_w, g, self.frames,
                          from_imu, sway)


# ------------------------------------------------------------------------------ runtime glue


@dataclass
class CameraModel:
    """What the runtime needs of the camera: intrinsics and the (scale-corrected) pose."""

    intrinsics: Intrinsics
    pose: CameraPose

    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K

    @property
    def T_hat_c2w(self) -> np.ndarray:
        return self.pose.T_hat_c2w


def estimate_static_camera(frames, pose_estimator, intrinsics: Intrinsics,
                           config: StaticCameraConfig | None = None, max_frames: int = 300,
                           say=print) -> CameraModel:
    """Run the pose estimator on a source's first frames until the static estimate is ready.

    ``frames``: an iterable of ``sources.Frame``; ``pose_estimator``: a ``pose.PoseEstimator``.
    Prints (through ``say``) the stand-still prompt and then the estimate. Frames without a
    person are skipped; raises RuntimeError naming the count if ``max_frames`` pass without enough.
    """
    est = StaticCameraEstimator(intrinsics.K, config)
    say(STAND_STILL_PROMPT)
    seen = 0
    for f in frames:
        seen += 1
        r = pose_estimator.process(f.image, f.timestamp)
        if r.found:
            px = intrinsics.undistort_points(r.landmarks_px)
            est.add(px, r.confidence, r.world, f.timestamp, f.imu_rotation)
        if est.ready():
            break
        if seen >= max_frames:
            break
    if not est.ready():
        raise RuntimeError(f"static camera estimate: a standing person was usable in {est.frames} of {seen} "
                           f"frames; need {est.config.min_frames} over {est.config.duration_s:g} s")
    pose = est.estimate()
    say(pose.describe())
    if pose.sway > 0.05:
        say(f"warning: the person moved {100 * pose.sway:.0f} cm during the estimate; the floor may be off")
    return CameraModel(intrinsics, pose)
