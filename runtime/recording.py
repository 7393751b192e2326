"""Run recordings (``--record run.npz``): written incrementally, readable after a crash.

A recording is a zip file that ``numpy.load`` opens like any ``.npz``.  Its members are

* ``meta.npy`` — a 0-d string: JSON header (format, version, fps, source, mode, bundle, fields);
* ``rows.<chunk>.npy`` — one member per chunk (``chunk`` = 00000, 00001, ...): a structured array
  with one named field per entry of :data:`FIELDS` (``np.load(path)["rows.00000"]["qpos"]``);
* ``summary.npy`` — JSON summary, written when the run closes cleanly.

One member per chunk keeps the zip directory small (600 entries for 10 minutes), so appending stays
cheap and memory stays flat however long the run.

Rows are buffered and flushed as a new chunk at least every ``flush_s`` seconds of simulated time
(1 s by default): the zip is reopened in append mode, the chunk's members written, the central
directory rewritten and the file fsynced (with ``background=True``, as the real-time loop uses it, by a
writer thread: the fsync then never holds up a tick).  A crash or an unplugged camera therefore loses at
most the unflushed second (and the chunk being written).  Should the process die while a chunk is being appended (the central
directory is then partly overwritten), :func:`load_recording` falls back to scanning the local
file headers, which recovers every chunk written completely before.

Per-tick fields (T rows): see :data:`FIELDS`.
"""

from __future__ import annotations

import io
import json
import os
import queue
import struct
import threading
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import NQ

FORMAT = "physhmr.run"
VERSION = 1

# name -> (per-row shape, dtype)
FIELDS: dict[str, tuple[tuple[int, ...], str]] = {
    "tick": ((), "int64"),              # control tick index (sim time = tick / fps)
    "frame_index": ((), "int64"),       # source frame used by this tick
    "frame_time": ((), "float64"),      # its capture timestamp (s, stream time)
    "new_frame": ((), "bool"),          # a new pose result arrived for this tick
    "qpos": ((NQ,), "float64"),         # avatar qpos as output (after any reset blend)
    "body_pos": ((sk.NUM_BODIES, 3), "float64"),
    "body_quat": ((sk.NUM_BODIES, 4), "float64"),
    "site_pos": ((len(sk.SITE_NAMES), 3), "float32"),
    "pose_found": ((), "bool"),         # the pose stage found a person
    "keypoints_px": ((33, 2), "float32"),
    "keypoints_conf": ((33,), "float32"),
    "keypoints_world": ((33, 3), "float32"),
    "person": ((), "bool"),             # the loop tracked a person this tick (pose + Kin valid)
    "kin_root_pos": ((3,), "float64"),
    "kin_root_quat": ((4,), "float64"),
    "kin_hinges": ((sk.NUM_HINGES,), "float64"),
    "mode": ((), "int8"),               # MODE_CODES
    "flags": ((), "uint16"),            # FLAG_* bits
    "camera_K": ((3, 3), "float64"),    # NaN until the camera model is ready
    "camera_T": ((4, 4), "float64"),    # T̂_c2w (humanoid units)
    "image_size": ((2,), "int32"),      # width, height of the source frame
}

ROW_DTYPE = np.dtype([(k, d, s) for k, (s, d) in FIELDS.items()])

MODE_CODES = {"kinematic": 0, "track": 1, "v2a": 2, "standing": 3}
FLAG_NAN_SKIPPED = 1       # a model output was non-finite: tick skipped, avatar held
FLAG_RESET = 2             # fall / divergence: avatar teleported to the Kin pose
FLAG_NO_PERSON = 4         # recovery: standing reference
FLAG_BLENDING = 8          # output blended after a reset
FLAG_CAMERA_PENDING = 16   # static camera estimate not ready yet
FLAG_DIVERGED = 32         # MuJoCo reported an unstable step
FLAG_MOVING_START = 64     # the moving start: re-placed at the Kin pose with Kin's velocities
FLAG_FALLING = 128         # the reset came from the early fall test (head far below Kin's: stages.FallWatch)
FLAG_NAMES = {FLAG_NAN_SKIPPED: "nan_skipped", FLAG_RESET: "reset", FLAG_NO_PERSON: "no_person",
              FLAG_BLENDING: "blending", FLAG_CAMERA_PENDING: "camera_pending", FLAG_DIVERGED: "diverged",
              FLAG_MOVING_START: "moving_start", FLAG_FALLING: "falling"}


