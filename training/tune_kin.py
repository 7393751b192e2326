"""Tune Kin's smoothing and floor parameters on the validation split (never the test split).

Validation clips: the encoder's validation names (a hashed share of the train split, see
``training/encoder.split_names``), cut into 100-frame clips, seen through cameras of ``VAL_SEED`` with
the fitted noise.  Objective (lower is better, all in mm or mm/frame):
``MPJPE + WA-MPJPE + 2 * FS`` averaged over the clips — accuracy with the foot sliding that
smoothing exists to remove.  Coordinate descent over a small grid per parameter, a few sweeps.
The result is written to ``runtime/configs/kin.toml``, with the objective before and after.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from physhmr.runtime.kin import DEFAULT_CONFIG_PATH, KinConfig
from physhmr.sim import metrics as M

from .bench_quality import Context, kin_method

VAL_SEED = 4242
GRID = {
    "pos_accel_std": [0.75, 1.5, 3.0],
    "pos_depth_rel": [0.015, 0.03, 0.06],
    "floor_weight": [0.3, 1.0, 3.0],
    "contact_lock": [0.0, 0.5, 0.8],
    "smooth_min_cutoff_hz": [1.0, 2.0, 4.0, 8.0],
    "smooth_beta": [0.0, 0.3, 1.0],
}
# the orientation/hinge smoothing of IK mode has its own fields
IK_NAMES = {"smooth_min_cutoff_hz": "ik_smooth_min_cutoff_hz", "smooth_beta": "ik_smooth_beta"}


def objective(cfg: KinConfig, streams, clips, use_encoder: bool = False, encoder_path=None) -> float:
    run = kin_method(Context(30.0, encoder_path, cfg), use_encoder)
    vals = []
    for st, clip in zip(streams, clips):
        m = M.clip_metrics(run(st), clip.body_pos, clip.fps)
        vals.append(m["mpjpe"] + m["wa_mpjpe"] + 2.0 * m["fs"])
    return float(np.mean(vals))


def tune(clips, base: KinConfig | None = None, sweeps: int = 2, say=print, **kw) -> tuple[KinConfig, float, float]:
    from .noise_model import NoiseModel
    from .synthetic import Noise, make_stream

    noise = Noise(model=NoiseModel.load())
    streams = [make_stream(c, np.random.default_rng([VAL_SEED, i]), noise=noise) for i, c in enumerate(clips)]
    cfg = dataclasses.replace(base or KinConfig())
    best = start = objective(cfg, streams, clips, **kw)
    say(f"start objective {start:.1f}")
    use_encoder = kw.get("use_encoder", False)
    for s in range(sweeps):
        for name, values in GRID.items():
            name = name if use_encoder else IK_NAMES.get(name, name)
            for v in values:
                if v == getattr(cfg, name):
                    continue
                trial = dataclasses.replace(cfg, **{name: v})
                o = objective(trial, streams, clips, **kw)
                if o < best:
                    best, cfg = o, trial
                    say(f"sweep {s}: {name} = {v} -> {o:.1f}")
    return cfg, start, best


def write_config(cfg: KinConfig, path: Path, note: str) -> Path:
    lines = ["# Kin (runtime/kin.py) configuration, tuned by `physhmr encoder tune-kin` on the validation split.",
             f"# {note}", "[kin]"]
    for k, v in cfg.to_dict().items():
        lines.append(f"{k} = {v!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


__all__ = ["tune", "objective", "write_config", "DEFAULT_CONFIG_PATH", "VAL_SEED"]
