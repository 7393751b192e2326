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
from .rotations import (heading_quat, heading_quat_inv, mat_to_quat, normalize, quat_conj, quat_mul, quat_rotate,
                        quat_to_6d, sixd_to_mat)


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

    def take(self, ids) -> "BodyState":
        """The humanoids ``ids`` (an index array or ``None`` for all)."""
        if ids is None:
            return self
        return BodyState(self.body_pos[ids], self.body_quat[ids], self.body_vel[ids], self.body_angvel[ids])


def _hinv(root_quat: np.ndarray, nb: int) -> np.ndarray:
    h = heading_quat_inv(root_quat)  # (N, 4)
    return np.broadcast_to(h[:, None, :], (h.shape[0], nb, 4))


def _rotate_many(hinv1: np.ndarray, *vecs: np.ndarray) -> list[np.ndarray]:
    """Rotate several (N, k_i, 3) arrays by one (N, 4) quaternion per humanoid in one call."""
    sizes = [v.shape[1] for v in vecs]
    allv = np.concatenate(vecs, axis=1)
    q = np.broadcast_to(hinv1[:, None, :], allv.shape[:2] + (4,))
    out = quat_rotate(q, allv)
    return np.split(out, np.cumsum(sizes)[:-1], axis=1)


def self_obs(s: BodyState) -> np.ndarray:
    """PHC self observation (N, 358)."""
    root_pos = s.body_pos[:, 0]
    n = root_pos.shape[0]
    h1 = heading_quat_inv(s.body_quat[:, 0])
    hinv = np.broadcast_to(h1[:, None, :], (n, sk.NUM_BODIES, 4))
    pos, vel, ang = _rotate_many(h1, s.body_pos[:, 1:] - root_pos[:, None], s.body_vel, s.body_angvel)
    parts = [
        root_pos[:, 2:3],
        pos.reshape(n, -1),
        quat_to_6d(quat_mul(hinv, s.body_quat)).reshape(n, -1),
        vel.reshape(n, -1),
        ang.reshape(n, -1),
    ]
    return np.concatenate(parts, axis=1).astype(np.float32)


def task_obs(sim: BodyState, ref: BodyState) -> np.ndarray:
    """PHC imitation task observation (N, 576): reference vs simulated state, heading frame."""
    n = sim.body_pos.shape[0]
    root_quat = sim.body_quat[:, 0]
    h1 = heading_quat_inv(root_quat)
    hinv = np.broadcast_to(h1[:, None, :], (n, sk.NUM_BODIES, 4))
    hq = np.broadcast_to(heading_quat(root_quat)[:, None, :], hinv.shape)
    diff_rot = quat_mul(ref.body_quat, quat_conj(sim.body_quat))
    rots = np.concatenate([quat_mul(quat_mul(hinv, diff_rot), hq), quat_mul(hinv, ref.body_quat)], axis=1)
    six = quat_to_6d(rots)
    dp, dv, da, rp = _rotate_many(h1, ref.body_pos - sim.body_pos, ref.body_vel - sim.body_vel,
                                  ref.body_angvel - sim.body_angvel, ref.body_pos - sim.body_pos[:, :1])
    nb = sk.NUM_BODIES
    parts = [
        dp.reshape(n, -1),
        six[:, :nb].reshape(n, -1),
        dv.reshape(n, -1),
        da.reshape(n, -1),
        rp.reshape(n, -1),
        six[:, nb:].reshape(n, -1),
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


def student_obs(sim: BodyState, sim_sites: np.ndarray, feature: np.ndarray, root_rot_next_cam: np.ndarray,
                ray_px: np.ndarray, ray_conf: np.ndarray, K: np.ndarray, T_hat_c2w: np.ndarray) -> np.ndarray:
    """The student's observation (N, 540), laid out as ``obs_spec.STUDENT``; the runtime and the
    student's training env both build it here.

    sim: the simulated humanoids; sim_sites (N, 19, 3) their keypoint sites (``skeleton.SITE_NAMES``
    order, world); feature (N, 128) the encoder's F_t; root_rot_next_cam (N, 6) its τ̄_{t+1} in the
    camera frame; ray_px (N, 12, 2) undistorted pixels of the 12 ray keypoints
    (``skeleton.RAY_SITE_NAMES``) and ray_conf (N, 12) their confidences; K (N, 3, 3) or (3, 3);
    T_hat_c2w (N, 4, 4) or (4, 4) the scale-corrected camera-to-world.  No ground-truth pose enters.
    """
    from .rays import ray_displacements, split_ray_obs

    n = sim.body_pos.shape[0]
    feature = np.asarray(feature, np.float64).reshape(n, -1)
    if feature.shape[1] != spec.FEATURE_DIM:
        raise ValueError(f"student_obs: feature has {feature.shape[1]} values, spec declares {spec.FEATURE_DIM}")
    T = np.broadcast_to(np.asarray(T_hat_c2w, np.float64), (n, 4, 4))
    Kb = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3))
    tau = sim.body_quat[:, 0]
    R_next = T[:, :3, :3] @ sixd_to_mat(np.asarray(root_rot_next_cam, np.float64).reshape(n, 6))
    dtau = quat_mul(quat_conj(tau), normalize(mat_to_quat(R_next)))
    r = ray_displacements(np.asarray(ray_px, np.float64), np.asarray(ray_conf, np.float64), Kb, T,
                          np.asarray(sim_sites)[:, sk.RAY_SITE_INDEX], tau)
    rays, rconf = split_ray_obs(r)
    return np.concatenate([self_obs(sim), feature, quat_to_6d(dtau), rays, rconf], axis=1).astype(np.float32)


