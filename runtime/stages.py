"""Pluggable stages of the runtime loop: pose, camera, kinematics, policies.

Every stage is a small class with one call per tick, so the loop (``pipeline.py``) does not care
which implementation runs:

* pose:   :class:`BlazePoseStage` (BlazePose on onnxruntime), :class:`SyntheticPoseStage` (the exact
          keypoints of a :class:`~physhmr.runtime.sources.SyntheticSource`), :class:`RecordedPoseStage`
          (the keypoint stream of a ``run.npz`` recording).
* camera: :class:`CameraStage` (fixed camera, or the static-camera estimate of ``camera.py`` over the
          first frames, with a level default camera if no standing person shows up).
* kin:    ``physhmr.runtime.kin.KinematicEstimator`` when installed (issue 5), or a
          :class:`ReferenceKin` that plays a known motion clip (synthetic inputs whose truth is known:
          tests and the demo before the estimator exists; always labelled "reference" in reports).
* policy: :class:`TeacherPolicy` (residual tracking of a reference, the ``track`` mode and the
          no-person recovery), :class:`StudentPolicy` (the ``v2a`` bundle).

Policies read their contract from the bundle manifest and fail loudly when it is missing; their
observation buffers are preallocated float32 and laid out by ``sim/obs_spec.py`` names.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from physhmr.policies.bundle import Bundle, BundleError, load_bundle
from physhmr.runtime.camera import (CameraModel, CameraPose, Intrinsics, StaticCameraConfig, StaticCameraEstimator,
                                    resolve_intrinsics)
from physhmr.runtime.pose import LANDMARK_INDEX, NUM_LANDMARKS, PoseConfig, PoseEstimator, PoseResult
from physhmr.runtime.sources import Frame, SyntheticSource
from physhmr.runtime.synthetic_view import look_at
from physhmr.sim import obs_spec
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.observations import BodyState, self_obs, teacher_obs

log = logging.getLogger("physhmr.runtime")

POLICIES_DIR = Path(__file__).resolve().parent.parent / "policies"
DEFAULT_STUDENT = POLICIES_DIR / "default"
DEFAULT_TEACHER = POLICIES_DIR / "teacher"
DEFAULT_ENCODER = DEFAULT_TEACHER.parent / "encoder"
FF = sk.HINGE_KD / sk.HINGE_KP  # velocity feed-forward of the PD law in position-actuator form


# ------------------------------------------------------------------------------------ pose

class BlazePoseStage:
    """BlazePose (``pose.PoseEstimator``) on each frame."""

    name = "blazepose"

    def __init__(self, threads: int = 1, mirror: bool = False, smoothing: bool = False):
        self.estimator = PoseEstimator(PoseConfig(threads=threads, mirror=mirror, smoothing=smoothing))
        self.mirror = mirror

    def process(self, frame: Frame) -> PoseResult:
        return self.estimator.process(frame.image, frame.timestamp)

    def warmup(self) -> None:
        """Run both models once on blank inputs (onnxruntime's first run allocates and is several times
        slower); the tracking state is untouched."""
        e = self.estimator
        e.detector(np.zeros_like(e._det_buf))
        e.landmarker(np.zeros_like(e._lm_buf))


class SyntheticPoseStage:
    """The exact pose of a synthetic source: its projected sites as landmarks, confidence 1 where
    visible, world landmarks hip-centred in camera axes (what BlazePose reports), optional noise."""

    name = "synthetic"

    def __init__(self, source: SyntheticSource, noise_px: float = 0.0, seed: int = 0):
        self.source = source
        self.noise_px = noise_px
        self.rng = np.random.default_rng(seed)
        names = list(source.site_names)
        self.index = np.array([LANDMARK_INDEX[n] for n in names])
        self.hips = [names.index("left_hip"), names.index("right_hip")]
        self.R_w2c = source.camera.T_c2w[:3, :3].T

    def process(self, frame: Frame) -> PoseResult:
        t = frame.source_index
        px = np.zeros((NUM_LANDMARKS, 2), np.float32)
        conf = np.zeros(NUM_LANDMARKS, np.float32)
        world = np.zeros((NUM_LANDMARKS, 3), np.float32)
        kp = np.asarray(frame.keypoints_px, np.float64)
        if self.noise_px:
            kp = kp + self.rng.normal(0.0, self.noise_px, kp.shape)
        vis = np.asarray(frame.keypoints_visible, bool)
        px[self.index] = kp
        conf[self.index] = vis.astype(np.float32)
        pos = self.source.site_positions[t]
        world[self.index] = (pos - pos[self.hips].mean(0)) @ self.R_w2c.T
        found = int(vis.sum()) >= 8
        box = np.concatenate([kp[vis].min(0), kp[vis].max(0)]).astype(np.float32) if vis.any() else np.zeros(4, np.float32)
        return PoseResult(found, px, np.zeros(NUM_LANDMARKS, np.float32), conf, conf.copy(), world, box,
                          1.0 if found else 0.0, None, False, {"total": 0.0})


class RecordedPoseStage:
    """The pose stream of a recording (``--source run.npz``), row by row (``Frame.source_index``)."""

    name = "recorded"

    def __init__(self, recording):
        self.rec = recording

    def process(self, frame: Frame) -> PoseResult:
        r, i = self.rec, frame.source_index
        px = r["keypoints_px"][i]
        conf = r["keypoints_conf"][i]
        found = bool(r["pose_found"][i])
        box = np.concatenate([px.min(0), px.max(0)]).astype(np.float32)
        return PoseResult(found, px.copy(), np.zeros(NUM_LANDMARKS, np.float32), conf.copy(), conf.copy(),
                          r["keypoints_world"][i].copy(), box, 1.0 if found else 0.0, None, False, {"total": 0.0})


# ---------------------------------------------------------------------------------- camera

def fixed_camera(K: np.ndarray, T_c2w: np.ndarray, size: tuple[int, int], source: str = "known") -> CameraModel:
    """A CameraModel for a camera whose pose is known (virtual cameras, recordings)."""
    K = np.asarray(K, np.float64)
    T = np.asarray(T_c2w, np.float64)
    intr = Intrinsics(int(size[0]), int(size[1]), K[0, 0], K[1, 1], K[0, 2], K[1, 2], source=source)
    g = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    pose = CameraPose(T.copy(), T.copy(), "humanoid", 1.0, float(T[2, 3]), g, 0, False, 0.0)
    return CameraModel(intr, pose)


@dataclass
class CameraStageConfig:
    calib: Path | None = None
    hfov_deg: float = 60.0
    max_frames: int = 90
    """Frames of a standing person tried for the static estimate before the default camera is used."""
    default_height: float = 1.2
    default_distance: float = 3.5
    camera_height_m: float | None = None


class CameraStage:
    """Produces the CameraModel: fixed, or estimated from the first frames (static camera)."""

    def __init__(self, config: CameraStageConfig | None = None, fixed: CameraModel | None = None):
        self.config = config or CameraStageConfig()
        self.model: CameraModel | None = fixed
        self.intrinsics: Intrinsics | None = fixed.intrinsics if fixed else None
        self.estimator: StaticCameraEstimator | None = None
        self.seen = 0
        self.how = "fixed" if fixed else "pending"

    @property
    def ready(self) -> bool:
        return self.model is not None

    def update(self, frame: Frame, pose: PoseResult) -> CameraModel | None:
        if self.model is not None:
            return self.model
        h, w = frame.image.shape[:2]
        if self.intrinsics is None:
            self.intrinsics = resolve_intrinsics(w, h, self.config.calib, self.config.hfov_deg, frame.K)
            self.estimator = StaticCameraEstimator(self.intrinsics.K, StaticCameraConfig(
                camera_height_m=self.config.camera_height_m))
        self.seen += 1
        if pose.found:
            px = self.intrinsics.undistort_points(pose.landmarks_px)
            self.estimator.add(px, pose.confidence, pose.world, frame.timestamp, frame.imu_rotation)
        if self.estimator.ready():
            self._finish("static estimate")
        elif self.seen >= self.config.max_frames:
            if self.estimator.frames >= self.estimator.config.min_frames:
                self._finish("static estimate (short)")
            else:
                T = look_at([-self.config.default_distance, 0.0, self.config.default_height], [0.0, 0.0, self.config.default_height])
                self.model = fixed_camera(self.intrinsics.K, T, (w, h), self.intrinsics.source)
                self.model.intrinsics = self.intrinsics
                self.how = "default (no standing person in the first frames)"
                log.warning("camera: no standing person in the first %d frames; using a level camera %.1f m high",
                            self.seen, self.config.default_height)
        return self.model

    def _finish(self, how: str) -> None:
        try:
            pose = self.estimator.estimate()
        except RuntimeError as exc:
            log.warning("camera: static estimate failed (%s); using the default camera", exc)
            T = look_at([-self.config.default_distance, 0.0, self.config.default_height], [0.0, 0.0, self.config.default_height])
            self.model = fixed_camera(self.intrinsics.K, T, (self.intrinsics.width, self.intrinsics.height))
            self.model.intrinsics = self.intrinsics
            self.how = f"default ({exc})"
            return
        self.model = CameraModel(self.intrinsics, pose)
        self.how = how
        log.info(pose.describe())


# ------------------------------------------------------------------------------------- kin

@dataclass
class KinState:
    """The kinematic estimate the loop consumes (the fields of runtime/kin.py's KinFrame)."""

    root_pos: np.ndarray
    root_quat: np.ndarray
    hinges: np.ndarray
    valid: bool
    confidence: float = 1.0


class ReferenceKin:
    """Kin that plays a known motion clip: the frame at ``timestamp * clip.fps``, valid while the
    pose stage sees a person.  For synthetic inputs whose truth is known (tests, the demo before
    the kinematic estimator of issue 5 exists); reports always call it "reference"."""

    name = "reference"

    def __init__(self, clip):
        self.clip = clip

    def update(self, pose_result, timestamp: float, encoder_out=None) -> KinState:
        i = int(np.clip(round(timestamp * self.clip.fps), 0, self.clip.num_frames - 1))
        c = self.clip
        return KinState(c.root_pos[i].copy(), c.root_quat[i].copy(), c.hinges[i].copy(), bool(pose_result.found),
                        1.0 if pose_result.found else 0.0)


def estimator_kin_factory():
    """A factory camera -> Kin from ``physhmr.runtime.kin`` (issue 5), or None if not installed."""
    try:
        from physhmr.runtime import kin as kin_mod  # noqa: F401
    except ImportError:
        return None

    def make(camera: CameraModel):
        return kin_mod.KinematicEstimator(camera)
    return make


def as_kin_state(k) -> KinState:
    return KinState(np.asarray(k.root_pos, np.float64).reshape(3), np.asarray(k.root_quat, np.float64).reshape(4),
                    np.asarray(k.hinges, np.float64).reshape(sk.NUM_HINGES), bool(k.valid),
                    float(getattr(k, "confidence", 1.0)))


def kin_finite(k: KinState) -> bool:
    return bool(np.isfinite(k.root_pos).all() and np.isfinite(k.root_quat).all() and np.isfinite(k.hinges).all())


# ------------------------------------------------------------------------------- reference

@dataclass
class Pose:
    root_pos: np.ndarray
    root_quat: np.ndarray
    hinges: np.ndarray

    def copy(self) -> "Pose":
        return Pose(self.root_pos.copy(), self.root_quat.copy(), self.hinges.copy())


def rest_hinges() -> np.ndarray:
    from physhmr.sim.procedural import _rest_hinges
    return _rest_hinges(1)[0]


def standing_pose(at: Pose) -> Pose:
    """Standing, arms down, at the xy and heading of ``at``."""
    return Pose(np.array([at.root_pos[0], at.root_pos[1], sk.standing_height()]),
                rot.heading_quat(at.root_quat[None])[0], rest_hinges())


def blend_pose(a: Pose, b: Pose, w: float) -> Pose:
    """(1 - w) a + w b: lerp positions and hinges, slerp the root."""
    w = float(np.clip(w, 0.0, 1.0))
    return Pose((1 - w) * a.root_pos + w * b.root_pos, rot.slerp(a.root_quat[None], b.root_quat[None], np.array([w]))[0],
                (1 - w) * a.hinges + w * b.hinges)


def extrapolate(prev: Pose, cur: Pose, ratio: float) -> Pose:
    """Causal constant-velocity extrapolation: cur + ratio * (cur - prev), hinges inside the limits (one pose, or
    a batch: leading axis N)."""
    dq = rot.quat_mul(cur.root_quat, rot.quat_conj(prev.root_quat))
    aa = rot.quat_to_axis_angle(dq) * ratio
    q = rot.normalize(rot.quat_mul(rot.axis_angle_to_quat(aa), cur.root_quat))
    h = cur.hinges + ratio * (cur.hinges - prev.hinges)
    return Pose(cur.root_pos + ratio * (cur.root_pos - prev.root_pos), q,
                np.clip(h, sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1]))


