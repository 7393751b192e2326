"""BVH reader and writer (any hierarchy, 3- or 6-channel joints, any Euler order per joint).

``read_bvh(path)`` parses a file into a :class:`BvhMotion` (raw channel values, as in the file);
``BvhMotion.fk(units=..., up=...)`` turns it into world joint positions (metres, our Z-up frame)
and world rotation matrices; ``write_bvh(path, motion)`` writes one back.

BVH conventions used (the common ones, e.g. Blender, MotionBuilder, CMU, Bandai-Namco):
- a joint's rotation channels, in the order listed, compose as R = R_c1 @ R_c2 @ R_c3
  (column vectors; a child-local vector v maps to the parent frame as R @ v + t);
- a joint's position channels, where present, *replace* its OFFSET (t = channel values);
  joints without position channels use t = OFFSET;
- angles in degrees.

Every parse error names the file, the line and what was wrong (:class:`BvhError`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

UNITS_TO_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "in": 0.0254, "ft": 0.3048}
_ROT_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
_POS_CHANNELS = ("Xposition", "Yposition", "Zposition")
_ALL_CHANNELS = _ROT_CHANNELS + _POS_CHANNELS


class BvhError(ValueError):
    """A malformed BVH file; the message names the file, line and offending value."""


@dataclass
class BvhJoint:
    name: str
    parent: int                       # index into BvhMotion.joints, -1 for a root
    offset: np.ndarray                # (3,) in file units
    channels: tuple[str, ...]         # e.g. ("Xposition", ..., "Zrotation", "Xrotation", "Yrotation")
    end_site: np.ndarray | None = None  # (3,) End Site offset in file units, if any
    line: int = 0                     # line of the JOINT/ROOT keyword (for messages)

    @property
    def rotation_order(self) -> str:
        """Euler order of the rotation channels as letters, e.g. "ZXY"."""
        return "".join(c[0] for c in self.channels if c in _ROT_CHANNELS)


@dataclass
class BvhMotion:
    joints: list[BvhJoint]
    frame_time: float
    frames: np.ndarray                # (T, C) raw channel values, float64
    source: str = "<memory>"
    channel_start: list[int] = field(default_factory=list)  # first column of each joint

    def __post_init__(self) -> None:
        if not self.channel_start:
            start, acc = [], 0
            for j in self.joints:
                start.append(acc)
                acc += len(j.channels)
            self.channel_start = start
        n_ch = sum(len(j.channels) for j in self.joints)
        if self.frames.ndim != 2 or self.frames.shape[1] != n_ch:
            raise BvhError(f"{self.source}: frames have shape {self.frames.shape}, hierarchy declares {n_ch} channels")

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def fps(self) -> float:
        """1 / Frame Time, snapped to the nearest integer when within 1e-3 of it (files store a
        rounded frame time: Bandai's 0.0333333 s means 30 fps, not 30.00003)."""
        fps = 1.0 / self.frame_time
        r = round(fps)
        return float(r) if r > 0 and abs(fps - r) < 1e-3 else fps

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    def index(self, name: str) -> int:
        for i, j in enumerate(self.joints):
            if j.name == name:
                return i
        raise KeyError(f"{self.source}: no joint named {name!r} (joints: {', '.join(self.names)})")

    def channel(self, joint: int, name: str) -> np.ndarray | None:
        j = self.joints[joint]
        if name not in j.channels:
            return None
        return self.frames[:, self.channel_start[joint] + j.channels.index(name)]

    def local_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame local rotations (T, J, 3, 3) and translations (T, J, 3), file units and axes."""
        T, J = self.num_frames, len(self.joints)
        rot = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
        trans = np.empty((T, J, 3))
        for ji, j in enumerate(self.joints):
            trans[:, ji] = j.offset
            for ax, cname in enumerate(_POS_CHANNELS):
                col = self.channel(ji, cname)
                if col is not None:
                    trans[:, ji, ax] = col
            r = np.broadcast_to(np.eye(3), (T, 3, 3))
            for cname in j.channels:
                if cname in _ROT_CHANNELS:
                    r = r @ axis_rotation(cname[0], np.deg2rad(self.channel(ji, cname)))
            rot[:, ji] = r
        return rot, trans

    def fk(self, *, units: str = "cm", up: str = "y") -> tuple[np.ndarray, np.ndarray]:
        """World joint positions (T, J, 3) in metres and rotations (T, J, 3, 3), in our Z-up frame.

        up="y": the file is Y-up with the performer's forward along +z and left along +x (the usual
        convention, SMPL's too): (x, y, z)_file -> (z, x, y)_ours, so forward becomes +x, left +y.
        up="z": the file is already Z-up; axes are kept.
        """
        scale = units_scale(units, self.source)
        M = up_axis_matrix(up, self.source)
        rot, trans = self.local_transforms()
        T, J = rot.shape[:2]
        gpos = np.empty((T, J, 3))
        grot = np.empty((T, J, 3, 3))
        for ji, j in enumerate(self.joints):
            if j.parent < 0:
                grot[:, ji] = rot[:, ji]
                gpos[:, ji] = trans[:, ji]
            else:
                pr = grot[:, j.parent]
                grot[:, ji] = pr @ rot[:, ji]
                gpos[:, ji] = gpos[:, j.parent] + np.einsum("tij,tj->ti", pr, trans[:, ji])
        gpos = (gpos * scale) @ M.T
        grot = M @ grot @ M.T
        return gpos, grot

    def end_site_positions(self, gpos: np.ndarray, grot: np.ndarray, *, units: str = "cm", up: str = "y") -> dict[int, np.ndarray]:
        """World positions (T, 3) of each joint's End Site (keyed by joint index), from ``fk`` output."""
        scale = units_scale(units, self.source)
        M = up_axis_matrix(up, self.source)
        out = {}
        for ji, j in enumerate(self.joints):
            if j.end_site is not None:
                out[ji] = gpos[:, ji] + np.einsum("tij,j->ti", grot[:, ji], M @ (j.end_site * scale))
        return out


def units_scale(units: str, source: str = "<memory>") -> float:
    try:
        return UNITS_TO_METRES[units]
    except KeyError:
        raise BvhError(f"{source}: unknown units {units!r} (choose from {', '.join(UNITS_TO_METRES)})") from None


def up_axis_matrix(up: str, source: str = "<memory>") -> np.ndarray:
    """Matrix taking file-frame vectors to our Z-up frame."""
    if up == "y":
        return np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    if up == "z":
        return np.eye(3)
    raise BvhError(f"{source}: unknown up axis {up!r} (choose 'y' or 'z')")


def axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about a principal axis by angle (rad)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    if axis == "X":
        m = [o, z, z, z, c, -s, z, s, c]
    elif axis == "Y":
        m = [c, z, s, z, o, z, -s, z, c]
    elif axis == "Z":
        m = [c, -s, z, s, c, z, z, z, o]
    else:
        raise ValueError(f"unknown axis {axis!r}")
    return np.stack(m, axis=-1).reshape(angle.shape + (3, 3))


def euler_from_matrix(m: np.ndarray, order: str) -> np.ndarray:
    """Angles (..., 3) in radians, in the given intrinsic order (e.g. "ZXY"), with m = R_o1 R_o2 R_o3.

    The middle angle lies in [-pi/2, pi/2].  Inverse of composing :func:`axis_rotation` in order.
    """
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    i, j, k = ("XYZ".index(c) for c in order)
    # parity of the permutation (i, j, k): +1 for cyclic (XYZ, YZX, ZXY), -1 otherwise
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    m = np.asarray(m, dtype=np.float64)
    # For R = R_i(a) R_j(b) R_k(c): R[i,k] = sign*sin(b); R[j,k] = -sign*sin(a)cos(b); R[k,k] = cos(a)cos(b);
    # R[i,j] = -sign*cos(b)sin(c); R[i,i] = cos(b)cos(c)
    b = np.arcsin(np.clip(sign * m[..., i, k], -1.0, 1.0))
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    gimbal = np.abs(np.cos(b)) < 1e-9
    if np.any(gimbal):
        # c is free: put the whole rotation into a
        a_g = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(gimbal, a_g, a)
        c = np.where(gimbal, 0.0, c)
    return np.stack([a, b, c], axis=-1)


# --- reading -------------------------------------------------------------------------------

class _Tokens:
    """Whitespace tokens with their line numbers."""

    def __init__(self, text: str, source: str):
        self.source = source
        self.items: list[tuple[str, int]] = []
        self.pos = 0
        lines = text.splitlines()
        self.motion_line = None
        for ln, line in enumerate(lines, 1):
            stripped = line.strip()
            if stripped.upper() == "MOTION" or stripped.upper().startswith("MOTION "):
                self.motion_line = ln
                break
            for tok in line.replace("{", " { ").replace("}", " } ").split():
                self.items.append((tok, ln))
        self.lines = lines

    def peek(self) -> tuple[str, int]:
        if self.pos >= len(self.items):
            last = self.items[-1][1] if self.items else 1
            raise BvhError(f"{self.source}:{last}: unexpected end of HIERARCHY (file truncated?)")
        return self.items[self.pos]

    def next(self) -> tuple[str, int]:
        tok = self.peek()
        self.pos += 1
        return tok

    def expect(self, word: str) -> int:
        tok, ln = self.next()
        if tok.upper() != word.upper():
            raise BvhError(f"{self.source}:{ln}: expected {word!r}, found {tok!r}")
        return ln

    def number(self, what: str) -> float:
        tok, ln = self.next()
        try:
            v = float(tok)
        except ValueError:
            raise BvhError(f"{self.source}:{ln}: {what}: expected a number, found {tok!r}") from None
        if not math.isfinite(v):
            raise BvhError(f"{self.source}:{ln}: {what}: non-finite value {tok!r}")
        return v


def read_bvh(path: str | Path) -> BvhMotion:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise BvhError(f"{path}: cannot read: {exc}") from None
    return parse_bvh(text, source=str(path))


def parse_bvh(text: str, source: str = "<memory>") -> BvhMotion:
    tk = _Tokens(text, source)
    if not tk.items:
        raise BvhError(f"{source}:1: empty file")
    tk.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    names: set[str] = set()

    def parse_joint(parent: int, keyword_line: int) -> None:
        name, ln = tk.next()
        if name in ("{", "}"):
            raise BvhError(f"{source}:{ln}: joint without a name")
        if name in names:
            raise BvhError(f"{source}:{ln}: duplicate joint name {name!r}")
        names.add(name)
        tk.expect("{")
        tk.expect("OFFSET")
        off = np.array([tk.number(f"joint {name} OFFSET") for _ in range(3)])
        tk.expect("CHANNELS")
        n_tok, n_ln = tk.next()
        try:
            n = int(n_tok)
        except ValueError:
            raise BvhError(f"{source}:{n_ln}: joint {name}: channel count must be an integer, found {n_tok!r}") from None
        if n < 0 or n > 6:
            raise BvhError(f"{source}:{n_ln}: joint {name}: channel count {n} (expected 0..6)")
        chans = []
        for _ in range(n):
            c, c_ln = tk.next()
            canon = next((a for a in _ALL_CHANNELS if a.lower() == c.lower()), None)
            if canon is None:
                raise BvhError(f"{source}:{c_ln}: joint {name}: unknown channel {c!r} "
                               f"(CHANNELS declares {n}; valid names {', '.join(_ALL_CHANNELS)})")
            if canon in chans:
                raise BvhError(f"{source}:{c_ln}: joint {name}: channel {canon} listed twice")
            chans.append(canon)
        me = len(joints)
        joints.append(BvhJoint(name, parent, off, tuple(chans), line=keyword_line))
        while True:
            tok, t_ln = tk.next()
            up = tok.upper()
            if tok == "}":
                return
            if up == "JOINT":
                parse_joint(me, t_ln)
            elif up == "END":
                tk.expect("Site")
                tk.expect("{")
                tk.expect("OFFSET")
                joints[me].end_site = np.array([tk.number(f"joint {name} End Site OFFSET") for _ in range(3)])
                tk.expect("}")
            else:
                raise BvhError(f"{source}:{t_ln}: joint {name}: expected JOINT, End Site or '}}', found {tok!r}")

    while tk.pos < len(tk.items):
        tok, ln = tk.next()
        if tok.upper() != "ROOT":
            raise BvhError(f"{source}:{ln}: expected ROOT, found {tok!r}")
        parse_joint(-1, ln)
    if not joints:
        raise BvhError(f"{source}: no joints in HIERARCHY")
    if tk.motion_line is None:
        raise BvhError(f"{source}:{len(tk.lines)}: no MOTION section (file truncated?)")

    lines = tk.lines
    i = tk.motion_line  # index of the line after MOTION (0-based)

    def header(key: str) -> tuple[str, int]:
        nonlocal i
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise BvhError(f"{source}:{i}: missing {key!r} line after MOTION (file truncated?)")
        line = lines[i]
        if not line.strip().lower().startswith(key.lower()):
            raise BvhError(f"{source}:{i + 1}: expected {key!r}, found {line.strip()[:40]!r}")
        i += 1
        return line.split(":", 1)[1].strip(), i

    n_txt, n_ln = header("Frames:")
    try:
        n_frames = int(n_txt)
    except ValueError:
        raise BvhError(f"{source}:{n_ln}: Frames: expected an integer, found {n_txt!r}") from None
    ft_txt, ft_ln = header("Frame Time:")
    try:
        frame_time = float(ft_txt)
    except ValueError:
        raise BvhError(f"{source}:{ft_ln}: Frame Time: expected a number, found {ft_txt!r}") from None
    if not (frame_time > 0 and math.isfinite(frame_time)):
        raise BvhError(f"{source}:{ft_ln}: Frame Time must be positive, found {ft_txt!r}")

    n_ch = sum(len(j.channels) for j in joints)
    starts = np.cumsum([0] + [len(j.channels) for j in joints])
    rows = []
    first_data = i
    for ln0 in range(i, len(lines)):
        line = lines[ln0]
        if not line.strip():
            continue
        vals = line.split()
        if len(vals) != n_ch:
            raise BvhError(f"{source}:{ln0 + 1}: frame {len(rows)}: {len(vals)} values, hierarchy declares {n_ch} channels")
        try:
            row = np.array(vals, dtype=np.float64)
        except ValueError:
            bad = next(v for v in vals if not _is_float(v))
            raise BvhError(f"{source}:{ln0 + 1}: frame {len(rows)}: not a number: {bad!r}") from None
        if not np.all(np.isfinite(row)):
            col = int(np.flatnonzero(~np.isfinite(row))[0])
            ji = int(np.searchsorted(starts, col, side="right") - 1)
            chan = joints[ji].channels[col - starts[ji]]
            raise BvhError(f"{source}:{ln0 + 1}: frame {len(rows)}: joint {joints[ji].name} {chan} = {vals[col]!r} (non-finite)")
        rows.append(row)
    if len(rows) != n_frames:
        where = first_data + 1 if not rows else len(lines)
        raise BvhError(f"{source}:{where}: Frames: {n_frames} declared, {len(rows)} found (file truncated?)")
    if n_frames == 0:
        raise BvhError(f"{source}:{n_ln}: no frames")
    frames = np.stack(rows) if rows else np.zeros((0, n_ch))
    return BvhMotion(joints, frame_time, frames, source=source)


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# --- writing -------------------------------------------------------------------------------

def write_bvh(path: str | Path, motion: BvhMotion, *, precision: int = 6) -> Path:
    """Write ``motion`` as BVH text (tabs for indentation, one frame per line)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not np.all(np.isfinite(motion.frames)):
        t, c = np.argwhere(~np.isfinite(motion.frames))[0]
        raise BvhError(f"{path}: refusing to write non-finite value at frame {t}, column {c}")
    children: dict[int, list[int]] = {i: [] for i in range(len(motion.joints))}
    roots = []
    for i, j in enumerate(motion.joints):
        (roots if j.parent < 0 else children[j.parent]).append(i)
    order = []
    out: list[str] = ["HIERARCHY"]
    fmt = f"{{:.{precision}f}}"

    def num(v: float) -> str:
        s = fmt.format(float(v))
        return "0" if s.strip("-0.") == "" else s.rstrip("0").rstrip(".")

    def emit(i: int, depth: int) -> None:
        j = motion.joints[i]
        order.append(i)
        ind = "\t" * depth
        out.append(f"{ind}{'ROOT' if j.parent < 0 else 'JOINT'} {j.name}")
        out.append(f"{ind}{{")
        out.append(f"{ind}\tOFFSET {' '.join(num(v) for v in j.offset)}")
        out.append(f"{ind}\tCHANNELS {len(j.channels)}{''.join(' ' + c for c in j.channels)}")
        for c in children[i]:
            emit(c, depth + 1)
        if j.end_site is not None:
            out.append(f"{ind}\tEnd Site")
            out.append(f"{ind}\t{{")
            out.append(f"{ind}\t\tOFFSET {' '.join(num(v) for v in j.end_site)}")
            out.append(f"{ind}\t}}")
        out.append(f"{ind}}}")

    for r in roots:
        emit(r, 0)
    # columns in the written (depth-first) order
    cols = np.concatenate([np.arange(motion.channel_start[i], motion.channel_start[i] + len(motion.joints[i].channels))
                           for i in order]).astype(np.int64)
    data = motion.frames[:, cols]
    out.append("MOTION")
    out.append(f"Frames: {data.shape[0]}")
    out.append(f"Frame Time: {motion.frame_time:.8f}")
    for row in data:
        out.append(" ".join(num(v) for v in row))
    path.write_text("\n".join(out) + "\n")
    return path