GUIDANCE_MODES = ("rays", "root3d", "none")
"""Global guidance in the student observation (paper Table 3): "rays" (pixel-as-ray, the method),
"root3d" (an explicit 3-D root estimate instead: the rays slot holds its displacement from the simulated
root in the heading frame, the rest of the slot and the confidences are zero), "none" (rays and
confidences zeroed)."""


def apply_guidance(obs: np.ndarray, mode: str, sim: BodyState | None = None,
                   root_estimate: np.ndarray | None = None) -> np.ndarray:
    """``obs`` (N, 540) from :func:`student_obs` with its global guidance replaced as ``mode`` says
    (a copy; "rays" returns ``obs`` itself).  "root3d" needs ``sim`` and ``root_estimate`` (N, 3): the
    estimated world root position (the runtime's Kin root from the same frames), observed as
    R_heading⁻¹ (estimate − simulated root) in rays[0:3]."""
    if mode not in GUIDANCE_MODES:
        raise ValueError(f"student guidance must be one of {GUIDANCE_MODES}, got {mode!r}")
    if mode == "rays":
        return obs
    out = np.array(obs, np.float32, copy=True)
    sl = spec.STUDENT.slices()
    out[:, sl["rays"]] = 0.0
    out[:, sl["ray_conf"]] = 0.0
    if mode == "root3d":
        if sim is None or root_estimate is None:
            raise ValueError("apply_guidance: 'root3d' needs the simulated state and the root estimate")
        est = np.asarray(root_estimate, np.float64).reshape(-1, 3)
        d = quat_rotate(heading_quat_inv(sim.body_quat[:, 0]), est - sim.body_pos[:, 0])
        out[:, sl["rays"].start:sl["rays"].start + 3] = d
    return out


def check_layout(group: str, obs: np.ndarray) -> None:
    """Raise ValueError if ``obs`` does not have the size the spec declares for ``group``."""
    size = spec.GROUPS[group].size
    if obs.shape[-1] != size:
        raise ValueError(f"observation group {group!r}: got {obs.shape[-1]} values, spec v{spec.OBS_SPEC_VERSION} declares {size}")