RESET_MAX_LINVEL = 3.0
"""m/s: the root speed a fall reset starts with is capped here (a walk is ~1.4, a run ~3.5)."""
RESET_MAX_ANGVEL = 6.0
"""rad/s: the root's angular speed cap at a reset."""
RESET_MAX_HINGE_VEL = 10.0
"""rad/s: each hinge's speed cap at a reset (Kin's per-frame hinge noise over 33 ms is large)."""


class KinMotion:
    """Kin's valid estimates of the last ``window_s`` seconds, for the fall reset and the moving start, in the
    runtime and the quality harness alike.  :meth:`speed`: horizontal root speed (m/s; net displacement over
    the span: a standing person's jitter cancels, a walker's 1 m/s does not); :meth:`velocities`: the
    least-squares velocities over the window (root, hinges; the root's rotation from the first to the
    newest estimate), which a moving start is given.  ``None`` until two estimates at least ``min_span_s``
    apart are in."""

    def __init__(self, window_s: float = 0.33, min_span_s: float = 0.05):
        self.window_s, self.min_span_s = float(window_s), float(min_span_s)
        self._t: list[float] = []
        self._poses: list[Pose] = []

    def push(self, t: float, pose: Pose) -> None:
        if self._t and t <= self._t[-1]:
            return
        self._t.append(float(t))
        self._poses.append(Pose(np.array(pose.root_pos, np.float64), np.array(pose.root_quat, np.float64),
                                np.array(pose.hinges, np.float64)))
        while self._t[-1] - self._t[0] > self.window_s:
            self._t.pop(0)
            self._poses.pop(0)

    @property
    def newest_t(self) -> float | None:
        return self._t[-1] if self._t else None

    def span(self) -> float:
        return self._t[-1] - self._t[0] if self._t else 0.0

    def speed(self) -> float | None:
        if len(self._t) < 2 or self.span() < self.min_span_s:
            return None
        d = self._poses[-1].root_pos[:2] - self._poses[0].root_pos[:2]
        return float(np.linalg.norm(d)) / self.span()

    def feet_travel(self) -> float:
        """m: the most the left-to-right ankle vector (horizontal, world) moved from the window's first
        estimate: a step moves one foot against the other (a walker: 0.2-0.8 m over 0.3 s), while a drift of
        Kin's root moves both (a standing person: under 0.13 m in 90 % of the test gestures' starts)."""
        if len(self._poses) < 2:
            return 0.0
        bpos, _, _ = _kinematics()(np.stack([p.root_pos for p in self._poses]),
                                   np.stack([p.root_quat for p in self._poses]), np.stack([p.hinges for p in self._poses]))
        d = bpos[:, sk.BODY_INDEX["L_Ankle"], :2] - bpos[:, sk.BODY_INDEX["R_Ankle"], :2]
        return float(np.linalg.norm(d - d[0], axis=1).max())

    def velocities(self, share: float) -> dict[str, np.ndarray] | None:
        """``share`` of the window's least-squares root and hinge velocities and of its mean root angular
        velocity, capped (``RESET_MAX_*``), as ``ShadowSim.reset_pose``'s velocity keywords; None before
        :meth:`speed` is known."""
        if self.speed() is None:
            return None
        t = np.asarray(self._t)
        dt = t - t.mean()

        def slope(x: np.ndarray) -> np.ndarray:
            return dt @ (x - x.mean(0)) / float(dt @ dt)

        lin = _cap(share * slope(np.stack([p.root_pos for p in self._poses])), RESET_MAX_LINVEL)
        hv = np.clip(share * slope(np.stack([p.hinges for p in self._poses])), -RESET_MAX_HINGE_VEL, RESET_MAX_HINGE_VEL)
        dq = rot.quat_mul(self._poses[-1].root_quat, rot.quat_conj(self._poses[0].root_quat))
        ang = _cap(share * rot.quat_to_axis_angle(dq) / self.span(), RESET_MAX_ANGVEL)
        return {"root_linvel": lin, "root_angvel": ang, "hinge_vel": hv}


