"""The visual-to-action student: DAgger distillation from the teacher plus PPO with AMP and energy rewards.

    physhmr train student --config configs/student.toml [--resume] [--export policies/default]

Phases (by iteration; ``[student]`` in the config):

1. *distill* (``distill_iters``): DAgger with a β-mixture — per env and step the teacher's action is
   executed with probability β (decayed linearly 1 → 0 over ``beta_decay_iters``), else the
   student's; the loss is on the student's mean target against the teacher's absolute target at the
   visited states, L_distill = mean over hinges of (offset + scale·μ − target_teacher)² (rad²).  The
   asymmetric critic (student obs ++ teacher obs, 540 + 934) already learns the return meanwhile.
2. *warmup* (``ppo.critic_warmup_iters``): the policy frozen, the critic alone updated, the student
   acting (sampled) as it will under PPO.
3. *ppo*: L = L_distill + L_ppo (paper eq. 6) on R = α1 R_pose + α2 R_amp + α3 R_energy (+ the
   power penalty, its own term); the surrogate averages over the steps the student itself chose.

Ablations switch ``student.distill`` / ``student.ppo`` / ``weights.alpha_amp`` / ``student.guidance``
(``configs/student_ablations/``).  The runner, checkpoint, log and progress bar are the teacher's
(``training.runner.RunnerBase``).  ``export_student_bundle`` writes ``policies/default`` (encoder.onnx +
policy.onnx + manifest.json + README.md), the bundle the runtime's ``v2a`` mode loads by default.
"""

from __future__ import annotations

import argparse
import random
import time
from pathlib import Path

import numpy as np
import torch

from physhmr.sim import obs_spec, skeleton as sk

from .config import StudentConfig, load_config, parse_overrides
from .ppo import PPO, ActorCritic, load_adam_state, mlp_widths, widen_mlp_state
from .reference import ReferenceBank
from .runner import RunnerBase, load_training_clips, max_rss_mb, read_checkpoint, resolve, rollout_columns, save_atomic
from .student_env import StudentEnv, Teacher, student_targets

S_DIM = obs_spec.STUDENT.size
C_DIM = obs_spec.STUDENT.size + obs_spec.TEACHER.size
OFFSET = torch.from_numpy(sk.ACTION_OFFSET.astype(np.float32))
SCALE = torch.from_numpy(sk.ACTION_SCALE.astype(np.float32))


def beta_at(iteration: int, cfg) -> float:
    """Probability that the teacher acts: β_start decayed linearly to 0 over ``beta_decay_iters``."""
    s = cfg.student
    if not s.distill:
        return 0.0
    if s.beta_decay_iters <= 0:
        return 0.0
    return float(s.beta_start * max(0.0, 1.0 - iteration / s.beta_decay_iters))


def ppo_lr_at(steps: int, cfg) -> float:
    """The PPO phase's learning rate after ``steps`` env steps: ``student.ppo_lr``, annealed linearly to
    ``student.ppo_lr_final`` over ``student.ppo_lr_anneal`` = [from_steps, to_steps] when that is set."""
    s = cfg.student
    if not s.ppo_lr_anneal:
        return float(s.ppo_lr)
    try:
        a, b = (int(x) for x in s.ppo_lr_anneal)
    except (TypeError, ValueError):
        raise ValueError(f"student.ppo_lr_anneal {s.ppo_lr_anneal!r}: expected [from_steps, to_steps]") from None
    if not 0 <= a < b:
        raise ValueError(f"student.ppo_lr_anneal {list(s.ppo_lr_anneal)}: expected 0 <= from_steps < to_steps")
    if not s.ppo_lr_final >= 0:
        raise ValueError(f"student.ppo_lr_final {s.ppo_lr_final!r}: expected a learning rate >= 0")
    f = min(1.0, max(0.0, (steps - a) / (b - a)))
    return float(s.ppo_lr + f * (s.ppo_lr_final - s.ppo_lr))


def phase_at(iteration: int, cfg) -> str:
    """"distill" | "warmup" | "ppo" (see the module docstring)."""
    s = cfg.student
    if not s.ppo:
        return "distill"
    d = s.distill_iters if s.distill else 0
    if iteration < d:
        return "distill"
    if iteration < d + cfg.ppo.critic_warmup_iters:
        return "warmup"
    return "ppo"


