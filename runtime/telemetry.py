"""Telemetry: per-stage latency, frame age, drops, overruns, and the live plausibility meter.

``--telemetry run.jsonl`` writes one JSON object per tick::

    {"tick": 12, "t": 0.4, "frame": 12, "age_ms": 31.2, "person": true, "mode": "track",
     "lat_ms": {"pose": 18.1, "camera": 0.0, "kin": 0.4, "policy": 0.3, "sim": 0.6, "render": 0.0,
                "output": 0.2, "tick": 1.6},
     "drops": {"capture": 0, "pose": 0, "render": 0}, "overruns": 0, "skipped": 0, "resets": 0,
     "plaus": {"fs_mm": 0.8, "hv_mm2": 0.4, "pen_mm": 0.0}, "flags": []}

and a final ``{"summary": {...}}`` line (also printed at exit): p50/p99 of each stage, capture ->
command latency, ticks, drops, overruns, skipped and reset ticks, mean plausibility.

The plausibility meter uses ``sim/metrics.py`` over a sliding window of the avatar's own feet
(ankle and toe bodies), heights taken relative to each body's standing height: foot sliding (mm/frame
of horizontal motion while a foot is in contact — DESIGN.md's rule, < 5 cm up and < 1 cm/frame, applied
to the avatar's own feet since live runs have no ground truth), foot height variance (mm²), ground
penetration (mm).
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np

from physhmr.sim import metrics
from physhmr.sim import skeleton as sk

FOOT_IDS = np.array([sk.BODY_INDEX[b] for b in sk.FOOT_BODIES])


def _standing_foot_heights() -> np.ndarray:
    from physhmr.sim.motion import kinematics
    bpos, _, _ = kinematics()(np.array([[0.0, 0.0, sk.standing_height()]]), np.array([[1.0, 0, 0, 0]]),
                              np.zeros((1, sk.NUM_HINGES)))
    return bpos[0, FOOT_IDS, 2]


class PlausibilityMeter:
    """Sliding-window FS / HV / penetration of the avatar's feet (``window`` ticks)."""

    def __init__(self, window: int = 60, contact_margin: float = 0.05, contact_speed: float = 0.01):
        self.window = window
        self.contact_speed = contact_speed
        self.feet: deque[np.ndarray] = deque(maxlen=window)
        self.rest = _standing_foot_heights()
        self.margin = contact_margin
        self.last: dict = {}
        self._sums = {"fs_mm": 0.0, "hv_mm2": 0.0, "pen_mm": 0.0}
        self._n = 0

    def reset(self) -> None:
        self.feet.clear()

    def update(self, body_pos: np.ndarray) -> dict:
        self.feet.append(np.asarray(body_pos, np.float64)[FOOT_IDS].copy())
        if len(self.feet) < 3:
            return {"fs_mm": None, "hv_mm2": None, "pen_mm": None}
        f = np.stack(self.feet)
        # floor reference: heights relative to each foot body's standing height
        rel = f.copy()
        rel[..., 2] -= self.rest
        contact = metrics.contact_mask(rel, height=self.margin, speed=self.contact_speed)
        out = {"fs_mm": round(metrics.foot_sliding(f, contact), 3),
               "hv_mm2": round(metrics.foot_height_variance(rel), 3),
               "pen_mm": round(metrics.penetration(rel), 3)}
        self.last = out
        self._n += 1
        for k in self._sums:
            self._sums[k] += out[k]
        return out

    def summary(self) -> dict:
        """Means over the run of the sliding-window values."""
        if not self._n:
            return {}
        return {k: v / self._n for k, v in self._sums.items()}


class LatencyStats:
    """Per-stage latency (ms) in constant memory: a log-spaced histogram (percentiles within 1 %),
    the last value and a ring of recent values (status line), per stage."""

    EDGES = np.logspace(-3, 5, 1601)  # 1 µs .. 100 s

    def __init__(self, recent: int = 256):
        self.hist: dict[str, np.ndarray] = {}
        self.last: dict[str, float] = {}
        self.recent_values: dict[str, deque] = {}
        self.sums: dict[str, float] = {}
        self._recent = recent

    def add(self, stage: str, ms: float) -> None:
        ms = float(ms)
        h = self.hist.get(stage)
        if h is None:
            h = self.hist[stage] = np.zeros(len(self.EDGES) + 1, np.int64)
            self.recent_values[stage] = deque(maxlen=self._recent)
            self.sums[stage] = 0.0
        h[int(np.searchsorted(self.EDGES, ms))] += 1
        self.last[stage] = ms
        self.recent_values[stage].append(ms)
        self.sums[stage] += ms

    def count(self, stage: str) -> int:
        h = self.hist.get(stage)
        return int(h.sum()) if h is not None else 0

    def percentile(self, stage: str, q: float) -> float:
        h = self.hist.get(stage)
        if h is None or not h.sum():
            return float("nan")
        cum = np.cumsum(h)
        k = int(np.searchsorted(cum, q / 100.0 * cum[-1]))
        e = self.EDGES
        lo = e[k - 1] if k > 0 else 0.0
        hi = e[k] if k < len(e) else e[-1]
        return float(np.sqrt(lo * hi)) if lo > 0 else float(hi)

    def percentiles(self, stage: str, qs=(50, 99)) -> dict[str, float]:
        n = self.count(stage)
        if not n:
            return {}
        return {f"p{q}": round(self.percentile(stage, q), 3) for q in qs} | {
            "mean": round(self.sums[stage] / n, 3), "n": n}

    def recent(self, stage: str, q: float = 50) -> float:
        v = self.recent_values.get(stage)
        return float(np.percentile(np.asarray(v), q)) if v else float("nan")

    def table(self) -> dict[str, dict[str, float]]:
        return {k: self.percentiles(k) for k in self.hist}


class TelemetryWriter:
    """JSON lines, flushed every ``flush_every`` lines (and at close)."""

    def __init__(self, path: str | Path, flush_every: int = 30):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "w")
        self._n = 0
        self.flush_every = flush_every

    def write(self, obj: dict) -> None:
        self._f.write(json.dumps(obj, default=_json_default) + "\n")
        self._n += 1
        if self._n % self.flush_every == 0:
            self._f.flush()

    def close(self, summary: dict | None = None) -> None:
        if self._f.closed:
            return
        if summary is not None:
            self.write({"summary": summary})
        self._f.close()


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
