"""On-policy runner for the teacher: loop, logging, checkpoints, curriculum, DDP.

    physhmr train teacher --config configs/teacher.toml [--resume]
    torchrun --nproc_per_node 2 -m physhmr.training.runner --config ... (scale-out; gloo on CPU, nccl on GPU)

Checkpoint (``<out_dir>/checkpoint.pt``, written atomically every ``checkpoint_minutes`` and at
exit): model (incl. normaliser), optimiser, counters, curriculum stage, per-clip failure EMAs,
and the numpy/torch/python RNG states, so ``--resume`` continues the run where it stopped.
Log: ``<out_dir>/log.csv``, one row per iteration (reward terms, episode length, success,
steps/s, timings, memory).
"""

from __future__ import annotations

import argparse
import contextlib
from abc import ABC, abstractmethod
import csv
import os
import random
import resource
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from physhmr.sim import obs_spec, skeleton as sk

from .config import TeacherConfig, load_config, parse_overrides
from .imitation_env import ImitationEnv
from .ppo import PPO, ActorCritic, load_adam_state
from .reference import ReferenceBank

REPO_ROOT = Path(__file__).resolve().parent.parent


def shared_dir() -> Path:
    return Path(os.environ.get("PHYSHMR_SHARED", REPO_ROOT.parent / "shared"))


def resolve(path: str) -> Path:
    p = Path(path).expanduser()
    if p.is_absolute() or p.exists():
        return p
    q = REPO_ROOT / p
    return q


def default_split_file() -> Path:
    return shared_dir() / "mocap" / "bandai-namco" / "test_split.txt"


def load_training_clips(cfg: TeacherConfig):
    """Train-split clips from the library (test split removed), filtered as configured."""
    from physhmr.sim.motion import MotionLibrary, read_split_file
    lib_path = resolve(cfg.run.library)
    if not lib_path.is_file():
        raise FileNotFoundError(f"motion library not found: {lib_path} (build it with `physhmr motion import`)")
    lib = MotionLibrary.load(lib_path)
    split = Path(cfg.run.split_file) if cfg.run.split_file else default_split_file()
    test = set()
    if split.is_file():
        test = {Path(n).stem for n in read_split_file(split)}
    train = [c for c in lib if c.name not in test and Path(c.name).stem not in test]
    clips = train
    if cfg.run.clip_filter:
        pre = tuple(cfg.run.clip_filter)
        clips = [c for c in clips if str(c.meta.get("content", "")).startswith(pre)]
    if cfg.run.max_clips > 0:
        clips = clips[:cfg.run.max_clips]
    if cfg.run.mirror:
        from physhmr.sim.motion import mirrored_clips
        clips = clips + mirrored_clips(clips)
    if cfg.run.graft_arms > 0:
        from physhmr.sim.motion import grafted_clips
        clips = clips + grafted_clips(train, cfg.run.graft_arms, cfg.run.graft_bases, cfg.run.graft_donors, cfg.run.seed,
                                      sides=cfg.run.graft_sides, mirror=cfg.run.graft_mirror)
    if not clips:
        raise ValueError(f"no training clips left in {lib_path} after removing the test split and filters")
    return clips, sorted(test)


class Curriculum:
    def __init__(self, bank: ReferenceBank, stages: list[list[str]]):
        self.bank = bank
        self.stages = [s for s in stages]
        self.stage = 0
        self.iters_in_stage = 0

    def clip_ids(self) -> np.ndarray:
        prefixes = [p for st in self.stages[:self.stage + 1] for p in st]
        ids = self.bank.clip_ids_with_prefixes(prefixes) if prefixes else np.arange(self.bank.num_clips)
        if self.stage >= len(self.stages) - 1 or len(ids) == 0:
            # last stage (or contents we don't know): everything
            covered = self.bank.clip_ids_with_prefixes([p for st in self.stages for p in st])
            rest = np.setdiff1d(np.arange(self.bank.num_clips), covered)
            ids = np.union1d(ids, rest) if self.stage >= len(self.stages) - 1 else np.arange(self.bank.num_clips)
        return ids

    def maybe_advance(self, success: float, threshold: float, min_iters: int) -> bool:
        self.iters_in_stage += 1
        if self.stage < len(self.stages) - 1 and self.iters_in_stage >= min_iters and success >= threshold:
            self.stage += 1
            self.iters_in_stage = 0
            return True
        return False