def _stream_noise(delay_ticks) -> "Noise":
    """The training streams' noise: the fitted detector model and ``student.stream_delay_ticks``."""
    from .synthetic import delayed_noise

    return delayed_noise(delay_ticks, "student.stream_delay_ticks")


def distill_sq_error(mean: torch.Tensor, teacher_target: torch.Tensor) -> torch.Tensor:
    """(offset + scale · μ − target)² per sample and hinge (rad²): the student's absolute target against the teacher's."""
    return (OFFSET + SCALE * mean - teacher_target) ** 2


def distill_loss(mean: torch.Tensor, teacher_target: torch.Tensor) -> torch.Tensor:
    """mean over hinges and samples of :func:`distill_sq_error` (rad²)."""
    return distill_sq_error(mean, teacher_target).mean()


def steps_to_failure(terminated: np.ndarray, done: np.ndarray) -> np.ndarray:
    """(T, N) int: for each step of a rollout (``terminated``, ``done`` as the env's per-step flags, rows in
    time order), how many ticks later its episode ends in a failure -- 0 on the failing step itself -- or -1
    where the episode ends otherwise (a time-out) or is still running at the end of the data."""
    terminated = np.asarray(terminated, bool)
    done = np.asarray(done, bool)
    if terminated.shape != done.shape or terminated.ndim != 2:
        raise ValueError(f"steps_to_failure: terminated {terminated.shape} and done {done.shape} must be the "
                         "same (T, N)")
    if (terminated & ~done).any():
        raise ValueError("steps_to_failure: a terminated step must be done")
    out = np.full(terminated.shape, -1, np.int64)
    nxt = np.full(terminated.shape[1], -1, np.int64)
    for t in range(terminated.shape[0] - 1, -1, -1):
        nxt = np.where(terminated[t], 0, np.where(done[t] | (nxt < 0), -1, nxt + 1))
        out[t] = nxt
    return out


