"""Imitation reward terms: small pure functions of (sim, reference) state, numpy, batched (N, ...).

``imitation_terms`` returns a dict keyed like ``RewardConfig``'s weights; the env scales, sums
and logs each as ``reward/<name>``.
"""

from __future__ import annotations

import numpy as np

from physhmr.sim.observations import BodyState
from physhmr.sim.rotations import quat_angle, quat_conj, quat_mul

from .config import RewardConfig


def pos_error_sq(sim: BodyState, ref: BodyState) -> np.ndarray:
    """Mean over bodies and xyz of the squared position difference (N,)."""
    return ((ref.body_pos - sim.body_pos) ** 2).mean(axis=(1, 2))


def rot_error_sq(sim: BodyState, ref: BodyState) -> np.ndarray:
    """Mean over bodies of the squared rotation-difference angle (N,)."""
    return (quat_angle(quat_mul(ref.body_quat, quat_conj(sim.body_quat))) ** 2).mean(axis=1)


def vel_error_sq(sim: BodyState, ref: BodyState) -> np.ndarray:
    return ((ref.body_vel - sim.body_vel) ** 2).mean(axis=(1, 2))


def angvel_error_sq(sim: BodyState, ref: BodyState) -> np.ndarray:
    return ((ref.body_angvel - sim.body_angvel) ** 2).mean(axis=(1, 2))


def max_body_distance(sim: BodyState, ref: BodyState) -> np.ndarray:
    return np.linalg.norm(ref.body_pos - sim.body_pos, axis=-1).max(axis=1)


def imitation_terms(sim: BodyState, ref: BodyState, power: np.ndarray, cfg: RewardConfig) -> dict[str, np.ndarray]:
    """Weighted reward terms (already multiplied by their weights), each (N,)."""
    return {
        "pos": cfg.w_pos * np.exp(-cfg.k_pos * pos_error_sq(sim, ref)),
        "rot": cfg.w_rot * np.exp(-cfg.k_rot * rot_error_sq(sim, ref)),
        "vel": cfg.w_vel * np.exp(-cfg.k_vel * vel_error_sq(sim, ref)),
        "angvel": cfg.w_angvel * np.exp(-cfg.k_angvel * angvel_error_sq(sim, ref)),
        "power": -cfg.w_power * power,
    }


def energy_term(hinge_vel_prev: np.ndarray, hinge_vel: np.ndarray, dt: float, w: float) -> np.ndarray:
    """R_energy = −w · mean over hinges of q̈², q̈ = (q̇_t − q̇_{t−1}) / dt (N,)."""
    qdd = (np.asarray(hinge_vel) - np.asarray(hinge_vel_prev)) / dt
    return -w * (qdd * qdd).mean(axis=-1)
