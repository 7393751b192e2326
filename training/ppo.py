"""PPO (torch): model, rollout storage, and the algorithm (act → process_env_step → compute_returns → update).

- GAE with bootstrapping on time-outs: at a time-out the env's terminal observation's value is
  added as γ·V(s_T) to that step's reward, and the trace is then cut like any episode end; only a
  real termination contributes no future value.
- Running observation normalisation (``RunningNorm``, all-reduced across ranks under DDP).
- Clipped surrogate (clip 0.2), clipped value loss, bounds loss on means outside [-1, 1],
  gradient-norm clipping at 50, fixed log-std.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from .config import PPOConfig


def _dist() -> bool:
    return dist.is_available() and dist.is_initialized()


class RunningNorm(nn.Module):
    """Running mean/variance of observations (parallel Welford), applied with clipping."""

    def __init__(self, size: int, clip: float = 5.0, eps: float = 1e-5):
        super().__init__()
        self.clip = clip
        self.eps = eps
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(size, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.detach().to(torch.float64).reshape(-1, self.mean.numel())
        n = torch.tensor(float(x.shape[0]), dtype=torch.float64)
        s = x.sum(0)
        ss = (x * x).sum(0)
        if _dist():
            buf = torch.cat([n.reshape(1), s, ss])
            dist.all_reduce(buf)
            n, s, ss = buf[0], buf[1:1 + s.numel()], buf[1 + s.numel():]
        bmean = s / n
        bvar = torch.clamp(ss / n - bmean * bmean, min=0.0)
        tot = self.count + n
        delta = bmean - self.mean
        self.mean += delta * n / tot
        m2 = self.var * self.count + bvar * n + delta * delta * self.count * n / tot
        self.var.copy_(m2 / tot)
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m = self.mean.to(x.dtype)
        s = torch.sqrt(self.var.to(x.dtype) + self.eps)
        return torch.clamp((x - m) / s, -self.clip, self.clip)


def bf16_native() -> bool:
    """Whether this CPU has native bfloat16 matrix products for torch (oneDNN: AVX-512-BF16 or AMX)."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def make_adam(params, lr: float) -> torch.optim.Adam:
    """Adam with torch's fused CPU kernel (one pass over all parameters: ~1 ms instead of ~5 for an actor +
    critic step; the same update up to float rounding)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def load_adam_state(opt: torch.optim.Optimizer, state: dict) -> None:
    """``opt.load_state_dict(state)`` keeping ``opt``'s own kernel choice (fused/foreach): a checkpoint
    written before the fused kernel would otherwise switch it back."""
    kernel = [{k: g.get(k) for k in ("fused", "foreach")} for g in opt.param_groups]
    opt.load_state_dict(state)
    for g, kv in zip(opt.param_groups, kernel):
        g.update(kv)


def mlp(inp: int, hidden: list[int], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.SiLU()]
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


def mlp_widths(state: dict, prefix: str) -> list[int]:
    """The hidden widths of the :func:`mlp` stored under ``prefix`` (e.g. ``"actor."``) in a state dict."""
    ws = sorted((int(k[len(prefix):].split(".")[0]), v) for k, v in state.items()
                if k.startswith(prefix) and k.endswith(".weight"))
    return [int(w.shape[0]) for _, w in ws[:-1]]


def widen_mlp_state(state: dict, prefix: str, hidden: list[int], gen: torch.Generator | None = None) -> dict:
    """A copy of ``state`` whose :func:`mlp` under ``prefix`` has the hidden widths ``hidden`` (each >= the
    stored one, the same depth) and computes exactly the same function (from session 31).

    Each layer's new units get incoming weights drawn as :class:`torch.nn.Linear` draws them (uniform in
    ±1/sqrt(fan_in)) and a zero bias; every weight from a new unit into an old unit or into the output is zero.
    So the old units see what they saw and the output is unchanged, while the gradient reaches the zero weights
    at once (the new units' activations are not zero) and through them the new units' own.
    """
    old = mlp_widths(state, prefix)
    if len(old) != len(hidden):
        raise ValueError(f"{prefix.rstrip('.')}: cannot widen hidden layers {old} to {list(hidden)} "
                         f"(the depth must stay {len(old)})")
    if any(h < o for h, o in zip(hidden, old)):
        raise ValueError(f"{prefix.rstrip('.')}: cannot narrow hidden layers {old} to {list(hidden)}")
    out = dict(state)
    idx = sorted(int(k[len(prefix):].split(".")[0]) for k in state
                 if k.startswith(prefix) and k.endswith(".weight"))
    n_in = int(state[f"{prefix}{idx[0]}.weight"].shape[1])
    widths_in = [n_in] + list(hidden)
    for layer, i in enumerate(idx):
        w, b = state[f"{prefix}{i}.weight"], state[f"{prefix}{i}.bias"]
        o_rows, o_cols = w.shape
        rows = hidden[layer] if layer < len(hidden) else o_rows
        cols = widths_in[layer]
        bound = 1.0 / float(np.sqrt(cols))
        nw = torch.zeros(rows, cols, dtype=w.dtype)
        nw[o_rows:] = (torch.rand(rows - o_rows, cols, generator=gen, dtype=w.dtype) * 2.0 - 1.0) * bound
        nw[:o_rows, :o_cols] = w  # the old units' weights; [:o_rows, o_cols:] (new -> old) stays zero
        nb = torch.zeros(rows, dtype=b.dtype)
        nb[:o_rows] = b
        out[f"{prefix}{i}.weight"], out[f"{prefix}{i}.bias"] = nw, nb
    return out


class ActorCritic(nn.Module):
    """Gaussian actor with fixed log-std and a value critic, sharing one observation normaliser."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: PPOConfig, critic_obs_dim: int | None = None):
        super().__init__()
        self.obs_norm = RunningNorm(obs_dim, cfg.obs_clip)
        self.critic_obs_norm = RunningNorm(critic_obs_dim, cfg.obs_clip) if critic_obs_dim else None
        self.value_norm = RunningNorm(1, clip=1e6)
        self.actor = mlp(obs_dim, cfg.actor_hidden, act_dim)
        self.critic = mlp(critic_obs_dim or obs_dim, cfg.critic_hidden, 1)
        self.register_buffer("log_std", torch.full((act_dim,), float(cfg.log_std)))
        self.critic_bf16 = bool(cfg.critic_bf16)
        with torch.no_grad():  # small initial actions: start near the residual base
            self.actor[-1].weight.mul_(0.01)
            self.actor[-1].bias.zero_()

    def act_mean(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(self.obs_norm(obs))

    def value_normalized(self, obs: torch.Tensor, critic_obs: torch.Tensor | None = None) -> torch.Tensor:
        """Critic output in units of the running return statistics (rl_games' normalize_value); float32
        (the hidden layers' products in bfloat16 when ``ppo.critic_bf16``)."""
        x = self.critic_obs_norm(critic_obs) if self.critic_obs_norm is not None else self.obs_norm(obs)
        if not (self.critic_bf16 and x.device.type == "cpu"):
            return self.critic(x).squeeze(-1)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            h = self.critic[:-1](x)
        return self.critic[-1](h.float()).squeeze(-1)  # the output layer in float32: no bf16 step in the value

    def denorm_value(self, v: torch.Tensor) -> torch.Tensor:
        return v * torch.sqrt(self.value_norm.var.float() + self.value_norm.eps) + self.value_norm.mean.float()

    def norm_value(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.value_norm.mean.float()) / torch.sqrt(self.value_norm.var.float() + self.value_norm.eps)

    def value(self, obs: torch.Tensor, critic_obs: torch.Tensor | None = None) -> torch.Tensor:
        return self.denorm_value(self.value_normalized(obs, critic_obs))

    def forward(self, obs, actions, critic_obs=None):
        """(log_prob, value, mean) for the update (one DDP forward)."""
        mean = self.act_mean(obs)
        std = torch.exp(self.log_std)
        logp = torch.distributions.Normal(mean, std).log_prob(actions).sum(-1)
        return logp, self.value_normalized(obs, critic_obs), mean


@dataclass
class Batch:
    obs: torch.Tensor
    actions: torch.Tensor
    logp: torch.Tensor
    values: torch.Tensor
    returns: torch.Tensor
    advantages: torch.Tensor
    critic_obs: torch.Tensor | None = None
    mask: torch.Tensor | None = None


class RolloutStorage:
    """Typed per-step transitions for T steps × N envs.  ``critic_obs_dim``: also store the
    asymmetric critic's observation; ``mask`` (always stored, 1 by default) marks the steps whose
    action the policy itself chose (the surrogate averages over those only)."""

    def __init__(self, T: int, N: int, obs_dim: int, act_dim: int, critic_obs_dim: int | None = None):
        self.T, self.N = T, N
        self.obs = torch.zeros(T, N, obs_dim)
        self.critic_obs = torch.zeros(T, N, critic_obs_dim) if critic_obs_dim else None
        self.mask = torch.ones(T, N)
        self.actions = torch.zeros(T, N, act_dim)
        self.logp = torch.zeros(T, N)
        self.values = torch.zeros(T, N)
        self.rewards = torch.zeros(T, N)
        self.dones = torch.zeros(T, N)
        self.returns = torch.zeros(T, N)
        self.advantages = torch.zeros(T, N)
        self.t = 0

    def add(self, obs, actions, logp, values, rewards, dones, critic_obs=None, mask=None) -> None:
        if self.t >= self.T:
            raise IndexError("RolloutStorage is full; call clear() after the update")
        if (critic_obs is None) != (self.critic_obs is None):
            raise ValueError("RolloutStorage.add: critic_obs must be given exactly when the storage was built with critic_obs_dim")
        self.obs[self.t] = obs
        if critic_obs is not None:
            self.critic_obs[self.t] = critic_obs
        self.mask[self.t] = 1.0 if mask is None else mask.float()
        self.actions[self.t] = actions
        self.logp[self.t] = logp
        if values is not None:  # None: PPO.compute_returns fills the rollout's values in one pass
            self.values[self.t] = values
        self.rewards[self.t] = rewards
        self.dones[self.t] = dones
        self.t += 1

    def clear(self) -> None:
        self.t = 0


def compute_gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """GAE over (T, N). ``dones`` cut the trace (time-out rewards already include γ·V(s_T)).

    Returns (returns, advantages).
    """
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(last_value)
    next_value = last_value
    for t in reversed(range(T)):
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
        next_value = values[t]
    return adv + values, adv


class PPO:
    def __init__(self, model: ActorCritic, cfg: PPOConfig, num_envs: int, obs_dim: int, act_dim: int,
                 ddp_model: nn.Module | None = None, critic_obs_dim: int | None = None):
        self.model = model
        self.train_model = ddp_model if ddp_model is not None else model
        self.cfg = cfg
        self.lr = cfg.lr
        self.opt = make_adam(model.parameters(), cfg.lr)
        if model.critic_bf16 and not bf16_native():  # here, not in ActorCritic: a policy loaded only to act never runs its critic
            warnings.warn("ppo.critic_bf16: this CPU has no native bfloat16 matrix products; the critic will be "
                          "slower than in float32 (set ppo.critic_bf16 = false)", RuntimeWarning, stacklevel=2)
        self.storage = RolloutStorage(cfg.horizon, num_envs, obs_dim, act_dim, critic_obs_dim)
        self._deferred = False  # this rollout's values are left to compute_returns (act(..., value=False))
        self._pending: list = []  # its time-outs: (step, env ids, terminal obs, terminal critic obs)

    # -- rollout
    @torch.no_grad()
    def act(self, obs: torch.Tensor, critic_obs: torch.Tensor | None = None, value: bool = True):
        """(action, log-prob, value) at ``obs``; ``value=False`` leaves the value to :meth:`compute_returns`
        (``None`` here), which evaluates the critic on the whole rollout in one batched pass: the critic
        does not change during a rollout, so the values are the same, at a fraction of the per-step cost."""
        mean = self.model.act_mean(obs)
        std = torch.exp(self.model.log_std)
        dist_ = torch.distributions.Normal(mean, std)
        a = dist_.sample()
        return a, dist_.log_prob(a).sum(-1), (self.model.value(obs, critic_obs) if value else None)

    @torch.no_grad()
    def process_env_step(self, obs, actions, logp, values, rewards, dones, time_outs, terminal_obs,
                         critic_obs=None, terminal_critic_obs=None, mask=None) -> None:
        """Store one step.  ``values`` ``None`` (from ``act(..., value=False)``): the time-outs' bootstrap
        values are deferred with them to :meth:`compute_returns`."""
        rewards = rewards.clone()
        if self.storage.t == 0:
            self._pending = []
            self._deferred = values is None
        if (values is None) != self._deferred:
            raise ValueError("PPO.process_env_step: give values on every step of a rollout or on none")
        if time_outs.any():
            tc = terminal_critic_obs[time_outs] if terminal_critic_obs is not None else None
            if self._deferred:
                self._pending.append((self.storage.t, torch.nonzero(time_outs).squeeze(-1),
                                      terminal_obs[time_outs].clone(), None if tc is None else tc.clone()))
            else:
                rewards[time_outs] += self.cfg.gamma * self.model.value(terminal_obs[time_outs], tc)
        self.storage.add(obs, actions, logp, values, rewards, dones.float(), critic_obs, mask)

    @torch.no_grad()
    def compute_returns(self, last_obs: torch.Tensor, last_critic_obs: torch.Tensor | None = None) -> None:
        s = self.storage
        if self._deferred and s.t > 0:
            self._fill_deferred_values()
        last_v = self.model.value(last_obs, last_critic_obs)
        s.returns, s.advantages = compute_gae(s.rewards, s.values, s.dones, last_v, self.cfg.gamma, self.cfg.lam)

    def _fill_deferred_values(self) -> None:
        """The rollout's values, and its time-outs' γ·V(s_T) bootstraps, in one critic pass each."""
        s = self.storage
        n = s.T * s.N
        cobs = s.critic_obs.reshape(n, -1) if s.critic_obs is not None else None
        s.values.copy_(self.model.value(s.obs.reshape(n, -1), cobs).reshape(s.T, s.N))
        if self._pending:
            t_idx = torch.cat([torch.full_like(ids, t) for t, ids, _, _ in self._pending])
            e_idx = torch.cat([ids for _, ids, _, _ in self._pending])
            obs_T = torch.cat([o for _, _, o, _ in self._pending])
            tc = torch.cat([c for _, _, _, c in self._pending]) if self._pending[0][3] is not None else None
            s.rewards[t_idx, e_idx] += self.cfg.gamma * self.model.value(obs_T, tc)
        self._pending = []
        self._deferred = False

    # -- learning
    def update(self, generator: torch.Generator | None = None, policy_frozen: bool = False,
               surrogate: bool = True, aux_loss=None) -> dict[str, float]:
        """PPO epochs over the stored rollout. ``policy_frozen``: critic-only (warm-up).
        ``surrogate=False`` drops the policy-gradient term (distillation alone); ``aux_loss(idx, mean)
        -> (loss, logs)`` adds a term on the minibatch (the student's distillation loss, eq. 6)."""
        s, cfg = self.storage, self.cfg
        self.model.value_norm.update(s.returns.reshape(-1, 1))
        n = s.T * s.N
        flat = Batch(s.obs.reshape(n, -1), s.actions.reshape(n, -1), s.logp.reshape(n), s.values.reshape(n),
                     s.returns.reshape(n), s.advantages.reshape(n),
                     s.critic_obs.reshape(n, -1) if s.critic_obs is not None else None, s.mask.reshape(n))
        adv = flat.advantages
        if _dist():
            stats = torch.stack([adv.sum(), (adv * adv).sum(), torch.tensor(float(n))])
            dist.all_reduce(stats)
            mu = stats[0] / stats[2]
            sd = torch.sqrt(torch.clamp(stats[1] / stats[2] - mu * mu, min=1e-12))
        else:
            mu, sd = adv.mean(), adv.std()
        adv = (adv - mu) / (sd + 1e-8)
        mb = n // cfg.minibatches
        logs = {"loss/policy": 0.0, "loss/value": 0.0, "loss/bounds": 0.0, "ppo/clip_frac": 0.0, "ppo/kl": 0.0,
                "ppo/grad_norm": 0.0}
        k = 0
        for _ in range(cfg.epochs):
            perm = torch.randperm(n, generator=generator)
            for i in range(cfg.minibatches):
                idx = perm[i * mb:(i + 1) * mb]
                cobs = flat.critic_obs[idx] if flat.critic_obs is not None else None
                logp, v, mean = self.train_model(flat.obs[idx], flat.actions[idx], cobs)
                log_ratio = logp - flat.logp[idx]
                ratio = torch.exp(log_ratio)
                with torch.no_grad():
                    kl = float(((ratio - 1) - log_ratio).mean())
                    if _dist():
                        t_kl = torch.tensor([kl])
                        dist.all_reduce(t_kl)
                        kl = float(t_kl) / dist.get_world_size()
                    if cfg.desired_kl > 0 and not policy_frozen and surrogate:
                        if kl > 2.0 * cfg.desired_kl:
                            self.lr = max(cfg.lr_min, self.lr / 1.5)
                        elif kl < 0.5 * cfg.desired_kl:
                            self.lr = min(cfg.lr_max, self.lr * 1.5)
                        for g in self.opt.param_groups:
                            g["lr"] = self.lr
                a = adv[idx]
                surr = torch.min(ratio * a, torch.clamp(ratio, 1 - cfg.clip, 1 + cfg.clip) * a)
                m = flat.mask[idx]
                pl = -(surr * m).sum() / torch.clamp(m.sum(), min=1.0)
                v_old = self.model.norm_value(flat.values[idx])
                v_clip = v_old + torch.clamp(v - v_old, -cfg.value_clip, cfg.value_clip)
                ret = self.model.norm_value(flat.returns[idx])
                vl = torch.max((v - ret) ** 2, (v_clip - ret) ** 2).mean()
                bl = (torch.clamp(mean - 1.0, min=0) ** 2 + torch.clamp(-1.0 - mean, min=0) ** 2).sum(-1).mean()
                if policy_frozen:
                    loss = cfg.value_coef * vl
                else:
                    loss = (pl if surrogate else 0.0) + cfg.value_coef * vl + cfg.bounds_coef * bl
                    if aux_loss is not None:
                        al, alogs = aux_loss(idx, mean)
                        loss = loss + al
                        for key, val in alogs.items():
                            logs[key] = logs.get(key, 0.0) + float(val)
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                gn = nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
                self.opt.step()
                with torch.no_grad():
                    logs["loss/policy"] += float(pl)
                    logs["loss/value"] += float(vl)
                    logs["loss/bounds"] += float(bl)
                    logs["ppo/clip_frac"] += float(((ratio - 1).abs() > cfg.clip).float().mean())
                    logs["ppo/kl"] += kl
                    logs["ppo/grad_norm"] += float(gn)
                k += 1
        s.clear()
        out = {key: val / k for key, val in logs.items()}
        out["ppo/lr"] = self.lr
        return out