class DistillReplay:
    """A bounded DAgger data set (``student.replay_size``): raw student observations of earlier rollouts with
    the teacher's target at each, first in first out; :meth:`sample` draws a minibatch of them uniformly."""

    def __init__(self, size: int, obs_dim: int = S_DIM, act_dim: int = sk.NUM_HINGES):
        if size < 1:
            raise ValueError(f"DistillReplay: size must be >= 1, got {size}")
        self.size = int(size)
        self.obs = torch.zeros(self.size, obs_dim)
        self.targets = torch.zeros(self.size, act_dim)
        self.n = 0  # filled
        self.head = 0  # next row written
        self.added = 0  # pairs ever added

    def add(self, obs: torch.Tensor, targets: torch.Tensor) -> None:
        if len(obs) != len(targets):
            raise ValueError(f"DistillReplay.add: {len(obs)} observations against {len(targets)} targets")
        k = len(obs)
        self.added += k
        if k > self.size:
            obs, targets, k = obs[-self.size:], targets[-self.size:], self.size
        if k == 0:
            return
        idx = (self.head + torch.arange(k)) % self.size
        self.obs[idx] = obs
        self.targets[idx] = targets
        self.head = int((self.head + k) % self.size)
        self.n = min(self.size, self.n + k)

    def sample(self, k: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        if self.n == 0:
            raise ValueError("DistillReplay.sample: the replay is empty")
        idx = torch.randint(self.n, (k,), generator=generator)
        return self.obs[idx], self.targets[idx]

    def state_dict(self) -> dict:
        """The filled rows oldest first (so a resume with another ``replay_size`` keeps the newest)."""
        order = torch.cat([torch.arange(self.head, self.n), torch.arange(0, self.head)]) if self.n == self.size \
            else torch.arange(self.n)
        return {"obs": self.obs[order].clone(), "targets": self.targets[order].clone(), "added": self.added}

    def load_state_dict(self, d: dict) -> None:
        obs, targets = d["obs"], d["targets"]
        if obs.shape[1:] != self.obs.shape[1:] or targets.shape[1:] != self.targets.shape[1:] \
                or len(obs) != len(targets):
            raise ValueError(f"DistillReplay: a saved replay of observations {tuple(obs.shape)} and targets "
                             f"{tuple(targets.shape)} does not fit {tuple(self.obs.shape)} / "
                             f"{tuple(self.targets.shape)} (the observation spec changed)")
        self.n = self.head = 0
        added = int(d.get("added", len(obs)))
        self.add(obs, targets)
        self.added = added


def real_amp_windows(bank: ReferenceBank) -> np.ndarray:
    """Every 10-frame window of the train clips (frame indices into the bank), the AMP's real data."""
    from .amp import window_indices

    clips = np.concatenate([np.full(n, c) for c, n in enumerate(bank.lengths)])
    frames = np.concatenate([np.arange(n) for n in bank.lengths])
    keep = frames >= obs_spec.AMP_WINDOW - 1
    return window_indices(bank, clips[keep], frames[keep])


def _stream_cache_dir(setting: str, out_dir: str) -> Path | None:
    """``student.stream_cache`` as a folder (None: memory only)."""
    if not setting:
        return None
    if setting == "auto":
        return resolve(out_dir).parent / "stream_cache"
    return resolve(setting)


def make_stream_cache(cfg: StudentConfig, clips, encoder, max_streams: int | None = None):
    """The run's ``StreamCache`` (its noise, seed, extra outputs and disk folder from ``cfg.student``)."""
    from .student_streams import StreamCache

    return StreamCache(clips, encoder, cfg.student.streams_per_clip, noise=_stream_noise(cfg.student.stream_delay_ticks),
                       max_streams=cfg.student.max_streams if max_streams is None else max_streams,
                       seed=cfg.student.stream_seed, root_estimate=cfg.student.guidance == "root3d",
                       kin_pose=cfg.student.runtime_reset > 0,
                       disk=_stream_cache_dir(cfg.student.stream_cache, cfg.run.out_dir))


_PREBUILD: dict = {}


def _prebuild_init(cfg: StudentConfig) -> None:
    from physhmr.runtime.encoder import CausalEncoder

    clips, _ = load_training_clips(cfg)
    _PREBUILD["cache"] = make_stream_cache(cfg, clips, CausalEncoder(resolve(cfg.student.encoder)), max_streams=1)


def _prebuild_chunk(pairs: list) -> tuple[int, int]:
    cache = _PREBUILD["cache"]
    b0, h0 = cache.built, cache.disk.hits
    for clip, k in pairs:
        cache.get(clip, k)
    return cache.built - b0, cache.disk.hits - h0


def prebuild_streams(cfg: StudentConfig, workers: int = 2, chunk: int = 8, progress: bool = True) -> dict:
    """Build every training stream of ``cfg`` (its clips x ``student.streams_per_clip``) into the run's disk
    cache (``student.stream_cache``) with ``workers`` processes, so the run reads them instead of building
    them one by one at its start (one process, ~0.3-1 s a stream with Kin's poses).  Streams already on disk
    are read, not rebuilt.  Returns the counts and the cache folder."""
    import multiprocessing as mp

    if not cfg.student.stream_cache:
        raise ValueError("student.stream_cache is empty: there is no disk cache to build the streams into")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    clips, _ = load_training_clips(cfg)
    pairs = [(c, k) for c in range(len(clips)) for k in range(cfg.student.streams_per_clip)]
    chunks = [pairs[i:i + chunk] for i in range(0, len(pairs), chunk)]
    built = hits = 0
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(pairs), desc="streams", unit="stream")
    with mp.get_context("spawn").Pool(workers, initializer=_prebuild_init, initargs=(cfg,)) as pool:
        for (b, h), ch in zip(pool.imap(_prebuild_chunk, chunks), chunks):
            built, hits = built + b, hits + h
            if bar is not None:
                bar.update(len(ch))
                bar.set_postfix(built=built, on_disk=hits)
    if bar is not None:
        bar.close()
    folder = _stream_cache_dir(cfg.student.stream_cache, cfg.run.out_dir)
    return {"streams": len(pairs), "built": built, "on_disk": hits, "clips": len(clips), "folder": str(folder)}


