"""Teacher-training throughput: (control steps/s × mj_step per control step, during training incl. PPO
updates) ÷ raw ``mj_step`` rate of the same model on the same threads; time per PPO update; peak RSS.

    python bench/teacher.py [--rounds 4] [--iters 3] [--envs N] [--library data/bandai_lib.npz]
                            [--config configs/teacher.toml] [--set ppo.critic_bf16=false]

Uses the walk clips of the library when it exists, else procedural clips (sim/procedural.py).
Training and the raw rate alternate in ``--rounds`` rounds (``--iters`` training iterations, then the raw
rate for ``--raw-seconds``), so a noisy shared machine affects both sides alike; the ratio is the median of
the per-round ratios, the other columns medians over rounds.
"""

from __future__ import annotations

import argparse
import importlib.util
import resource
import tempfile
from pathlib import Path

import numpy as np

from physhmr.sim.physics_spec import PHYSICS_SPEC


def _bench_sim():
    """bench/sim.py as a module: its ``raw`` is the one raw-rollout measurement both benchmarks use."""
    spec = importlib.util.spec_from_file_location("physhmr_bench_sim", Path(__file__).with_name("sim.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--iters", type=int, default=3, help="training iterations per round")
    ap.add_argument("--raw-seconds", type=float, default=1.5, help="raw-rate measurement per round")
    ap.add_argument("--envs", type=int, default=None, help="default: configs/teacher.toml's env.num_envs")
    ap.add_argument("--library", default="data/bandai_lib.npz")
    ap.add_argument("--config", default="configs/teacher.toml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override as for `physhmr train` (e.g. ppo.critic_bf16=false)")
    args = ap.parse_args(argv)
    from physhmr.training.config import load_config, parse_overrides
    from physhmr.training.reference import ReferenceBank
    from physhmr.training.runner import TeacherRunner, resolve
    sim = _bench_sim()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        over = parse_overrides(args.set)
        if args.envs:
            over.setdefault("env", {})["num_envs"] = args.envs
        # full PPO updates from the first iteration (a fresh run's first ppo.critic_warmup_iters iterations
        # update only the critic: before session 11 they were most of what this benchmark timed)
        over.setdefault("ppo", {}).setdefault("critic_warmup_iters", 0)
        over.setdefault("run", {}).update({"out_dir": tmp, "library": args.library, "clip_filter": ["walk"],
                                           "total_steps": 10 ** 12})
        cfg = load_config(args.config if resolve(args.config).is_file() else None, over)
        bank = None
        if not resolve(args.library).is_file():
            from physhmr.sim import procedural
            bank = ReferenceBank.from_clips([procedural.walk(), procedural.wave()])
        r = TeacherRunner(cfg, bank=bank, quiet=True)
        r.iterate()  # warm-up (allocations, first normaliser statistics)
        per_round = []
        for _ in range(args.rounds):
            rows = [r.iterate() for _ in range(args.iters)]
            sps = len(rows) * cfg.ppo.horizon * cfg.env.num_envs / sum(x["rollout_s"] + x["update_s"] for x in rows)
            raw = sim.raw(cfg.env.num_envs, cfg.env.nthread, args.raw_seconds, rng) * PHYSICS_SPEC.steps_per_control
            per_round.append((sps, raw, sps * PHYSICS_SPEC.steps_per_control / raw,
                              float(np.median([x["rollout_s"] for x in rows])), float(np.median([x["update_s"] for x in rows]))))
    sps, raw, ratio, roll, upd = (float(np.median(c)) for c in zip(*per_round))
    lo, hi = min(x[2] for x in per_round), max(x[2] for x in per_round)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"| envs | threads | training control steps/s | mj_step/s in training | raw mj_step/s | ratio (range over {args.rounds} rounds) | rollout s/iter | PPO update s/iter | peak RSS MB |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {cfg.env.num_envs} | {cfg.env.nthread} | {sps:,.0f} | {sps * PHYSICS_SPEC.steps_per_control:,.0f} | {raw:,.0f} | "
          f"{ratio:.2f} ({lo:.2f}-{hi:.2f}) | {roll:.2f} | {upd:.2f} | {rss:,.0f} |")


if __name__ == "__main__":
    main()
