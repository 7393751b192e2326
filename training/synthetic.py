"""Synthetic observation streams: what the runtime would see of a motion clip through a virtual camera.

For one clip and a seeded generator (``make_stream``):

1. *Camera* (``CameraDistribution``): horizontal FOV 50-90°, height 0.5-2.5 m, 2-8 m from the clip's
   mean root position, any azimuth, tilt ±25°, a little roll, one of several image sizes; a share of
   cameras drift slowly (still looking at the first target).  Views where the person is mostly out of
   the image are redrawn.
2. *Sites*: the humanoid's 19 BlazePose-convention sites with their body-frame offsets jittered
   ±2 cm (per stream), projected (``runtime/synthetic_view.py``, the runtime's SyntheticSource's own
   projection); world landmarks hip-centred and camera-aligned, scaled by BlazePose's size error.
3. *Noise* (``training/noise_model.py``, fitted to real BlazePose output): AR(1) pixel and world
   jitter scaled with the box, confidences by the measured histogram, self-occlusion (a site hidden
   behind a body capsule gets low confidence and more jitter), outliers, random masking, left/right
   swaps, dropout runs (no person).
4. *The runtime's estimators*, not ground truth: the static camera estimator
   (``runtime/camera.py``) run on a 2 s standing prefix seen through the same camera and noise, with K
   from the 60° FOV guess while the true FOV varies; BlazePose's ±10 % size error flows into the
   estimated scale; 5 % whole-frame drops (the next observation carries Δt); a 1-2 tick delay
   (``delay``, applied by whoever pairs observations with simulation ticks).

Targets for the encoder are in the *true* camera frame (what the image shows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from physhmr.runtime import synthetic_view as sv
from physhmr.runtime.camera import StaticCameraConfig, StaticCameraEstimator, intrinsics_from_fov
from physhmr.runtime.encoder import encoder_input
from physhmr.sim import procedural
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.motion import MotionClip
from physhmr.sim.retarget import fk_numpy

from .noise_model import NoiseModel, ar1

IMAGE_SIZES = ((1280, 720), (720, 1280), (812, 720), (640, 480), (1920, 1080))
GUESSED_HFOV = 60.0
LEFT_RIGHT = np.array([sk.SITE_INDEX[n.replace("left", "right")] if "left" in n else
                       sk.SITE_INDEX[n.replace("right", "left")] if "right" in n else i
                       for i, n in enumerate(sk.SITE_NAMES)])
LEG_SITES = np.array([i for i, n in enumerate(sk.SITE_NAMES) if any(k in n for k in ("hip", "knee", "ankle", "heel", "foot"))])
ARM_SITES = np.array([i for i, n in enumerate(sk.SITE_NAMES) if any(k in n for k in ("shoulder", "elbow", "wrist"))])


@dataclass
class CameraDistribution:
    """Where virtual cameras are drawn from (issue 5's ranges)."""

    hfov_deg: tuple = (50.0, 90.0)
    height_m: tuple = (0.5, 2.5)
    distance_m: tuple = (2.0, 8.0)
    tilt_deg: tuple = (-25.0, 25.0)
    roll_std_deg: float = 2.0
    moving_fraction: float = 0.25
    """Share of cameras that drift (the rest are static)."""
    drift_speed_mps: float = 0.15
    """Maximum drift speed of a moving camera."""
    min_in_view: float = 0.85
    """Redraw the camera until this share of site-frames falls inside the image (10 tries)."""


@dataclass
class Noise:
    """Stream-level options on top of the fitted :class:`NoiseModel`."""

    model: NoiseModel = field(default_factory=NoiseModel)
    site_jitter_m: float = 0.02
    """Per-stream site offset jitter (uniform ±)."""
    frame_drop_rate: float = 0.05
    delay_ticks: tuple = (1, 2)
    enabled: bool = True
    """False: exact keypoints (ground-truth-like), for tests and the harness's sanity rows."""


def delayed_noise(delay_ticks, what: str = "delay_ticks", lo_min: int = -3) -> Noise:
    """The fitted detector noise with the observation delay drawn per stream from ``delay_ticks`` = [lo, hi]
    (ticks; negative: frames ahead of the simulation, a training option; ``lo_min`` 0 where a causal consumer
    reads the stream).  ``what`` names the setting in the error."""
    from .noise_model import NoiseModel

    try:
        lo, hi = (int(x) for x in delay_ticks)
    except (TypeError, ValueError):
        raise ValueError(f"{what} {delay_ticks!r}: expected two integers [lo, hi]") from None
    if not lo_min <= lo <= hi <= 5:
        raise ValueError(f"{what} {list(delay_ticks)}: expected [lo, hi] with {lo_min} <= lo <= hi <= 5")
    return Noise(model=NoiseModel.load(), delay_ticks=(lo, hi))


@dataclass
class Stream:
    """One synthetic observation stream (T frames of the clip; see the module docstring)."""

    name: str
    image_size: tuple
    K_true: np.ndarray  # (3, 3)
    T_c2w_true: np.ndarray  # (T, 4, 4)
    K: np.ndarray  # (3, 3) what the runtime uses (FOV guess)
    T_hat_c2w: np.ndarray  # (4, 4) the static-camera estimate (humanoid units)
    person_scale: float
    landmarks_px: np.ndarray  # (T, 33, 2)
    confidence: np.ndarray  # (T, 33)
    world: np.ndarray  # (T, 33, 3)
    found: np.ndarray  # (T,) person detected
    received: np.ndarray  # (T,) frame not dropped
    dt: np.ndarray  # (T,) seconds since the previous received frame
    delay: int
    occluded: np.ndarray  # (T, 19)
    root_rot_cam: np.ndarray  # (T, 6) targets, true camera frame
    root_rot_next_cam: np.ndarray  # (T, 6)
    local_rot: np.ndarray  # (T, 23 * 6)

    def encoder_inputs(self) -> np.ndarray:
        """(T, 119) encoder inputs with the runtime's K (rows of dropped frames are never stepped)."""
        return encoder_input(self.landmarks_px, self.confidence, self.world, self.K, self.dt, self.found)


def pose_frame(stream, t: int) -> SimpleNamespace:
    """Frame ``t`` of ``stream`` as the runtime's estimators take a BlazePose result."""
    return SimpleNamespace(found=bool(stream.found[t]), landmarks_px=stream.landmarks_px[t],
                           confidence=stream.confidence[t], world=stream.world[t])


def runtime_camera(stream) -> SimpleNamespace:
    """The camera the runtime works with on ``stream``: its K guess and the static-camera estimate."""
    return SimpleNamespace(K=stream.K, T_hat_c2w=stream.T_hat_c2w)


def sample_camera(rng: np.random.Generator, dist: CameraDistribution, target_xy: np.ndarray, T: int, fps: float,
                  extent: float = 0.0):
    """(hfov, size, T_c2w (T, 4, 4), params dict). ``extent``: the clip's horizontal radius around the
    target (m); the distance is raised so that much fits in the narrower field of view."""
    hfov = rng.uniform(*dist.hfov_deg)
    size = IMAGE_SIZES[rng.integers(len(IMAGE_SIZES))]
    narrow = 2 * math.atan(math.tan(math.radians(hfov) / 2) * min(size) / size[0])
    d = max(rng.uniform(*dist.distance_m), (extent + 0.5) / math.tan(narrow / 2) + extent)
    h = rng.uniform(*dist.height_m)
    yaw = rng.uniform(-math.pi, math.pi)
    # tilt so the camera roughly looks at the person: toward the body centre plus a random offset
    look = math.degrees(math.atan2(h - 0.9, d))
    tilt = float(np.clip(look + rng.normal(0, 6.0), *dist.tilt_deg))
    roll = rng.normal(0, dist.roll_std_deg)
    T0 = sv.camera_from_placement(d, h, yaw, tilt, target_xy, roll)
    Ts = np.repeat(T0[None], T, axis=0)
    moving = rng.random() < dist.moving_fraction
    if moving:
        v = rng.normal(size=3) * np.array([1, 1, 0.3])
        v *= rng.uniform(0.3, 1.0) * dist.drift_speed_mps / max(np.linalg.norm(v), 1e-9)
        tt = np.arange(T) / fps
        Ts[:, :3, 3] += tt[:, None] * v
    return hfov, size, Ts, dict(hfov=hfov, distance=d, height=h, yaw=yaw, tilt=tilt, roll=roll, moving=moving)


def jittered_sites(clip: MotionClip, rng: np.random.Generator, jitter: float) -> np.ndarray:
    """Site positions (T, 19, 3) with each site's body-frame offset moved by U(±jitter) per axis."""
    from physhmr.runtime.kin import SITE_BODY, SITE_OFFSET

    off = SITE_OFFSET + rng.uniform(-jitter, jitter, SITE_OFFSET.shape)
    R = rot.quat_to_mat(clip.body_quat[:, SITE_BODY])  # (T, 19, 3, 3)
    return clip.body_pos[:, SITE_BODY] + np.einsum("tsij,sj->tsi", R, off)


# body capsules for self-occlusion: (parent body, child body, radius)
_CAPSULES = [(sk.BODY_INDEX[a], sk.BODY_INDEX[b], r) for a, b, r in (
    ("Pelvis", "Chest", 0.13), ("Chest", "Neck", 0.11), ("Neck", "Head", 0.07),
    ("L_Hip", "L_Knee", 0.07), ("L_Knee", "L_Ankle", 0.055), ("R_Hip", "R_Knee", 0.07), ("R_Knee", "R_Ankle", 0.055),
    ("L_Shoulder", "L_Elbow", 0.05), ("L_Elbow", "L_Wrist", 0.04), ("R_Shoulder", "R_Elbow", 0.05),
    ("R_Elbow", "R_Wrist", 0.04), ("L_Thorax", "L_Shoulder", 0.06), ("R_Thorax", "R_Shoulder", 0.06))]


def self_occlusion(body_pos: np.ndarray, site_pos: np.ndarray, cam_pos: np.ndarray, margin: float = 0.04) -> np.ndarray:
    """(T, 19) bool: the segment from the camera to the site passes through a body capsule in front of it."""
    a = body_pos[:, [c[0] for c in _CAPSULES]]  # (T, C, 3)
    b = body_pos[:, [c[1] for c in _CAPSULES]]
    rad = np.array([c[2] for c in _CAPSULES])
    o = cam_pos[:, None, None, :]  # (T, 1, 1, 3)
    p = site_pos[:, :, None, :]  # (T, S, 1, 3)
    d = p - o
    L = np.linalg.norm(d, axis=-1, keepdims=True)
    d = d / L
    u = (b - a)[:, None]  # (T, 1, C, 3)
    w0 = o - a[:, None]
    # closest points between the line o + s d and the segment a + t u
    A = (d * d).sum(-1)
    B = (d * u).sum(-1)
    C = (u * u).sum(-1)
    D = (d * w0).sum(-1)
    E = (u * w0).sum(-1)
    den = np.maximum(A * C - B * B, 1e-12)
    t = np.clip((A * E - B * D) / den, 0.0, 1.0)
    s = (B * t - D) / A
    q1 = o + s[..., None] * d
    q2 = a[:, None] + t[..., None] * u
    dist = np.linalg.norm(q1 - q2, axis=-1)
    in_front = s < L[..., 0] - margin
    # a capsule does not hide a site that lies inside it (the landmark is on that body's surface)
    ts = np.clip(((p - a[:, None]) * u).sum(-1) / np.maximum(C, 1e-12), 0.0, 1.0)
    inside = np.linalg.norm(p - (a[:, None] + ts[..., None] * u), axis=-1) < rad + 0.01
    hit = (dist < rad) & in_front & (s > 0) & ~inside
    return hit.any(-1)


def _runs(rng: np.random.Generator, T: int, rate: float, mean_len: float) -> np.ndarray:
    """(T,) bool runs starting with probability ``rate`` per frame, geometric lengths of mean ``mean_len``."""
    out = np.zeros(T, bool)
    t = 0
    while t < T:
        if rng.random() < rate:
            n = int(rng.geometric(1.0 / max(mean_len, 1.0)))
            out[t:t + n] = True
            t += n
        else:
            t += 1
    return out


def apply_noise(view: sv.KeypointView, occluded: np.ndarray, rng: np.random.Generator, nm: NoiseModel,
                size: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noisy (landmarks_px, confidence, world, found) from an exact view (T frames)."""
    T = view.landmarks_px.shape[0]
    idx = sk.SITE_BLAZEPOSE
    px = view.landmarks_px[:, idx].copy()
    world = view.world[:, idx].copy()
    in_view = view.in_view[:, idx]
    box = np.concatenate([px.min(1), px.max(1)], -1)
    side = np.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1])[:, None, None]
    occ = occluded | ~in_view
    fac = np.where(occ, nm.occluded_jitter_factor, 1.0)[..., None]
    # jitter grows from the still value to the moving one with the site's speed (box sides per second)
    speed = np.linalg.norm(np.gradient(px, axis=0), axis=-1, keepdims=True) * 30.0 / side if T > 1 else np.zeros_like(px[..., :1])
    amp = nm.static_jitter + (nm.dynamic_jitter - nm.static_jitter) * np.minimum(1.0, speed / nm.jitter_speed_ref)
    px += side * fac * amp * ar1(rng, px.shape, nm.jitter_rho)
    world += fac * nm.world_jitter * ar1(rng, world.shape, nm.jitter_rho)
    # per-stream world-landmark rotation bias
    w = rng.normal(0, math.radians(nm.world_tilt_deg), 3)
    world = world @ rot.quat_to_mat(rot.axis_angle_to_quat(w)).T
    conf = nm.sample_confidence(rng, px.shape[:2], occ)
    # outliers and masking (paper §4.2)
    out = rng.random(px.shape[:2]) < nm.outlier_rate
    px = np.where(out[..., None], px + side * nm.outlier_scale * rng.normal(size=px.shape), px)
    conf = np.where(out, rng.uniform(0.2, 1.0, conf.shape), conf)
    mask = rng.random(px.shape[:2]) < nm.mask_rate
    conf = np.where(mask, 0.0, conf)
    # left/right swaps of the legs or arms (labels of both px and world)
    swap = _runs(rng, T, nm.swap_rate, nm.swap_mean_frames)
    if swap.any():
        group = LEG_SITES if rng.random() < 0.6 else ARM_SITES
        perm = np.arange(len(sk.SITE_NAMES))
        perm[group] = LEFT_RIGHT[group]
        for arr in (px, world, conf):
            arr[swap] = arr[swap][:, perm]
    found = ~_runs(rng, T, nm.dropout_rate, nm.dropout_mean_frames)
    # back to BlazePose's 33 (the 14 others copy their stand-in site)
    back = sv.LANDMARK_FROM_SITE
    P, Cf, Wd = px[:, back], conf[:, back], world[:, back]
    Cf = np.where(found[:, None], Cf, 0.0)
    return P, Cf, Wd, found


def estimate_camera(rng: np.random.Generator, K_true: np.ndarray, T_c2w: np.ndarray, size: tuple, start_xy,
                    facing_yaw: float, world_scale: float, nm: NoiseModel | None, K_guess: np.ndarray):
    """The runtime's static-camera estimate from a 2 s standing prefix through this camera (and noise),
    and the true mean xy of the standing feet (where the estimate puts its world origin)."""
    stand = procedural.stand(2.2, sway=0.005)
    q = rot.quat_from_axis("z", np.full(len(stand), facing_yaw))
    root = stand.root_pos + np.array([start_xy[0], start_xy[1], 0.0])
    R = rot.quat_to_mat(rot.quat_mul(q, stand.root_quat))
    pos, Rb, _ = fk_numpy(root, R, stand.hinges)
    from physhmr.runtime.kin import site_positions

    sp = site_positions(pos, Rb)
    view = sv.view_sites(sp, K_true, T_c2w, size, world_scale)
    if nm is not None:
        occ = np.zeros(sp.shape[:2], bool)
        px, conf, world, found = apply_noise(view, occ, rng, NoiseModel(**{**nm.__dict__, "outlier_rate": 0.0,
                                                                           "mask_rate": 0.0, "swap_rate": 0.0,
                                                                           "dropout_rate": 0.0}), size)
    else:
        px, conf, world, found = view.landmarks_px, view.confidence, view.world, np.ones(len(sp), bool)
    est = StaticCameraEstimator(K_guess, StaticCameraConfig())
    for t in range(len(sp)):
        if found[t]:
            est.add(px[t], conf[t], world[t], t / 30.0)
    if not est.ready() and nm is not None:  # like a user asked to stand still again
        return estimate_camera(rng, K_true, T_c2w, size, start_xy, facing_yaw, world_scale, None, K_guess)
    from physhmr.runtime.kin import FOOT_SITES

    return est.estimate(), sp[:, FOOT_SITES, :2].reshape(-1, 2).mean(0)


def make_stream(clip: MotionClip, rng: np.random.Generator, cams: CameraDistribution | None = None,
                noise: Noise | None = None, name: str | None = None, estimate_camera_pose: bool = True) -> Stream:
    """One synthetic stream of ``clip`` (see the module docstring).

    The static-camera estimate's world has its own gauge (origin under the standing person's feet, +x
    along the camera's view); ``T_hat_c2w`` is moved into the clip's world by that gauge's *true*
    placement (a yaw and a floor translation), so only the estimator's errors (gravity, height, scale,
    FOV) remain.  ``estimate_camera_pose=False`` skips the estimate (``T_hat_c2w`` is then the true
    camera at t = 0, ``person_scale`` 1): the encoder's training needs only K and the keypoints."""
    cams = cams or CameraDistribution()
    noise = noise or Noise()
    T = clip.num_frames
    target = clip.root_pos[:, :2].mean(0)
    extent = float(np.linalg.norm(clip.root_pos[:, :2] - target, axis=1).max())
    sites = jittered_sites(clip, rng, noise.site_jitter_m if noise.enabled else 0.0)
    for _ in range(10):
        hfov, size, Ts, params = sample_camera(rng, cams, target, T, clip.fps, extent)
        K_true = sv.intrinsics_matrix(size[0], size[1], hfov)
        view = sv.view_sites(sites, K_true, Ts, size)
        if view.in_view[:, sk.SITE_BLAZEPOSE].mean() >= cams.min_in_view:
            break
    nm = noise.model
    world_scale = 1.0 + (rng.uniform(-nm.world_scale_range, nm.world_scale_range) if noise.enabled else 0.0)
    view = sv.view_sites(sites, K_true, Ts, size, world_scale)
    occ = self_occlusion(clip.body_pos, sites, Ts[:, :3, 3])
    if noise.enabled:
        px, conf, world, found = apply_noise(view, occ, rng, nm, size)
    else:
        px, conf, world, found = view.landmarks_px, view.confidence, view.world, np.ones(T, bool)
    K_guess = intrinsics_from_fov(size[0], size[1], GUESSED_HFOV).K
    # the person stands at the scene's centre facing the camera (±40°) while the camera is estimated
    cam_xy = Ts[0, :2, 3]
    to_cam = math.atan2(cam_xy[1] - target[1], cam_xy[0] - target[0])
    if estimate_camera_pose:
        pose, feet_xy = estimate_camera(rng, K_true, Ts[0], size, target, to_cam + rng.uniform(-0.7, 0.7),
                               world_scale, nm if noise.enabled else None, K_guess)
        fwd = Ts[0, :3, 2]
        psi = math.atan2(fwd[1], fwd[0])
        G = np.eye(4)
        G[:3, :3] = rot.quat_to_mat(rot.quat_from_axis("z", np.array(psi)))
        G[:2, 3] = feet_xy
        T_hat, scale = G @ pose.T_hat_c2w, pose.person_scale
    else:
        T_hat, scale = Ts[0].copy(), 1.0
    received = np.ones(T, bool)
    if noise.enabled and T > 1:
        received[1:] = rng.random(T - 1) >= noise.frame_drop_rate
    dt = np.full(T, 1.0 / clip.fps)
    last = 0
    for t in range(1, T):
        if received[t]:
            dt[t] = (t - last) / clip.fps
            last = t
    delay = int(rng.integers(noise.delay_ticks[0], noise.delay_ticks[1] + 1)) if noise.enabled else 0
    R_w2c = np.swapaxes(Ts[:, :3, :3], -1, -2)
    root_cam = R_w2c @ rot.quat_to_mat(clip.root_quat)
    r6 = np.concatenate([root_cam[..., :, 0], root_cam[..., :, 1]], -1)
    r6_next = np.concatenate([r6[1:], r6[-1:]], 0)
    local = rot.quat_to_6d(clip.local_quat).reshape(T, sk.NUM_JOINTS * 6)
    return Stream(name or clip.name, size, K_true, Ts, K_guess, T_hat, scale, px, conf, world,
                  found, received, dt, delay, occ, r6, r6_next, local)