class StudentRunner(RunnerBase):
    progress_keys = {"ph": "phase", "β": "beta", "R": "reward/total", "len": "episode/length",
                     "dist": "distill/rmse_rad", "sps": "steps_per_s"}

    def __init__(self, cfg: StudentConfig, resume: bool = False, clips=None, quiet: bool = False,
                 teacher: Teacher | None = None, encoder=None):
        from physhmr.runtime.encoder import CausalEncoder

        from .amp import AMP

        self._setup_base(cfg, quiet, cfg.ppo.torch_threads)
        if self.world > 1:
            raise ValueError("the student runner is single-process (DDP is the teacher's)")
        ppo_lr_at(0, cfg)  # a malformed anneal fails here, not an hour into the run
        self.test_names: list[str] = []
        if clips is None:
            clips, self.test_names = load_training_clips(cfg)
        self.clips = list(clips)
        self.bank = ReferenceBank.from_clips(self.clips)
        self.teacher = teacher or Teacher(resolve(cfg.student.teacher_checkpoint))
        enc_dir = resolve(cfg.student.encoder)
        self.encoder = encoder or CausalEncoder(enc_dir)
        self.encoder_dir = enc_dir
        self.streams = make_stream_cache(cfg, self.clips, self.encoder)
        self.env = StudentEnv(self.bank, cfg.env, cfg.reward, cfg.student, cfg.weights, self.teacher, self.streams,
                              seed=cfg.run.seed)
        n = cfg.env.num_envs
        self.model = ActorCritic(S_DIM, sk.NUM_HINGES, cfg.ppo, critic_obs_dim=C_DIM)
        self.ppo = PPO(self.model, cfg.ppo, n, S_DIM, sk.NUM_HINGES, critic_obs_dim=C_DIM)
        self.amp = None
        if cfg.weights.alpha_amp > 0:
            self.amp = AMP(cfg.amp, self.env.real_amp, real_amp_windows(self.bank), seed=cfg.run.seed)
        self.teacher_targets = torch.zeros(cfg.ppo.horizon, n, sk.NUM_HINGES)
        self.gen = torch.Generator().manual_seed(cfg.run.seed + 17)
        self.mix_rng = np.random.default_rng(cfg.run.seed + 99)
        self.recent: list[bool] = []
        self.adam_warmup_left = 0
        if not 0 < cfg.student.prefail_ticks <= cfg.ppo.horizon:
            raise ValueError(f"student.prefail_ticks {cfg.student.prefail_ticks}: expected 1 .. ppo.horizon "
                             f"({cfg.ppo.horizon}; a state's label is decided one rollout late)")
        if cfg.student.replay_size < 0 or not cfg.student.replay_coef >= 0:
            raise ValueError(f"student.replay_size {cfg.student.replay_size} / replay_coef "
                             f"{cfg.student.replay_coef}: expected >= 0")
        self.replay = DistillReplay(cfg.student.replay_size) if cfg.student.replay_size > 0 else None
        self.replay_gen = torch.Generator().manual_seed(cfg.run.seed + 23)
        self._prev_rollout: tuple | None = None  # (obs, targets, terminated, done) of the last rollout
        self._resume(resume)
        self.obs = self.env.reset()
        if self.iteration == 0:
            s, c = self._tensors(self.obs)
            self.model.obs_norm.update(s)
            self.model.critic_obs_norm.update(c)

    @staticmethod
    def _tensors(obs: dict) -> tuple[torch.Tensor, torch.Tensor]:
        s = torch.from_numpy(obs["student"])
        return s, torch.cat([s, torch.from_numpy(obs["teacher"])], dim=1)

    # --------------------------------------------------------------- checkpoints
    def state_dict(self, slim: bool = False) -> dict:
        """``slim``: without optimiser states (the committed copy: small, resumable, Adam restarts)."""
        d = {
            "model": self.model.state_dict(), "lr": self.ppo.lr,
            "iteration": self.iteration, "steps": self.steps, "wall": self.wall,
            "fail_ema": self.env.fail_ema.copy(), "clip_names": list(self.bank.names),
            "rng": {"numpy_env": self.env.rng.bit_generator.state, "mix": self.mix_rng.bit_generator.state,
                    "torch": torch.get_rng_state(), "gen": self.gen.get_state(), "python": random.getstate(),
                    "np_global": np.random.get_state()},
            "config": self.cfg.to_dict(), "obs_spec_version": obs_spec.OBS_SPEC_VERSION,
            "teacher": {"checkpoint": str(self.teacher.path), "steps": self.teacher.steps},
            "optim": self.ppo.opt.state_dict(),
        }
        if self.amp is not None:
            d["amp"] = self.amp.state_dict()
        if self.replay is not None:
            d["replay"] = self.replay.state_dict()
            d["rng"]["replay"] = self.replay_gen.get_state()
        return slim_checkpoint(d) if slim else d

    def save_checkpoint(self) -> dict | None:
        d = super().save_checkpoint()
        if d is not None and self.cfg.run.keep_checkpoints:  # the same state, slim (run.keep_checkpoints)
            save_atomic(slim_checkpoint(d), self.checkpoint_path.parent / "snapshots" / f"{self.steps:012d}.pt")
        return d

    def save_slim(self, path: str | Path) -> Path:
        return save_atomic(self.state_dict(slim=True), path)

    def load_checkpoint(self) -> None:
        ck = self._load_checkpoint_file()
        widened = self._load_model(ck)
        if "optim" in ck and not widened:
            load_adam_state(self.ppo.opt, ck["optim"])
        else:  # a slim (or widened) checkpoint: Adam restarts; its moments are estimated before it moves a weight
            self.adam_warmup_left = self.cfg.student.adam_warmup_iters
        self.ppo.lr = ck.get("lr", self.ppo.lr)
        for g in self.ppo.opt.param_groups:
            g["lr"] = self.ppo.lr
        self.iteration, self.steps, self.wall = ck["iteration"], ck["steps"], ck["wall"]
        old = dict(zip(ck.get("clip_names", []), ck["fail_ema"]))
        self.env.fail_ema[:] = [old.get(n, 0.5) for n in self.bank.names]
        if self.amp is not None and "amp" in ck:
            a = ck["amp"]
            self.amp.disc.load_state_dict(a["disc"])
            if "opt" in a:
                load_adam_state(self.amp.opt, a["opt"])
            self.amp.gen.set_state(a["gen"])
        rng = ck["rng"]
        self.env.rng.bit_generator.state = rng["numpy_env"]
        self.mix_rng.bit_generator.state = rng["mix"]
        torch.set_rng_state(rng["torch"])
        self.gen.set_state(rng["gen"])
        if self.replay is not None and "replay" in ck:  # (a slim checkpoint has none: the replay refills)
            self.replay.load_state_dict(ck["replay"])
        if "replay" in rng:
            self.replay_gen.set_state(rng["replay"])
        random.setstate(rng["python"])
        np.random.set_state(rng["np_global"])
        if not self.quiet:
            print(f"resumed {self.checkpoint_path}: iteration {self.iteration}, {self.steps:,} steps")

    def _load_model(self, ck: dict) -> bool:
        """Load the checkpoint's weights; widen its actor first when ``student.widen_actor`` and it is narrower
        than ``ppo.actor_hidden``.  Returns whether it was widened."""
        state = ck["model"]
        stored, wanted = mlp_widths(state, "actor."), list(self.cfg.ppo.actor_hidden)
        widened = False
        if stored != wanted:
            if not self.cfg.student.widen_actor:
                raise ValueError(f"{self.checkpoint_path}: its actor has hidden layers {stored}, the config's "
                                 f"ppo.actor_hidden is {wanted} (set student.widen_actor = true to widen it)")
            gen = torch.Generator().manual_seed(int(self.cfg.run.seed) + 31)
            state = widen_mlp_state(state, "actor.", wanted, gen)
            widened = True
            if not self.quiet:
                print(f"widened the actor {stored} -> {wanted} (the same actions; Adam restarts)")
        self.model.load_state_dict(state)
        return widened

    # --------------------------------------------------------------- loop
    def iterate(self) -> dict:
        cfg = self.cfg
        it = self.iteration
        phase = phase_at(it, cfg)
        beta = beta_at(it, cfg)
        sample = phase != "distill" or cfg.student.explore_in_distill
        lr = cfg.ppo.lr if phase == "distill" else ppo_lr_at(self.steps, cfg)
        warming = self.adam_warmup_left > 0
        if warming:  # (see StudentSettings.adam_warmup_iters)
            lr = 0.0
            self.adam_warmup_left -= 1
        if self.ppo.lr != lr:
            self.ppo.lr = lr
            for g in self.ppo.opt.param_groups:
                g["lr"] = lr
        if phase != "distill":
            self.model.log_std.fill_(cfg.student.ppo_log_std)
        t0 = time.perf_counter()
        terms_sum: dict[str, float] = {}
        eps = []
        fakes = []
        teacher_share = 0.0
        diverged = 0
        H, n_env = cfg.ppo.horizon, cfg.env.num_envs
        term_hist = np.zeros((H, n_env), bool)
        done_hist = np.zeros((H, n_env), bool)
        for t in range(cfg.ppo.horizon):
            s_obs, c_obs = self._tensors(self.obs)
            a, logp, v = self.ppo.act(s_obs, c_obs, value=not cfg.ppo.batched_values)
            if not sample:  # DAgger: the student acts with its mean (logp kept consistent with it)
                with torch.no_grad():
                    a = self.model.act_mean(s_obs)
                    logp = torch.distributions.Normal(a, torch.exp(self.model.log_std)).log_prob(a).sum(-1)
            t_target = self.env.teacher_targets(self.obs)
            use_teacher = self.mix_rng.random(self.env.n) < beta
            teacher_share += float(use_teacher.mean())
            executed = np.where(use_teacher[:, None], t_target, student_targets(a.numpy().astype(np.float64)))
            obs, rew, done, info = self.env.step_targets(executed)
            rew = torch.from_numpy(rew)
            if self.amp is not None:
                win = torch.from_numpy(info["amp_windows"])
                r_amp = self.amp.reward(win)
                rew = rew + cfg.weights.alpha_amp * r_amp
                terms_sum["amp"] = terms_sum.get("amp", 0.0) + float(cfg.weights.alpha_amp * r_amp.mean())
                if (~use_teacher).any():
                    fakes.append(win[torch.from_numpy(~use_teacher)])
            ts, tc = self._tensors(info["terminal_obs"])
            self.ppo.process_env_step(s_obs, a, logp, v, rew, torch.from_numpy(done),
                                      torch.from_numpy(info["time_outs"]), ts, critic_obs=c_obs,
                                      terminal_critic_obs=tc, mask=torch.from_numpy(~use_teacher))
            self.teacher_targets[t] = torch.from_numpy(t_target.astype(np.float32))
            term_hist[t] = info["terminated"]
            done_hist[t] = done
            self.obs = obs
            for k, val in info["terms"].items():
                terms_sum[k] = terms_sum.get(k, 0.0) + float(val.mean())
            eps += info["episodes"]
            diverged += info["diverged"]
        t1 = time.perf_counter()
        last_s, last_c = self._tensors(self.obs)
        st = self.ppo.storage
        roll_s = st.obs.reshape(-1, S_DIM).clone()
        roll_c = st.critic_obs.reshape(-1, C_DIM).clone()
        targets = self.teacher_targets.reshape(-1, sk.NUM_HINGES)
        coef = cfg.student.distill_coef if phase == "distill" else cfg.student.ppo_distill_coef
        replay = self.replay if self.replay is not None and self.replay.n > 0 else None

        def aux(idx, mean):
            dl = distill_loss(mean, targets[idx])
            if replay is None:
                return coef * dl, {"distill/loss": dl.detach()}
            r_obs, r_tgt = replay.sample(len(idx), self.replay_gen)
            rl = distill_loss(self.model.act_mean(r_obs), r_tgt)
            return coef * (dl + cfg.student.replay_coef * rl), {"distill/loss": dl.detach(),
                                                                "distill/replay_loss": rl.detach()}

        with self._update_threads():
            self.ppo.compute_returns(last_s, last_c)
            logs = self.ppo.update(self.gen, policy_frozen=phase == "warmup", surrogate=phase == "ppo",
                                   aux_loss=aux if cfg.student.distill else None)
        if cfg.student.distill:
            logs.setdefault("distill/loss", float("nan"))  # (warm-up: the policy is frozen)
        if np.isfinite(logs.get("distill/loss", float("nan"))):
            logs["distill/rmse_rad"] = float(np.sqrt(logs["distill/loss"]))
        else:
            with torch.no_grad():
                logs["distill/rmse_rad"] = float(torch.sqrt(distill_loss(self.model.act_mean(roll_s), targets)))
        if self.amp is not None:  # the same log columns every iteration (nan: no policy windows to train on)
            amp_lrs = [g["lr"] for g in self.amp.opt.param_groups]
            if warming:
                for g in self.amp.opt.param_groups:
                    g["lr"] = 0.0
            logs.update(self.amp.update(torch.cat(fakes)) if fakes else
                        {k: float("nan") for k in ("amp/loss", "amp/d_real", "amp/d_fake", "amp/gp")})
            for g, v in zip(self.amp.opt.param_groups, amp_lrs):
                g["lr"] = v
        logs.update(self._prefail_and_replay(roll_s, targets, term_hist, done_hist))
        self.model.obs_norm.update(roll_s)
        self.model.critic_obs_norm.update(roll_c)
        t2 = time.perf_counter()
        n_steps = cfg.ppo.horizon * cfg.env.num_envs
        self.iteration += 1
        self.steps += n_steps
        self.wall += t2 - t0
        self.recent = (self.recent + [e.failed for e in eps])[-400:]
        success = 1.0 - float(np.mean(self.recent)) if self.recent else 0.0
        row = {"iteration": self.iteration, "steps": self.steps, "wall_s": round(self.wall, 2), "phase": phase,
               "beta": round(beta, 4), "teacher_share": round(teacher_share / H, 4), "adam_warmup": int(warming),
               "steps_per_s": round(n_steps / (t2 - t0), 1), "rollout_s": round(t1 - t0, 3),
               "update_s": round(t2 - t1, 3), "streams_built": self.streams.built,
               "streams_from_disk": self.streams.disk.hits if self.streams.disk is not None else 0}
        row.update(rollout_columns(terms_sum, H, eps, success, diverged))
        row.update({k: round(float(v), 6) for k, v in logs.items()})
        row["mem/max_rss_mb"] = max_rss_mb()
        return row

    def _prefail_and_replay(self, obs: torch.Tensor, targets: torch.Tensor, terminated: np.ndarray,
                            done: np.ndarray) -> dict:
        """After an update: the last rollout's states labelled pre-failure or not now that this rollout's
        flags show how their episodes went (``student.prefail_ticks``), their distillation RMSE under the
        updated policy logged apart, and the states the replay keeps added to it.  This rollout waits for
        the next iteration."""
        s = self.cfg.student
        prev, self._prev_rollout = self._prev_rollout, (obs.clone(), targets.clone(), terminated, done)
        logs = {"distill/prefail_share": float("nan"), "distill/rmse_prefail_rad": float("nan"),
                "distill/rmse_other_rad": float("nan")}
        if prev is not None:
            p_obs, p_tgt, p_term, p_done = prev
            s2f = steps_to_failure(np.concatenate([p_term, terminated]),
                                   np.concatenate([p_done, done]))[:len(p_term)]
            pre = torch.from_numpy(((s2f >= 0) & (s2f < s.prefail_ticks)).reshape(-1))
            logs["distill/prefail_share"] = float(pre.float().mean())
            with torch.no_grad():
                err = distill_sq_error(self.model.act_mean(p_obs), p_tgt).mean(-1)
            if pre.any():
                logs["distill/rmse_prefail_rad"] = float(torch.sqrt(err[pre].mean()))
            if (~pre).any():
                logs["distill/rmse_other_rad"] = float(torch.sqrt(err[~pre].mean()))
            if self.replay is not None and not s.replay_all_states:
                self.replay.add(p_obs[pre], p_tgt[pre])
        if self.replay is not None:
            if s.replay_all_states:
                self.replay.add(obs, targets)
            logs["replay/filled"] = self.replay.n
        return logs