def rollout_columns(terms_sum: dict[str, float], horizon: int, eps: list, success: float, diverged: int) -> dict:
    """The log columns teacher and student share: per-step reward terms (means over the rollout),
    their total, the episodes that ended in it (mean length, recent success, count; of those that
    began at rest: count and failed share, NaN when none ended) and the env-steps that diverged."""
    row = {f"reward/{k}": round(v / horizon, 5) for k, v in terms_sum.items()}
    row["reward/total"] = round(sum(v / horizon for v in terms_sum.values()), 5)
    row["episode/length"] = round(float(np.mean([e.length for e in eps])), 2) if eps else float("nan")
    row["episode/success"] = round(success, 4)
    row["episode/count"] = len(eps)
    rest = [e for e in eps if e.rest]
    row["episode/rest_count"] = len(rest)
    row["episode/rest_failed"] = round(float(np.mean([e.failed for e in rest])), 4) if rest else float("nan")
    row["sim/diverged"] = int(diverged)
    return row


def max_rss_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def save_atomic(obj, path: str | Path) -> Path:
    """``torch.save`` through a temporary file, so a crash mid-write never leaves a truncated checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: str | Path, what: str = "checkpoint") -> dict:
    """A run's checkpoint, refused (naming the file) when missing or written for another observation spec."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if ck.get("obs_spec_version") != obs_spec.OBS_SPEC_VERSION:
        raise ValueError(f"{path}: obs spec v{ck.get('obs_spec_version')} != v{obs_spec.OBS_SPEC_VERSION}")
    return ck


