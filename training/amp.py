"""Adversarial motion prior (AMP) for the student: discriminator, replay buffer, real-motion sampler.

The discriminator reads windows of ``obs_spec.AMP_WINDOW`` (10) frames at 30 Hz, each frame built by
``sim.observations.amp_frame`` (root height, heading-frame root rotation 6-D, local root linear and
angular velocity, 69 hinge positions and velocities, hands and feet in the root frame) — the same
function for the mocap (real) windows and the policy's (fake) ones.

Loss (least squares GAN): (D(real) − 1)² + (D(fake) + 1)² + ``gp_weight`` · ‖∇D(real)‖² (the
gradient penalty on real samples, w.r.t. the normalised input) + ``logit_reg`` · Σ w²(output layer) +
``weight_decay`` · Σ w²(all layers) — the last two keep D off its ±1 targets, where the reward is flat.  Style reward:
r = max(0, 1 − 0.25 (D(fake) − 1)²).  Fake samples mix the newest rollout with a replay buffer of
older policy windows.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from physhmr.sim import obs_spec
from physhmr.sim.observations import amp_frame

from .config import AMPConfig
from .ppo import RunningNorm, load_adam_state, make_adam, mlp
from .reference import ReferenceBank

FRAME_DIM = obs_spec.AMP_FRAME.size
WINDOW = obs_spec.AMP_WINDOW


def bank_amp_frames(bank: ReferenceBank) -> np.ndarray:
    """AMP frames (F, 163) of every reference frame (the real motion)."""
    out = np.empty((len(bank.hinges), FRAME_DIM), np.float32)
    step = 4096
    for a in range(0, len(out), step):
        b = min(a + step, len(out))
        out[a:b] = amp_frame(bank.body_pos[a:b], bank.body_quat[a:b], bank.body_vel[a:b], bank.body_angvel[a:b],
                             bank.hinges[a:b], bank.dof_vel[a:b])
    return out


def window_indices(bank: ReferenceBank, clip: np.ndarray, end_frame: np.ndarray) -> np.ndarray:
    """(k, WINDOW) global frame indices of the windows ending at ``end_frame`` of ``clip`` (frames
    before the clip's start repeat its first frame)."""
    offs = np.arange(-WINDOW + 1, 1)
    f = np.clip(np.asarray(end_frame)[:, None] + offs[None], 0, None)
    return bank.index(np.asarray(clip)[:, None], f)


class Discriminator(nn.Module):
    def __init__(self, hidden: list[int], obs_clip: float = 5.0):
        super().__init__()
        self.norm = RunningNorm(WINDOW * FRAME_DIM, obs_clip)
        self.net = mlp(WINDOW * FRAME_DIM, hidden, 1)

    def output_weight(self) -> torch.Tensor:
        return self.net[-1].weight

    def weight_penalties(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(Σ w² of the output layer, Σ w² of every linear layer's weights)."""
        ws = [m.weight for m in self.net if isinstance(m, nn.Linear)]
        return (self.output_weight() ** 2).sum(), sum((w ** 2).sum() for w in ws)

    def forward_normed(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z).squeeze(-1)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        return self.forward_normed(self.norm(windows.reshape(windows.shape[0], -1)))


def style_reward(d: torch.Tensor) -> torch.Tensor:
    """max(0, 1 − 0.25 (d − 1)²)."""
    return torch.clamp(1.0 - 0.25 * (d - 1.0) ** 2, min=0.0)


class AMP:
    """Discriminator training and the style reward."""

    def __init__(self, cfg: AMPConfig, real_frames: np.ndarray, real_windows: np.ndarray, seed: int = 0):
        """real_frames (F, 163); real_windows (M, WINDOW) rows of frame indices into it."""
        if len(real_windows) == 0:
            raise ValueError("AMP: no real motion windows (is the train split empty?)")
        self.cfg = cfg
        self.disc = Discriminator(cfg.hidden)
        self.opt = make_adam(self.disc.parameters(), cfg.lr)
        self.real_frames = torch.from_numpy(np.asarray(real_frames, np.float32))
        self.real_windows = torch.from_numpy(np.asarray(real_windows, np.int64))
        self.replay = torch.zeros(cfg.replay_size, WINDOW * FRAME_DIM)
        self.replay_n = 0
        self.replay_i = 0
        self.gen = torch.Generator().manual_seed(seed + 4242)

    def sample_real(self, n: int) -> torch.Tensor:
        i = torch.randint(0, len(self.real_windows), (n,), generator=self.gen)
        return self.real_frames[self.real_windows[i]].reshape(n, -1)

    def add_replay(self, fake: torch.Tensor) -> None:
        fake = fake.reshape(fake.shape[0], -1)
        for row in torch.split(fake, self.cfg.replay_size):
            k = row.shape[0]
            idx = (self.replay_i + torch.arange(k)) % self.cfg.replay_size
            self.replay[idx] = row
            self.replay_i = int((self.replay_i + k) % self.cfg.replay_size)
            self.replay_n = min(self.cfg.replay_size, self.replay_n + k)

    @torch.no_grad()
    def reward(self, windows: torch.Tensor) -> torch.Tensor:
        return style_reward(self.disc(windows))

    def update(self, fake: torch.Tensor) -> dict[str, float]:
        """Train on this rollout's policy windows (k, WINDOW, 163) plus the replay buffer; returns logs."""
        cfg = self.cfg
        fake = fake.reshape(fake.shape[0], -1)
        self.disc.norm.update(torch.cat([fake, self.sample_real(fake.shape[0])]))
        logs = {"amp/loss": 0.0, "amp/d_real": 0.0, "amp/d_fake": 0.0, "amp/gp": 0.0}
        k = 0
        for _ in range(cfg.steps):
            b = cfg.batch
            nf = b // 2 if self.replay_n > 0 else b
            fi = torch.randint(0, fake.shape[0], (nf,), generator=self.gen)
            parts = [fake[fi]]
            if b - nf > 0:
                parts.append(self.replay[torch.randint(0, self.replay_n, (b - nf,), generator=self.gen)])
            f = torch.cat(parts)
            r = self.sample_real(b)
            zr = self.disc.norm(r).requires_grad_(True)
            dr = self.disc.forward_normed(zr)
            df = self.disc(f)
            grad = torch.autograd.grad(dr.sum(), zr, create_graph=True)[0]
            gp = (grad * grad).sum(-1).mean()
            logit_w, all_w = self.disc.weight_penalties()
            loss = (((dr - 1.0) ** 2).mean() + ((df + 1.0) ** 2).mean() + cfg.gp_weight * gp
                    + cfg.logit_reg * logit_w + cfg.weight_decay * all_w)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(self.disc.parameters(), cfg.grad_clip)
            self.opt.step()
            logs["amp/loss"] += float(loss.detach())
            logs["amp/d_real"] += float(dr.detach().mean())
            logs["amp/d_fake"] += float(df.detach().mean())
            logs["amp/gp"] += float(gp.detach())
            k += 1
        self.add_replay(fake)
        return {key: v / max(k, 1) for key, v in logs.items()}

    def state_dict(self) -> dict:
        return {"disc": self.disc.state_dict(), "opt": self.opt.state_dict(), "replay_n": self.replay_n,
                "replay_i": self.replay_i, "gen": self.gen.get_state()}

    def load_state_dict(self, d: dict) -> None:
        self.disc.load_state_dict(d["disc"])
        load_adam_state(self.opt, d["opt"])
        self.replay_n, self.replay_i = 0, 0  # the replay buffer is not checkpointed (refills in a few iterations)
        self.gen.set_state(d["gen"])