def slim_checkpoint(ck: dict) -> dict:
    """A checkpoint without optimiser states or the distillation replay (what is committed beside the bundle)."""
    ck = dict(ck)
    ck.pop("optim", None)
    ck.pop("replay", None)
    if "amp" in ck:
        ck["amp"] = {k: v for k, v in ck["amp"].items() if k != "opt"}
    return ck


def _write_bundle(model, folder, cfg, ck: dict, log_path: Path | None, metrics: dict | None) -> Path:
    if ck.get("average_of"):
        metrics = {**(metrics or {}), "weights_averaged_over_steps": list(ck["average_of"])}
    from .export import export_student_bundle, onnx_parity

    folder = export_student_bundle(model, folder, cfg, ck["steps"], resolve(cfg.student.encoder), metrics=metrics,
                                   teacher=ck.get("teacher"), train_clips=ck.get("clip_names"))
    err = onnx_parity(model, folder / "policy.onnx", S_DIM)
    if err > 1e-4:
        raise RuntimeError(f"exported {folder / 'policy.onnx'} differs from torch by {err:.2e}")
    torch.save(slim_checkpoint(ck), folder / "checkpoint.pt")
    if log_path is not None and Path(log_path).is_file():
        import shutil
        shutil.copy2(log_path, folder / "train_log.csv")
    return folder


