"""The student's environment: the imitation task on the vectorised ShadowSim, seen through synthetic
cameras, with absolute PD targets.

Env contract (shapes for N = ``num_envs``), named observation groups as in rsl_rl's distillation:

- ``reset() -> obs`` and ``step_targets(targets (N, 69)) -> (obs, reward (N,), done (N,), info)``
  with ``obs = {"student": (N, 540), "teacher": (N, 934)}``.  ``student`` is
  ``sim.observations.student_obs`` (the runtime's own builder) on the episode's synthetic stream
  (``training/student_streams.py``): no ground-truth pose enters it.  ``teacher`` is the teacher's
  privileged observation (self ++ the reference at t + 1): the teacher's input and the asymmetric
  critic's extra input, never the student's.
- ``info`` as ``ImitationEnv`` plus ``amp_windows`` (N, 10, 163): the last 10 AMP frames of each
  humanoid after the step (before auto-resets), built by ``sim.observations.amp_frame``.
- Reference-state initialisation at a random frame of a train-split clip; each episode draws one of
  the clip's ``streams_per_clip`` streams (camera + noise seed) at random.
- Reward terms (weighted): ``pos``, ``rot``, ``vel``, ``angvel`` (α1 · PHC's imitation terms),
  ``power`` (PHC's power penalty, its own weight), ``energy`` (α3 · R_energy); the runner adds ``amp``.
- ``targets(actions)`` gives the *teacher's* absolute target for its residual actions (base(ref_{t+1})
  + teacher scale · a, the base and scale read from the teacher's checkpoint); ``student_targets``
  maps the student's actions (offset + scale · a).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from physhmr.sim import obs_spec
from physhmr.sim import skeleton as sk
from physhmr.sim.observations import GUIDANCE_MODES, BodyState, amp_frame, apply_guidance, student_obs, teacher_obs
from physhmr.sim.physics_spec import PHYSICS_SPEC
from physhmr.sim.tomlconfig import merge_into

from .amp import bank_amp_frames, window_indices
from .config import EnvConfig, RewardConfig, StudentRewardConfig, StudentSettings, TeacherConfig
from .imitation_env import ImitationEnv
from .reference import ReferenceBank
from .rewards import energy_term, imitation_terms

GUIDANCE = GUIDANCE_MODES


class Teacher:
    """The imitation teacher from its training checkpoint (``config`` inside): mean actions on the
    teacher observation, with the residual base and action multiplier it was trained with."""

    def __init__(self, checkpoint: str | Path):
        import torch

        from .ppo import ActorCritic

        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"teacher checkpoint not found: {path} (student.teacher_checkpoint)")
        ck = torch.load(path, map_location="cpu", weights_only=False)
        for key in ("model", "config"):
            if key not in ck:
                raise ValueError(f"teacher checkpoint {path}: lacks {key!r}")
        if ck.get("obs_spec_version") != obs_spec.OBS_SPEC_VERSION:
            raise ValueError(f"teacher checkpoint {path}: obs spec v{ck.get('obs_spec_version')}, "
                             f"this build is v{obs_spec.OBS_SPEC_VERSION}")
        self.cfg = merge_into(TeacherConfig(), ck["config"], f"{path}:config")
        if self.cfg.env.residual_base not in ("ref", "pd_ff"):
            raise ValueError(f"teacher checkpoint {path}: env.residual_base {self.cfg.env.residual_base!r}")
        self.model = ActorCritic(obs_spec.TEACHER.size, sk.NUM_HINGES, self.cfg.ppo)
        self.model.load_state_dict(ck["model"])
        self.model.eval()
        self.path = path
        self.steps = int(ck.get("steps", 0))
        self.residual_base = self.cfg.env.residual_base
        self.multiplier = float(self.cfg.env.action_scale)

    def act(self, obs: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.model.act_mean(torch.as_tensor(np.asarray(obs, np.float32))).numpy().astype(np.float64)


def student_targets(actions: np.ndarray) -> np.ndarray:
    """Absolute PD targets of student actions: offset + scale · clip(a, −1, 1)."""
    return sk.ACTION_OFFSET + sk.ACTION_SCALE * np.clip(actions, -1.0, 1.0)


def runtime_placement(kin_pose: tuple, t: int, dt: float, fall: bool = False, cfg=None):
    """Where the runtime would put the humanoid at tick ``t`` of a stream whose Kin estimate shown at each
    tick is ``kin_pose`` = (root_pos (T, 3), root_quat (T, 4), hinges (T, 69)), held over frames without a
    new one: Kin's pose of tick ``t`` and the keywords of ``ShadowSim.place`` (``balance`` and velocities),
    decided by the runtime's own ``runtime.stages`` functions on Kin's history as the runtime keeps it
    (``KinMotion``: the distinct estimates of the last 0.33 s, stamped with the tick they arrived on).
    ``fall``: a fall reset of a tracked person (``reset_plan``); else the start (``start_plan`` once the
    moving start decides: a walker re-placed with ``start_velocity`` of Kin's velocities, otherwise the
    acquisition's placement at rest over a standing stance).  ``cfg``: the ``PipelineConfig`` whose reset /
    start settings apply (default: the runtime's defaults)."""
    from physhmr.runtime.pipeline import PipelineConfig
    from physhmr.runtime.stages import KinMotion, Pose, START_SETTLE_S, reset_plan, start_plan

    cfg = cfg or PipelineConfig()
    pos, quat, hinges = kin_pose
    motion = KinMotion()
    window = int(np.ceil(motion.window_s / dt)) + 1
    def pose_at(j: int) -> Pose:
        return Pose(np.asarray(pos[j], np.float64), np.asarray(quat[j], np.float64), np.asarray(hinges[j], np.float64))

    distinct: list[tuple[float, Pose]] = []
    for j in range(max(0, t - window), t + 1):
        if not np.isfinite(hinges[j, 0]) or (distinct and np.array_equal(hinges[j], distinct[-1][1].hinges)):
            continue
        distinct.append((j * dt, pose_at(j)))
        motion.push(*distinct[-1])
    here = pose_at(t)
    if fall:
        last_two = None
        if len(distinct) >= 2:
            (ta, a), (tb, b) = distinct[-2:]
            last_two = (a, b, tb - ta)
        return here, reset_plan(True, motion.speed(), last_two, cfg.reset_balance_speed, cfg.reset_velocity)
    plan = None
    if motion.newest_t is not None:
        plan = start_plan(motion, motion.newest_t - START_SETTLE_S, cfg.reset_balance_speed, cfg.start_velocity)
    if not isinstance(plan, dict):  # standing (or unknown): the acquisition's placement stays
        plan = reset_plan(False, None, None, cfg.reset_balance_speed, cfg.reset_velocity)
    return here, plan


class StudentEnv(ImitationEnv):
    def __init__(self, bank: ReferenceBank, cfg: EnvConfig, reward: RewardConfig, student: StudentSettings,
                 weights: StudentRewardConfig, teacher: Teacher, streams, seed: int = 0,
                 clip_ids: np.ndarray | None = None, real_amp: np.ndarray | None = None):
        if student.guidance not in GUIDANCE:
            raise ValueError(f"student.guidance must be one of {GUIDANCE}, got {student.guidance!r}")
        if len(streams.clips) != bank.num_clips:
            raise ValueError(f"StudentEnv: {len(streams.clips)} stream clips for {bank.num_clips} reference clips")
        if cfg.ref_noise_share > 0 or cfg.ref_causal_share > 0:
            raise ValueError(f"student: env.ref_noise_share {cfg.ref_noise_share} / env.ref_causal_share "
                             f"{cfg.ref_causal_share} are the teacher's training settings; the student's teacher "
                             "sees the true reference, or with student.teacher_causal its causal one")
        cfg = copy.deepcopy(cfg)
        cfg.residual_base = teacher.residual_base  # the teacher's targets use its own base and scale
        cfg.action_scale = teacher.multiplier
        cfg.termination_distance = student.termination_distance
        super().__init__(bank, cfg, reward, seed=seed, clip_ids=clip_ids)
        self.student_cfg = student
        self.weights = weights
        self.teacher = teacher
        self.streams = streams
        self.stream: list = [None] * self.n
        self.prev_vel = np.zeros((self.n, sk.NUM_HINGES))
        self.real_amp = bank_amp_frames(bank) if real_amp is None else real_amp
        self.amp_hist = np.zeros((self.n, obs_spec.AMP_WINDOW, obs_spec.AMP_FRAME.size), np.float32)
        self.dt = PHYSICS_SPEC.control_dt
        self.runtime_resets = 0
        """Episodes started where the runtime puts the humanoid (``student.runtime_reset``) so far."""
        self.runtime_moving = 0
        """Of them, those placed with Kin's velocities (a moving start or a moving fall reset)."""
        for name in ("runtime_reset", "runtime_reset_fall_share"):
            v = getattr(student, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"student.{name} must be a share in [0, 1], got {v}")

    # ------------------------------------------------------------------ reset
    def _reset_envs(self, ids: np.ndarray) -> None:
        if len(ids) == 0:
            return
        super()._reset_envs(ids)
        ks = self.rng.integers(0, self.student_cfg.streams_per_clip, len(ids))
        for i, k in zip(ids, ks):
            self.stream[i] = self.streams.get(int(self.clip[i]), int(k))
        if self.student_cfg.teacher_causal:
            self.set_causal(ids, [max(int(self.stream[i].delay), 0) for i in ids])
        share = self.student_cfg.runtime_reset
        if share > 0:
            self._runtime_reset(ids[self.rng.random(len(ids)) < share])
        self.prev_vel[ids] = self.sim.hinge_vel[ids]
        self.amp_hist[ids] = self.real_amp[window_indices(self.bank, self.clip[ids], self.frame[ids])]

    def _runtime_reset(self, ids: np.ndarray) -> None:
        """Start ``ids`` where the runtime puts the humanoid (``student.runtime_reset``): Kin's pose of this
        tick from the episode's stream, placed by ``runtime_placement`` (envs where Kin has no estimate yet
        keep their start)."""
        share = self.student_cfg.runtime_reset_fall_share
        for i in ids:
            kp = self.stream[i].kin_pose
            if kp is None:
                raise RuntimeError("student.runtime_reset > 0 needs streams built with kin_pose=True")
            t = min(int(self.frame[i]), len(kp[2]) - 1)
            if not np.isfinite(kp[2][t, 0]):
                continue
            pose, plan = runtime_placement(kp, t, self.dt, fall=bool(self.rng.random() < share))
            hinges = np.clip(pose.hinges, sk.HINGE_LIMITS[:, 0], sk.HINGE_LIMITS[:, 1])
            balance = plan.pop("balance")
            self.start_at_rest(np.array([i]), pose.root_pos[None], pose.root_quat[None], hinges[None],
                               balance=[balance], **{k: np.asarray(v, np.float64)[None] for k, v in plan.items()})
            self.runtime_resets += 1
            self.runtime_moving += int("hinge_vel" in plan)

    # ------------------------------------------------------------------ observations
    def stream_inputs(self, ids: np.ndarray | None = None):
        """Per env (of ``ids``, default all) the stream's inputs at the current tick: feature, τ̄_{t+1},
        ray px, conf, K, T̂."""
        ids = np.arange(self.n) if ids is None else np.asarray(ids)
        n = len(ids)
        feat = np.empty((n, obs_spec.FEATURE_DIM), np.float32)
        rrn = np.empty((n, 6))
        px = np.empty((n, sk.RAY_SITE_INDEX.size, 2))
        conf = np.empty((n, sk.RAY_SITE_INDEX.size))
        K = np.empty((n, 3, 3))
        T = np.empty((n, 4, 4))
        for i, e in enumerate(ids):
            so = self.stream[e]
            t = min(int(self.frame[e]), len(so.feature) - 1)
            feat[i], rrn[i], px[i], conf[i] = so.feature[t], so.root_rot_next_cam[t], so.ray_px[t], so.ray_conf[t]
            K[i], T[i] = so.K, so.T_hat_c2w
        return feat, rrn, px, conf, K, T

    def root_estimates(self, ids: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) per env (of ``ids``) the stream's Kin root at the current tick (the "root3d" guidance)."""
        ids = np.arange(self.n) if ids is None else np.asarray(ids)
        out = np.empty((len(ids), 3))
        for i, e in enumerate(ids):
            so = self.stream[e]
            if so.root_estimate is None:
                raise RuntimeError("student.guidance = 'root3d' needs streams built with root_estimate=True")
            out[i] = so.root_estimate[min(int(self.frame[e]), len(so.root_estimate) - 1)]
        return out

    def observe(self, ids: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The student's and the teacher's observations of envs ``ids`` (default all), row-wise."""
        sim = self.sim_state().take(ids)
        sites = self.sim.site_pos if ids is None else self.sim.site_pos[ids]
        feat, rrn, px, conf, K, T = self.stream_inputs(ids)
        s = student_obs(sim, sites, feat, rrn, px, conf, K, T)
        mode = self.student_cfg.guidance
        if mode != "rays":
            root = self.root_estimates(ids) if mode == "root3d" else None
            s = apply_guidance(s, mode, sim, root)
        return {"student": s, "teacher": teacher_obs(sim, self.observed_reference(self.next_ref_index(ids), ids))}

    def teacher_targets(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The teacher's absolute target at the current state (what the student distils)."""
        return self.targets(self.teacher.act(obs["teacher"]))

    # ------------------------------------------------------------------ rewards
    def reward_terms(self, sim: BodyState, ref: BodyState) -> dict[str, np.ndarray]:
        w = self.weights
        terms = imitation_terms(sim, ref, self.sim.power(), self.reward_cfg)
        out = {k: (w.alpha_pose * v if k != "power" else v) for k, v in terms.items()}
        vel = self.sim.hinge_vel
        out["energy"] = np.nan_to_num(w.alpha_energy * energy_term(self.prev_vel, vel, self.dt, w.w_energy),
                                      nan=0.0, neginf=-1.0)
        self.prev_vel = vel.copy()
        return out

    def after_step(self, info: dict) -> None:
        s = self.sim
        f = amp_frame(s.body_pos, s.body_quat, s.body_vel, s.body_angvel, s.hinge_pos, s.hinge_vel)
        self.amp_hist = np.roll(self.amp_hist, -1, axis=1)
        self.amp_hist[:, -1] = f
        info["amp_windows"] = self.amp_hist.copy()
