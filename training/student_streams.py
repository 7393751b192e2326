"""What the student sees of a training clip: one synthetic stream per (clip, camera, noise seed), run once
through the runtime's estimators and the causal encoder, and cached as per-frame observation inputs.

``build_stream_obs`` makes the stream (``training.synthetic.make_stream``: virtual camera, fitted
BlazePose noise, the static-camera estimate, frame drops, a 1-2 tick delay), steps the exported
encoder over the frames the runtime would have received (``CausalEncoder.run_sequence``; a test
proves it equals stepping the encoder frame by frame as the pipeline does) and lays out, per clip
frame t (the simulation tick), what ``sim.observations.student_obs`` needs at that tick:

- the encoder's F_t and τ̄_{t+1} (camera frame) of the newest received frame <= t - delay (held over
  drops, as the runtime holds the last estimate);
- the 12 ray keypoints and confidences of the newest received frame <= t - delay that had a person
  (the runtime never feeds the student a frame without one: it hands over to the standing teacher);
- the runtime's K (the 60° FOV guess) and the estimated T̂_c2w.

No ground truth enters: the targets of the stream are never read here.
"""

from __future__ import annotations

import zlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from physhmr.sim import skeleton as sk

from .synthetic import CameraDistribution, Noise, make_stream


MAX_CAMERA_TRIES = 5
"""Camera draws tried per stream when the runtime's static-camera estimate fails on a view."""


@dataclass
class StreamObs:
    """Per-frame student inputs of one stream (T = the clip's frames)."""

    key: tuple
    feature: np.ndarray  # (T, 128) float32
    root_rot_next_cam: np.ndarray  # (T, 6)
    ray_px: np.ndarray  # (T, 12, 2)
    ray_conf: np.ndarray  # (T, 12)
    K: np.ndarray  # (3, 3)
    T_hat_c2w: np.ndarray  # (4, 4)
    delay: int
    root_estimate: np.ndarray | None = None  # (T, 3) Kin's world root (the "root3d" guidance), when asked
    kin_pose: tuple | None = None
    """(root_pos (T, 3), root_quat (T, 4), hinges (T, 69)) Kin's estimate shown at each tick (NaN before its
    first), when asked: the pose the runtime resets the humanoid to (``student.runtime_reset``)."""


def stream_seed(clip_name: str, camera: int, noise_seed: int) -> list[int]:
    """Seed of the stream of ``clip_name`` (stable across library orderings)."""
    return [zlib.crc32(clip_name.encode()), int(camera), int(noise_seed)]


def newest_at_or_before(ok: np.ndarray, delay: int) -> np.ndarray:
    """(T,) index of the newest frame j <= t - delay with ok[j] (0 where there is none yet)."""
    T = len(ok)
    idx = np.where(ok, np.arange(T), -1)
    idx = np.maximum.accumulate(idx)
    src = np.clip(np.arange(T) - delay, 0, T - 1)
    return np.maximum(idx[src], 0)


def build_stream_obs(clip, key: tuple, encoder, cams: CameraDistribution | None = None,
                     noise: Noise | None = None, root_estimate: bool = False, kin_pose: bool = False) -> StreamObs:
    """Stream ``key`` = (camera, noise seed) of ``clip`` through the encoder (see the module docstring).
    Where the runtime's static-camera estimate fails on a drawn view (it would fall back to a default
    camera), the stream is redrawn from the next seed (``MAX_CAMERA_TRIES``)."""
    st = None
    for attempt in range(MAX_CAMERA_TRIES):
        rng = np.random.default_rng(stream_seed(clip.name, *key) + ([attempt] if attempt else []))
        try:
            st = make_stream(clip, rng, cams=cams, noise=noise)
            break
        except RuntimeError as exc:  # the static-camera estimate failed on this view: draw another camera
            last = exc
    if st is None:
        raise RuntimeError(f"stream {key} of clip {clip.name!r}: the camera estimate failed {MAX_CAMERA_TRIES} times "
                           f"({last})")
    return stream_obs(st, encoder, (clip.name,) + tuple(key), root_estimate=root_estimate, kin_pose=kin_pose)