def _cap(v: np.ndarray, m: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (m / n) if n > m else v


_FK = None  # sim.motion.Kinematics, made on first use


def _kinematics():
    """The module's one ``sim.motion.Kinematics`` (FK of reference poses), made on first use."""
    global _FK
    if _FK is None:
        from physhmr.sim.motion import Kinematics
        _FK = Kinematics()
    return _FK

START_SETTLE_S = 0.3
"""s: how long after a start at rest (just acquired, speed unknown) the moving start decides."""
START_STEP_M = 0.15
"""m: the feet's relative travel (:meth:`KinMotion.feet_travel`) over the window that tells a walker from a
standing person whose Kin root drifts while its filter settles (12 % of the test gestures' starts read
>= 0.4 m/s; 2.5 % with this too, against 88 % of the walks' starts)."""


def start_plan(motion: KinMotion, started_t: float, balance_speed: float, share: float,
               settle_s: float = START_SETTLE_S, step_m: float = START_STEP_M) -> dict | str | None:
    """The moving start, for the runtime and the quality harness alike: an avatar put down at rest where a
    person was just found (speed unknown) is re-placed, ``settle_s`` after, with ``share`` of Kin's
    velocities over the window (:meth:`KinMotion.velocities`) when the person walks: Kin's root moves at
    ``balance_speed`` or faster and the feet moved against each other by ``step_m`` -- a walker caught
    mid-stride and put down at rest stands still while the person walks off, and falls.  Returns "wait"
    (not yet ``settle_s`` of estimates since ``started_t``), None (no moving start: standing, unknown, or
    ``share`` 0) or ``ShadowSim.place``'s keywords."""
    newest = motion.newest_t
    if newest is None or newest - started_t < settle_s - 1e-9:
        return "wait"
    speed = motion.speed()
    if share <= 0.0 or speed is None or speed < max(balance_speed, 1e-9) or motion.feet_travel() < step_m:
        return None
    return {"balance": False, **motion.velocities(share)}


class PendingStart:
    """A start at rest awaiting its moving-start decision (:func:`start_plan`), for the runtime and the
    quality harness alike: :meth:`arm` at the start, :meth:`cancel` on a fall reset or a lost person,
    :meth:`due` once per tick."""

    def __init__(self):
        self.started_t: float | None = None

    def arm(self, t: float | None) -> None:
        self.started_t = None if t is None else float(t)

    def cancel(self) -> None:
        self.started_t = None

    def due(self, motion: KinMotion, balance_speed: float, share: float) -> dict | None:
        """``ShadowSim.place``'s keywords on the tick a moving start is decided for, else None (nothing
        armed, still waiting, or decided against); a decision disarms it."""
        if self.started_t is None:
            return None
        plan = start_plan(motion, self.started_t, balance_speed, share)
        if isinstance(plan, str):  # "wait"
            return None
        self.started_t = None
        return plan


FALL_HEAD_DROP_M = 0.25
"""m: the early fall test's margin (:class:`FallWatch`): the avatar's head this far below the head of Kin's
pose."""
FALL_HEAD_TICKS = 2
"""Consecutive control ticks the early fall test must hold."""


class FallWatch:
    """The early fall test, for the runtime and the quality harness alike: the avatar is falling when its
    head is ``drop`` m or more below the head of Kin's pose (FK) for ``ticks`` consecutive control ticks.
    ``ShadowSim.fallen`` (head below 0.55 m or pelvis below 0.3 m) holds only once the avatar lies on the
    floor, ~20 ticks after it began to go down (session 14, 25.65 M student, 46 test walks: the mean
    root-relative body error rises from ~130 mm 24 ticks before that test to 440 mm on its last ticks);
    relative to Kin a bow or a squat the person makes is no fall.  ``drop`` 0: off.  :meth:`clear` after any
    re-placement or while nobody is tracked."""

    def __init__(self, drop: float = FALL_HEAD_DROP_M, ticks: int = FALL_HEAD_TICKS):
        if not (drop >= 0 and ticks >= 1):  # (a NaN drop fails too)
            raise ValueError(f"FallWatch: drop must be >= 0 and ticks >= 1, got drop={drop}, ticks={ticks}")
        self.drop = float(drop)
        self.ticks = int(ticks)
        self.count = 0

    def clear(self) -> None:
        self.count = 0

    @staticmethod
    def head_drop(sim_body_pos: np.ndarray, ref: Pose) -> float:
        """How far (m) the avatar's head (``sim_body_pos`` (24, 3)) is below the head of ``ref``'s FK."""
        bpos, _, _ = _kinematics()(np.asarray(ref.root_pos, np.float64)[None],
                                   np.asarray(ref.root_quat, np.float64)[None], np.asarray(ref.hinges, np.float64)[None])
        head = sk.BODY_INDEX["Head"]
        return float(bpos[0, head, 2] - np.asarray(sim_body_pos)[head, 2])

    def update(self, sim_body_pos: np.ndarray, ref: Pose) -> bool:
        """One tick after the step: True once the test has held ``ticks`` ticks in a row (then cleared)."""
        if self.drop <= 0.0:
            return False
        self.count = self.count + 1 if self.head_drop(sim_body_pos, ref) >= self.drop else 0
        if self.count >= self.ticks:
            self.count = 0
            return True
        return False


def reset_plan(moving: bool, speed: float | None, last_two: tuple[Pose, Pose, float] | None,
               balance_speed: float, velocity_share: float) -> dict:
    """The keywords of ``ShadowSim.place`` for a fall reset, for the runtime and the quality harness alike.
    ``moving``: a fall while the person is tracked (else: just (re)acquired, speed unknown); ``speed``: Kin's
    root speed (:class:`KinMotion`); ``last_two``: Kin's last two estimates and their span (s), or None.
    Kin slower than ``balance_speed`` (m/s; 0: never): ``balance`` (tipped over the feet), at rest; speed
    unknown: ``balance="stance"`` (a standing stance only); otherwise ``velocity_share`` of Kin's velocity
    (:func:`reset_velocities`)."""
    if balance_speed <= 0.0:
        balance: bool | str = False
    elif not moving or speed is None:
        balance = "stance"
    else:
        balance = speed < balance_speed
    plan: dict = {"balance": balance}
    if moving and balance is False and last_two is not None:
        plan.update(reset_velocities(*last_two, velocity_share))
    return plan


def reset_velocities(prev: Pose, cur: Pose, span: float, share: float) -> dict[str, np.ndarray]:
    """``share`` of the finite-difference velocities from ``prev`` to ``cur`` (``span`` s apart), capped
    (``RESET_MAX_*``), as the velocity keywords of ``ShadowSim.reset_pose``: a fall reset starts inside the
    person's motion rather than at rest (root linear and angular velocity in the world frame)."""
    if share <= 0.0 or span <= 0.0:
        z = np.zeros(3)
        return {"root_linvel": z, "root_angvel": z.copy(), "hinge_vel": np.zeros(sk.NUM_HINGES)}

    lin = _cap(share * (np.asarray(cur.root_pos) - prev.root_pos) / span, RESET_MAX_LINVEL)
    dq = rot.quat_mul(np.asarray(cur.root_quat), rot.quat_conj(np.asarray(prev.root_quat)))
    ang = _cap(share * rot.quat_to_axis_angle(dq) / span, RESET_MAX_ANGVEL)
    hv = np.clip(share * (np.asarray(cur.hinges) - prev.hinges) / span, -RESET_MAX_HINGE_VEL, RESET_MAX_HINGE_VEL)
    return {"root_linvel": lin, "root_angvel": ang, "hinge_vel": hv}


class ReferenceState:
    """FK of two consecutive reference poses -> the BodyState (at the second) a teacher reads.  One pose each
    (root (3,)) gives a batch of one; a batch of N (root (N, 3), as the training env's causal references)
    gives N rows."""

    def __init__(self):
        from physhmr.sim.motion import Kinematics
        self.fk = Kinematics()

    def __call__(self, cur: Pose, nxt: Pose, dt: float) -> BodyState:
        two = [np.concatenate([np.atleast_2d(a), np.atleast_2d(b)]) for a, b in
               ((cur.root_pos, nxt.root_pos), (cur.root_quat, nxt.root_quat), (cur.hinges, nxt.hinges))]
        n = len(two[0]) // 2
        bpos, bquat, _ = self.fk(*two)
        vel = (bpos[n:] - bpos[:n]) / dt
        dq = rot.quat_mul(bquat[n:], rot.quat_conj(bquat[:n]))
        angvel = rot.quat_to_axis_angle(dq) / dt
        return BodyState(bpos[n:], bquat[n:], vel, angvel)


# ---------------------------------------------------------------------------------- policy

class NonFiniteOutput(ArithmeticError):
    """A model produced NaN/inf; the message names the model and the first bad index."""


def check_finite(name: str, x: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(x)):
        bad = int(np.argmax(~np.isfinite(np.asarray(x).reshape(-1))))
        raise NonFiniteOutput(f"{name}: non-finite output at index {bad}")
    return x


class TeacherPolicy:
    """The imitation teacher: obs = teacher_obs(sim, ref at t+1); target = ref + (kd/kp) q̇_ref +
    multiplier · scale · a (the manifest's ``residual`` block; refuses a bundle without it)."""

    def __init__(self, bundle: Bundle | str | Path, threads: int = 1):
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle, kind="teacher")
        man = self.bundle.manifest
        if self.bundle.action_mode != "residual":
            raise BundleError(f"bundle {self.bundle.folder}: teacher action mode {self.bundle.action_mode!r}, "
                              "the runtime's track mode needs 'residual'")
        res = man.get("residual")
        if not isinstance(res, dict) or "multiplier" not in res:
            raise BundleError(f"bundle {self.bundle.folder}: manifest lacks 'residual.multiplier'")
        self.base = res.get("base", "pd_ff")
        if self.base not in ("pd_ff", "ref"):
            raise BundleError(f"bundle {self.bundle.folder}: residual.base {self.base!r} not supported")
        self.scale = float(res["multiplier"]) * self.bundle.action_scale
        inputs = man.get("inputs", {}).get("policy")
        if inputs != ["teacher"]:
            raise BundleError(f"bundle {self.bundle.folder}: policy reads {inputs!r}, expected ['teacher']")
        self.session = self.bundle.session("policy", threads)
        self.input_name = self.session.get_inputs()[0].name
        self.obs = np.zeros((1, obs_spec.TEACHER.size), np.float32)

    def targets(self, sim_state: BodyState, ref: BodyState, ref_hinges: np.ndarray, ref_hinge_vel: np.ndarray) -> np.ndarray:
        self.obs[:] = teacher_obs(sim_state, ref)
        a = self.session.run(None, {self.input_name: self.obs})[0][0].astype(np.float64)
        check_finite("teacher policy", a)
        base = ref_hinges + (FF * ref_hinge_vel if self.base == "pd_ff" else 0.0)
        return base + self.scale * np.clip(a, -1.0, 1.0)


