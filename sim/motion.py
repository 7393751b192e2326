"""Motion clips of the humanoid: hinge trajectories + everything FK gives, and a library of them.

A :class:`MotionClip` is built from a root trajectory and 69 hinge angles; body positions,
rotations, velocities and keypoint sites come from forward kinematics through the MuJoCo model
(``mujoco.mj_kinematics``), so what a clip says about bodies is exactly what the simulator would
show for the same qpos.  Velocities are finite differences at the clip's fps (central inside,
one-sided at the ends), so ``body_vel`` is consistent with ``body_pos`` and ``fps``.

Files are ``.npz`` without pickle: arrays, plus the name / fps / meta as JSON strings.
A :class:`MotionLibrary` concatenates many clips in one file (``offsets`` delimit them).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

import mujoco
import numpy as np

from . import rotations as rot
from . import skeleton as sk
from .humanoid import HINGE_QPOS, ROOT_POS, ROOT_QUAT, body_ids, build_model, site_ids

MOTION_FORMAT_VERSION = 1
# arrays a clip stores, with their per-frame shapes
_PRIMARY = {"root_pos": (3,), "root_quat": (4,), "hinges": (sk.NUM_HINGES,)}
_DERIVED = {
    "local_quat": (sk.NUM_JOINTS, 4), "body_pos": (sk.NUM_BODIES, 3), "body_quat": (sk.NUM_BODIES, 4),
    "body_vel": (sk.NUM_BODIES, 3), "body_angvel": (sk.NUM_BODIES, 3), "dof_vel": (sk.NUM_HINGES,),
    "site_pos": (len(sk.SITE_NAMES), 3),
}
_ARRAYS = {**_PRIMARY, **_DERIVED}


class MotionError(ValueError):
    """Bad motion data (wrong shapes, non-finite values, malformed files)."""


class Kinematics:
    """Forward kinematics of the humanoid through its MuJoCo model (free root, no physics)."""

    def __init__(self, model: mujoco.MjModel | None = None):
        self.model = model if model is not None else build_model()
        self.data = mujoco.MjData(self.model)
        self.bid = body_ids(self.model)
        self.sid = site_ids(self.model)

    def __call__(self, root_pos: np.ndarray, root_quat: np.ndarray, hinges: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T,3), (T,4), (T,69) -> body_pos (T,24,3), body_quat (T,24,4), site_pos (T,19,3)."""
        T = root_pos.shape[0]
        qpos = np.empty((T, self.model.nq))
        qpos[:, ROOT_POS] = root_pos
        qpos[:, ROOT_QUAT] = rot.normalize(root_quat)
        qpos[:, HINGE_QPOS] = hinges
        bpos = np.empty((T, sk.NUM_BODIES, 3))
        bquat = np.empty((T, sk.NUM_BODIES, 4))
        spos = np.empty((T, len(sk.SITE_NAMES), 3))
        m, d = self.model, self.data
        for t in range(T):
            d.qpos[:] = qpos[t]
            mujoco.mj_kinematics(m, d)
            bpos[t] = d.xpos[self.bid]
            bquat[t] = d.xquat[self.bid]
            spos[t] = d.site_xpos[self.sid]
        return bpos, bquat, spos


_KIN: Kinematics | None = None


def kinematics() -> Kinematics:
    """A shared :class:`Kinematics` (built on first use)."""
    global _KIN
    if _KIN is None:
        _KIN = Kinematics()
    return _KIN