def export_from_runner(runner: StudentRunner, folder: str | Path, metrics: dict | None = None) -> Path:
    """Bundle + slim checkpoint + log of a live runner into ``folder`` (e.g. policies/default)."""
    return _write_bundle(runner.model, folder, runner.cfg, runner.state_dict(), runner.log_path, metrics)


def average_checkpoints(cks: list[dict]) -> dict:
    """The uniform average of the checkpoints' network weights (a slim checkpoint): the running
    normalisers (observations, value), counters, config and everything else are the last one's.  The
    checkpoints must come from one run (same shapes, the same clips); ``average_of`` lists their steps."""
    if not cks:
        raise ValueError("average_checkpoints: no checkpoints")
    last = cks[-1]
    for ck in cks:
        if ck["model"].keys() != last["model"].keys() or any(
                ck["model"][k].shape != v.shape for k, v in last["model"].items()):
            raise ValueError(f"average_checkpoints: the checkpoint at {ck.get('steps')} steps has other weights "
                             f"than the one at {last.get('steps')}")
    model = {}
    for k, v in last["model"].items():
        if "norm" in k.split(".")[0] or not torch.is_floating_point(v):
            model[k] = v.clone()
        else:
            model[k] = (sum(ck["model"][k].double() for ck in cks) / len(cks)).to(v.dtype)
    out = slim_checkpoint(dict(last))
    out["model"] = model
    out["average_of"] = [int(ck["steps"]) for ck in cks]
    return out


