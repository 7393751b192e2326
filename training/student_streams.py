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

import dataclasses
import hashlib
import os
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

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

    from .synthetic import pose_frame, runtime_camera

    kin = KinematicEstimator(runtime_camera(st), kin_config or default_config())
    T = len(st.received)
    pos, quat, hinges = np.full((T, 3), np.nan), np.full((T, 4), np.nan), np.full((T, sk.NUM_HINGES), np.nan)
    row = -1
    for t in range(T):
        if not st.received[t]:
            if t:
                pos[t], quat[t], hinges[t] = pos[t - 1], quat[t - 1], hinges[t - 1]
            continue
        row += 1
        pr = pose_frame(st, t)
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


PACKAGE_ROOT = Path(__file__).resolve().parent.parent
STREAM_SOURCES = tuple(f"sim/{m}.py" for m in ("bvh", "humanoid", "motion", "obs_spec", "physics_spec", "procedural",
                                                "rays", "retarget", "rotations", "skeleton", "tomlconfig")) + tuple(
    f"runtime/{m}.py" for m in ("blazepose_geometry", "camera", "encoder", "kin", "pose", "synthetic_view")) + (
    "runtime/configs/kin.toml", "training/synthetic.py", "training/noise_model.py", "training/student_streams.py")
"""The package files a stream's contents depend on (relative to the package root; the modules the stream
code imports, not the physics: sim.shadow, sim.observations are not read): any change to one of them
changes the disk cache's fingerprint, so a stale stream is never read back."""

_ARRAYS = ("feature", "root_rot_next_cam", "ray_px", "ray_conf", "K", "T_hat_c2w")


def _digest(h, obj) -> None:
    """Feed ``obj`` (dataclasses, arrays, containers, scalars) into hash ``h`` unambiguously."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(f"<{type(obj).__qualname__}".encode())
        for f in dataclasses.fields(obj):
            h.update(f.name.encode())
            _digest(h, getattr(obj, f.name))
        h.update(b">")
    elif isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"<a{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif isinstance(obj, dict):
        h.update(b"<d")
        for k in sorted(obj, key=str):
            _digest(h, str(k))
            _digest(h, obj[k])
        h.update(b">")
    elif isinstance(obj, (list, tuple)):
        h.update(f"<l{len(obj)}".encode())
        for v in obj:
            _digest(h, v)
    else:
        h.update(f"<{type(obj).__name__}:{obj!r}>".encode())


def source_fingerprint(root: Path = PACKAGE_ROOT, sources=STREAM_SOURCES) -> str:
    """sha256 over the stream-defining package files (``STREAM_SOURCES``; an absent one, as a missing
    ``kin.toml``, counts by its name only)."""
    h = hashlib.sha256()
    for rel in sources:
        h.update(rel.encode())
        if (root / rel).is_file():
            h.update((root / rel).read_bytes())
    return h.hexdigest()


def clip_fingerprint(clip) -> str:
    """Short hash of a clip's motion (name, rate and every array)."""
    h = hashlib.sha256()
    _digest(h, [clip.name, float(clip.fps)] + [getattr(clip, k) for k in
                                                 ("root_pos", "root_quat", "hinges", "site_pos", "body_pos")])
    return h.hexdigest()[:16]


class StreamDiskCache:
    """Built streams kept on disk between runs, one ``.npz`` per stream in a folder named by the fingerprint
    of everything a stream depends on: the encoder model's bytes, the noise and camera settings, the
    stream seed, the extra outputs asked for, Kin's shipped configuration and the package sources
    (``STREAM_SOURCES``); file names carry the clip's own fingerprint.  Building a stream with Kin's
    per-tick estimate costs ~0.3-1 s, so a run's ~2,000 streams cost ~25 min at its start without it.
    Writes are atomic (a crashed run leaves no half file); an unreadable file is rebuilt and replaced."""

    def __init__(self, root: str | Path, encoder, noise, cams, seed: int, root_estimate: bool, kin_pose: bool):
        from physhmr.runtime.kin import default_config

        h = hashlib.sha256()
        enc_path = getattr(encoder, "path", None)
        if enc_path is None or not Path(enc_path).is_file():
            raise ValueError(f"stream disk cache: the encoder has no model file to fingerprint ({enc_path!r})")
        h.update(Path(enc_path).read_bytes())
        _digest(h, [noise, cams, int(seed), bool(root_estimate), bool(kin_pose), default_config(),
                    source_fingerprint()])
        self.fingerprint = h.hexdigest()[:20]
        self.dir = Path(root) / self.fingerprint
        self.hits = 0
        self.writes = 0

    def path(self, clip, key: tuple) -> Path:
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in clip.name)[:80]
        return self.dir / f"{safe}-{clip_fingerprint(clip)}-{'_'.join(str(int(k)) for k in key)}.npz"

    def load(self, p: Path, name: str, key: tuple) -> StreamObs | None:
        """The stream in file ``p`` (``path``), None when there is none or it is unreadable."""
        if not p.is_file():
            return None
        try:
            with np.load(p) as z:
                arr = {k: z[k] for k in _ARRAYS}
                root = z["root_estimate"] if "root_estimate" in z else None
                pose = tuple(z[k] for k in ("kin_root_pos", "kin_root_quat", "kin_hinges")) if "kin_hinges" in z \
                    else None
                delay = int(z["delay"])
        except Exception:  # noqa: BLE001 - a damaged file is rebuilt and replaced
            return None
        self.hits += 1
        return StreamObs(key=(name,) + tuple(key), delay=delay, root_estimate=root, kin_pose=pose, **arr)

    def save(self, p: Path, so: StreamObs) -> None:
        p.parent.mkdir(parents=True, exist_ok=True)
        out = {k: getattr(so, k) for k in _ARRAYS}
        out["delay"] = np.int64(so.delay)
        if so.root_estimate is not None:
            out["root_estimate"] = so.root_estimate
        if so.kin_pose is not None:
            out.update(kin_root_pos=so.kin_pose[0], kin_root_quat=so.kin_pose[1], kin_hinges=so.kin_pose[2])
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, **out)
        os.replace(tmp, p)
        self.writes += 1


class StreamCache:
    """Streams per (clip, camera, noise seed), built on first use and kept (least recently used out
    beyond ``max_streams``); with ``disk`` (a folder) also kept on disk across runs
    (:class:`StreamDiskCache`)."""

    def __init__(self, clips, encoder, streams_per_clip: int, noise: Noise | None = None,
                 cams: CameraDistribution | None = None, max_streams: int = 2048, seed: int = 0,
                 root_estimate: bool = False, kin_pose: bool = False, disk: str | Path | None = None):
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
        self.disk = None if disk is None else StreamDiskCache(disk, encoder, noise, cams, seed, root_estimate,
                                                              kin_pose)

    def get(self, clip: int, k: int) -> StreamObs:
        key = (int(clip), int(k))
        hit = self.cache.get(key)
        if hit is not None:
            self.cache.move_to_end(key)
            return hit
        c, skey = self.clips[clip], (k, self.seed)
        p = self.disk.path(c, skey) if self.disk is not None else None
        so = self.disk.load(p, c.name, skey) if p is not None else None
        if so is None:
            so = build_stream_obs(c, skey, self.encoder, self.cams, self.noise,
                                  root_estimate=self.root_estimate, kin_pose=self.kin_pose)
            self.built += 1
            if p is not None:
                self.disk.save(p, so)
        self.cache[key] = so
        while len(self.cache) > self.max:
            self.cache.popitem(last=False)
        return so
