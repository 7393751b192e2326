"""Training-curve plots (matplotlib, Agg)."""

from __future__ import annotations

import csv
from pathlib import Path


def _read(log: str | Path) -> dict[str, list[float]]:
    cols: dict[str, list[float]] = {}
    with open(log, newline="") as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                try:
                    cols.setdefault(k, []).append(float(v))
                except (TypeError, ValueError):
                    cols.setdefault(k, []).append(float("nan"))
    if not cols:
        raise ValueError(f"{log}: empty training log")
    return cols


def plot_training_log(log: str | Path, out: str | Path | None = None) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    log = Path(log)
    if not log.is_file():
        raise FileNotFoundError(f"training log not found: {log}")
    c = _read(log)
    x = [s / 1e6 for s in c["steps"]]
    panels = [
        ("reward per step", [k for k in c if k.startswith("reward/")]),
        ("episode", ["episode/length"]),
        ("success / curriculum gate / stage / rest starts failed",
         ["episode/success", "curriculum/success", "stage", "episode/rest_failed"]),
        ("throughput (steps/s)", ["steps_per_s"]),
    ]
    if "distill/rmse_rad" in c:  # the student's log
        panels[2] = ("distillation: rmse to the teacher (rad), β", ["distill/rmse_rad", "distill/rmse_prefail_rad",
                     "distill/rmse_other_rad", "beta", "episode/success"])
        panels[3] = ("AMP discriminator", ["amp/d_real", "amp/d_fake"])
    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for ax, (title, keys) in zip(axes.ravel(), panels):
        for k in keys:
            if k in c:
                ax.plot(x, c[k], label=k, lw=1)
        ax.set_title(title)
        ax.set_xlabel("control steps (M)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"training: {log.parent.name}")
    fig.tight_layout()
    out = Path(out) if out else log.with_suffix(".png")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