def run_snapshots(run: str | Path, from_steps: int = 0) -> list[Path]:
    """A run's kept checkpoints (``run.keep_checkpoints``) at or after ``from_steps``, oldest first."""
    snaps = sorted(Path(run, "snapshots").glob("*.pt"))
    return [p for p in snaps if int(p.stem) >= from_steps]


def export_from_checkpoint(checkpoint: str | Path, folder: str | Path, metrics: dict | None = None,
                           average: list[str | Path] | None = None) -> Path:
    """Bundle + slim checkpoint (+ the log beside the checkpoint) from a run's checkpoint.pt; with
    ``average`` (checkpoint paths), from the average of their weights (``average_checkpoints``)."""
    from physhmr.sim.tomlconfig import merge_into

    path = Path(checkpoint)
    if average:
        ck = average_checkpoints([read_checkpoint(p, "student checkpoint") for p in average])
    else:
        ck = read_checkpoint(path, "student checkpoint")
    cfg = merge_into(StudentConfig(), ck["config"], f"{path}:config")
    model = ActorCritic(S_DIM, sk.NUM_HINGES, cfg.ppo, critic_obs_dim=C_DIM)
    model.load_state_dict(ck["model"])
    log = path.parent / "log.csv"
    return _write_bundle(model, folder, cfg, ck, log if log.is_file() else path.parent / "train_log.csv", metrics)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Train the visual-to-action student")
    ap.add_argument("--config", default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON")
    args = ap.parse_args(argv)
    try:
        overrides = parse_overrides(args.set)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    cfg = load_config(args.config, overrides, cls=StudentConfig)
    StudentRunner(cfg, resume=args.resume).train()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
