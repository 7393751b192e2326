"""Small reference clips the tests build themselves (FK through the MuJoCo model)."""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import numpy as np

from physhmr.sim import humanoid, skeleton as sk
from physhmr.sim.rotations import angular_velocity


def fk_clip(name: str, root_pos, root_quat, hinges, fps: float = 30.0, content: str = "wave"):
    """A MotionClip-shaped namespace: FK through the model, velocities by finite differences."""
    m = humanoid.build_model()
    d = mujoco.MjData(m)
    T = len(hinges)
    bid = humanoid.body_ids(m)
    sid = humanoid.site_ids(m)
    bp = np.empty((T, 24, 3))
    bq = np.empty((T, 24, 4))
    sp = np.empty((T, len(sid), 3))
    for t in range(T):
        d.qpos[:3] = root_pos[t]
        d.qpos[3:7] = root_quat[t]
        d.qpos[7:] = hinges[t]
        mujoco.mj_kinematics(m, d)
        bp[t] = d.xpos[bid]
        bq[t] = d.xquat[bid]
        sp[t] = d.site_xpos[sid]
    return SimpleNamespace(name=name, fps=fps, root_pos=np.asarray(root_pos, float), root_quat=np.asarray(root_quat, float),
                           hinges=np.asarray(hinges, float), body_pos=bp, body_quat=bq,
                           body_vel=np.gradient(bp, 1 / fps, axis=0), body_angvel=angular_velocity(bq, 1 / fps),
                           dof_vel=np.gradient(np.asarray(hinges, float), 1 / fps, axis=0), site_pos=sp,
                           meta={"content": content})


def standing_wave_clip(T: int = 90, fps: float = 30.0, name: str = "stand_wave", amp: float = 0.5):
    """Standing still, the right arm lowered and waving slowly (easy to imitate)."""
    t = np.arange(T) / fps
    h = np.zeros((T, 69))
    ix = sk.HINGE_NAMES.index
    h[:, ix("L_Shoulder_x")] = -1.2
    h[:, ix("R_Shoulder_x")] = 1.2 + amp * np.sin(2 * np.pi * 0.5 * t)
    h[:, ix("R_Elbow_z")] = -0.3 - 0.3 * (1 - np.cos(2 * np.pi * 0.5 * t))
    root = np.tile([0.0, 0.0, sk.standing_height() + 0.002], (T, 1))
    quat = np.tile([1.0, 0, 0, 0], (T, 1))
    return fk_clip(name, root, quat, h, fps)