class RunnerBase(ABC):
    """What every training runner shares: ranks, seeding, the output folder, the atomic checkpoint,
    the CSV log, seeding a run from a committed checkpoint, and the SIGTERM-safe ``train`` loop with
    a progress bar.  Subclasses provide ``iterate() -> row``, ``state_dict()``, ``load_checkpoint()``
    and keep ``self.steps`` (the budget counter); ``progress_keys`` name the row fields the bar shows."""

    progress_keys: dict[str, str] = {}

    def _setup_base(self, cfg, quiet: bool, threads: int) -> None:
        self.cfg = cfg
        self.quiet = quiet
        self.rank, self.world = 0, 1
        if dist.is_available() and int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            dist.init_process_group(backend)
        if dist.is_available() and dist.is_initialized():
            self.rank, self.world = dist.get_rank(), dist.get_world_size()
        torch.set_num_threads(threads)
        self._seed(cfg.run.seed)
        self.out = resolve(cfg.run.out_dir)
        if self.rank == 0:
            self.out.mkdir(parents=True, exist_ok=True)
        self.iteration = 0
        self.steps = 0
        self.wall = 0.0

    @contextlib.contextmanager
    def _update_threads(self):
        """torch's thread count raised to ``ppo.update_threads`` for a gradient update (the envs' native
        threads are idle then), restored after."""
        ppo = self.cfg.ppo
        torch.set_num_threads(ppo.update_threads or ppo.torch_threads)
        try:
            yield
        finally:
            torch.set_num_threads(ppo.torch_threads)

    def _resume(self, resume: bool) -> None:
        """With ``resume``: load ``<out>/checkpoint.pt``, or first copy ``run.seed_checkpoint`` (and the
        ``train_log.csv`` beside it) there when the run folder has none."""
        cfg = self.cfg
        seed = resolve(cfg.run.seed_checkpoint) if cfg.run.seed_checkpoint else None
        if resume and not self.checkpoint_path.is_file() and seed is not None and seed.is_file() and self.rank == 0:
            import shutil
            shutil.copy2(seed, self.checkpoint_path)
            if (seed.parent / "train_log.csv").is_file() and not self.log_path.is_file():
                shutil.copy2(seed.parent / "train_log.csv", self.log_path)
            if not self.quiet:
                print(f"resuming from the committed checkpoint {seed}")
        if resume and dist.is_available() and dist.is_initialized():
            dist.barrier()
        if resume and self.checkpoint_path.is_file():
            self.load_checkpoint()
        elif resume and self.rank == 0 and not self.quiet:
            print(f"no checkpoint at {self.checkpoint_path}; starting fresh")

    @staticmethod
    def _seed(seed: int) -> None:
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)

    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoint.pt"

    @property
    def log_path(self) -> Path:
        return self.out / "log.csv"

    @abstractmethod
    def state_dict(self) -> dict:
        """Everything ``load_checkpoint`` needs to continue the run."""

    @abstractmethod
    def load_checkpoint(self) -> None:
        """Restore the state written by ``save_checkpoint`` from ``checkpoint_path``."""

    @abstractmethod
    def iterate(self) -> dict:
        """One training iteration; returns the log row (with ``steps``)."""

    def save_checkpoint(self) -> dict | None:
        """Write ``state_dict()`` to ``checkpoint_path`` (rank 0; others write nothing); returns what it wrote."""
        if self.rank != 0:
            return None
        d = self.state_dict()
        save_atomic(d, self.checkpoint_path)
        return d

    def _load_checkpoint_file(self) -> dict:
        return read_checkpoint(self.checkpoint_path)

    def write_log(self, row: dict) -> None:
        if self.rank != 0:
            return
        new = not self.log_path.is_file()
        fields = list(row.keys())
        if not new:  # keep the file's columns (a row never shifts under another header) ...
            with open(self.log_path, newline="") as f:
                header = next(csv.reader(f), None)
            if header:
                fields = header
                added = [k for k in row if k not in header]
                if added:  # ... and a column added since extends it: earlier rows get blanks there
                    fields = header + added
                    self._rewrite_log_header(fields)
        with open(self.log_path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)

    def _rewrite_log_header(self, fields: list[str]) -> None:
        with open(self.log_path, newline="") as f:
            rows = list(csv.DictReader(f))
        tmp = self.log_path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, self.log_path)

    def train(self) -> dict:
        """Iterate until the budget, ``max_iters`` or ``max_minutes``; SIGTERM/Ctrl-C stop cleanly
        with a checkpoint (the run resumes from it with ``--resume``)."""
        import signal
        from tqdm import tqdm
        cfg = self.cfg
        stop = {"flag": False}

        def _term(signum, frame):  # finish the current iteration, then checkpoint and return
            stop["flag"] = True
        old = {}
        for sig in (signal.SIGTERM, signal.SIGHUP):  # SIGHUP: torchrun forwards it when its terminal goes away
            try:
                old[sig] = signal.signal(sig, _term)
            except ValueError:  # not the main thread
                pass
        start = time.monotonic()
        last_ck = time.monotonic()
        bar = None
        if self.rank == 0 and not self.quiet:
            bar = tqdm(total=cfg.run.total_steps, initial=self.steps, unit="step", unit_scale=True, dynamic_ncols=True)
        row: dict = {}
        done_iters = 0
        try:
            while self.steps < cfg.run.total_steps:
                row = self.iterate()
                done_iters += 1
                self.write_log(row)
                if bar is not None:
                    bar.update(row["steps"] - bar.n)
                    bar.set_postfix({short: row.get(key) for short, key in self.progress_keys.items()})
                if time.monotonic() - last_ck > 60 * cfg.run.checkpoint_minutes:
                    self.save_checkpoint()
                    last_ck = time.monotonic()
                quit_now = bool(stop["flag"]) or bool(cfg.run.max_iters and done_iters >= cfg.run.max_iters) \
                    or bool(cfg.run.max_minutes and time.monotonic() - start > 60 * cfg.run.max_minutes)
                if self.world > 1:  # every rank leaves at the same iteration (no rank left waiting in a collective)
                    flag = torch.tensor([float(quit_now)])
                    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                    quit_now = bool(flag.item() > 0)
                if quit_now:
                    break
        except KeyboardInterrupt:
            pass
        finally:
            self.save_checkpoint()
            if bar is not None:
                bar.close()
            for sig, handler in old.items():
                signal.signal(sig, handler)
        return row


