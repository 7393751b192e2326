"""ShadowSim throughput: control steps/s for 1 env and a batch of 64 on 1 and 2 threads, beside the
raw ``mujoco.rollout`` rate of the same model, threads and substeps (open-loop controls).

    python bench/sim.py [--seconds 3] [--markdown]

Each configuration alternates ours/raw in several rounds and reports medians, so a noisy shared
machine affects both sides alike; the ratio column is what the target (>= 85 %) refers to.
"""

from __future__ import annotations

import argparse
import statistics
import time

import mujoco
import mujoco.rollout
import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import build_model
from physhmr.sim.physics_spec import PHYSICS_SPEC
from physhmr.sim.shadow import VecShadowSim


def _targets(rng, n, steps):
    return rng.uniform(-0.3, 0.3, (steps, n, sk.NUM_HINGES))


def ours(n, nthread, seconds, rng):
    sim = VecShadowSim(n, nthread=nthread)
    sim.reset(None, [0, 0, sk.standing_height()], [1, 0, 0, 0], np.zeros(sk.NUM_HINGES))
    tg = _targets(rng, n, 64)
    steps = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sim.step(tg[steps % 64])
        # what a training env reads every step
        _ = sim.body_pos, sim.body_quat, sim.body_vel, sim.body_angvel
        steps += 1
        if steps % 15 == 0:  # keep it upright-ish: periodic resets as an env would
            sim.reset(None, [0, 0, sk.standing_height()], [1, 0, 0, 0], np.zeros(sk.NUM_HINGES))
    return steps * n / (time.perf_counter() - t0)


def raw(n, nthread, seconds, rng):
    model = build_model()
    nsub = PHYSICS_SPEC.steps_per_control
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    d0 = mujoco.MjData(model)
    mujoco.mj_forward(model, d0)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, d0, state, spec)
    init = np.tile(state, (n, 1))
    chunk = 15
    ctrl = np.repeat(_targets(rng, n, chunk).transpose(1, 0, 2), nsub, axis=1)  # (n, chunk*nsub, nu)
    steps = 0
    with mujoco.rollout.Rollout(nthread=nthread) as r:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            r.rollout(model, datas, init, ctrl, nstep=chunk * nsub)
            steps += chunk
    return steps * n / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for n, nthread in ((1, 1), (64, 1), (64, 2)):
        a, b = [], []
        for _ in range(args.rounds):
            a.append(ours(n, nthread, args.seconds, rng))
            b.append(raw(n, nthread, args.seconds, rng))
        ma, mb = statistics.median(a), statistics.median(b)
        rows.append((n, nthread, ma, mb, ma / mb))
    print(f"physics: {PHYSICS_SPEC.substeps} substeps of {PHYSICS_SPEC.timestep * 1e3:.3f} ms per 1/60 s tick, "
          f"{PHYSICS_SPEC.steps_per_control} mj_step per control step, {PHYSICS_SPEC.integrator}")
    print("| envs | threads | ShadowSim control steps/s | raw rollout control steps/s | ratio |")
    print("|---:|---:|---:|---:|---:|")
    for n, t, ma, mb, r in rows:
        print(f"| {n} | {t} | {ma:,.0f} | {mb:,.0f} | {r:.2f} |")


if __name__ == "__main__":
    main()
