"""Kin: the causal kinematic estimate of the humanoid's world motion from one person's keypoints.

Per frame, from a BlazePose :class:`~physhmr.runtime.pose.PoseResult` (or any object with the same
``found``, ``landmarks_px`` (33, 2), ``confidence`` (33,), ``world`` (33, 3)) and the camera model
(``K``, ``T_hat_c2w``: humanoid units, Z-up world, floor z = 0):

1. *Local pose and root orientation*:
   - with encoder outputs (``runtime/encoder.py``): the encoder's root orientation (camera frame)
     rotated into the world by ``T_hat_c2w``, and its 23 local joint rotations turned into hinge
     angles on the branch nearest the previous frame;
   - without: inverse kinematics of the 19 keypoint sites of the zero-shape humanoid onto BlazePose's
     world landmarks (rotated into the world, rescaled to the humanoid's size): a few damped
     Gauss-Newton steps on (root translation, root rotation, 69 hinges) through the project's numpy
     FK (``sim.retarget.fk_numpy``, tested equal to MuJoCo's), started from the previous frame, with
     priors towards the previous frame and the zero pose, clamped to the hinge limits.
2. *Root position* from the 12 keypoint rays (``sim.skeleton.RAY_SITE_NAMES``): with the pose fixed,
   the site offsets r_i from the root are known, and the root x minimises
   sum_i c_i |(I - d_i d_i^T)(x + r_i - o)|^2 (the perpendicular distance of each site to its ray,
   the same geometry as ``sim.rays``) + w_floor (z of the lowest sole)^2; then no sole below the floor.
3. *Causal smoothing*: the root position through a constant-velocity Kalman filter whose measurement
   noise is anisotropic (monocular depth is several times noisier than the lateral position, and both
   grow with distance), root orientation and hinges through one-euro filters
   (``runtime.pose.OneEuroFilter``); optionally, feet on the floor are kept planted by a decaying
   root shift. Orientation/hinge smoothing has its own parameters in IK mode (``ik_smooth_*``).
   Parameters: :class:`KinConfig`, tuned on the validation split by ``training/tune_kin.py``
   and shipped as ``runtime/configs/kin.toml``.

No torch here; everything is numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from physhmr.runtime.pose import OneEuroFilter
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.rotations import nearest_branch
from physhmr.sim.rays import project_points
from physhmr.sim.retarget import fk_numpy
from physhmr.sim.tomlconfig import merge_into, read_toml

NUM_SITES = len(sk.SITE_NAMES)
SITE_BODY = np.array([sk.BODY_INDEX[s.body] for s in sk.SITES], np.int64)
SITE_OFFSET = np.array([s.offset for s in sk.SITES], np.float64)
FOOT_SITES = np.array([sk.SITE_INDEX[n] for n in ("left_heel", "right_heel", "left_foot_index", "right_foot_index")])
FOOT_BODIES = np.array([sk.BODY_INDEX[n] for n in sk.FOOT_BODIES])  # ankles and toes
FOOT_SITE_HEIGHT = 0.012  # heel / toe sites above the sole (runtime.camera.FOOT_SITE_HEIGHT)
_HINGE_LO, _HINGE_HI = sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]


def _descendants() -> np.ndarray:
    """(24, 24) bool: [a, b] when body b is a or lies below it."""
    d = np.eye(sk.NUM_BODIES, dtype=bool)
    for b in range(sk.NUM_BODIES):
        p = sk.PARENT_INDEX[b]
        while p >= 0:
            d[p, b] = True
            p = sk.PARENT_INDEX[p]
    return d


# joint j (body j + 1) moves site s
_MOVES = _descendants()[1:][:, SITE_BODY]  # (23, 19)


def site_positions(body_pos: np.ndarray, body_R: np.ndarray) -> np.ndarray:
    """Keypoint sites (..., 19, 3) from FK body positions (..., 24, 3) and rotations (..., 24, 3, 3)."""
    return body_pos[..., SITE_BODY, :] + np.einsum("...sij,sj->...si", body_R[..., SITE_BODY, :, :], SITE_OFFSET)


def fk_sites(root_pos: np.ndarray, root_R: np.ndarray, hinges: np.ndarray):
    """(N,3), (N,3,3), (N,69) -> body_pos (N,24,3), body_R (N,24,3,3), hinge axes (N,23,3,3), sites (N,19,3)."""
    pos, R, axes = fk_numpy(root_pos, root_R, hinges)
    return pos, R, axes, site_positions(pos, R)


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], -1).reshape(v.shape[:-1] + (3, 3))


def _exp_so3(w: np.ndarray) -> np.ndarray:
    return rot.quat_to_mat(rot.axis_angle_to_quat(w))


def ik_sites(target: np.ndarray, weight: np.ndarray, root_pos: np.ndarray, root_R: np.ndarray,
             hinges: np.ndarray, prior_hinges: np.ndarray, *, iterations: int = 4, prior_prev: float = 1e-3,
             prior_zero: float = 2e-4, damping: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fit the humanoid's 19 sites to ``target`` (N, 19, 3) with per-site weights (N, 19).

    Unknowns per item: root translation, root rotation (left increments), 69 hinges; starts from
    ``root_pos`` (N, 3), ``root_R`` (N, 3, 3), ``hinges`` (N, 69).  Minimises
    sum_s w_s |site_s - target_s|^2 + prior_prev |q - prior_hinges|^2 + prior_zero |q|^2 by damped
    Gauss-Newton, hinges clamped to their limits after each step.  Returns root_pos, root_R, hinges and
    the weighted RMS site error (N,) in metres.
    """
    rp, R, q = root_pos.copy(), root_R.copy(), hinges.copy()
    N = q.shape[0]
    n = 6 + sk.NUM_HINGES
    sw = np.sqrt(np.maximum(weight, 0.0))[..., None]  # (N, 19, 1)
    ii = np.arange(n)
    for _ in range(iterations):
        pos, _, axes, sp = fk_sites(rp, R, q)
        r = ((sp - target) * sw).reshape(N, 3 * NUM_SITES)
        J = np.zeros((N, NUM_SITES, 3, n))
        J[:, :, :, 0:3] = np.eye(3)
        J[:, :, :, 3:6] = -_skew(sp - rp[:, None])
        lever = sp[:, None, :, :] - pos[:, 1:, None, :]  # (N, 23, 19, 3)
        cr = np.cross(axes[:, :, None, :, :], lever[:, :, :, None, :]) * _MOVES[None, :, :, None, None]
        J[:, :, :, 6:] = np.transpose(cr, (0, 2, 4, 1, 3)).reshape(N, NUM_SITES, 3, sk.NUM_HINGES)
        J = (J * sw[..., None]).reshape(N, 3 * NUM_SITES, n)
        H = np.einsum("tin,tim->tnm", J, J)
        g = np.einsum("tin,ti->tn", J, r)
        g[:, 6:] += prior_prev * (q - prior_hinges) + prior_zero * q
        H[:, ii[6:], ii[6:]] += prior_prev + prior_zero
        H[:, ii, ii] += damping
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        rp = rp + step[:, 0:3]
        R = _exp_so3(step[:, 3:6]) @ R
        q = np.clip(q + step[:, 6:], _HINGE_LO, _HINGE_HI)
    _, _, _, sp = fk_sites(rp, R, q)
    wsum = np.maximum(weight.sum(-1), 1e-9)
    rms = np.sqrt((weight * ((sp - target) ** 2).sum(-1)).sum(-1) / wsum)
    return rp, R, q, rms