class TeacherRunner(RunnerBase):
    progress_keys = {"R": "reward/total", "len": "episode/length", "succ": "episode/success", "stage": "stage",
                     "sps": "steps_per_s"}

    def __init__(self, cfg: TeacherConfig, resume: bool = False, bank: ReferenceBank | None = None,
                 quiet: bool = False):
        self._setup_base(cfg, quiet, cfg.ppo.torch_threads)
        self.test_names: list[str] = []
        if bank is None:
            clips, self.test_names = load_training_clips(cfg)
            bank = ReferenceBank.from_clips(clips)
        self.bank = bank
        self.curriculum = Curriculum(bank, cfg.env.curriculum)
        self.env = ImitationEnv(bank, cfg.env, cfg.reward, seed=cfg.run.seed + 1000 * self.rank,
                                clip_ids=self.curriculum.clip_ids())
        self.obs_dim = obs_spec.TEACHER.size
        self.model = ActorCritic(self.obs_dim, sk.NUM_HINGES, cfg.ppo)
        ddp = None
        if self.world > 1:
            ddp = torch.nn.parallel.DistributedDataParallel(self.model, find_unused_parameters=True)
        self.ppo = PPO(self.model, cfg.ppo, cfg.env.num_envs, self.obs_dim, sk.NUM_HINGES, ddp_model=ddp)
        self.gen = torch.Generator().manual_seed(cfg.run.seed + 17)
        self.recent: list[tuple[int, bool]] = []
        self._resume(resume)
        self.obs = torch.from_numpy(self.env.reset())
        if self.iteration == 0:
            self.model.obs_norm.update(self.obs)

    # --------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(), "optim": self.ppo.opt.state_dict(), "lr": self.ppo.lr,
            "iteration": self.iteration, "steps": self.steps, "wall": self.wall,
            "stage": self.curriculum.stage, "iters_in_stage": self.curriculum.iters_in_stage,
            "fail_ema": self.env.fail_ema.copy(), "track_fail_ema": self.env.track_fail_ema.copy(),
            "clip_names": list(self.bank.names),
            "rng": {"numpy_env": self.env.rng.bit_generator.state, "numpy_noise": self.env.noise_rng.bit_generator.state,
                    "torch": torch.get_rng_state(),
                    "gen": self.gen.get_state(), "python": random.getstate(), "np_global": np.random.get_state()},
            "config": self.cfg.to_dict(), "obs_spec_version": obs_spec.OBS_SPEC_VERSION,
        }

    def load_checkpoint(self) -> None:
        ck = self._load_checkpoint_file()
        self.model.load_state_dict(ck["model"])
        with torch.no_grad():  # the exploration std is a fixed hyperparameter: the config's value governs a resumed run
            self.model.log_std.fill_(float(self.cfg.ppo.log_std))
        load_adam_state(self.ppo.opt, ck["optim"])
        self.ppo.lr = ck.get("lr", self.ppo.lr)
        self.iteration, self.steps, self.wall = ck["iteration"], ck["steps"], ck["wall"]
        self.curriculum.stage, self.curriculum.iters_in_stage = ck["stage"], ck["iters_in_stage"]
        names = ck.get("clip_names", [])
        same_clips = names == list(self.bank.names)
        for attr in ("fail_ema", "track_fail_ema"):
            # (checkpoints before session 8 have no tracking-only EMA: the all-episode one stands in for it)
            saved = ck.get(attr, ck["fail_ema"])
            if not same_clips:  # library changed: carry failure rates over by name
                old = dict(zip(names, saved))
                saved = [old.get(n, 0.5) for n in self.bank.names]
            getattr(self.env, attr)[:] = saved
        self.env.set_active_clips(self.curriculum.clip_ids())
        rng = ck["rng"]
        if self.rank == 0:
            self.env.rng.bit_generator.state = rng["numpy_env"]
            if "numpy_noise" in rng:  # (checkpoints before session 6 have no reference-noise stream)
                self.env.noise_rng.bit_generator.state = rng["numpy_noise"]
        torch.set_rng_state(rng["torch"])
        self.gen.set_state(rng["gen"])
        random.setstate(rng["python"])
        np.random.set_state(rng["np_global"])
        if not self.quiet and self.rank == 0:
            print(f"resumed {self.checkpoint_path}: iteration {self.iteration}, {self.steps:,} steps, stage {self.curriculum.stage}")

    # --------------------------------------------------------------- loop
    def iterate(self) -> dict:
        cfg = self.cfg
        t0 = time.perf_counter()
        terms_sum: dict[str, float] = {}
        eps = []
        diverged = 0
        for _ in range(cfg.ppo.horizon):
            a, logp, v = self.ppo.act(self.obs, value=not cfg.ppo.batched_values)
            obs, rew, done, info = self.env.step(a.numpy())
            obs_t = torch.from_numpy(obs)
            self.ppo.process_env_step(self.obs, a, logp, v, torch.from_numpy(rew), torch.from_numpy(done),
                                      torch.from_numpy(info["time_outs"]), torch.from_numpy(info["terminal_obs"]))
            self.obs = obs_t
            for k, val in info["terms"].items():
                terms_sum[k] = terms_sum.get(k, 0.0) + float(val.mean())
            eps += info["episodes"]
            diverged += info["diverged"]
        t1 = time.perf_counter()
        rollout_obs = self.ppo.storage.obs.reshape(-1, self.obs_dim).clone()
        with self._update_threads():
            self.ppo.compute_returns(self.obs)
            logs = self.ppo.update(self.gen, policy_frozen=self.iteration < cfg.ppo.critic_warmup_iters)
        self.model.obs_norm.update(rollout_obs)
        t2 = time.perf_counter()
        n_steps = cfg.ppo.horizon * cfg.env.num_envs * self.world
        self.iteration += 1
        self.steps += n_steps
        self.wall += t2 - t0
        # success of the tracking episodes as sampled (logged; rest starts are logged on their own) and the
        # curriculum's gate: the same per clip, averaged uniformly over the unlocked clips (the sampled
        # success sits far below it by construction: hard-negative mining draws the failing clips)
        self.recent = (self.recent + [(e.clip, e.failed) for e in eps if not e.rest])[-400:]
        success = 1.0 - float(np.mean([f for _, f in self.recent])) if self.recent else 0.0
        gate = self.env.uniform_success()
        if self.curriculum.maybe_advance(gate, cfg.env.curriculum_success, cfg.env.curriculum_min_iters):
            self.env.set_active_clips(self.curriculum.clip_ids())
            self.recent = []
        row = {"iteration": self.iteration, "steps": self.steps, "wall_s": round(self.wall, 2),
               "steps_per_s": round(n_steps / (t2 - t0), 1), "rollout_s": round(t1 - t0, 3),
               "update_s": round(t2 - t1, 3), "stage": self.curriculum.stage, "active_clips": len(self.env.active)}
        row.update(rollout_columns(terms_sum, cfg.ppo.horizon, eps, success, diverged))
        row["curriculum/success"] = round(gate, 4)
        row.update({k: round(v, 6) for k, v in logs.items()})
        row["mem/max_rss_mb"] = max_rss_mb()
        return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Train the imitation teacher (PPO)")
    ap.add_argument("--config", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON",
                    help="override a config field, e.g. --set run.max_iters=10")
    args = ap.parse_args(argv)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    cfg = load_config(args.config, overrides)
    runner = TeacherRunner(cfg, resume=args.resume)
    runner.train()
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