def finite_difference(x: np.ndarray, fps: float) -> np.ndarray:
    """d/dt along axis 0: central differences inside, one-sided at the ends; zeros for T = 1."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] < 2:
        return np.zeros_like(x)
    return np.gradient(x, 1.0 / fps, axis=0)


def hinges_to_local_quat(hinges: np.ndarray) -> np.ndarray:
    h = np.asarray(hinges, dtype=np.float64)
    return rot.quat_from_xyz(h.reshape(h.shape[:-1] + (sk.NUM_JOINTS, 3)))


def local_quat_to_hinges(local_quat: np.ndarray, reference: np.ndarray | None = None, *,
                         limit_weight: float = 2.0) -> np.ndarray:
    """(T, 23, 4) local rotations -> (T, 69) hinge angles on one continuous branch.

    Every rotation has two intrinsic x-y-z solutions, (a, b, c) and (a + pi, pi - b, c + pi), each
    angle also modulo 2 pi.  Without ``reference``, frame by frame and joint by joint the solution
    is the one minimising  |angles - previous frame's angles|_1 + limit_weight * (how far the
    angles lie outside the skeleton's hinge limits)_1  (the first frame: distance to zero).  The
    limit term keeps a joint that passes through gimbal lock (its middle angle at +-90 deg, e.g. a
    knee bent past 90 deg about y) from leaving it on the mirrored branch (x and z near +-180 deg).
    With ``reference`` (T, 69), each frame takes the solution nearest the reference frame (used
    when resampling or refining an existing hinge trajectory).
    """
    q = np.asarray(local_quat, dtype=np.float64)
    T = q.shape[0]
    xyz = rot.quat_to_xyz(q)  # (T, 23, 3), b in [-pi/2, pi/2]
    if reference is not None:
        ref = np.asarray(reference, dtype=np.float64).reshape(T, sk.NUM_JOINTS, 3)
        return rot.nearest_branch(xyz, ref).reshape(T, sk.NUM_HINGES)
    lo = sk.HINGE_LIMITS[:, 0].reshape(sk.NUM_JOINTS, 3)
    hi = sk.HINGE_LIMITS[:, 1].reshape(sk.NUM_JOINTS, 3)
    alt = np.stack([xyz[..., 0] + np.pi, np.pi - xyz[..., 1], xyz[..., 2] + np.pi], axis=-1)
    out = np.empty_like(xyz)
    prev = np.zeros((sk.NUM_JOINTS, 3))
    two_pi = 2 * np.pi
    for t in range(T):
        best, best_c = None, None
        for cand in (xyz[t], alt[t]):
            cand = cand - two_pi * np.round((cand - prev) / two_pi)
            viol = np.maximum(cand - hi, 0.0) + np.maximum(lo - cand, 0.0)
            c = np.abs(cand - prev).sum(-1) + limit_weight * viol.sum(-1)
            if best is None:
                best, best_c = cand, c
            else:
                take = c < best_c
                best = np.where(take[:, None], cand, best)
                best_c = np.where(take, c, best_c)
        out[t] = best
        prev = best
    return out.reshape(T, sk.NUM_HINGES)


@dataclass
class MotionClip:
    """One motion of the humanoid at a fixed frame rate (world frame: Z-up, metres, radians).

    root_pos (T,3), root_quat (T,4) wxyz, hinges (T,69) continuous branch, local_quat (T,23,4),
    body_pos/body_vel/body_angvel (T,24,3), body_quat (T,24,4), dof_vel (T,69), site_pos (T,19,3).
    meta: free-form strings (source path, content, style, take, licence, ...).
    """

    name: str
    fps: float
    root_pos: np.ndarray
    root_quat: np.ndarray
    hinges: np.ndarray
    local_quat: np.ndarray
    body_pos: np.ndarray
    body_quat: np.ndarray
    body_vel: np.ndarray
    body_angvel: np.ndarray
    dof_vel: np.ndarray
    site_pos: np.ndarray
    meta: dict[str, str] = field(default_factory=dict)

    # --- construction ---------------------------------------------------------------------

    @classmethod
    def from_hinges(cls, name: str, fps: float, root_pos: np.ndarray, root_quat: np.ndarray,
                    hinges: np.ndarray, meta: dict[str, str] | None = None,
                    kin: Kinematics | None = None) -> "MotionClip":
        """Build a clip from its primary arrays; FK through the MuJoCo model fills the rest."""
        root_pos = np.array(root_pos, dtype=np.float64)
        root_quat = np.array(root_quat, dtype=np.float64)
        hinges = np.array(hinges, dtype=np.float64)
        if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
            raise MotionError(f"clip {name!r}: fps must be a positive number, got {fps!r}")
        _check_primary(name, root_pos, root_quat, hinges)
        root_quat = rot.normalize(root_quat)
        root_quat = _continuous_quat(root_quat)
        kin = kin or kinematics()
        bpos, bquat, spos = kin(root_pos, root_quat, hinges)
        bquat = _continuous_quat(bquat)
        return cls(
            name=name, fps=float(fps), root_pos=root_pos, root_quat=root_quat, hinges=hinges,
            local_quat=hinges_to_local_quat(hinges), body_pos=bpos, body_quat=bquat,
            body_vel=finite_difference(bpos, fps), body_angvel=rot.angular_velocity(bquat, 1.0 / fps),
            dof_vel=finite_difference(hinges, fps), site_pos=spos,
            meta={str(k): str(v) for k, v in (meta or {}).items()},
        )

    @property
    def num_frames(self) -> int:
        return int(self.hinges.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps

    def __len__(self) -> int:
        return self.num_frames

    def with_root_offset(self, offset: Sequence[float]) -> "MotionClip":
        """The same clip with the root (and so every body) moved by a constant offset."""
        return MotionClip.from_hinges(self.name, self.fps, self.root_pos + np.asarray(offset, float),
                                      self.root_quat, self.hinges, self.meta)

    def slice(self, start: int, stop: int) -> "MotionClip":
        return MotionClip.from_hinges(self.name, self.fps, self.root_pos[start:stop], self.root_quat[start:stop],
                                      self.hinges[start:stop], self.meta)

    def resample(self, fps: float = 30.0) -> "MotionClip":
        """The clip at another frame rate: roots lerped/slerped, joints slerped by timestamp, then FK.

        New frames sit at 0, 1/fps, ... up to the clip's duration.  Hinges follow the branch
        nearest the linear interpolation of the original hinges, so they stay continuous.
        """
        if not (np.isfinite(fps) and fps > 0):
            raise MotionError(f"clip {self.name!r}: resample fps must be positive, got {fps!r}")
        if abs(fps - self.fps) < 1e-9 or self.num_frames < 2:
            return MotionClip.from_hinges(self.name, fps, self.root_pos, self.root_quat, self.hinges, self.meta)
        n_new = int(np.floor(self.duration * fps + 1e-6)) + 1
        t_new = np.arange(n_new) / fps
        u = t_new * self.fps
        i0 = np.clip(np.floor(u).astype(np.int64), 0, self.num_frames - 2)
        w = np.clip(u - i0, 0.0, 1.0)
        i1 = i0 + 1
        root_pos = self.root_pos[i0] * (1 - w)[:, None] + self.root_pos[i1] * w[:, None]
        root_quat = rot.slerp(self.root_quat[i0], self.root_quat[i1], w)
        lq = rot.slerp(self.local_quat[i0], self.local_quat[i1], w[:, None])
        h_lin = self.hinges[i0] * (1 - w)[:, None] + self.hinges[i1] * w[:, None]
        hinges = local_quat_to_hinges(lq, reference=h_lin)
        return MotionClip.from_hinges(self.name, fps, root_pos, root_quat, hinges, self.meta)

    # --- files ----------------------------------------------------------------------------

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in _ARRAYS}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        header = {"format": "physhmr.motion_clip", "version": MOTION_FORMAT_VERSION, "name": self.name,
                  "fps": self.fps, "meta": self.meta, "hinge_names": list(sk.HINGE_NAMES),
                  "skeleton_version": sk.SKELETON_VERSION}
        with open(path, "wb") as f:
            np.savez(f, header=np.array(json.dumps(header)), **self.arrays())
        return path

    @classmethod
    def load(cls, path: str | Path) -> "MotionClip":
        path = Path(path)
        z = _open_npz(path)
        header = _header(path, z, "physhmr.motion_clip")
        arrays = {}
        for k in _ARRAYS:
            if k not in z:
                raise MotionError(f"{path}: missing array {k!r}")
            arrays[k] = np.asarray(z[k], dtype=np.float64)
        T = arrays["hinges"].shape[0]
        for k, shp in _ARRAYS.items():
            if arrays[k].shape != (T,) + shp:
                raise MotionError(f"{path}: array {k} has shape {arrays[k].shape}, expected {(T,) + shp}")
        return cls(name=str(header["name"]), fps=float(header["fps"]), meta=dict(header.get("meta", {})), **arrays)


def _continuous_quat(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs along time so consecutive frames have a non-negative dot product."""
    q = np.array(q, dtype=np.float64, copy=True)
    if q.shape[0] < 2:
        return q
    d = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.cumprod(np.where(d < 0, -1.0, 1.0), axis=0)
    q[1:] *= flips[..., None]
    return q


