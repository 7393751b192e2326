"""ShadowSim: the simulated humanoid at 60 Hz physics / 30 Hz control, single and vectorised.

``VecShadowSim`` steps N humanoids together on native threads with ``mujoco.batch.Batch``
(bit-identical to a loop over single simulations at any thread count); ``ShadowSim`` is the
same class with N = 1, so the two share every line of reset/step/observation semantics.

Control: ``step(targets)`` holds the 69 PD targets (rad) for one control step
(``PHYSICS_SPEC.steps_per_control`` ``mj_step`` calls); ``step_actions(a)`` maps actions in
[-1, 1] through ``skeleton.ACTION_OFFSET + ACTION_SCALE * a`` first.  PD runs inside
``mj_step`` (position actuators, kv = kd, implicitfast), so no Python-side force is ever applied:
``qfrc_applied`` and ``xfrc_applied`` stay zero (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import mujoco.batch
import numpy as np

from . import skeleton as sk
from .humanoid import HINGE_QPOS, HINGE_QVEL, NQ, NV, ROOT_POS, ROOT_QUAT, build_model
from .physics_spec import PHYSICS_SPEC, PhysicsSpec
from .rotations import normalize


@dataclass(frozen=True)
class FallConfig:
    """A humanoid has fallen when its head or pelvis is this low (m above the floor)."""

    min_head_height: float = 0.55
    min_pelvis_height: float = 0.30


_BAD_WARNINGS = [int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
                 int(mujoco.mjtWarning.mjWARN_BADQACC)]


BLOWUP_SPEED = 25.0
"""m/s: a root moving faster than this after a step is an explosion (no person moves at half of it; a fall
from standing height lands at ~4.5 m/s), counted as a divergence.  MuJoCo's instability warnings fire on
NaN or huge accelerations only: a state it integrates into 20 km/s goes unflagged for a step (seen once in
the quality harness: the avatar 600 m away for one tick)."""


HINGE_BLOWUP_SPEED = 150.0
"""rad/s: a hinge turning faster than this after a step is an explosion too (the mocap library's fastest
hinge reaches 18.6 rad/s, a baseball pitcher's shoulder ~120): a limb can blow up while the root stays
slow (seen in training from runtime-style placements: hinges at thousands of rad/s, energy terms of
-1e12 that wrecked PPO's value function for the iterations after), and MuJoCo flags only accelerations
beyond 1e10."""


class SimulationDiverged(RuntimeError):
    """MuJoCo flagged an unstable simulation (NaN/Inf/huge accelerations)."""


class VecShadowSim:
    """N humanoids stepped together.

    Shapes (N = ``n``): ``body_pos`` (N, 24, 3), ``body_quat`` (N, 24, 4) (w, x, y, z),
    ``body_vel``/``body_angvel`` (N, 24, 3) world frame, ``site_pos`` (N, 19, 3),
    ``hinge_pos``/``hinge_vel`` (N, 69), ``root_pos`` (N, 3), ``root_quat`` (N, 4).
    All returned arrays are copies, safe to keep.
    """

    def __init__(self, n: int, physics: PhysicsSpec = PHYSICS_SPEC, *, nthread: int = 1,
                 fall: FallConfig = FallConfig(), model: mujoco.MjModel | None = None):
        if n < 1:
            raise ValueError(f"VecShadowSim: n must be >= 1, got {n}")
        self.n = n
        self.physics = physics
        self.fall_config = fall
        self.model = model if model is not None else build_model(physics)
        self.batch = mujoco.batch.Batch(self.model, nsim=n, nthread=nthread, persistent=True)
        b = self.batch
        self._qpos = b.bind("qpos")
        self._qvel = b.bind("qvel")
        self._ctrl = b.bind("ctrl")
        self._act_force = b.bind("actuator_force")
        self._xpos = b.bind("xpos")
        self._xquat = b.bind("xquat")
        self._site = b.bind("site_xpos")
        self._sens = b.bind("sensordata")
        self._qfrc_applied = b.bind("qfrc_applied")
        self._xfrc_applied = b.bind("xfrc_applied")
        self._body_ids = np.array([self.model.body(nm).id for nm in sk.BODY_NAMES])
        self._site_ids = np.array([self.model.site(nm).id for nm in sk.SITE_NAMES])
        self._head = sk.BODY_INDEX["Head"]
        self.nsteps = physics.steps_per_control
        self.dt = physics.control_dt
        self.time = np.zeros(n)
        self.batch.reset(stage=mujoco.mjtStage.mjSTAGE_VEL)
        self._warn_seen = self._warning_counts()

    # ------------------------------------------------------------------ state in
    def reset(self, ids, root_pos, root_quat, hinges, root_linvel=None, root_angvel=None, hinge_vel=None) -> None:
        """Put simulations ``ids`` into a pose (and optionally velocities); controls = pose."""
        ids = self._ids(ids)
        k = len(ids)
        root_pos = np.broadcast_to(np.asarray(root_pos, np.float64), (k, 3))
        root_quat = normalize(np.broadcast_to(np.asarray(root_quat, np.float64), (k, 4)))
        hinges = np.broadcast_to(np.asarray(hinges, np.float64), (k, sk.NUM_HINGES))
        for name, arr in (("root_pos", root_pos), ("root_quat", root_quat), ("hinges", hinges)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"VecShadowSim.reset: non-finite {name}")
        qpos = np.empty((k, NQ))
        qpos[:, ROOT_POS] = root_pos
        qpos[:, ROOT_QUAT] = root_quat
        qpos[:, HINGE_QPOS] = hinges
        qvel = np.zeros((k, NV))
        if root_linvel is not None:
            qvel[:, 0:3] = root_linvel
        if root_angvel is not None:
            # free joint angular velocity is in the body frame in MuJoCo
            from .rotations import quat_rotate_inv
            qvel[:, 3:6] = quat_rotate_inv(root_quat, np.broadcast_to(root_angvel, (k, 3)))
        if hinge_vel is not None:
            qvel[:, HINGE_QVEL] = hinge_vel
        self.batch.reset(ids=ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[ids] = qpos
        self._qvel[ids] = qvel
        self._ctrl[ids] = hinges
        self.batch.forward(ids=ids, stage=mujoco.mjtStage.mjSTAGE_VEL)
        self.time[ids] = 0.0
        self._warn_seen[ids] = self._warning_counts()[ids]

    def _ids(self, ids) -> np.ndarray:
        if ids is None:
            return np.arange(self.n)
        ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
        if ids.size and (ids.min() < 0 or ids.max() >= self.n):
            raise IndexError(f"VecShadowSim: ids out of range 0..{self.n - 1}: {ids}")
        return ids

    # ------------------------------------------------------------------ stepping
    @staticmethod
    def actions_to_targets(actions: np.ndarray) -> np.ndarray:
        a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
        return sk.ACTION_OFFSET + sk.ACTION_SCALE * a

    def step(self, targets: np.ndarray, ids=None) -> np.ndarray:
        """Advance one control step with PD targets (rad) ``(len(ids), 69)``.

        Returns a bool array (len(ids),): True where MuJoCo reported the simulation unstable
        during this step (MuJoCo then resets that simulation to the model's default pose) or where it
        blew up (non-finite state, root faster than :data:`BLOWUP_SPEED`, a hinge faster than
        :data:`HINGE_BLOWUP_SPEED`); the caller must reset it to a
        pose of its choice — it is never hidden.
        """
        ids_arr = self._ids(ids)
        targets = np.asarray(targets, np.float64)
        if targets.shape != (len(ids_arr), sk.NUM_HINGES):
            raise ValueError(f"VecShadowSim.step: targets shape {targets.shape}, expected {(len(ids_arr), sk.NUM_HINGES)}")
        bad = ~np.all(np.isfinite(targets), axis=1)
        if np.any(bad):
            raise ValueError(f"VecShadowSim.step: non-finite PD targets in simulations {ids_arr[bad].tolist()}")
        self._ctrl[ids_arr] = targets
        call_ids = None if ids is None else ids_arr
        try:
            self.batch.step(ids=call_ids, nstep=self.nsteps, stage=mujoco.mjtStage.mjSTAGE_VEL)
        except mujoco.batch.SimulationError:
            pass  # reported per simulation below
        self.time[ids_arr] += self.dt
        counts = self._warning_counts()
        diverged = counts[ids_arr] > self._warn_seen[ids_arr]
        self._warn_seen[ids_arr] = counts[ids_arr]
        qv = self._qvel[ids_arr]
        blown = ~np.isfinite(self._qpos[ids_arr]).all(axis=1) | ~np.isfinite(qv).all(axis=1)
        blown |= np.einsum("ij,ij->i", qv[:, :3], qv[:, :3]) > BLOWUP_SPEED ** 2
        blown |= np.abs(qv[:, HINGE_QVEL]).max(axis=1) > HINGE_BLOWUP_SPEED
        return diverged | blown

    def _warning_counts(self) -> np.ndarray:
        w = self.batch.warning  # (N, mjNWARNING, 2): (last info, count)
        return w[:, _BAD_WARNINGS, 1].sum(axis=1)

    def step_actions(self, actions: np.ndarray, ids=None) -> np.ndarray:
        return self.step(self.actions_to_targets(actions), ids=ids)

    # ------------------------------------------------------------------ state out
    @property
    def qpos(self) -> np.ndarray:
        return self._qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        return self._qvel.copy()

    @property
    def root_pos(self) -> np.ndarray:
        return self._qpos[:, ROOT_POS].copy()

    @property
    def root_quat(self) -> np.ndarray:
        return self._qpos[:, ROOT_QUAT].copy()

    @property
    def hinge_pos(self) -> np.ndarray:
        return self._qpos[:, HINGE_QPOS].copy()

    @property
    def hinge_vel(self) -> np.ndarray:
        return self._qvel[:, HINGE_QVEL].copy()

    @property
    def body_pos(self) -> np.ndarray:
        return self._xpos[:, self._body_ids].copy()

    @property
    def body_quat(self) -> np.ndarray:
        return self._xquat[:, self._body_ids].copy()

    @property
    def body_vel(self) -> np.ndarray:
        s = self._sens.reshape(self.n, sk.NUM_BODIES, 2, 3)
        return s[:, :, 0].copy()

    @property
    def body_angvel(self) -> np.ndarray:
        s = self._sens.reshape(self.n, sk.NUM_BODIES, 2, 3)
        return s[:, :, 1].copy()

    @property
    def site_pos(self) -> np.ndarray:
        return self._site[:, self._site_ids].copy()

    @property
    def actuator_force(self) -> np.ndarray:
        return self._act_force.copy()

    @property
    def applied_forces_max(self) -> float:
        """max |qfrc_applied|, |xfrc_applied| over all sims (always 0: nothing is applied)."""
        return float(max(np.abs(self._qfrc_applied).max(), np.abs(self._xfrc_applied).max()))

    def power(self) -> np.ndarray:
        """Mechanical power Σ|τ·q̇| over the 69 hinges, (N,)."""
        return np.abs(self._act_force * self._qvel[:, HINGE_QVEL]).sum(axis=1)

    def fallen(self) -> np.ndarray:
        z = self._xpos[:, self._body_ids, 2]
        return (z[:, self._head] < self.fall_config.min_head_height) | (z[:, 0] < self.fall_config.min_pelvis_height)

    def get_data(self, i: int = 0) -> mujoco.MjData:
        """A full MjData of simulation i (for rendering or any mujoco function)."""
        return self.batch.get_data(int(i))


RESET_LIFT = 0.03
"""Clearance (m) above the floor of the lowest keypoint site after a fall reset (the runtime's default)."""
SITE_SOLE = 0.012
"""The keypoint sites' height above the sole they sit on (m) that the reset clearance adds."""


def lifted_root(root_pos: np.ndarray, site_z_min: np.ndarray | float, lift: float = RESET_LIFT) -> np.ndarray:
    """Root position(s) (..., 3) raised (never lowered) so that the lowest keypoint site, now at
    ``site_z_min`` (...), clears the floor by ``lift`` + :data:`SITE_SOLE`: the pose a fall reset puts
    the humanoid in (runtime, quality harness and the student's runtime-reset episodes)."""
    root_pos = np.array(root_pos, np.float64)
    up = np.maximum(0.0, lift + SITE_SOLE - np.asarray(site_z_min, np.float64))
    root_pos[..., 2] += up
    return root_pos


BALANCE_MAX_ANGLE = 0.35
"""rad: the most a fall reset's pose is tipped to bring its centre of mass over the feet (20 degrees)."""
SUPPORT_BAND = 0.05
"""m: a foot whose lowest point is within this of the lowest foot's counts as support."""
STANCE_WIDTH = 0.35
"""m: ``balanced_root(require_stance=True)`` tips only a pose on both feet with its ankles closer than this
(horizontally): a standing stance, not a stride."""
_FOOT_BODIES = (("L_Ankle", "L_Toe"), ("R_Ankle", "R_Toe"))
_scratch: dict[int, mujoco.MjData] = {}


def rotated_about(pivot, rotation, root_pos, root_quat) -> tuple[np.ndarray, np.ndarray]:
    """Root position and rotation (w x y z) of a pose turned as a whole by the world-frame quaternion
    ``rotation`` about the world point ``pivot`` (hinges unchanged); broadcasts over leading axes."""
    from .rotations import quat_mul, quat_rotate

    pivot = np.asarray(pivot, np.float64)
    pos = pivot + quat_rotate(rotation, np.asarray(root_pos, np.float64) - pivot)
    return pos, normalize(quat_mul(rotation, np.asarray(root_quat, np.float64)))


def balanced_root(model: mujoco.MjModel, root_pos, root_quat, hinges, max_angle: float = BALANCE_MAX_ANGLE,
                  iterations: int = 2, require_stance: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Root position and rotation of the pose (``hinges`` kept) tipped about its support so that its centre
    of mass sits over the support: the mean of the ankle and toe bodies of the feet within
    :data:`SUPPORT_BAND` of the lowest one.  A pose estimate's small joint errors put a standing person's
    centre of mass 10-15 cm off their feet; reset there at rest, the humanoid topples before a policy can
    catch it.  The tip is at most ``max_angle`` in all; poses whose centre of mass is less than 0.2 m
    above the support (lying, sitting on the floor) are returned unchanged, and with ``require_stance``
    (the caller does not know whether the person moves) so are poses not standing on both feet within
    :data:`STANCE_WIDTH` (a stride is left to fall into its next step)."""
    from .rotations import axis_angle_to_quat

    data = _scratch.get(id(model))
    if data is None:
        data = _scratch[id(model)] = mujoco.MjData(model)
    pos = np.array(root_pos, np.float64)
    quat = normalize(np.array(root_quat, np.float64))
    h = np.asarray(hinges, np.float64)
    root = model.body(sk.BODY_NAMES[0]).id
    feet = [[model.body(n).id for n in side] for side in _FOOT_BODIES]
    budget = float(max_angle)
    for _ in range(iterations):
        data.qpos[ROOT_POS] = pos
        data.qpos[ROOT_QUAT] = quat
        data.qpos[HINGE_QPOS] = h
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        com = data.subtree_com[root].copy()
        low = np.array([data.xpos[ids, 2].min() for ids in feet])
        support = [ids for ids, z in zip(feet, low) if z <= low.min() + SUPPORT_BAND]
        if require_stance and (len(support) < 2 or
                               np.hypot(*(data.xpos[feet[0][0], :2] - data.xpos[feet[1][0], :2])) > STANCE_WIDTH):
            break
        pivot = data.xpos[np.concatenate(support)].mean(0)
        pivot[2] = low.min()
        r = com - pivot
        off = float(np.hypot(r[0], r[1]))
        if r[2] < 0.2 or off < 1e-4 or budget <= 0.0:
            break
        angle = min(float(np.arctan2(off, r[2])), budget)
        budget -= angle
        axis = np.array([r[1], -r[0], 0.0]) / off  # r x z: turns r toward the vertical
        pos, quat = rotated_about(pivot, axis_angle_to_quat(axis * angle), pos, quat)
    return pos, quat


def pd_targets_for_trajectory(hinges: np.ndarray, fps: float, lead: int = 1) -> np.ndarray:
    """PD targets that make the position actuators track a hinge trajectory (T, 69).

    A position actuator applies kp (u - q) - kd q̇; with u = q_ref + (kd / kp) q̇_ref this is the
    full PD law kp (q_ref - q) + kd (q̇_ref - q̇).  ``lead`` shifts the reference so that the
    target held during control step t is frame t + lead (the pose wanted at the step's end).
    Used for kinematic replay (tests, rig previews) and as the teacher's residual base.
    """
    h = np.asarray(hinges, np.float64)
    T = h.shape[0]
    vel = np.gradient(h, 1.0 / fps, axis=0) if T > 1 else np.zeros_like(h)
    idx = np.minimum(np.arange(T) + lead, T - 1)
    return h[idx] + (sk.HINGE_KD / sk.HINGE_KP) * vel[idx]


class ShadowSim(VecShadowSim):
    """One humanoid: ``VecShadowSim`` with N = 1 and 1-D accessors."""

    def __init__(self, physics: PhysicsSpec = PHYSICS_SPEC, *, fall: FallConfig = FallConfig(),
                 model: mujoco.MjModel | None = None):
        super().__init__(1, physics, nthread=1, fall=fall, model=model)

    def reset_pose(self, root_pos, root_quat, hinges, root_linvel=None, root_angvel=None, hinge_vel=None) -> None:
        self.reset(None, root_pos, root_quat, hinges, root_linvel, root_angvel, hinge_vel)

    def place(self, root_pos, root_quat, hinges, lift: float = RESET_LIFT, balance: bool | str = False,
              **velocities) -> np.ndarray:
        """The fall reset: the pose (hinges clipped to their limits), tipped over its feet first when
        ``balance`` (:func:`balanced_root`; ``"stance"``: only a standing stance, ``require_stance``), lifted
        clear of the floor (:func:`lifted_root`), with the ``velocities`` of :meth:`reset_pose` (default at
        rest).  Returns the root position used."""
        hinges = np.clip(np.asarray(hinges, np.float64), sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1])
        pos, quat = np.asarray(root_pos, np.float64), np.asarray(root_quat, np.float64)
        if balance:
            pos, quat = balanced_root(self.model, pos, quat, hinges, require_stance=balance == "stance")
        self.reset_pose(pos, quat, hinges)
        pos = lifted_root(pos, float(self.site_pos[0][:, 2].min()), lift)
        self.reset_pose(pos, quat, hinges, **velocities)
        return pos

    def step1(self, targets: np.ndarray) -> bool:
        return bool(self.step(np.asarray(targets, np.float64)[None])[0])

    def standing(self) -> None:
        """Reset to the zero (T-)pose standing on the floor, facing +x."""
        self.reset(None, [0.0, 0.0, sk.standing_height() + 0.002], [1.0, 0.0, 0.0, 0.0], np.zeros(sk.NUM_HINGES))
