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
(ankle and toe bodies): foot sliding (mm/frame of horizontal motion while a foot is in contact,
contact = within 3 cm of its standing height), foot height variance (mm²), ground penetration (mm).
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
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

    def __init__(self, window: int = 60, contact_margin: float = 0.03):
        self.window = window
        self.feet: deque[np.ndarray] = deque(maxlen=window)
        self.rest = _standing_foot_heights()
        self.margin = contact_margin
        self.history: list[dict] = []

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
        contact = rel[..., 2] < self.margin
        out = {"fs_mm": round(metrics.foot_sliding(f, contact), 3),
               "hv_mm2": round(metrics.foot_height_variance(rel), 3),
               "pen_mm": round(metrics.penetration(rel), 3)}
        self.history.append(out)
        return out

    def summary(self) -> dict:
        if not self.history:
            return {}
        return {k: float(np.mean([h[k] for h in self.history])) for k in ("fs_mm", "hv_mm2", "pen_mm")}


@dataclass
class LatencyStats:
    """Per-stage latency samples (ms) and counters."""

    samples: dict[str, list[float]] = field(default_factory=dict)

    def add(self, stage: str, ms: float) -> None:
        self.samples.setdefault(stage, []).append(float(ms))

    def percentiles(self, stage: str, qs=(50, 99)) -> dict[str, float]:
        v = self.samples.get(stage)
        if not v:
            return {}
        a = np.asarray(v)
        return {f"p{q}": round(float(np.percentile(a, q)), 3) for q in qs} | {"mean": round(float(a.mean()), 3),
                                                                              "n": len(v)}

    def recent(self, stage: str, n: int = 90, q: float = 50) -> float:
        v = self.samples.get(stage)
        if not v:
            return float("nan")
        return float(np.percentile(np.asarray(v[-n:]), q))

    def table(self) -> dict[str, dict[str, float]]:
        return {k: self.percentiles(k) for k in self.samples}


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
