"""Observation builders (numpy, batched over a leading N axis) laid out as ``obs_spec`` declares.

One implementation, used by the training environments and by the runtime.  All inputs are
world-frame arrays: body_pos (N, 24, 3), body_quat (N, 24, 4) (w, x, y, z), body_vel and
body_angvel (N, 24, 3).  Outputs are float32.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import obs_spec as spec
from . import skeleton as sk
from .rotations import heading_quat, heading_quat_inv, quat_conj, quat_mul, quat_rotate, quat_to_6d


@dataclass
class BodyState:
    """World-frame state of N humanoids (sim or reference)."""

    body_pos: np.ndarray
    body_quat: np.ndarray
    body_vel: np.ndarray
    body_angvel: np.ndarray

    @classmethod
    def from_sim(cls, sim) -> "BodyState":
        return cls(sim.body_pos, sim.body_quat, sim.body_vel, sim.body_angvel)


def _hinv(root_quat: np.ndarray, nb: int) -> np.ndarray:
    h = heading_quat_inv(root_quat)  # (N, 4)
    return np.broadcast_to(h[:, None, :], (h.shape[0], nb, 4))


def self_obs(s: BodyState) -> np.ndarray:
    """PHC self observation (N, 358)."""
    root_pos = s.body_pos[:, 0]
    n = root_pos.shape[0]
    hinv = _hinv(s.body_quat[:, 0], sk.NUM_BODIES)
    rel = s.body_pos[:, 1:] - root_pos[:, None]
    parts = [
        root_pos[:, 2:3],
        quat_rotate(hinv[:, 1:], rel).reshape(n, -1),
        quat_to_6d(quat_mul(hinv, s.body_quat)).reshape(n, -1),
        quat_rotate(hinv, s.body_vel).reshape(n, -1),
        quat_rotate(hinv, s.body_angvel).reshape(n, -1),
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)


def task_obs(sim: BodyState, ref: BodyState) -> np.ndarray:
    """PHC imitation task observation (N, 576): reference vs simulated state, heading frame."""
    n = sim.body_pos.shape[0]
    root_quat = sim.body_quat[:, 0]
    hinv = _hinv(root_quat, sk.NUM_BODIES)
    hq = np.broadcast_to(heading_quat(root_quat)[:, None, :], hinv.shape)
    diff_rot = quat_mul(ref.body_quat, quat_conj(sim.body_quat))
    diff_rot_local = quat_mul(quat_mul(hinv, diff_rot), hq)
    parts = [
        quat_rotate(hinv, ref.body_pos - sim.body_pos).reshape(n, -1),
        quat_to_6d(diff_rot_local).reshape(n, -1),
        quat_rotate(hinv, ref.body_vel - sim.body_vel).reshape(n, -1),
        quat_rotate(hinv, ref.body_angvel - sim.body_angvel).reshape(n, -1),
        quat_rotate(hinv, ref.body_pos - sim.body_pos[:, :1]).reshape(n, -1),
        quat_to_6d(quat_mul(hinv, ref.body_quat)).reshape(n, -1),
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)


def teacher_obs(sim: BodyState, ref: BodyState) -> np.ndarray:
    """Teacher input (N, 934) = self obs ++ task obs."""
    return np.concatenate([self_obs(sim), task_obs(sim, ref)], axis=1)


def amp_frame(body_pos, body_quat, body_vel, body_angvel, hinge_pos, hinge_vel) -> np.ndarray:
    """One AMP frame per humanoid (N, 163); stack ``AMP_WINDOW`` of them for the discriminator."""
    n = body_pos.shape[0]
    rq = body_quat[:, 0]
    hinv = heading_quat_inv(rq)
    key = np.array([sk.BODY_INDEX[b] for b in sk.AMP_KEY_BODIES])
    rel = body_pos[:, key] - body_pos[:, :1]
    rq_b = np.broadcast_to(quat_conj(rq)[:, None], (n, len(key), 4))
    parts = [
        body_pos[:, 0, 2:3],
        quat_to_6d(quat_mul(hinv, rq)),
        quat_rotate(hinv, body_vel[:, 0]),
        quat_rotate(hinv, body_angvel[:, 0]),
        hinge_pos,
        hinge_vel,
        quat_rotate(rq_b, rel).reshape(n, -1),
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)


def check_layout(group: str, obs: np.ndarray) -> None:
    """Raise ValueError if ``obs`` does not have the size the spec declares for ``group``."""
    size = spec.GROUPS[group].size
    if obs.shape[-1] != size:
        raise ValueError(f"observation group {group!r}: got {obs.shape[-1]} values, spec v{spec.OBS_SPEC_VERSION} declares {size}")
