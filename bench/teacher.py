"""Teacher-training throughput: (control steps/s × mj_step per control step, during training incl. PPO
updates) ÷ raw ``mj_step`` rate of the same model on the same threads; time per PPO update; peak RSS.

    python bench/teacher.py [--iters 8] [--envs N] [--library data/bandai_lib.npz]

Uses the walk clips of the library when it exists, else procedural clips (sim/procedural.py).
Training and the raw rate are measured back to back in one run.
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


def raw_mj_step_rate(nthread: int, n: int, seconds: float = 3.0) -> float:
    """Raw ``mujoco.rollout`` mj_step/s of the same model, envs and threads (bench/sim.py's ``raw``)."""
    return _bench_sim().raw(n, nthread, seconds, np.random.default_rng(0)) * PHYSICS_SPEC.steps_per_control


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=8)
    ap.add_argument("--envs", type=int, default=None, help="default: configs/teacher.toml's env.num_envs")
    ap.add_argument("--library", default="data/bandai_lib.npz")
    args = ap.parse_args(argv)
    from physhmr.training.config import load_config
    from physhmr.training.reference import ReferenceBank
    from physhmr.training.runner import TeacherRunner, resolve
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_config("configs/teacher.toml" if resolve("configs/teacher.toml").is_file() else None,
                          {"env": {"num_envs": args.envs} if args.envs else {}, "run": {"out_dir": tmp, "library": args.library,
                                                                     "clip_filter": ["walk"], "total_steps": 10 ** 12}})
        bank = None
        if not resolve(args.library).is_file():
            from physhmr.sim import procedural
            bank = ReferenceBank.from_clips([procedural.walk(), procedural.wave()])
        r = TeacherRunner(cfg, bank=bank, quiet=True)
        r.iterate()  # warm-up (critic warm-up iteration, allocations)
        rows = [r.iterate() for _ in range(args.iters)]
    sps = sum(cfg.ppo.horizon * cfg.env.num_envs for _ in rows) / sum(x["rollout_s"] + x["update_s"] for x in rows)
    upd = float(np.median([x["update_s"] for x in rows]))
    roll = float(np.median([x["rollout_s"] for x in rows]))
    raw = raw_mj_step_rate(cfg.env.nthread, cfg.env.num_envs)
    ratio = sps * PHYSICS_SPEC.steps_per_control / raw
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"| envs | threads | training control steps/s | mj_step/s in training | raw mj_step/s | ratio | rollout s/iter | PPO update s/iter | peak RSS MB |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {cfg.env.num_envs} | {cfg.env.nthread} | {sps:,.0f} | {sps * PHYSICS_SPEC.steps_per_control:,.0f} | {raw:,.0f} | "
          f"{ratio:.2f} | {roll:.2f} | {upd:.2f} | {rss:,.0f} |")


if __name__ == "__main__":
    main()