class StudentPolicy:
    """The visual-to-action student: obs laid out as ``obs_spec.STUDENT`` from named fields;
    absolute actions (target = offset + scale · a)."""

    def __init__(self, bundle: Bundle | str | Path, threads: int = 1, guidance: tuple[str, ...] = ("rays",)):
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        if self.bundle.kind not in ("student", "encoder"):
            raise BundleError(f"bundle {self.bundle.folder}: kind {self.bundle.kind!r} is not a student bundle")
        if self.bundle.action_mode != "absolute":
            raise BundleError(f"bundle {self.bundle.folder}: student action mode {self.bundle.action_mode!r}, expected 'absolute'")
        self.guidance = str(self.bundle.manifest.get("guidance", "rays"))
        if self.guidance not in guidance:
            raise BundleError(f"bundle {self.bundle.folder}: manifest field 'guidance' is {self.guidance!r}; this consumer "
                              f"builds {list(guidance)} (the runtime feeds pixel-as-ray guidance; the Table 3 ablation "
                              f"bundles run in the benchmark harness)")
        self.session = self.bundle.session("policy", threads)
        self.input_name = self.session.get_inputs()[0].name
        self.obs = np.zeros((1, obs_spec.STUDENT.size), np.float32)
        self.slices = obs_spec.STUDENT.slices()

    def targets(self, fields: dict[str, np.ndarray]) -> np.ndarray:
        for name, sl in self.slices.items():
            if name in ("root_height", "body_pos", "body_rot", "body_vel", "body_angvel"):
                continue
            self.obs[0, sl] = fields[name]
        so = obs_spec.SELF.size
        self.obs[0, :so] = fields["self"]
        return self.targets_from_obs(self.obs)

    def targets_from_obs(self, obs: np.ndarray) -> np.ndarray:
        """PD targets (69,) from a ready (1, 540) student observation."""
        a = self.session.run(None, {self.input_name: np.asarray(obs, np.float32).reshape(1, -1)})[0][0].astype(np.float64)
        check_finite("student policy", a)
        return self.bundle.action_offset + self.bundle.action_scale * np.clip(a, -1.0, 1.0)