def _check_primary(name: str, root_pos: np.ndarray, root_quat: np.ndarray, hinges: np.ndarray) -> None:
    T = hinges.shape[0] if hinges.ndim == 2 else -1
    for key, arr in (("root_pos", root_pos), ("root_quat", root_quat), ("hinges", hinges)):
        shp = (T,) + _PRIMARY[key]
        if arr.shape != shp or T < 1:
            raise MotionError(f"clip {name!r}: {key} has shape {arr.shape}, expected {shp} with T >= 1")
        bad = ~np.isfinite(arr)
        if np.any(bad):
            t, c = np.argwhere(bad)[0]
            what = sk.HINGE_NAMES[c] if key == "hinges" else f"component {c}"
            raise MotionError(f"clip {name!r}: {key} frame {t} {what} = {arr[t, c]!r} (non-finite)")
    n = np.linalg.norm(root_quat, axis=-1)
    if np.any(n < 1e-6):
        t = int(np.argmax(n < 1e-6))
        raise MotionError(f"clip {name!r}: root_quat frame {t} has zero norm")


def _open_npz(path: Path):
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise MotionError(f"{path}: cannot read as npz: {exc}") from None


def _header(path: Path, z, fmt: str) -> dict:
    if "header" not in z:
        raise MotionError(f"{path}: no 'header' entry (not a physhmr motion file)")
    header = json.loads(str(z["header"]))
    if header.get("format") != fmt:
        raise MotionError(f"{path}: format {header.get('format')!r}, expected {fmt!r}")
    if header.get("version") != MOTION_FORMAT_VERSION:
        raise MotionError(f"{path}: format version {header.get('version')!r}, this code reads {MOTION_FORMAT_VERSION}")
    if header.get("hinge_names") != list(sk.HINGE_NAMES):
        raise MotionError(f"{path}: hinge order differs from this skeleton's HINGE_NAMES")
    return header


