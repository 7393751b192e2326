"""Procedural humanoid motion -> :class:`HumanoidFrame` (tests, bench, ``--fake-hardware`` demos).

The humanoid is the real MuJoCo model from ``physhmr.sim.humanoid``: hinge angles are set
procedurally (arms hanging and waving, elbows bending, head turning, legs stepping in place)
and ``mj_kinematics`` gives the body positions and rotations the retargeting reads.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import HINGE_QPOS, build_model

from .retarget import HumanoidFrame

H = {n: i for i, n in enumerate(sk.HINGE_NAMES)}


class SyntheticMotion:
    """``frame(t)`` gives the humanoid at time t (s); smooth, within the humanoid's limits."""

    def __init__(self, freq_hz: float = 0.3, amplitude: float = 1.0):
        self.model = build_model(fixed_root=False, floor=False)
        self.data = mujoco.MjData(self.model)
        self.f = freq_hz
        self.a = amplitude

    def hinges(self, t: float) -> np.ndarray:
        w = 2 * math.pi * self.f
        s, c = math.sin(w * t), math.cos(w * t)
        s2 = math.sin(1.3 * w * t + 0.7)
        a = self.a
        q = np.zeros(sk.NUM_HINGES)
        q[H["L_Shoulder_x"]] = -1.35 + 0.35 * a * s
        q[H["R_Shoulder_x"]] = 1.35 - 0.35 * a * c
        q[H["L_Shoulder_z"]] = -0.35 * a * (1 + c)
        q[H["R_Shoulder_z"]] = 0.35 * a * (1 + s)
        q[H["L_Shoulder_y"]] = 0.2 * a * s2
        q[H["R_Shoulder_y"]] = -0.2 * a * s2
        q[H["L_Elbow_z"]] = -(0.9 + 0.45 * a * s2)
        q[H["R_Elbow_z"]] = 0.9 + 0.45 * a * c
        q[H["Neck_z"]] = 0.25 * a * s
        q[H["Head_z"]] = 0.15 * a * s
        q[H["Head_y"]] = 0.15 * a * c
        for side, ph in (("L", 0.0), ("R", math.pi)):
            ls = math.sin(w * t + ph)
            q[H[f"{side}_Hip_y"]] = -0.35 + 0.3 * a * ls
            q[H[f"{side}_Hip_x"]] = (0.08 if side == "L" else -0.08) * (1 + a * c)
            q[H[f"{side}_Hip_z"]] = 0.1 * a * s2
            q[H[f"{side}_Knee_y"]] = 0.7 + 0.35 * a * ls
            q[H[f"{side}_Ankle_y"]] = -0.3 + 0.15 * a * ls
            q[H[f"{side}_Ankle_x"]] = 0.08 * a * c
        return np.clip(q, sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1])

    def frame(self, t: float, offsets: dict[str, float] | None = None, **flags) -> HumanoidFrame:
        """The humanoid at time t; ``offsets`` adds to named hinges (e.g. a sudden jump in a test)."""
        d = self.data
        d.qpos[:] = 0.0
        d.qpos[2] = 1.0
        d.qpos[3] = 1.0
        q = self.hinges(t)
        for name, v in (offsets or {}).items():
            q[H[name]] += v
        d.qpos[HINGE_QPOS] = np.clip(q, sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1])
        mujoco.mj_kinematics(self.model, d)
        return HumanoidFrame.from_mujoco(self.model, d, t, **flags)


__all__ = ["SyntheticMotion"]