def _kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation R minimising sum w |R src - dst|^2 about the weighted centroids."""
    w = w / max(w.sum(), 1e-9)
    a = src - (w[:, None] * src).sum(0)
    b = dst - (w[:, None] * dst).sum(0)
    u, _, vt = np.linalg.svd((b * w[:, None]).T @ a)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def root_from_rays(offsets: np.ndarray, keypoints_px: np.ndarray, weight: np.ndarray, K: np.ndarray,
                   T_c2w: np.ndarray, sole_offset: float | None = None, floor_weight: float = 0.0) -> np.ndarray:
    """Root position x (3,) with sites at x + offsets (J, 3) nearest their pixel rays (J keypoints).

    Least squares of the perpendicular site-to-ray distances, weighted by ``weight`` (J,); with
    ``sole_offset`` (the lowest sole's z relative to the root) adds floor_weight (x_z + sole_offset)^2.
    Raises ValueError when fewer than 2 rays have weight (the position is then undetermined).
    """
    if int((weight > 0).sum()) < 2:
        raise ValueError(f"root_from_rays: {int((weight > 0).sum())} usable keypoints, need at least 2")
    pix = np.concatenate([keypoints_px, np.ones((len(keypoints_px), 1))], axis=1)
    d = pix @ np.linalg.inv(K).T @ T_c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = T_c2w[:3, 3]
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (J, 3, 3)
    A = (weight[:, None, None] * P).sum(0)
    b = np.einsum("j,jab,jb->a", weight, P, o[None] - offsets)
    if sole_offset is not None and floor_weight > 0:
        A[2, 2] += floor_weight
        b[2] += -floor_weight * sole_offset
    return np.linalg.solve(A, b)


IMAGE_ROLL_SITES = np.array([sk.SITE_INDEX[n] for n in (
    "left_shoulder", "right_shoulder", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle")])
"""The sites whose image layout gives the body's in-image rotation (``KinConfig.image_roll``): the trunk and
legs; the arms move on their own (a wave would turn the body)."""


def image_rotation(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> float:
    """The angle (rad; from +u toward +v) of the rotation about the weighted 2-D centroids that best maps
    points ``a`` (N, 2) onto ``b`` (N, 2) (weighted least squares; scale free)."""
    w = np.asarray(w, float)
    a = a - (w[:, None] * a).sum(0) / w.sum()
    b = b - (w[:, None] * b).sum(0) / w.sum()
    c = float((w * (a * b).sum(1)).sum())
    s = float((w * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum())
    return math.atan2(s, c)


class RootKalman:
    """Constant-velocity Kalman filter of a 3-D position with explicit timestamps.

    Measurement covariance: (lat d)^2 I + ((dep d)^2 - (lat d)^2) v v^T, with d the distance from the
    camera centre ``origin`` and v the unit viewing direction.  Process: white acceleration of std
    ``accel_std`` (m/s²).
    """

    def __init__(self, accel_std: float, lateral_rel: float, depth_rel: float):
        self.q, self.lat, self.dep = accel_std ** 2, lateral_rel, depth_rel
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None
        self.P = np.eye(6)
        self.t = 0.0

    def __call__(self, z: np.ndarray, t: float, origin: np.ndarray) -> np.ndarray:
        z = np.asarray(z, float)
        ray = z - origin
        d = max(float(np.linalg.norm(ray)), 1e-3)
        v = ray / d
        R = (self.lat * d) ** 2 * np.eye(3) + ((self.dep * d) ** 2 - (self.lat * d) ** 2) * np.outer(v, v)
        if self.x is None or t <= self.t:
            self.x = np.concatenate([z, np.zeros(3)])
            self.P = np.zeros((6, 6))
            self.P[:3, :3] = R
            self.P[3:, 3:] = np.eye(3) * 1.0  # (m/s)^2: unknown initial velocity
            self.t = t
            return z.copy()
        dt = t - self.t
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        Q = self.q * np.block([[dt ** 3 / 3 * np.eye(3), dt ** 2 / 2 * np.eye(3)],
                               [dt ** 2 / 2 * np.eye(3), dt * np.eye(3)]])
        x = F @ self.x
        P = F @ self.P @ F.T + Q
        S = P[:3, :3] + R
        K = P[:, :3] @ np.linalg.inv(S)
        self.x = x + K @ (z - x[:3])
        self.P = P - K @ P[:3, :]
        self.t = t
        return self.x[:3].copy()


@dataclass
class KinConfig:
    """Options of the kinematic estimator (``configs/kin.toml``, ``[kin]`` table)."""

    min_confidence: float = 0.5
    """Keypoints below this visibility get no weight."""
    min_sites: int = 8
    """Fewer confident sites than this: the frame is not valid (the last estimate is held)."""
    ik_iterations: int = 3
    """Gauss-Newton steps per frame (started from the previous frame)."""
    ik_first_iterations: int = 15
    """Steps on the first frame of a track (started from the zero pose)."""
    ik_prior_prev: float = 1e-3
    """Weight (m^2 per rad^2) pulling hinges to the previous frame's."""
    ik_prior_zero: float = 2e-4
    """Weight pulling hinges to the zero pose (resolves unobserved twists)."""
    ik_damping: float = 1e-3
    """Levenberg damping."""
    encoder_ik_iterations: int = 0
    """Encoder mode: Gauss-Newton steps refining the encoder's pose on the frame's world landmarks
    (0: the encoder's pose as is, the paper's Kin)."""
    encoder_ik_prior: float = 3e-3
    """Encoder mode refinement: weight (m^2 per rad^2) keeping hinges near the encoder's."""
    size_window: int = 30
    """Frames in the running median of the person's landmark size (scale to the humanoid)."""
    floor_weight: float = 0.3
    """Weight of "lowest sole on the floor" against the ray residuals (per unit ray weight sum)."""
    ik_smooth_min_cutoff_hz: float = 8.0
    """IK mode (no encoder): one-euro minimum cutoff of hinges and root orientation."""
    ik_smooth_beta: float = 0.3
    """IK mode: one-euro speed coefficient (1/(rad/s))."""
    smooth_min_cutoff_hz: float = 2.0
    """One-euro minimum cutoff of hinges and root orientation."""
    smooth_beta: float = 0.3
    """One-euro speed coefficient of hinges (1/(rad/s)) and root orientation."""
    pos_accel_std: float = 3.0
    """Root position Kalman filter (constant velocity): std of the white-noise acceleration, m/s²."""
    pos_lateral_rel: float = 0.003
    """Measurement std of the rays' root position across the viewing direction, per metre of distance."""
    pos_depth_rel: float = 0.015
    """Measurement std along the viewing direction (depth), per metre of distance."""
    contact_height: float = 0.04
    """A foot joint (ankle or toe) lower than this (m) is taken to be on the floor (causal, from the estimate)."""
    contact_lock: float = 0.0
    """Share of a planted foot's horizontal slip removed each frame by shifting the root (0: off)."""
    contact_leak: float = 0.1
    """Per-frame decay of that accumulated root shift back towards the rays' root position."""
    reset_after_s: float = 0.5
    """A gap without a valid frame longer than this restarts the track (filters and IK start)."""
    image_roll: float = 0.0
    """Share (0-1) of the in-image rotation between the estimate's projected body sites and the keypoints
    that is removed each frame by turning the whole estimate about the camera ray through its sites'
    centroid (0: off).  The encoder's root orientation is not fitted to the image: its error about the
    optical axis shows there as a rotation of the projected body (session 19)."""
    image_roll_max_deg: float = 15.0
    """Largest such turn per frame (degrees); a larger misfit is a detection error, not a lean."""

    @classmethod
    def from_toml(cls, path: str | Path) -> "KinConfig":
        return cls.from_dict(read_toml(path, "kin", what="kin config"), str(path))

    @classmethod
    def from_dict(cls, table: dict, where: str = "<dict>") -> "KinConfig":
        cfg = merge_into(cls(), table, f"{where}: kin")
        cfg.validate(where)
        return cfg

    def validate(self, where: str = "KinConfig") -> None:
        for name in ("smooth_min_cutoff_hz", "ik_smooth_min_cutoff_hz", "reset_after_s", "pos_accel_std", "pos_lateral_rel", "pos_depth_rel"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{where}: kin.{name} must be > 0, got {getattr(self, name)}")
        if not (0.0 <= self.contact_lock <= 1.0 and 0.0 <= self.contact_leak <= 1.0):
            raise ValueError(f"{where}: kin.contact_lock and kin.contact_leak must be in [0, 1], got "
                             f"{self.contact_lock}, {self.contact_leak}")
        for name in ("smooth_beta", "ik_smooth_beta", "floor_weight", "ik_prior_prev", "ik_prior_zero", "ik_damping",
                     "contact_height"):
            if getattr(self, name) < 0:
                raise ValueError(f"{where}: kin.{name} must be >= 0, got {getattr(self, name)}")
        if self.encoder_ik_iterations < 0 or self.encoder_ik_prior < 0:
            raise ValueError(f"{where}: kin.encoder_ik_iterations and kin.encoder_ik_prior must be >= 0")
        if self.ik_iterations < 1 or self.ik_first_iterations < 1 or self.size_window < 1:
            raise ValueError(f"{where}: kin iteration counts and size_window must be >= 1")
        if not 0.0 <= self.image_roll <= 1.0 or not self.image_roll_max_deg >= 0.0:
            raise ValueError(f"{where}: kin.image_roll must be in [0, 1] and kin.image_roll_max_deg >= 0, got "
                             f"{self.image_roll}, {self.image_roll_max_deg}")
        if not 2 <= self.min_sites <= NUM_SITES:
            raise ValueError(f"{where}: kin.min_sites must be in [2, {NUM_SITES}], got {self.min_sites}")

    def to_dict(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent / "configs" / "kin.toml"


def default_config() -> KinConfig:
    """The tuned configuration shipped with the package (``runtime/configs/kin.toml``), else defaults."""
    return KinConfig.from_toml(DEFAULT_CONFIG_PATH) if DEFAULT_CONFIG_PATH.is_file() else KinConfig()


@dataclass
class KinFrame:
    """One frame of the kinematic estimate, in the humanoid's world (Z-up, floor z = 0, humanoid units)."""

    root_pos: np.ndarray  # (3,)
    root_quat: np.ndarray  # (4,) w x y z
    hinges: np.ndarray  # (69,) sim.skeleton.HINGE_NAMES order
    valid: bool  # False: no usable observation this frame (the last estimate is held)
    confidence: float  # mean visibility of the 19 sites (0 when not valid)
    timestamp: float
    body_pos: np.ndarray  # (24, 3) FK of the estimate
    site_pos: np.ndarray  # (19, 3) FK keypoint sites
    fit_error: float  # IK: weighted RMS site error (m); encoder mode: nan

    @property
    def qpos(self) -> np.ndarray:
        """MuJoCo qpos (76,) of the humanoid (free root + hinges)."""
        return np.concatenate([self.root_pos, self.root_quat, self.hinges])


@dataclass
class EncoderPose:
    """What Kin takes from the causal encoder for one frame (``runtime.encoder.EncoderOutput`` fits)."""

    root_rot_cam: np.ndarray  # (6,) root orientation at t in the camera frame, 6-D (two columns)
    local_rot: np.ndarray  # (23, 6) local joint rotations, 6-D


_TORSO = np.array([sk.SITE_INDEX[n] for n in ("left_hip", "right_hip", "left_shoulder", "right_shoulder",
                                               "left_ear", "right_ear", "nose")])


def _standing_template() -> np.ndarray:
    pos, R, _, sp = fk_sites(np.array([[0.0, 0.0, sk.standing_height()]]), np.eye(3)[None],
                             np.zeros((1, sk.NUM_HINGES)))
    return sp[0]


class KinematicEstimator:
    """Causal per-frame kinematic estimate; see the module docstring.

    ``camera_model``: anything with ``K`` (3, 3) and ``T_hat_c2w`` (4, 4) (``runtime.camera.CameraModel``);
    its optional ``intrinsics.undistort_points`` is applied to the keypoints.
    """

    def __init__(self, camera_model: Any, cfg: KinConfig | None = None):
        self.cfg = cfg or default_config()
        self.cfg.validate()
        self.camera = camera_model
        K = np.asarray(camera_model.K, float)
        T = np.asarray(camera_model.T_hat_c2w, float)
        if K.shape != (3, 3) or T.shape != (4, 4) or not (np.all(np.isfinite(K)) and np.all(np.isfinite(T))):
            raise ValueError(f"KinematicEstimator: camera K must be finite 3x3 and T_hat_c2w finite 4x4, got "
                             f"{K.shape}, {T.shape}")
        self.K, self.T_c2w = K, T
        self.R_c2w = T[:3, :3]
        self._template = _standing_template()
        self._template_size = _site_size(self._template)
        self._hip_mid = 0.5 * (self._template[sk.SITE_INDEX["left_hip"]] + self._template[sk.SITE_INDEX["right_hip"]])
        self._pelvis_rel = np.array([0.0, 0.0, sk.standing_height()]) - self._hip_mid
        self.reset()

    def reset(self) -> None:
        """Forget the track (the next valid frame starts from the zero pose)."""
        self._last: KinFrame | None = None
        self._last_valid_t: float | None = None
        self._sizes: list[float] = []
        self._rp = np.zeros(3)
        self._R = np.eye(3)
        self._q = np.zeros(sk.NUM_HINGES)
        self._f_pos = RootKalman(self.cfg.pos_accel_std, self.cfg.pos_lateral_rel, self.cfg.pos_depth_rel)
        self._mode: str | None = None  # "encoder" or "ik": which filter parameters are in use
        self._set_filters("encoder")
        self._quat_prev: np.ndarray | None = None
        self._offset = np.zeros(3)  # root shift that keeps planted feet planted
        self._anchors: list[np.ndarray | None] = [None] * len(FOOT_BODIES)

    # ------------------------------------------------------------------------------------------

    def _keypoints(self, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        px = np.asarray(pose.landmarks_px, float)
        conf = np.asarray(pose.confidence, float)
        world = np.asarray(pose.world, float)
        if px.shape != (33, 2) or conf.shape != (33,) or world.shape != (33, 3):
            raise ValueError(f"KinematicEstimator.update: expected landmarks_px (33, 2), confidence (33,), "
                             f"world (33, 3); got {px.shape}, {conf.shape}, {world.shape}")
        intr = getattr(self.camera, "intrinsics", None)
        if intr is not None and hasattr(intr, "undistort_points"):
            px = intr.undistort_points(px)
        idx = sk.SITE_BLAZEPOSE
        px, conf, world = px[idx], conf[idx], world[idx]
        ok = np.all(np.isfinite(px), 1) & np.all(np.isfinite(world), 1) & np.isfinite(conf)
        w = np.where(ok & (conf >= self.cfg.min_confidence), conf, 0.0)
        return np.where(ok[:, None], px, 0.0), np.where(ok[:, None], world, 0.0), w

    def _held(self, timestamp: float) -> KinFrame:
        if self._last is None:
            z = np.zeros
            pos, R, _, sp = fk_sites(np.array([[0.0, 0.0, sk.standing_height()]]), np.eye(3)[None],
                                     z((1, sk.NUM_HINGES)))
            return KinFrame(np.array([0.0, 0.0, sk.standing_height()]), np.array([1.0, 0, 0, 0]),
                            z(sk.NUM_HINGES), False, 0.0, timestamp, pos[0], sp[0], math.nan)
        f = self._last
        return KinFrame(f.root_pos.copy(), f.root_quat.copy(), f.hinges.copy(), False, 0.0, timestamp,
                        f.body_pos.copy(), f.site_pos.copy(), math.nan)

    def update(self, pose_result, timestamp: float, encoder_out: EncoderPose | Any | None = None) -> KinFrame:
        """The estimate for this frame (causal: uses this and earlier frames only)."""
        cfg = self.cfg
        timestamp = float(timestamp)
        if self._last_valid_t is not None and timestamp - self._last_valid_t > cfg.reset_after_s:
            last = self._last
            self.reset()
            self._last = last  # the held output stays available while lost
        if not getattr(pose_result, "found", False):
            return self._held(timestamp)
        px, world, w = self._keypoints(pose_result)
        if int((w > 0).sum()) < cfg.min_sites:
            return self._held(timestamp)
        fresh = self._last_valid_t is None

        fit = math.nan
        if encoder_out is not None:
            R, q = self._from_encoder(encoder_out)
        if encoder_out is None or cfg.encoder_ik_iterations > 0:
            # world landmarks -> world axes, humanoid size
            size = _site_size(world, w > 0)
            if math.isfinite(size) and size > 1e-3:
                self._sizes.append(size)
                self._sizes = self._sizes[-cfg.size_window:]
            scale = self._template_size / float(np.median(self._sizes)) if self._sizes else 1.0
            target = (world @ self.R_c2w.T) * scale
            if encoder_out is not None:  # refine the encoder's pose on this frame's landmarks
                rp0 = self._rp if not fresh else R @ self._pelvis_rel
                rp, R, q, rms = ik_sites(target[None], w[None], rp0[None], R[None], q[None], q[None],
                                         iterations=cfg.encoder_ik_iterations, prior_prev=cfg.encoder_ik_prior,
                                         prior_zero=0.0, damping=cfg.ik_damping)
                self._rp, self._R, self._q = rp[0], R[0], q[0]
                R, q, fit = R[0], q[0], float(rms[0])
            else:
                if fresh:
                    tmpl = self._template - self._hip_mid
                    R0 = _kabsch(tmpl[_TORSO], target[_TORSO], np.maximum(w[_TORSO], 1e-3))
                    self._R = R0
                    self._q = np.zeros(sk.NUM_HINGES)
                    self._rp = R0 @ self._pelvis_rel
                    iters = cfg.ik_first_iterations
                else:
                    iters = cfg.ik_iterations
                rp, R, q, rms = ik_sites(target[None], w[None], self._rp[None], self._R[None], self._q[None],
                                         self._q[None], iterations=iters, prior_prev=0.0 if fresh else cfg.ik_prior_prev,
                                         prior_zero=cfg.ik_prior_zero, damping=cfg.ik_damping)
                self._rp, self._R, self._q = rp[0], R[0], q[0]
                R, q, fit = R[0], q[0], float(rms[0])
        pos, Rb, _, sp = fk_sites(np.zeros((1, 3)), R[None], q[None])
        rel_sites = sp[0]

        try:
            x = self._root_from_rays(rel_sites, px, w)
        except ValueError:
            return self._held(timestamp)
        if cfg.image_roll > 0.0:
            G = self._image_turn(x, rel_sites, px, w)
            if G is not None:
                R, rel_sites = G @ R, rel_sites @ G.T
                x = self._root_from_rays(rel_sites, px, w)
        # smoothing (causal); the orientation/hinge filters restart when the mode changes
        mode = "encoder" if encoder_out is not None else "ik"
        if mode != self._mode:
            self._set_filters(mode)
        x = self._f_pos(x, timestamp, self.T_c2w[:3, 3])
        quat = rot.mat_to_quat(R)
        if self._quat_prev is not None and float(quat @ self._quat_prev) < 0:
            quat = -quat
        quat = rot.normalize(self._f_rot(quat, timestamp))
        self._quat_prev = quat
        q = np.clip(self._f_q(q, timestamp), _HINGE_LO, _HINGE_HI)
        pos, Rb, _, sp = fk_sites(x[None], rot.quat_to_mat(quat)[None], q[None])
        low = float(sp[0][FOOT_SITES, 2].min()) - FOOT_SITE_HEIGHT
        if low < 0.0:  # never below the floor
            x = x + np.array([0.0, 0.0, -low])
            pos, sp = pos + np.array([0.0, 0.0, -low]), sp + np.array([0.0, 0.0, -low])
        if cfg.contact_lock > 0:
            shift = self._plant_feet(pos[0])
            x, pos, sp = x + shift, pos + shift, sp + shift
        frame = KinFrame(x, quat, q, True, float(np.mean(np.where(w > 0, w, 0.0))), timestamp, pos[0], sp[0], fit)
        self._last = frame
        self._last_valid_t = timestamp
        return frame

    def _root_from_rays(self, rel_sites: np.ndarray, px: np.ndarray, w: np.ndarray) -> np.ndarray:
        """The root position from the rays of the 12 ray sites (+ the lowest sole on the floor) for the
        pose's sites relative to the root (``root_from_rays``; ValueError with too few usable keypoints)."""
        ray = sk.RAY_SITE_INDEX
        sole = float(rel_sites[FOOT_SITES, 2].min()) - FOOT_SITE_HEIGHT
        wr = w[ray]
        return root_from_rays(rel_sites[ray], px[ray], wr, self.K, self.T_c2w, sole,
                              self.cfg.floor_weight * float(wr.sum()))

    def _image_turn(self, x: np.ndarray, rel_sites: np.ndarray, px: np.ndarray, w: np.ndarray) -> np.ndarray | None:
        """World rotation (3, 3) about the camera ray through the weighted centroid of the body sites that
        removes ``image_roll`` of the in-image rotation (about the 2-D centroids) from the projection of
        ``x + rel_sites`` to the keypoints ``px``; None with fewer than 3 weighted body sites in front of the
        camera."""
        idx = IMAGE_ROLL_SITES
        world = x + rel_sites[idx]
        uv, depth = project_points(world, self.K, self.T_c2w)
        front = (depth > 0.05) & np.all(np.isfinite(uv), axis=1)  # a site at or behind the camera has no image position
        wt, uv = np.where(front, w[idx], 0.0), np.where(front[:, None], uv, 0.0)
        if int((wt > 0).sum()) < 3:
            return None
        theta = image_rotation(uv, px[idx], wt)
        if not math.isfinite(theta):
            return None
        lim = math.radians(self.cfg.image_roll_max_deg)
        theta = self.cfg.image_roll * float(np.clip(theta, -lim, lim))
        c = (wt[:, None] * world).sum(0) / wt.sum()
        d = c - self.T_c2w[:3, 3]
        n = float(np.linalg.norm(d))
        if n < 1e-6 or theta == 0.0:
            return None
        return _exp_so3(d / n * theta)

    def _set_filters(self, mode: str) -> None:
        c = self.cfg
        fc, beta = (c.smooth_min_cutoff_hz, c.smooth_beta) if mode == "encoder" else (c.ik_smooth_min_cutoff_hz, c.ik_smooth_beta)
        self._f_rot = OneEuroFilter(fc, beta)
        self._f_q = OneEuroFilter(fc, beta)
        self._mode = mode

    def _plant_feet(self, body_pos: np.ndarray) -> np.ndarray:
        """Horizontal root shift (3,) that removes ``contact_lock`` of the slip of feet on the floor."""
        cfg = self.cfg
        self._offset *= 1.0 - cfg.contact_leak
        feet = body_pos[FOOT_BODIES] + self._offset
        contact = feet[:, 2] < cfg.contact_height
        slips = [self._anchors[j] - feet[j, :2] for j in range(len(FOOT_BODIES))
                 if contact[j] and self._anchors[j] is not None]
        if slips:
            d = np.mean(slips, axis=0)
            n = float(np.linalg.norm(d))
            if n < 0.15:  # a larger jump is a new step, not a slip
                self._offset[:2] += cfg.contact_lock * d
        feet = body_pos[FOOT_BODIES] + self._offset
        self._anchors = [feet[j, :2].copy() if contact[j] else None for j in range(len(FOOT_BODIES))]
        return self._offset.copy()

    def _from_encoder(self, enc) -> tuple[np.ndarray, np.ndarray]:
        r6 = np.asarray(enc.root_rot_cam, float).reshape(6)
        l6 = np.asarray(enc.local_rot, float).reshape(sk.NUM_JOINTS, 6)
        if not (np.all(np.isfinite(r6)) and np.all(np.isfinite(l6))):
            raise ValueError("KinematicEstimator.update: encoder output has non-finite values")
        R = self.R_c2w @ rot.sixd_to_mat(r6)
        lq = rot.mat_to_quat(rot.sixd_to_mat(l6))
        xyz = rot.quat_to_xyz(lq)
        q = nearest_branch(xyz, self._q.reshape(sk.NUM_JOINTS, 3)).reshape(sk.NUM_HINGES)
        q = np.clip(q, _HINGE_LO, _HINGE_HI)
        self._q, self._R = q, R
        return R, q


# rotation-invariant bones that measure size (on the 19 sites)
_SIZE_BONES = np.array([[sk.SITE_INDEX[a], sk.SITE_INDEX[b]] for a, b in (
    ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"), ("left_hip", "left_knee"),
    ("right_hip", "right_knee"), ("left_knee", "left_ankle"), ("right_knee", "right_ankle"),
    ("left_hip", "right_hip"), ("left_shoulder", "right_shoulder"))])


def _site_size(sites: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Sum of the size bones of 19 sites; nan when a bone end is masked out."""
    if mask is not None and not mask[_SIZE_BONES].all():
        return math.nan
    return float(np.linalg.norm(sites[_SIZE_BONES[:, 0]] - sites[_SIZE_BONES[:, 1]], axis=-1).sum())


__all__ = ["KinConfig", "KinFrame", "KinematicEstimator", "EncoderPose", "ik_sites", "root_from_rays",
           "image_rotation",
           "site_positions", "fk_sites", "default_config"]