class MotionLibrary:
    """Many clips; one ``.npz`` holds them all (arrays concatenated along time + ``offsets``)."""

    def __init__(self, clips: Iterable[MotionClip] = ()):
        self.clips: list[MotionClip] = list(clips)
        self._index = {}
        for i, c in enumerate(self.clips):
            if c.name in self._index:
                raise MotionError(f"duplicate clip name {c.name!r} in library")
            self._index[c.name] = i

    def __len__(self) -> int:
        return len(self.clips)

    def __iter__(self):
        return iter(self.clips)

    def __getitem__(self, key: int | str) -> MotionClip:
        if isinstance(key, str):
            if key not in self._index:
                raise KeyError(f"no clip named {key!r} in the library ({len(self)} clips)")
            return self.clips[self._index[key]]
        return self.clips[key]

    def __contains__(self, name: str) -> bool:
        return name in self._index

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.clips]

    @property
    def total_frames(self) -> int:
        return int(sum(c.num_frames for c in self.clips))

    @property
    def total_seconds(self) -> float:
        return float(sum(c.num_frames / c.fps for c in self.clips))

    def subset(self, names: Iterable[str]) -> "MotionLibrary":
        return MotionLibrary(self[n] for n in names)

    def split_names(self, test_split_file: str | Path) -> tuple[list[str], list[str]]:
        """(train names, test names): a clip is in the test split when its name (the file stem)
        or its ``meta['source']`` path ends with an entry of ``test_split_file`` (one per line)."""
        test = read_split_file(test_split_file)
        tr, te = [], []
        for c in self.clips:
            (te if in_split(c.name, c.meta.get("source", ""), test) else tr).append(c.name)
        return tr, te

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not self.clips:
            raise MotionError(f"{path}: refusing to save an empty motion library")
        lengths = np.array([c.num_frames for c in self.clips], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        header = {"format": "physhmr.motion_library", "version": MOTION_FORMAT_VERSION,
                  "names": self.names, "fps": [c.fps for c in self.clips], "meta": [c.meta for c in self.clips],
                  "hinge_names": list(sk.HINGE_NAMES), "skeleton_version": sk.SKELETON_VERSION}
        arrays = {k: np.concatenate([getattr(c, k) for c in self.clips]) for k in _ARRAYS}
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez(f, header=np.array(json.dumps(header)), offsets=offsets, **arrays)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "MotionLibrary":
        path = Path(path)
        z = _open_npz(path)
        header = _header(path, z, "physhmr.motion_library")
        offsets = np.asarray(z["offsets"], dtype=np.int64)
        names, fpss, metas = header["names"], header["fps"], header["meta"]
        if not (len(names) == len(fpss) == len(metas) == len(offsets) - 1):
            raise MotionError(f"{path}: {len(names)} names, {len(fpss)} fps, {len(metas)} meta, {len(offsets)} offsets disagree")
        data = {}
        for k, shp in _ARRAYS.items():
            if k not in z:
                raise MotionError(f"{path}: missing array {k!r}")
            a = np.asarray(z[k], dtype=np.float64)
            if a.shape != (offsets[-1],) + shp:
                raise MotionError(f"{path}: array {k} has shape {a.shape}, expected {(int(offsets[-1]),) + shp}")
            data[k] = a
        clips = []
        for i, n in enumerate(names):
            s, e = offsets[i], offsets[i + 1]
            clips.append(MotionClip(name=n, fps=float(fpss[i]), meta=dict(metas[i]),
                                    **{k: data[k][s:e] for k in _ARRAYS}))
        return cls(clips)


ARM_JOINTS = ("Thorax", "Shoulder", "Elbow", "Wrist", "Hand")
ARM_HINGES = tuple(i for i, n in enumerate(sk.HINGE_NAMES) if n.split("_")[1] in ARM_JOINTS)
"""The hinges of both arms (collar to hand), which :func:`graft_arms` takes from its donor."""
_SIDE_HINGES = {side: [i for i in ARM_HINGES if sk.HINGE_NAMES[i].startswith(side + "_")] for side in "LR"}
# every hinge's mirror image, and the sign it takes: the other side's hinge (a spine hinge its own); the reflection
# through the body's sagittal (x-z) plane turns a rotation about x or z the other way, one about y not
_MIRROR_ALL = [sk.HINGE_NAMES.index({"L": "R", "R": "L"}[n[0]] + n[1:]) if n[:2] in ("L_", "R_") else i
               for i, n in enumerate(sk.HINGE_NAMES)]
_MIRROR_ALL_SIGN = np.array([1.0 if n.endswith("_y") else -1.0 for n in sk.HINGE_NAMES])
# the same for each arm's hinges (L_Elbow_x <-> R_Elbow_x)
_MIRROR_OF = {side: [_MIRROR_ALL[i] for i in _SIDE_HINGES[side]] for side in "LR"}
_MIRROR_SIGN = {side: _MIRROR_ALL_SIGN[_SIDE_HINGES[side]] for side in "LR"}


def ping_pong(index: np.ndarray, n: int) -> np.ndarray:
    """Frame indices of a clip of ``n`` frames played forward, then backward, then forward ... (a donor
    shorter than the base continues without a jump)."""
    index = np.asarray(index, np.int64)
    if n < 2:
        return np.zeros_like(index)
    period = 2 * (n - 1)
    k = np.mod(index, period)
    return np.where(k < n, k, period - k)


def mirror_arm(hinges: np.ndarray, side: str) -> np.ndarray:
    """The ``side`` ("L" / "R") arm's hinges (T, 15) that mirror the other arm of ``hinges`` (T, 69): the
    other side's pose reflected through the sagittal plane (a right-hand wave becomes a left-hand one)."""
    h = np.asarray(hinges, np.float64)
    return h[:, _MIRROR_OF[side]] * _MIRROR_SIGN[side]


def _arm_from(donor: MotionClip, start: int, mirrored: bool, side: str, frames: int, fps: float) -> np.ndarray:
    if abs(fps - donor.fps) > 1e-6:
        raise MotionError(f"graft_arms: base at {fps} fps, donor {donor.name!r} at {donor.fps} fps (resample one first)")
    if not 0 <= int(start) < donor.num_frames:
        raise MotionError(f"graft_arms: start {start} outside donor {donor.name!r} ({donor.num_frames} frames)")
    h = donor.hinges[ping_pong(int(start) + np.arange(frames), donor.num_frames)]
    return mirror_arm(h, side) if mirrored else h[:, _SIDE_HINGES[side]]


def graft_arms(base: MotionClip, donor: MotionClip, start: int = 0, name: str | None = None, *,
               mirror: bool = False, right: tuple[MotionClip, int, bool] | None = None) -> MotionClip:
    """``base`` (its root and every hinge but the arms') with the arms of ``donor`` from its frame ``start``
    on (played back and forth where the donor is shorter): a walk with a gesture's arms, the combination
    the Bandai-Namco train split lacks and its test-only "musical" style is made of (arms raised while
    walking).  The arms keep the donor's pose relative to the chest; FK recomputes every body.

    ``mirror``: the left arm is the donor's right one mirrored (and, without ``right``, the right arm its left
    one).  ``right`` = (donor, start, mirror): the right arm from another donor, so the two arms combine
    poses no single clip has."""
    T = base.num_frames
    hinges = base.hinges.copy()
    hinges[:, _SIDE_HINGES["L"]] = _arm_from(donor, start, mirror, "L", T, base.fps)
    rd, rs, rm = right if right is not None else (donor, start, mirror)
    hinges[:, _SIDE_HINGES["R"]] = _arm_from(rd, rs, rm, "R", T, base.fps)
    meta = {**base.meta, "style": f"{base.meta.get('style', '') or '?'}+arms", "graft_base": base.name,
            "graft_arms": donor.name, "graft_start": str(int(start))}
    m = "m" if mirror else ""
    if right is None:
        default = f"{base.name}+arms-{donor.name}-{int(start)}{m}"
    else:
        meta.update(graft_right=rd.name, graft_right_start=str(int(rs)))
        default = f"{base.name}+L-{donor.name}-{int(start)}{m}+R-{rd.name}-{int(rs)}{'m' if rm else ''}"
    if mirror or rm:
        meta["graft_mirror"] = ("L" if mirror else "") + ("R" if rm else "")
    return MotionClip.from_hinges(name or default, base.fps, base.root_pos, base.root_quat, hinges, meta)


MIRROR_SUFFIX = "~mirror"
"""What :func:`mirror_clip` appends to a clip's name by default."""


def mirror_content(content: str) -> str:
    """A content label's mirror image: "left" and "right" trade places ("walk-turn-left" -> "walk-turn-right")."""
    return "-".join({"left": "right", "right": "left"}.get(w, w) for w in str(content).split("-"))


def mirror_clip(clip: MotionClip, name: str | None = None) -> MotionClip:
    """``clip``'s mirror image through the world's x-z plane (the body's sagittal plane when it faces +x): the
    left side does what the right side did and the other way round, a turn to the left becomes one to the
    right, the root's y and its rotations about x and z change sign.  The joint limits are symmetric, so the
    mirror stays inside them; the body is not quite (SMPL's legs differ by ~7 mm), so the root is raised or
    lowered by the difference of the median lowest foot height, frame by frame the mirror's feet are within a
    few mm of the floor the original's touched.  ``name`` defaults to the clip's with :data:`MIRROR_SUFFIX`;
    meta keeps the style, mirrors the content's sides (:func:`mirror_content`) and records ``mirror_of``.  The mirror of the mirror is the clip again."""
    hinges = np.asarray(clip.hinges, np.float64)[:, _MIRROR_ALL] * _MIRROR_ALL_SIGN
    root_pos = np.asarray(clip.root_pos, np.float64) * [1.0, -1.0, 1.0]
    root_quat = np.asarray(clip.root_quat, np.float64) * [1.0, -1.0, 1.0, -1.0]
    back = "mirror_of" in clip.meta  # a mirror mirrored again: the original, its height shift undone
    meta = {k: v for k, v in clip.meta.items() if k not in ("mirror_of", "mirror_dz")}
    if "content" in meta:  # a left-hand wave's mirror is a right-hand wave
        meta["content"] = mirror_content(meta["content"])
    if back:
        root_pos[:, 2] -= float(clip.meta.get("mirror_dz", 0.0))
        return MotionClip.from_hinges(name or clip.meta["mirror_of"], clip.fps, root_pos, root_quat, hinges, meta)
    feet = [sk.BODY_INDEX[n] for n in sk.FOOT_BODIES]
    out = MotionClip.from_hinges(name or clip.name + MIRROR_SUFFIX, clip.fps, root_pos, root_quat, hinges, meta)
    dz = float(np.median(clip.body_pos[:, feet, 2].min(axis=1)) - np.median(out.body_pos[:, feet, 2].min(axis=1)))
    up = np.array([0.0, 0.0, dz])  # a vertical shift of the whole clip: positions move, nothing else changes
    return replace(out, root_pos=out.root_pos + up, body_pos=out.body_pos + up, site_pos=out.site_pos + up,
                   meta={**meta, "mirror_of": clip.name, "mirror_dz": f"{dz:.6f}"})


def mirrored_clips(clips: Sequence[MotionClip]) -> list[MotionClip]:
    """The mirror image (:func:`mirror_clip`) of each clip, in order (what ``run.mirror`` adds to training)."""
    return [mirror_clip(c) for c in clips]


def grafted_clips(train: Sequence[MotionClip], count: int, bases: Sequence[str], donors: Sequence[str],
                  seed: int, *, sides: bool = False, mirror: float = 0.0) -> list[MotionClip]:
    """``count`` clips of ``sim.motion.graft_arms``: a base whose content starts with one of ``bases``, the arms
    of a donor whose content starts with one of ``donors`` from a random frame; all drawn from ``train`` (the
    train split) with ``seed``, so a resumed run rebuilds the same clips.  ``sides``: each arm from its own
    donor and frame; ``mirror``: the chance that an arm (with ``sides``) or both (without) come mirrored
    from the donor's other side (defaults: the draws of session 20's first run, unchanged)."""
    def having(prefixes):
        return [c for c in train if str(c.meta.get("content", "")).startswith(tuple(prefixes))]

    base_pool, donor_pool = having(bases), having(donors)
    if not base_pool or not donor_pool:
        which = f"base contents {list(bases)}" if not base_pool else f"donor contents {list(donors)}"
        raise MotionError(f"graft {count} clips: no clips of the {which} (run.graft_bases / run.graft_donors)")
    if not 0.0 <= float(mirror) <= 1.0:
        raise MotionError(f"graft: mirror {mirror!r} is a probability in [0, 1] (run.graft_mirror)")
    rng = np.random.default_rng([int(seed), 20])
    out, names = [], set()

    def arm():
        d = donor_pool[rng.integers(len(donor_pool))]
        return d, int(rng.integers(d.num_frames)), bool(mirror > 0 and rng.random() < mirror)

    for _ in range(int(count)):
        b = base_pool[rng.integers(len(base_pool))]
        if sides:
            (d, s, m), r = arm(), arm()
            g = graft_arms(b, d, s, mirror=m, right=r)
        else:
            d, s, m = arm()
            g = graft_arms(b, d, s, mirror=m)
        if g.name not in names:  # the same pair and frame drawn twice: once
            names.add(g.name)
            out.append(g)
    return out


def library_meta(path: str | Path) -> list[tuple[str, dict]]:
    """(name, meta) of every clip of a saved motion library, from its header alone (no arrays read)."""
    path = Path(path)
    z = _open_npz(path)
    header = _header(path, z, "physhmr.motion_library")
    names, metas = header["names"], header["meta"]
    if len(names) != len(metas):
        raise MotionError(f"{path}: {len(names)} names but {len(metas)} meta entries")
    return [(n, dict(m)) for n, m in zip(names, metas)]


def read_split_file(path: str | Path) -> list[str]:
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise MotionError(f"{path}: cannot read split file: {exc}") from None
    return [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]


def in_split(name: str, source: str, entries: Sequence[str]) -> bool:
    src = source.replace("\\", "/")
    for e in entries:
        stem = Path(e).stem
        if name == stem or (src and src.endswith(e)):
            return True
    return False
