"""Motion-imitation environment on the vectorised ShadowSim (PHC-style teacher task).

Env contract (shapes for N = ``num_envs``):

- ``reset() -> obs``: (N, 934) float32 teacher observation (self 358 ++ task 576).
- ``step(actions (N, 69)) -> (obs, reward (N,), done (N,), info)`` (``step_targets`` takes absolute PD
  targets instead: the student's env) where ``info`` has
  ``time_outs`` (N,) bool — episodes cut by the cap or the clip's end, which the algorithm
  bootstraps; ``terminal_obs`` (N, 934) — the observation reached before an auto-reset (valid
  where ``done``); ``terms`` — each weighted reward term (N,); ``episodes`` — a list of finished
  episodes (clip, length, failed, return).
- Residual actions: target = base(ref_{t+1}) + m · ACTION_SCALE · clip(a, -1, 1).
- Reference-state initialisation at random clip frames; early termination when any body is
  farther than ``termination_distance`` from the reference; clips sampled toward failures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.observations import BodyState, teacher_obs
from physhmr.sim.physics_spec import PHYSICS_SPEC
from physhmr.sim.shadow import VecShadowSim

from .config import EnvConfig, RewardConfig
from .reference import ReferenceBank
from .rewards import imitation_terms, max_body_distance

_FF = sk.HINGE_KD / sk.HINGE_KP


@dataclass
class Episode:
    clip: int
    length: int
    failed: bool
    ret: float
    rest: bool = False
    """It began at rest (``env.rest_start``, or the student's runtime-style reset)."""


def causal_delay_range(cfg: EnvConfig) -> tuple[int, int]:
    """``env.ref_causal_delay`` checked: (lo, hi) ticks with 0 <= lo <= hi <= 5."""
    try:
        lo, hi = (int(x) for x in cfg.ref_causal_delay)
    except (TypeError, ValueError):
        raise ValueError(f"env.ref_causal_delay {cfg.ref_causal_delay!r}: expected [lo, hi] ticks") from None
    if not 0 <= lo <= hi <= 5:
        raise ValueError(f"env.ref_causal_delay {list(cfg.ref_causal_delay)}: expected [lo, hi] with 0 <= lo <= hi <= 5")
    if not 0.0 <= cfg.ref_causal_share <= 1.0:
        raise ValueError(f"env.ref_causal_share {cfg.ref_causal_share}: expected a share in [0, 1]")
    return lo, hi


def tilted_about_lowest(root_pos: np.ndarray, root_quat: np.ndarray, site_pos: np.ndarray, tilt_xy: np.ndarray):
    """Root positions (N, 3) and rotations (N, 4) of poses tilted as a whole by the world-frame rotation
    vectors (tilt_x, tilt_y, 0) (N, 2; rad) about each pose's lowest keypoint site (``site_pos`` (N, S, 3),
    the pose's sites before the tilt): a lean that keeps the pose's support where it was."""
    from physhmr.sim.rotations import axis_angle_to_quat
    from physhmr.sim.shadow import rotated_about

    tilt_xy, site_pos = np.asarray(tilt_xy, np.float64), np.asarray(site_pos, np.float64)
    q = axis_angle_to_quat(np.concatenate([tilt_xy, np.zeros((len(tilt_xy), 1))], axis=1))
    low = site_pos[np.arange(len(tilt_xy)), np.argmin(site_pos[:, :, 2], axis=1)]
    return rotated_about(low, q, root_pos, root_quat)


def reference_velocities(bank: ReferenceBank, g: np.ndarray, share) -> dict[str, np.ndarray]:
    """``share`` (scalar or per row) of the reference's velocities at bank rows ``g``, as the velocity
    keywords of ``VecShadowSim.reset`` / :meth:`ImitationEnv.start_at_rest`."""
    u = np.broadcast_to(np.asarray(share, np.float64), (len(g),))[:, None]
    return {"root_linvel": u * bank.body_vel[g, 0], "root_angvel": u * bank.body_angvel[g, 0],
            "hinge_vel": u * bank.dof_vel[g]}


def content_multipliers(bank: ReferenceBank, weights: dict[str, float]) -> np.ndarray:
    """Per clip of ``bank``: the multiplier of the longest prefix in ``weights`` its content starts with (1 if
    none).  ValueError naming the entry for a weight that is not a finite number > 0, or for a value that is not a
    table (TOML lets ``content_weight = 3`` through the config merge)."""
    if not isinstance(weights, dict):
        raise ValueError(f"env.content_weight: expected a table of content prefix = weight, got {weights!r}")
    mult = np.ones(bank.num_clips)
    for prefix, v in sorted(weights.items(), key=lambda kv: len(kv[0])):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"env.content_weight.{prefix}: expected a finite number > 0, got {v!r}")
        mult[bank.clip_ids_with_prefixes([str(prefix)])] = float(v)
    return mult