class RecordingError(ValueError):
    """A file that is not a readable physhmr run recording (the message names the file)."""


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


class Recorder:
    """Appends per-tick rows; flushes a chunk every ``flush_s`` of simulated time and on close."""

    def __init__(self, path: str | Path, meta: dict, fps: float = 30.0, flush_s: float = 1.0,
                 background: bool = False):
        self.path = Path(path)
        if self.path.suffix.lower() != ".npz":
            raise RecordingError(f"{self.path}: a recording must end in .npz")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_rows = max(1, int(round(flush_s * fps)))
        self.meta = {"format": FORMAT, "version": VERSION, "fps": fps,
                     "fields": {k: [list(s), d] for k, (s, d) in FIELDS.items()},
                     "modes": MODE_CODES, "flags": {str(k): v for k, v in FLAG_NAMES.items()},
                     "body_names": list(sk.BODY_NAMES), "site_names": list(sk.SITE_NAMES), **meta}
        self._rows: dict[str, list] = {k: [] for k in FIELDS}
        self.chunks = 0
        self.rows = 0
        self.closed = False
        if self.path.exists():
            self.path.unlink()
        with zipfile.ZipFile(self.path, "w", zipfile.ZIP_STORED) as zf:
            zf.writestr("meta.npy", _npy_bytes(np.array(json.dumps(self.meta))))
        self._sync()
        self._queue: queue.Queue | None = None
        self._error: BaseException | None = None
        if background:
            self._queue = queue.Queue()
            self._writer = threading.Thread(target=self._write_loop, name="physhmr-recorder", daemon=True)
            self._writer.start()

    def _sync(self) -> None:
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def append(self, **row) -> None:
        if self.closed:
            raise RecordingError(f"{self.path}: recording already closed")
        missing = set(FIELDS) - set(row)
        extra = set(row) - set(FIELDS)
        if missing or extra:
            raise RecordingError(f"recording row: missing {sorted(missing)}, unknown {sorted(extra)}")
        for k, (shape, dtype) in FIELDS.items():
            v = np.asarray(row[k], dtype=dtype)
            if v.shape != shape:
                raise RecordingError(f"recording field {k!r}: shape {v.shape}, expected {shape}")
            self._rows[k].append(v)
        self.rows += 1
        if len(self._rows["tick"]) >= self.flush_rows:
            self.flush()

    def flush(self) -> None:
        self._raise()
        if not self._rows["tick"]:
            return
        rows = np.zeros(len(self._rows["tick"]), ROW_DTYPE)
        for k in FIELDS:
            rows[k] = np.stack(self._rows[k])
        chunk = self.chunks
        self.chunks += 1
        self._rows = {k: [] for k in FIELDS}
        if self._queue is not None:
            self._queue.put((chunk, rows))
        else:
            self._write_chunk(chunk, rows)

    def _write_chunk(self, chunk: int, rows: np.ndarray) -> None:
        with zipfile.ZipFile(self.path, "a", zipfile.ZIP_STORED) as zf:
            zf.writestr(f"rows.{chunk:05d}.npy", _npy_bytes(rows))
        self._sync()

    def _write_loop(self) -> None:
        while True:
            job = self._queue.get()
            try:
                if job is None:
                    return
                if self._error is None:
                    self._write_chunk(*job)
            except BaseException as exc:  # raised in the loop's thread at the next flush / close
                self._error = exc
            finally:
                self._queue.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            raise RecordingError(f"{self.path}: writing a chunk failed: {err}") from err

    def drain(self) -> None:
        """Wait until every flushed chunk is on disk (background mode)."""
        if self._queue is not None:
            self._queue.join()
        self._raise()

    def close(self, summary: dict | None = None) -> None:
        if self.closed:
            return
        self.flush()
        if self._queue is not None:
            self._queue.put(None)
            self._writer.join()
            self._queue = None
            self._raise()
        with zipfile.ZipFile(self.path, "a", zipfile.ZIP_STORED) as zf:
            zf.writestr("summary.npy", _npy_bytes(np.array(json.dumps(summary or {}, default=float))))
        self._sync()
        self.closed = True