def student_fields(sim_state: BodyState, sim_sites: np.ndarray, feature: np.ndarray, root_rot_next_cam: np.ndarray,
                   pose: PoseResult, camera: CameraModel) -> dict[str, np.ndarray]:
    """The student's observation fields by obs_spec name (self, feature, delta_root_rot, rays, ray_conf),
    built by ``sim.observations.student_obs`` (the one implementation the training env uses too)."""
    from physhmr.sim.observations import student_obs
    px = camera.intrinsics.undistort_points(pose.landmarks_px[sk.RAY_SITE_BLAZEPOSE])
    conf = pose.confidence[sk.RAY_SITE_BLAZEPOSE].astype(np.float64)
    obs = student_obs(sim_state, np.asarray(sim_sites)[None], np.asarray(feature)[None],
                      np.asarray(root_rot_next_cam, np.float64).reshape(1, 6), px[None], conf[None],
                      camera.K, camera.T_hat_c2w)[0]
    sl = obs_spec.STUDENT.slices()
    out = {"self": obs[:obs_spec.SELF.size]}
    for name in ("feature", "delta_root_rot", "rays", "ray_conf"):
        out[name] = obs[sl[name]]
    return out


def find_bundles(policy: str | Path | None, teacher: str | Path | None) -> tuple[Path | None, Path | None]:
    """(student, teacher) folders: explicit ones, else the defaults under policies/ when present."""
    def present(p):
        return p if (p / "manifest.json").is_file() else None
    student = Path(policy) if policy else present(DEFAULT_STUDENT)
    teach = Path(teacher) if teacher else present(DEFAULT_TEACHER)
    if student is not None and teacher is None:
        # --policy may name a teacher bundle (track mode)
        try:
            import json
            kind = json.loads((student / "manifest.json").read_text()).get("kind")
        except (OSError, ValueError):
            kind = None
        if kind == "teacher":
            return None, student
    return student, teach


def radians_between(q0: np.ndarray, q1: np.ndarray) -> float:
    return float(rot.quat_angle(rot.quat_mul(q1, rot.quat_conj(q0)))) if np.all(np.isfinite(q0)) else math.nan