def kin_per_frame(st, enc: dict, kin_config=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runtime's Kin estimate after each received frame of ``st``: root position (T, 3), root
    quaternion (T, 4) and hinges (T, 69), NaN before the first estimate (held over frames without one),
    with the encoder's outputs ``enc`` of the received frames (``CausalEncoder.run_sequence``): Kin as
    the runtime runs it, causal, frame by frame."""
    from physhmr.runtime.kin import EncoderPose, KinematicEstimator, default_config
    from physhmr.sim.physics_spec import PHYSICS_SPEC

    from .bench_quality import _camera, _pose_frames

    kin = KinematicEstimator(_camera(st), kin_config or default_config())
    T = len(st.received)
    pos, quat, hinges = np.full((T, 3), np.nan), np.full((T, 4), np.nan), np.full((T, sk.NUM_HINGES), np.nan)
    row = -1
    for t in range(T):
        if not st.received[t]:
            if t:
                pos[t], quat[t], hinges[t] = pos[t - 1], quat[t - 1], hinges[t - 1]
            continue
        row += 1
        pr = _pose_frames(st, t)
        eo = EncoderPose(enc["root_rot"][row], enc["local_rot"][row]) if pr.found else None
        f = kin.update(pr, t * PHYSICS_SPEC.control_dt, encoder_out=eo)
        pos[t], quat[t], hinges[t] = f.root_pos, f.root_quat, f.hinges
    return pos, quat, hinges


def stream_obs(st, encoder, key: tuple = (), root_estimate: bool = False, kin_pose: bool = False) -> StreamObs:
    """Per-tick student inputs of a ready ``synthetic.Stream`` (the benchmark's streams come this way).
    ``root_estimate``: also Kin's root at each tick (the "root3d" guidance's input); ``kin_pose``: also
    Kin's whole pose at each tick (what the runtime resets the humanoid to after a fall)."""
    x = st.encoder_inputs()
    rows = np.nonzero(st.received)[0]
    enc = encoder.run_sequence(x[rows])
    pos = np.cumsum(st.received) - 1  # row of each received frame in the encoder's sequence
    j = newest_at_or_before(st.received, st.delay)
    jf = newest_at_or_before(st.received & st.found, st.delay)
    px = st.landmarks_px[:, sk.RAY_SITE_BLAZEPOSE]
    conf = st.confidence[:, sk.RAY_SITE_BLAZEPOSE]
    ray_conf = conf[jf].astype(np.float32)
    ray_conf[~(st.received & st.found)[jf]] = 0.0  # no person seen yet
    root = pose = None
    if root_estimate or kin_pose:
        kp, kq, kh = kin_per_frame(st, enc)
        if root_estimate:
            root = kp[j]
            first = np.nonzero(np.isfinite(kp[:, 0]))[0]
            root[~np.isfinite(root[:, 0])] = kp[first[0]] if len(first) else 0.0  # before Kin's first estimate
            root = root.astype(np.float32)
        if kin_pose:  # NaN rows (all three) before Kin's first estimate: no reset pose there
            pose = (kp[j].astype(np.float32), kq[j].astype(np.float32), kh[j].astype(np.float32))
    return StreamObs(key=tuple(key), feature=np.asarray(enc["feature"][pos[j]], np.float32),
                     root_rot_next_cam=np.asarray(enc["root_rot_next"][pos[j]], np.float32),
                     ray_px=px[jf].astype(np.float32), ray_conf=ray_conf,
                     K=np.asarray(st.K, np.float64), T_hat_c2w=np.asarray(st.T_hat_c2w, np.float64), delay=st.delay,
                     root_estimate=root, kin_pose=pose)


class StreamCache:
    """Streams per (clip, camera, noise seed), built on first use and kept (least recently used out
    beyond ``max_streams``)."""

    def __init__(self, clips, encoder, streams_per_clip: int, noise: Noise | None = None,
                 cams: CameraDistribution | None = None, max_streams: int = 2048, seed: int = 0,
                 root_estimate: bool = False, kin_pose: bool = False):
        if streams_per_clip < 1:
            raise ValueError(f"student.streams_per_clip must be >= 1, got {streams_per_clip}")
        self.clips = list(clips)
        self.encoder = encoder
        self.k = streams_per_clip
        self.noise = noise
        self.cams = cams
        self.max = max_streams
        self.seed = seed
        self.root_estimate = root_estimate
        self.kin_pose = kin_pose
        self.cache: OrderedDict[tuple, StreamObs] = OrderedDict()
        self.built = 0

    def get(self, clip: int, k: int) -> StreamObs:
        key = (int(clip), int(k))
        hit = self.cache.get(key)
        if hit is not None:
            self.cache.move_to_end(key)
            return hit
        so = build_stream_obs(self.clips[clip], (k, self.seed), self.encoder, self.cams, self.noise,
                              root_estimate=self.root_estimate, kin_pose=self.kin_pose)
        self.built += 1
        self.cache[key] = so
        while len(self.cache) > self.max:
            self.cache.popitem(last=False)
        return so
