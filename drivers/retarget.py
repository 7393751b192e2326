"""Retargeting the simulated humanoid onto a rig's joints.

Input each tick is a :class:`HumanoidFrame` (what the runtime's ShadowSim knows: 69 hinge
angles, 24 body world positions and quaternions, a time stamp and the hold/reset flags).
Each rig joint reads one source (see ``rig.py``):

* ``hinge`` — direct mapping where the rig's axis agrees with one humanoid hinge;
* ``rotation`` — a body's rotation relative to another body, re-decomposed in the rig's own
  intrinsic axis order (a yaw-roll-pitch hip from the humanoid's x-y-z hinges);
* ``limb`` (kind ``arm4``) — a small analytic IK: shoulder pitch/roll from the upper-arm
  direction, elbow from the angle between upper arm and forearm, shoulder yaw from the
  forearm's plane, so the rig's elbow and wrist directions match the humanoid's.  Near the
  gimbal singularities (arm along ±y, straight elbow) the ill-defined angle keeps its
  previous value instead of jumping.

Every output is clamped to the joint's limits, so limits hold by construction; the safety
layer clamps again.  Angles are unwrapped toward the previous output (no 2π jumps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk

from .rig import LIMB_KINDS, HingeSource, LimbConfig, LimbSource, RigConfig, RotationSource

_SINGULAR = 0.05  # |cos| below this: the dependent angle is ill-defined; keep the last value


@dataclass
class HumanoidFrame:
    """One humanoid state as the runtime hands it over (shapes fixed, float64)."""

    hinges: np.ndarray  # (69,) rad, HINGE_NAMES order
    body_pos: np.ndarray  # (24, 3) world, metres
    body_quat: np.ndarray  # (24, 4) world, (w, x, y, z)
    timestamp: float  # seconds (the runtime's clock; the rig uses its own monotonic time of arrival)
    holding: bool = False  # the runtime asks the rig to hold (e.g. tracking lost)
    resetting: bool = False  # the avatar is being reset: hold now, ramp in when it clears

    def __post_init__(self):
        self.hinges = np.asarray(self.hinges, dtype=np.float64).reshape(sk.NUM_HINGES)
        self.body_pos = np.asarray(self.body_pos, dtype=np.float64).reshape(sk.NUM_BODIES, 3)
        self.body_quat = np.asarray(self.body_quat, dtype=np.float64).reshape(sk.NUM_BODIES, 4)

    def finite(self) -> bool:
        return bool(np.isfinite(self.hinges).all() and np.isfinite(self.body_pos).all()
                    and np.isfinite(self.body_quat).all())

    @classmethod
    def from_mujoco(cls, model, data, timestamp: float, **flags) -> "HumanoidFrame":
        """From a ``physhmr.sim.humanoid`` model/data after ``mj_kinematics``/``mj_step``."""
        from physhmr.sim.humanoid import HINGE_QPOS, body_ids
        ids = body_ids(model)
        return cls(np.array(data.qpos[HINGE_QPOS]), np.array(data.xpos[ids]), np.array(data.xquat[ids]),
                   timestamp, **flags)


def euler_decompose(m: np.ndarray, order: str) -> np.ndarray:
    """Rotation matrix -> intrinsic angles (a, b, c) with R = R_order[0](a) R_order[1](b) R_order[2](c)."""
    i, j, k = ("xyz".index(c) for c in order)
    cyclic = order in ("xyz", "yzx", "zxy")
    if cyclic:
        b = math.asin(max(-1.0, min(1.0, m[i, k])))
        a = math.atan2(-m[j, k], m[k, k])
        c = math.atan2(-m[i, j], m[i, i])
    else:
        b = math.asin(max(-1.0, min(1.0, -m[i, k])))
        a = math.atan2(m[j, k], m[k, k])
        c = math.atan2(m[i, j], m[i, i])
    return np.array([a, b, c])


def euler_compose(angles, order: str) -> np.ndarray:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for ax, ang in zip(order, angles):
        q = rot.quat_mul(q, rot.quat_from_axis(ax, ang))
    return rot.quat_to_mat(q)


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_DOWN = np.array([0.0, 0.0, -1.0])


def arm4_fk(pitch: float, roll: float, yaw: float, elbow: float, side: str = "left") -> tuple[np.ndarray, np.ndarray]:
    """The rig arm's unit upper-arm and forearm directions in the limb frame.

    Left arm: R = Ry(-pitch) Rx(roll) Rz(yaw); upper = R·(-z), forearm = R·Ry(-elbow)·(-z).
    The right arm is the mirror image (y -> -y, roll and yaw negated).
    """
    if side == "right":
        u, f = arm4_fk(pitch, -roll, -yaw, elbow, "left")
        return u * [1, -1, 1], f * [1, -1, 1]
    r = _ry(-pitch) @ _rx(roll) @ _rz(yaw)
    return r @ _DOWN, r @ _ry(-elbow) @ _DOWN


def arm4_ik(u: np.ndarray, f: np.ndarray, side: str, prev: np.ndarray) -> np.ndarray:
    """Unit upper-arm / forearm directions (limb frame) -> (pitch, roll, yaw, elbow)."""
    if side == "right":
        out = arm4_ik(u * [1, -1, 1], f * [1, -1, 1], "left", prev * [1, -1, -1, 1])
        return out * [1, -1, -1, 1]
    u = u / max(np.linalg.norm(u), 1e-9)
    f = f / max(np.linalg.norm(f), 1e-9)
    roll = math.asin(max(-1.0, min(1.0, u[1])))
    pitch = math.atan2(u[0], -u[2]) if math.cos(roll) > _SINGULAR else float(prev[0])
    elbow = math.acos(max(-1.0, min(1.0, float(u @ f))))
    if math.sin(elbow) > _SINGULAR:
        g = _rx(-roll) @ _ry(pitch) @ f
        yaw = math.atan2(g[1], g[0])
    else:
        yaw = float(prev[2])
    return np.array([pitch, roll, yaw, elbow])


def _unwrap_toward(a: float, ref: float) -> float:
    return a + 2 * math.pi * round((ref - a) / (2 * math.pi))


class Retargeter:
    """Maps a :class:`HumanoidFrame` to the rig's joint angles (joint space, rad, within limits)."""

    def __init__(self, rig: RigConfig):
        self.rig = rig
        self.n = len(rig.joints)
        self.lower = np.array([j.lower for j in rig.joints])
        self.upper = np.array([j.upper for j in rig.joints])
        self.prev = np.clip(np.zeros(self.n), self.lower, self.upper)
        self._limb_prev: dict[str, np.ndarray] = {name: np.zeros(4) for name in rig.limbs}
        self.clamped = np.zeros(self.n, dtype=bool)

    def _limb(self, lc: LimbConfig, frame: HumanoidFrame) -> np.ndarray:
        bi = sk.BODY_INDEX
        r_frame = rot.quat_to_mat(frame.body_quat[bi[lc.frame]])
        u = r_frame.T @ (frame.body_pos[bi[lc.upper[1]]] - frame.body_pos[bi[lc.upper[0]]])
        f = r_frame.T @ (frame.body_pos[bi[lc.lower[1]]] - frame.body_pos[bi[lc.lower[0]]])
        return arm4_ik(u, f, lc.side, self._limb_prev[lc.name])

    def __call__(self, frame: HumanoidFrame) -> np.ndarray:
        bi = sk.BODY_INDEX
        limbs = {name: self._limb(lc, frame) for name, lc in self.rig.limbs.items()}
        rots: dict[tuple, np.ndarray] = {}
        out = np.empty(self.n)
        for i, j in enumerate(self.rig.joints):
            s = j.source
            if isinstance(s, HingeSource):
                a = float(frame.hinges[s.index])
            elif isinstance(s, RotationSource):
                key = (s.body, s.relative_to, s.order)
                if key not in rots:
                    q_rel = rot.quat_mul(rot.quat_conj(frame.body_quat[bi[s.relative_to]]), frame.body_quat[bi[s.body]])
                    rots[key] = euler_decompose(rot.quat_to_mat(q_rel), s.order)
                a = float(rots[key][s.order.index(s.axis)])
            elif isinstance(s, LimbSource):
                a = float(limbs[s.limb][LIMB_KINDS[self.rig.limbs[s.limb].kind].index(s.dof)])
            else:  # pragma: no cover - the loader admits no other source
                raise TypeError(f"joint {j.name}: unknown source {s!r}")
            out[i] = _unwrap_toward(a, self.prev[i])
        for name, vals in limbs.items():
            self._limb_prev[name] = vals
        clipped = np.clip(out, self.lower, self.upper)
        self.clamped = clipped != out
        self.prev = clipped
        return clipped.copy()


__all__ = ["HumanoidFrame", "Retargeter", "euler_decompose", "euler_compose", "arm4_fk", "arm4_ik"]
