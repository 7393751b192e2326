"""Per-frame cost of the causal encoder (onnxruntime, one thread) and of Kin (with and without it).

    python bench/encoder.py                         # policies/encoder, 600 frames of a procedural walk
    python bench/encoder.py --encoder DIR --frames 1000 --json out.json

Prints a Markdown table (docs/encoder.md holds the measured one): median and 90th-percentile
milliseconds per frame of ``CausalEncoder.step`` (input building + ONNX step), ``Kin`` from BlazePose
world landmarks (IK) and ``Kin`` from encoder outputs.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from physhmr.runtime import synthetic_view as sv
from physhmr.runtime.kin import KinematicEstimator
from physhmr.sim import procedural

REPO = Path(__file__).resolve().parents[1]


def _time(fn, n):
    ts = []
    for t in range(n):
        t0 = time.perf_counter()
        fn(t)
        ts.append((time.perf_counter() - t0) * 1e3)
    ts = np.array(ts[10:])
    return float(np.median(ts)), float(np.percentile(ts, 90))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--encoder", default=str(REPO / "policies" / "encoder"))
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    clip = procedural.walk(a.frames / 30.0)
    K = sv.intrinsics_matrix(1280, 720, 60.0)
    T = sv.camera_from_placement(6.0, 1.4, 0.3, 8.0, clip.root_pos[len(clip) // 2, :2])
    v = sv.view_sites(clip.site_pos, K, T, (1280, 720))
    poses = [SimpleNamespace(found=True, landmarks_px=v.landmarks_px[t], confidence=v.confidence[t], world=v.world[t])
             for t in range(len(clip))]
    cam = SimpleNamespace(K=K, T_hat_c2w=T)
    rows = []
    kin = KinematicEstimator(cam)
    rows.append(("Kin (IK from world landmarks)",) + _time(lambda t: kin.update(poses[t], t / 30.0), len(poses)))
    enc_path = Path(a.encoder)
    if (enc_path / "encoder.onnx").is_file():
        from physhmr.runtime.encoder import CausalEncoder

        enc = CausalEncoder(enc_path, threads=1)
        outs = []
        rows.append(("CausalEncoder.step (1 thread)",) +
                    _time(lambda t: outs.append(enc.step(poses[t], K, 1 / 30.0)), len(poses)))
        kin2 = KinematicEstimator(cam)
        rows.append(("Kin from encoder outputs",) + _time(lambda t: kin2.update(poses[t], t / 30.0, outs[t]), len(poses)))
    print("| stage | median ms/frame | p90 ms/frame |\n|---|---:|---:|")
    for name, med, p90 in rows:
        print(f"| {name} | {med:.3f} | {p90:.3f} |")
    if a.json:
        Path(a.json).write_text(json.dumps([dict(stage=r[0], median_ms=r[1], p90_ms=r[2]) for r in rows], indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