class ImitationEnv:
    def __init__(self, bank: ReferenceBank, cfg: EnvConfig, reward: RewardConfig, seed: int = 0,
                 clip_ids: np.ndarray | None = None):
        self.bank = bank
        self.cfg = cfg
        self.reward_cfg = reward
        self.n = cfg.num_envs
        self.rng = np.random.default_rng(seed)
        self.sim = VecShadowSim(self.n, nthread=cfg.nthread)
        self.clip = np.zeros(self.n, np.int64)
        self.frame = np.zeros(self.n, np.int64)
        self.steps = np.zeros(self.n, np.int64)
        self.ret = np.zeros(self.n)
        self.grace = np.zeros(self.n, np.int64)
        """Per env: the distance termination is off while ``steps`` <= this (rest starts)."""
        self.at_rest = np.zeros(self.n, bool)
        """Per env: the current episode began at rest (:meth:`start_at_rest`)."""
        self.rest_starts = 0
        """Episodes started at the reference pose at rest (``env.rest_start``; with ``env.rest_velocity``
        keeping part of the reference's velocities) so far."""
        self.ref_noisy = np.zeros(self.n, bool)
        """Per env: this episode sees its reference through Kin-like errors (``env.ref_noise_share``)."""
        self.ref_offset = np.zeros((self.n, 3))
        """Per env: the episode's horizontal offset of the observed reference (m)."""
        self.ref_causal = np.zeros(self.n, bool)
        """Per env: this episode sees a causal reference (``env.ref_causal_share``): the frame
        ``ref_delay`` ticks old, extrapolated one tick."""
        self.ref_delay = np.zeros(self.n, np.int64)
        self._causal_lo, self._causal_hi = causal_delay_range(cfg)
        self._ref_state = None
        self.noise_rng = np.random.default_rng([seed, 0x6E6F6973])
        """Reference noise draws (its own stream: the clip sampling is the same with or without it)."""
        self.fail_ema = np.full(bank.num_clips, 0.5)
        """Per clip: EMA of episode failures (every episode; the hard-negative sampling weights)."""
        self.track_fail_ema = np.full(bank.num_clips, 0.5)
        """Per clip: the same EMA over the tracking episodes only (not begun at rest): the curriculum's gate
        (:meth:`uniform_success`)."""
        self.content_mult = content_multipliers(bank, cfg.content_weight)
        """Per clip: the sampling-weight multiplier of ``env.content_weight``."""
        self.set_active_clips(np.arange(bank.num_clips) if clip_ids is None else clip_ids)
        self.scale = cfg.action_scale * sk.ACTION_SCALE

    # ------------------------------------------------------------------ clip sampling
    def set_active_clips(self, clip_ids: np.ndarray) -> None:
        clip_ids = np.asarray(clip_ids, np.int64)
        if clip_ids.size == 0:
            raise ValueError("ImitationEnv: no clips selected for training")
        self.active = clip_ids

    def uniform_success(self) -> float:
        """Tracking success as if every active clip were drawn equally often: 1 - the mean of
        ``track_fail_ema`` over them.  (The success of the episodes as sampled is lower by construction:
        hard-negative mining draws the failing clips most.)"""
        return 1.0 - float(self.track_fail_ema[self.active].mean())

    def clip_weights(self) -> np.ndarray:
        if self.cfg.hard_negative:
            w = self.fail_ema[self.active] + self.cfg.hard_negative_floor
        else:
            w = np.ones(len(self.active))
        w = w * self.content_mult[self.active]
        cap = self.cfg.graft_share_max
        if cap > 0:
            g = self.bank.grafted[self.active]
            if g.any() and not g.all() and w[g].sum() > cap * w.sum():
                # scale the grafted weights (w is this call's own array) together so that they sum to cap of the total
                w[g] *= cap * w[~g].sum() / ((1.0 - cap) * w[g].sum())
        return w / w.sum()

    def _sample(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        clips = self.rng.choice(self.active, size=k, p=self.clip_weights())
        frames = (self.rng.random(k) * (self.bank.lengths[clips] - 2)).astype(np.int64)
        return clips, frames

    # ------------------------------------------------------------------ reset / step
    def _reset_envs(self, ids: np.ndarray) -> None:
        if len(ids) == 0:
            return
        clips, frames = self._sample(len(ids))
        self.clip[ids] = clips
        self.frame[ids] = frames
        self.steps[ids] = 0
        self.ret[ids] = 0.0
        g = self.bank.index(clips, frames)
        hinges = self.bank.hinges[g]
        if self.cfg.init_noise > 0:
            hinges = hinges + self.rng.normal(0.0, self.cfg.init_noise, hinges.shape)
        self.sim.reset(ids, self.bank.body_pos[g, 0], self.bank.body_quat[g, 0], hinges,
                       root_linvel=self.bank.body_vel[g, 0], root_angvel=self.bank.body_angvel[g, 0],
                       hinge_vel=self.bank.dof_vel[g])
        self.grace[ids] = 0
        self.at_rest[ids] = False
        if self.cfg.ref_noise_share > 0:
            self.ref_noisy[ids] = self.noise_rng.random(len(ids)) < self.cfg.ref_noise_share
            self.ref_offset[ids] = 0.0
            self.ref_offset[ids, :2] = self.noise_rng.normal(0.0, self.cfg.ref_noise_root, (len(ids), 2))
        if self.cfg.ref_causal_share > 0:
            self.ref_causal[ids] = self.noise_rng.random(len(ids)) < self.cfg.ref_causal_share
            self.ref_delay[ids] = self.noise_rng.integers(self._causal_lo, self._causal_hi + 1, len(ids))
        if self.cfg.rest_start > 0:  # (no draw otherwise: existing runs keep their random streams)
            mask = self.rng.random(len(ids)) < self.cfg.rest_start
            rest = ids[mask]
            vel = {}
            if self.cfg.rest_velocity > 0 and len(rest):  # a share u of the reference's velocities
                vel = reference_velocities(self.bank, g[mask], self.rng.random(len(rest)) * self.cfg.rest_velocity)
            bal = None
            if self.cfg.rest_balance_speed > 0 and len(rest):
                bal = np.hypot(*self.bank.body_vel[g[mask], 0, :2].T) < self.cfg.rest_balance_speed
            self.start_at_rest(rest, *self._rest_perturbation(rest), balance=bal, **vel)
            self.rest_starts += len(rest)

    def _rest_perturbation(self, ids: np.ndarray):
        """Root position, rotation and hinges of rest starts ``ids``: the reference's, with
        ``env.rest_noise`` (rad, hinges, clipped to their limits), ``env.rest_root_noise`` (m,
        horizontal) and ``env.rest_tilt`` (rad, a whole-body tilt about the lowest point) Gaussian errors,
        like the pose estimate a runtime reset uses."""
        pos, quat, hinges = self.sim.root_pos[ids], self.sim.root_quat[ids], self.sim.hinge_pos[ids]
        if len(ids) and self.cfg.rest_noise > 0:
            hinges = np.clip(hinges + self.rng.normal(0.0, self.cfg.rest_noise, hinges.shape),
                             sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1])
        if len(ids) and self.cfg.rest_root_noise > 0:
            pos = pos.copy()
            pos[:, :2] += self.rng.normal(0.0, self.cfg.rest_root_noise, (len(ids), 2))
        if len(ids) and self.cfg.rest_tilt > 0:  # the sites as the root noise moved them
            sites = self.sim.site_pos[ids] + (pos - self.sim.root_pos[ids])[:, None]
            pos, quat = tilted_about_lowest(pos, quat, sites, self.rng.normal(0.0, self.cfg.rest_tilt, (len(ids), 2)))
        return pos, quat, hinges

    def start_at_rest(self, ids: np.ndarray, root_pos=None, root_quat=None, hinges=None,
                      balance: np.ndarray | None = None, **velocities) -> None:
        """Put ``ids`` at rest (or at the ``velocities`` given: ``root_linvel``, ``root_angvel``,
        ``hinge_vel`` as for ``VecShadowSim.reset``), lifted clear of the floor like a fall reset, in their
        current pose or the one given (the student's runtime-style resets), those where ``balance`` (per id)
        tipped over their feet first (``sim.shadow.balanced_root``; ``"stance"``: only a standing stance, as
        ``ShadowSim.place``); the distance termination waits ``env.rest_grace_steps``."""
        from physhmr.sim.shadow import balanced_root, lifted_root

        ids = np.asarray(ids, np.int64)
        if len(ids) == 0:
            return
        pos = self.sim.root_pos[ids] if root_pos is None else np.asarray(root_pos, np.float64)
        quat = self.sim.root_quat[ids] if root_quat is None else np.asarray(root_quat, np.float64)
        hinges = self.sim.hinge_pos[ids] if hinges is None else np.asarray(hinges, np.float64)
        if balance is not None and any(balance):
            pos, quat = pos.copy(), quat.copy()
            for j, b in enumerate(balance):
                if b:
                    pos[j], quat[j] = balanced_root(self.sim.model, pos[j], quat[j], hinges[j],
                                                    require_stance=isinstance(b, str) and b == "stance")
        self.sim.reset(ids, pos, quat, hinges)
        self.sim.reset(ids, lifted_root(pos, self.sim.site_pos[ids][:, :, 2].min(-1)), quat, hinges, **velocities)
        self.grace[ids] = self.cfg.rest_grace_steps
        self.at_rest[ids] = True

    def reset(self) -> np.ndarray:
        self._reset_envs(np.arange(self.n))
        return self.observe()

    def sim_state(self) -> BodyState:
        return BodyState.from_sim(self.sim)

    def next_ref_index(self, ids: np.ndarray | None = None) -> np.ndarray:
        if ids is None:
            return self.bank.index(self.clip, self.frame + 1)
        return self.bank.index(self.clip[ids], self.frame[ids] + 1)

    def set_causal(self, ids: np.ndarray, delay: int | np.ndarray) -> None:
        """Envs ``ids`` see a causal reference with newest frame ``delay`` ticks old (>= 0) from now on (their
        episode's draw of ``env.ref_causal_share``; the student's env and the evaluation set it)."""
        delay = np.broadcast_to(np.asarray(delay, np.int64), (len(ids),))
        if np.any(delay < 0):
            raise ValueError(f"causal reference delay {delay.min()} < 0: a causal reference cannot be ahead")
        self.ref_causal[ids] = True
        self.ref_delay[ids] = delay

    def causal_poses(self, ids: np.ndarray):
        """(cur, nxt) Poses (batched) of envs ``ids``' causal reference: cur = the reference at t - delay (at
        least the clip's first frame), nxt = its one-tick constant-velocity extrapolation from the frame before
        (nxt = cur at the clip's first frame: no velocity yet)."""
        from physhmr.runtime.stages import Pose, extrapolate

        f = self.frame[ids] - self.ref_delay[ids]
        gc = self.bank.index(self.clip[ids], np.maximum(f, 0))
        gp = self.bank.index(self.clip[ids], np.maximum(f - 1, 0))
        b = self.bank
        cur = Pose(b.body_pos[gc, 0], b.body_quat[gc, 0], b.hinges[gc])
        prev = Pose(b.body_pos[gp, 0], b.body_quat[gp, 0], b.hinges[gp])
        return cur, extrapolate(prev, cur, 1.0)

    def _causal_rows(self, ids: np.ndarray) -> BodyState:
        from physhmr.runtime.stages import ReferenceState

        if self._ref_state is None:
            self._ref_state = ReferenceState()
        cur, nxt = self.causal_poses(ids)
        return self._ref_state(cur, nxt, PHYSICS_SPEC.control_dt)

    def observed_reference(self, g: np.ndarray, ids: np.ndarray | None = None) -> BodyState:
        """The reference state at bank rows ``g`` (the next frames of envs ``ids``, default all) as the policy
        sees it: clean; for the causal episodes (``env.ref_causal_share``) the extrapolation of an older frame
        (:meth:`causal_poses`); for the episodes drawn by ``env.ref_noise_share`` then shifted by their offset
        and jittered per body (velocities stay clean)."""
        ref = self.bank.state(np.asarray(g))  # (index arrays: its arrays are copies, not views of the bank)
        ids_all = np.arange(self.n) if ids is None else np.asarray(ids)
        c = self.ref_causal[ids_all]
        if c.any():
            rows = self._causal_rows(ids_all[c])
            for k in ("body_pos", "body_quat", "body_vel", "body_angvel"):
                getattr(ref, k)[c] = getattr(rows, k)
        m = self.ref_noisy if ids is None else self.ref_noisy[ids]
        if not m.any():
            return ref
        offset = self.ref_offset if ids is None else self.ref_offset[ids]
        pos = ref.body_pos.copy()
        jitter = self.noise_rng.normal(0.0, self.cfg.ref_noise_body, (int(m.sum()),) + pos.shape[1:])
        pos[m] += offset[m][:, None, :] + jitter
        return BodyState(pos, ref.body_quat, ref.body_vel, ref.body_angvel)

    def observe(self, ids: np.ndarray | None = None) -> np.ndarray:
        """The policy's observation of envs ``ids`` (default all), row-wise."""
        return teacher_obs(self.sim_state().take(ids), self.observed_reference(self.next_ref_index(ids), ids))

    def base_targets(self) -> np.ndarray:
        g = self.next_ref_index()
        base = self.bank.hinges[g]
        vel = self.bank.dof_vel[g]
        if self.ref_causal.any():  # Track's base: the extrapolated hinges and their one-tick velocity
            ids = np.nonzero(self.ref_causal)[0]
            cur, nxt = self.causal_poses(ids)
            base, vel = base.copy(), vel.copy()
            base[ids] = nxt.hinges
            vel[ids] = (nxt.hinges - cur.hinges) / PHYSICS_SPEC.control_dt
        if self.ref_noisy.any():  # the runtime's base is Kin's hinges
            base = base.copy()
            m = self.ref_noisy
            base[m] += self.noise_rng.normal(0.0, self.cfg.ref_noise_hinge, (int(m.sum()), base.shape[1]))
        if self.cfg.residual_base == "pd_ff":
            base = base + _FF * vel
        elif self.cfg.residual_base != "ref":
            raise ValueError(f"env.residual_base must be 'ref' or 'pd_ff', got {self.cfg.residual_base!r}")
        return base

    def targets(self, actions: np.ndarray) -> np.ndarray:
        """Absolute PD targets for residual actions (what a student distils)."""
        return self.base_targets() + self.scale * np.clip(actions, -1.0, 1.0)

    def reward_terms(self, sim: BodyState, ref: BodyState) -> dict[str, np.ndarray]:
        """Weighted reward terms (N,) each, after a step (the student's env adds its own)."""
        return imitation_terms(sim, ref, self.sim.power(), self.reward_cfg)

    def after_step(self, info: dict) -> None:
        """Hook run after the physics step and before auto-resets (the student's env records AMP frames)."""

    def step(self, actions: np.ndarray):
        actions = np.asarray(actions, np.float64)
        if not np.all(np.isfinite(actions)):
            raise FloatingPointError("ImitationEnv.step: policy produced non-finite actions")
        return self.step_targets(self.targets(actions))

    def step_targets(self, targets: np.ndarray):
        """One control step with absolute PD targets (N, 69); returns as :meth:`step`."""
        targets = np.asarray(targets, np.float64)
        if not np.all(np.isfinite(targets)):
            raise FloatingPointError("ImitationEnv.step_targets: non-finite PD targets")
        diverged = self.sim.step(targets)
        self.frame += 1
        self.steps += 1
        g = self.bank.index(self.clip, self.frame)
        sim, ref = self.sim_state(), self.bank.state(g)
        terms = self.reward_terms(sim, ref)
        if diverged.any():  # an exploded state earns nothing (its terms reach -1e12; the log shows what PPO gets)
            terms = {k: np.where(diverged, 0.0, v) for k, v in terms.items()}
        reward = sum(terms.values())
        limit = self.cfg.termination_distance
        if self.cfg.rest_termination_distance > 0:  # rest starts may trail the reference by more
            limit = np.where(self.at_rest, self.cfg.rest_termination_distance, limit)
        far = max_body_distance(sim, ref) > limit
        # a fall ends a rest-start episode even inside its grace (else it lies there until the grace ends)
        fell = self.sim.fallen() & self.at_rest
        terminated = (far & (self.steps > self.grace)) | fell | diverged
        clip_end = self.frame >= self.bank.lengths[self.clip] - 1
        time_out = ((self.steps >= self.cfg.episode_steps) | clip_end) & ~terminated
        done = terminated | time_out
        self.ret += reward
        info = {"time_outs": time_out, "terms": terms, "episodes": [], "diverged": int(diverged.sum()),
                "terminated": terminated}
        self.after_step(info)
        obs = self.observe()  # of every env before auto-resets: the time-outs' bootstrapping target
        info["terminal_obs"] = obs
        if done.any():
            ids = np.nonzero(done)[0]
            a = self.cfg.hard_negative_ema
            for i in ids:
                c = int(self.clip[i])
                failed = bool(terminated[i])
                info["episodes"].append(Episode(c, int(self.steps[i]), failed, float(self.ret[i]),
                                                  bool(self.at_rest[i])))
                self.fail_ema[c] = (1 - a) * self.fail_ema[c] + a * float(failed)
                if not self.at_rest[i]:
                    self.track_fail_ema[c] = (1 - a) * self.track_fail_ema[c] + a * float(failed)
            self._reset_envs(ids)
            obs = _replace_rows(obs, ids, self.observe(ids))  # a copy: only the reset envs' rows changed
        return obs, reward.astype(np.float32), done, info


def _replace_rows(obs, ids: np.ndarray, rows):
    """A copy of ``obs`` (an array, or a dict of arrays, with one row per env) with rows ``ids`` replaced."""
    if isinstance(obs, dict):
        return {k: _replace_rows(v, ids, rows[k]) for k, v in obs.items()}
    out = obs.copy()
    out[ids] = rows
    return out