@dataclass
class Recording:
    path: Path
    meta: dict
    data: dict[str, np.ndarray]
    summary: dict | None
    """None when the run did not close cleanly (crash, kill): the data are what was flushed."""
    recovered: bool = False
    """True when the zip directory was damaged and the chunks were recovered by scanning."""
    chunks: int = 0
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.data["tick"]))

    @property
    def fps(self) -> float:
        return float(self.meta["fps"])

    def __getitem__(self, k: str) -> np.ndarray:
        return self.data[k]


def _scan_members(path: Path) -> dict[str, bytes]:
    """Members of a zip whose central directory is damaged, from the local file headers."""
    raw = path.read_bytes()
    out: dict[str, bytes] = {}
    i = 0
    while True:
        i = raw.find(b"PK\x03\x04", i)
        if i < 0 or i + 30 > len(raw):
            break
        (_, _, flag, method, _, _, crc, csize, usize, nlen, xlen) = struct.unpack("<IHHHHHIIIHH", raw[i:i + 30])
        name = raw[i + 30:i + 30 + nlen].decode("utf-8", "replace")
        start = i + 30 + nlen + xlen
        if method != 0 or flag & 0x08 or start + csize > len(raw):
            i += 4
            continue
        body = raw[start:start + csize]
        if zlib.crc32(body) & 0xFFFFFFFF == crc:
            out[name] = body
        i = start + csize
    return out


def load_recording(path: str | Path) -> Recording:
    """Read a recording, complete or not; errors name the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording not found: {path}")
    recovered = False
    try:
        with zipfile.ZipFile(path) as zf:
            members = {n: zf.read(n) for n in zf.namelist()}
    except (zipfile.BadZipFile, OSError, EOFError):
        members = _scan_members(path)
        recovered = True
    if "meta.npy" not in members:
        raise RecordingError(f"{path}: not a physhmr run recording (no meta.npy member)")

    def arr(b: bytes) -> np.ndarray:
        return np.lib.format.read_array(io.BytesIO(b), allow_pickle=False)

    try:
        meta = json.loads(arr(members["meta.npy"]).item())
    except (ValueError, json.JSONDecodeError) as exc:
        raise RecordingError(f"{path}: unreadable meta.npy ({exc})") from None
    if meta.get("format") != FORMAT:
        raise RecordingError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise RecordingError(f"{path}: recording version {meta.get('version')!r}, this build reads {VERSION}")
    chunk_ids = sorted(n for n in members if n.startswith("rows.") and n.endswith(".npy"))
    parts = []
    for name in chunk_ids:
        try:
            rows = arr(members[name])
        except ValueError as exc:
            raise RecordingError(f"{path}: member {name} unreadable ({exc})") from None
        missing = [k for k in FIELDS if k not in (rows.dtype.names or ())]
        if missing:
            raise RecordingError(f"{path}: member {name} lacks fields {missing}")
        parts.append(rows)
    data = {}
    for k, (shape, dtype) in FIELDS.items():
        data[k] = np.concatenate([r[k] for r in parts]).astype(dtype) if parts else np.zeros((0,) + shape, dtype)
    summary = json.loads(arr(members["summary.npy"]).item()) if "summary.npy" in members else None
    return Recording(path, meta, data, summary, recovered, len(chunk_ids))


# ---------------------------------------------------------------------------------- replay

def recorded_frames(rec: Recording) -> Iterator[int]:
    """Row indices of the ticks that consumed a new frame (what a replay feeds again)."""
    yield from np.nonzero(rec["new_frame"])[0].tolist()
