"""Physics rows of the quality benchmark: ``track`` (the teacher tracking Kin) and ``v2a`` (the student),
plus the two checks that the student's visual input does the work (``v2a-nofeat``: F_t zeroed;
``v2a-shuffle``: the rays and their confidences taken from another clip's stream).

Both run the runtime's own pieces on one :class:`~physhmr.sim.shadow.ShadowSim` per clip at 30 Hz:

- ``track``: Kin (``runtime/kin.py``, with the encoder, as ``bench_quality.kin_method``) gives the
  pose at each tick (held over drops, ``stream.delay`` ticks late); the reference at t + 1 is its
  causal constant-velocity extrapolation (``runtime.stages.extrapolate``), the teacher reads it through
  ``runtime.stages.ReferenceState`` and acts through ``runtime.stages.TeacherPolicy`` — the runtime's
  track mode, without its no-person and re-acquisition blending.
- ``v2a``: the student bundle (``runtime.stages.StudentPolicy``) on ``sim.observations.student_obs``
  of the stream's per-tick inputs (``training.student_streams.stream_obs``: the encoder stepped over
  the received frames, delay and drops as the runtime sees them).

The humanoid starts at Kin's first estimate (at rest; a moving person's start is re-placed with Kin's
velocities 0.3 s later: the runtime's moving start); when it falls (``ShadowSim.fallen``, or earlier the
runtime's early fall test ``runtime.stages.FallWatch`` when ``ctx.fall_head_drop`` is set) it is reset to
the current Kin pose, as the runtime does, and the reset is counted.  Output: the simulated bodies (T, 24, 3).

A diagnostic no runtime has (``Context.placement`` "truth", ``bench quality --placement truth``): every placement
-- start, moving start, fall reset, decided on Kin's estimates as always -- puts the avatar in the clip's true
state at that tick (pose and velocities) instead of Kin's, so the falls that remain are the policy's own
tracking and not the state it was put in.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Callable

import numpy as np

from physhmr.sim import skeleton as sk

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_TEACHER = REPO_ROOT / "policies" / "teacher"
DEFAULT_STUDENT = REPO_ROOT / "policies" / "default"
PLACEMENTS = ("kin", "truth")
"""Where the physics rows place the avatar: Kin's estimate (the runtime) or the clip's true state (diagnostic)."""


def kin_ticks(ctx, stream) -> list:
    """Kin's estimate (a KinFrame) shown at each tick: newest received frame <= t - delay."""
    from physhmr.runtime.encoder import CausalEncoder
    from physhmr.runtime.kin import KinematicEstimator, default_config

    from .synthetic import pose_frame, runtime_camera

    kin = KinematicEstimator(runtime_camera(stream), ctx.kin_config or default_config())
    enc = CausalEncoder(ctx.encoder_path) if ctx.encoder_path is not None else None
    per_frame = []
    for t in range(len(stream.found)):
        if not stream.received[t]:
            per_frame.append(None)
            continue
        pr = pose_frame(stream, t)
        eo = enc.step(pr, stream.K, float(stream.dt[t])) if enc is not None else None
        per_frame.append(kin.update(pr, t / ctx.fps, encoder_out=eo if pr.found else None))
    held, last = [], per_frame[0]
    for f in per_frame:
        if f is not None:
            last = f
        held.append(last)
    return [held[max(0, t - stream.delay)] for t in range(len(held))]


class _Sim:
    """A ShadowSim that starts at and falls back to Kin poses, as the runtime does: the clip's first start
    is the runtime's acquisition (at rest, speed unknown: a standing stance tipped over its feet), followed
    ``START_SETTLE_S`` later by its moving start (``runtime.stages.start_plan``: re-placed with
    ``start_velocity`` of Kin's velocities when Kin's root moves at ``balance_speed`` or faster); a fall
    reset keeps ``reset_velocity`` of Kin's velocity between its last two distinct estimates
    (``runtime.stages.reset_velocities``) or, slower than ``balance_speed``, is tipped over its feet at rest
    (``sim.shadow.balanced_root``).  A fall is ``ShadowSim.fallen`` or, ``fall_head_drop`` > 0, the early
    fall test (``runtime.stages.FallWatch``).  ``resets`` counts the falls (``early`` those of the early
    test), ``starts`` the moving starts; ``fall_ticks`` holds per fall (tick of the fall, ticks since the
    avatar was last placed: the start, the moving start or the reset before) -- the falls of a policy that
    cannot take up the state it is put in come 10-60 ticks after a placement."""

    def __init__(self, reset_velocity: float = 0.0, balance_speed: float = 0.0, start_velocity: float = 0.0,
                 fall_head_drop: float = 0.0, truth=None):
        from physhmr.runtime.stages import FallWatch, KinMotion, PendingStart
        from physhmr.sim.shadow import ShadowSim

        self.sim = ShadowSim()
        self.resets = 0
        self.starts = 0
        self.reset_velocity = reset_velocity
        self.balance_speed = balance_speed
        self.start_velocity = start_velocity
        self._hist: list = []  # the last two Kin frames with distinct timestamps (the runtime's _kin_hist)
        self._motion = KinMotion()
        self._start = PendingStart()  # a start at rest awaiting its moving-start decision
        self._watch = FallWatch(fall_head_drop)  # the early fall test
        self.early = 0  # of the resets: the early fall test's
        self.tick = 0  # control ticks stepped
        self.placed = 0  # tick of the last placement
        self.fall_ticks: list[tuple[int, int]] = []
        self.truth = truth
        """A ``MotionClip`` (the diagnostic): every placement puts the avatar in its true state of the tick."""

    def _see(self, k) -> None:
        from physhmr.runtime.stages import Pose

        if not self._hist or k.timestamp != self._hist[-1].timestamp:
            self._hist = (self._hist + [k])[-2:]
            self._motion.push(k.timestamp, Pose(k.root_pos, k.root_quat, k.hinges))

    def _place(self, k, plan: dict) -> None:
        """Put the avatar at Kin's estimate ``k`` with ``ShadowSim.place``'s keywords ``plan``, or, with
        ``truth``, in the clip's true state of this tick (frame ``tick``: the state a step ends in is the
        next frame's), with its velocities and not tipped."""
        if self.truth is None:
            self.sim.place(k.root_pos, k.root_quat, k.hinges, **plan)
        else:
            c = self.truth
            j = min(self.tick, len(c.hinges) - 1)
            self.sim.place(c.root_pos[j], c.root_quat[j], c.hinges[j], root_linvel=c.body_vel[j, 0],
                           root_angvel=c.body_angvel[j, 0], hinge_vel=c.dof_vel[j])
        self._watch.clear()
        self.placed = self.tick

    def reset_to(self, k, moving: bool = False) -> None:
        from physhmr.runtime.stages import reset_plan

        self._see(k)
        last_two = None
        if len(self._hist) == 2:
            a, b = self._hist
            last_two = (a, b, b.timestamp - a.timestamp)
        plan = reset_plan(moving, self._motion.speed(), last_two, self.balance_speed, self.reset_velocity)
        self._place(k, plan)
        self._start.cancel()

    def start(self, k) -> None:
        """The clip's first start (the runtime's acquisition far from the avatar)."""
        self.reset_to(k, moving=False)
        self._start.arm(k.timestamp)

    def observe(self, k) -> None:
        """Once per tick, before the policy reads the state: Kin's estimate in, and the moving start."""
        self._see(k)
        plan = self._start.due(self._motion, self.balance_speed, self.start_velocity)
        if plan is not None:
            self._place(k, plan)
            self.starts += 1

    def step(self, targets, k) -> np.ndarray:
        from physhmr.runtime.stages import Pose

        self._see(k)
        diverged = self.sim.step1(targets)
        down = diverged or bool(self.sim.fallen()[0])
        falling = not down and self._watch.update(self.sim.body_pos[0], Pose(k.root_pos, k.root_quat, k.hinges))
        self.tick += 1
        if down or falling:
            self.fall_ticks.append((self.tick, self.tick - self.placed))
            self.reset_to(k, moving=True)
            self.resets += 1
            self.early += int(falling)
        return self.sim.body_pos[0].copy()


def _sim_for(ctx, truth=None) -> _Sim:
    """The harness's simulation for one run; ``truth``: the run's clip, used when ``ctx.placement`` is "truth"."""
    placement = getattr(ctx, "placement", "kin")
    if placement not in PLACEMENTS:
        raise ValueError(f"placement {placement!r}: expected one of {PLACEMENTS}")
    if placement == "truth" and truth is None:
        raise ValueError("placement 'truth' needs the run's clip (run(stream, truth=clip))")
    return _Sim(getattr(ctx, "reset_velocity", 0.0), getattr(ctx, "reset_balance_speed", 0.0),
                getattr(ctx, "start_velocity", 0.0), getattr(ctx, "fall_head_drop", 0.0),
                truth if placement == "truth" else None)


def track_method(ctx, teacher: str | Path | None = None) -> Callable:
    from physhmr.runtime.stages import Pose, ReferenceState, TeacherPolicy, extrapolate
    from physhmr.sim.observations import BodyState

    policy = TeacherPolicy(Path(teacher or getattr(ctx, "teacher_path", None) or DEFAULT_TEACHER))
    ref_state = ReferenceState()
    dt = 1.0 / ctx.fps

    def run(stream, truth=None) -> np.ndarray:
        ks = kin_ticks(ctx, stream)
        s = _sim_for(ctx, truth)
        s.start(ks[0])
        out = np.empty((len(ks), sk.NUM_BODIES, 3))
        prev = Pose(ks[0].root_pos, ks[0].root_quat, ks[0].hinges)
        for t, k in enumerate(ks):
            s.observe(k)
            cur = Pose(k.root_pos, k.root_quat, k.hinges)
            nxt = extrapolate(prev, cur, 1.0)
            ref = ref_state(cur, nxt, dt)
            targets = policy.targets(BodyState.from_sim(s.sim), ref, nxt.hinges, (nxt.hinges - cur.hinges) / dt)
            out[t] = s.step(targets, k)
            prev = cur
        run.resets = getattr(run, "resets", 0) + s.resets
        run.starts = getattr(run, "starts", 0) + s.starts
        run.early = getattr(run, "early", 0) + s.early
        run.fall_ticks = list(s.fall_ticks)  # this run's
        return out

    return run


def v2a_method(ctx, variant: str = "", student: str | Path | None = None) -> Callable:
    """``variant``: "" (the student), "nofeat" (F_t zeroed), "shuffle" (rays from the previous clip's stream)."""
    from physhmr.runtime.encoder import CausalEncoder
    from physhmr.runtime.stages import StudentPolicy
    from physhmr.sim.observations import GUIDANCE_MODES, BodyState, apply_guidance, student_obs

    from .student_streams import stream_obs

    folder = Path(student or getattr(ctx, "student_path", None) or DEFAULT_STUDENT)
    policy = StudentPolicy(folder, guidance=GUIDANCE_MODES)  # ablation bundles (Table 3) run here too
    mode = policy.guidance
    enc = CausalEncoder(policy.bundle.path("encoder"))
    state = SimpleNamespace(prev=None)

    def run(stream, truth=None) -> np.ndarray:
        ks = kin_ticks(ctx, stream)
        so = stream_obs(stream, enc, root_estimate=mode == "root3d")
        px, conf, root = so.ray_px, so.ray_conf, so.root_estimate
        if variant == "shuffle":  # the global guidance (rays, or the 3-D root) from another clip
            other = state.prev if state.prev is not None and len(state.prev.ray_px) == len(px) else None
            state.prev = so
            if other is None:  # the first clip: its own guidance, time-reversed
                px, conf = px[::-1], conf[::-1]
                root = root[::-1] if root is not None else None
            else:
                px, conf, root = other.ray_px, other.ray_conf, other.root_estimate
        feat = np.zeros_like(so.feature) if variant == "nofeat" else so.feature
        s = _sim_for(ctx, truth)
        s.start(ks[0])
        out = np.empty((len(ks), sk.NUM_BODIES, 3))
        for t, k in enumerate(ks):
            s.observe(k)
            body = BodyState.from_sim(s.sim)
            obs = student_obs(body, s.sim.site_pos, feat[t:t + 1], so.root_rot_next_cam[t:t + 1],
                              px[t:t + 1], conf[t:t + 1], so.K, so.T_hat_c2w)
            if mode != "rays":
                obs = apply_guidance(obs, mode, body, root[t:t + 1] if root is not None else None)
            out[t] = s.step(policy.targets_from_obs(obs), k)
        run.resets = getattr(run, "resets", 0) + s.resets
        run.starts = getattr(run, "starts", 0) + s.starts
        run.early = getattr(run, "early", 0) + s.early
        run.fall_ticks = list(s.fall_ticks)  # this run's
        return out

    return run



# ----------------------------------------------------------------------------- real video, whole pipeline


def _recording(rec):
    """A loaded ``physhmr run`` recording: ``rec`` itself, or the one at that path."""
    from physhmr.runtime.recording import load_recording

    return load_recording(rec) if isinstance(rec, (str, Path)) else rec


def camera_ticks(rec) -> np.ndarray:
    """(T,) bool: the ticks of a ``physhmr run`` recording (or its path) that have a camera model."""
    return np.isfinite(_recording(rec)["camera_K"]).all(axis=(1, 2))


def recording_metrics(path, ticks: np.ndarray | None = None, keypoints_of=None) -> dict:
    """From a ``physhmr run`` recording: FS / HV / penetration / jitter of the avatar (FK of its qpos) and
    the 2D reprojection error of its keypoint sites against the detector's keypoints (px), on the
    ticks with a camera model — and, given ``ticks`` ((T,) bool), only on those of them; ``resets_scored``:
    the fall resets on those ticks.  ``path``: the recording's path, or the recording loaded;
    ``keypoints_of``: another recording of the same ticks (or its path) whose detector keypoints are scored
    against instead (a replay of :func:`kin_view_recording`'s copy is scored against the live run's)."""
    from physhmr.runtime.recording import FLAG_RESET
    from physhmr.sim import metrics as M
    from physhmr.sim.motion import Kinematics
    from physhmr.sim.rays import project_points

    rec = _recording(path)
    ok = camera_ticks(rec)
    if ticks is not None:
        ticks = np.asarray(ticks, bool)
        if ticks.shape != ok.shape:
            raise ValueError(f"{path}: {len(ok)} ticks recorded, the tick mask has {len(ticks)}")
        ok &= ticks
    kp = rec if keypoints_of is None else _recording(keypoints_of)
    if len(kp["tick"]) != len(ok):
        raise ValueError(f"{path}: {len(ok)} ticks recorded, the keypoints' recording has {len(kp['tick'])}")
    q = rec["qpos"][ok]
    bpos, _, _ = Kinematics()(q[:, :3], q[:, 3:7], q[:, 7:])
    err = []
    for K, T, sp, px, c in zip(rec["camera_K"][ok], rec["camera_T"][ok], rec["site_pos"][ok], kp["keypoints_px"][ok],
                               kp["keypoints_conf"][ok]):
        pr, _ = project_points(np.asarray(sp, np.float64), K, T)
        err.append(M.reprojection_error(pr, px[sk.SITE_BLAZEPOSE], c[sk.SITE_BLAZEPOSE]))
    return {"ticks": int(ok.sum()), "resets_scored": int(((rec["flags"][ok] & FLAG_RESET) != 0).sum()),
            "reprojection_px": float(np.nanmean(err)), **M.plausibility(bpos, 30.0)}


KIN_VIEW = "kin-view"
"""``video_modes`` suffix (``v2a@kin-view``): the mode replayed on :func:`kin_view_recording`'s copy."""


def kin_view_recording(live, path: str | Path) -> Path:
    """A copy of a live ``physhmr run`` recording (or its path) whose 19 site landmarks — pixels, world
    landmarks, confidences — are an exact view of the live run's own avatar sites (in kinematic mode:
    Kin's reconstruction) through its camera model, written to ``path``.  Replayed, a policy sees the motion
    Kin reconstructed with no detector error: rays that a humanoid pose fits, world landmarks consistent
    with them.  The world landmarks keep the detector's scale (one ratio, the median over the ticks);
    ticks without a camera model or without a person, and the 14 landmarks the humanoid does not carry, are
    kept as recorded."""
    from physhmr.runtime.recording import FIELDS, Recorder
    from physhmr.runtime.synthetic_view import view_sites

    rec = _recording(live)
    ok = camera_ticks(rec)
    if not ok.any():
        raise ValueError(f"{getattr(rec, 'path', live)}: no tick has a camera model; nothing to view")
    if not np.isfinite(rec["site_pos"][ok]).all():
        raise ValueError(f"{getattr(rec, 'path', live)}: non-finite avatar sites on ticks with a camera model")
    ids = sk.SITE_BLAZEPOSE
    views = {}
    ratios = []
    for i in np.nonzero(ok & rec["pose_found"])[0]:  # a tick without a person stays one
        v = view_sites(np.asarray(rec["site_pos"][i], np.float64)[None], rec["camera_K"][i], rec["camera_T"][i],
                       tuple(int(x) for x in rec["image_size"][i]))
        views[i] = v
        w_rec, w_view = np.asarray(rec["keypoints_world"][i][ids], np.float64), v.world[0][ids]
        n_view = np.linalg.norm(w_view, axis=-1).mean()
        if np.isfinite(w_rec).all() and n_view > 0:
            ratios.append(np.linalg.norm(w_rec, axis=-1).mean() / n_view)
    scale = float(np.median(ratios)) if ratios else 1.0
    meta = {k: v for k, v in rec.meta.items()
            if k not in ("format", "version", "fps", "fields", "modes", "flags", "body_names", "site_names")}
    meta["kin_view_of"] = str(getattr(rec, "path", ""))
    out = Recorder(path, meta, fps=rec.fps)
    for i in range(len(rec["tick"])):
        row = {k: rec[k][i] for k in FIELDS}
        if i in views:
            v = views[i]
            px, world, conf = row["keypoints_px"].copy(), row["keypoints_world"].copy(), row["keypoints_conf"].copy()
            px[ids], world[ids], conf[ids] = v.landmarks_px[0][ids], scale * v.world[0][ids], v.confidence[0][ids]
            row.update(keypoints_px=px, keypoints_world=world, keypoints_conf=conf)
        out.append(**row)
    out.close({"kin_view_of": meta["kin_view_of"], "world_scale": scale})
    return Path(path)


def video_modes(video: str | Path, out: str | Path, modes: list[str], teacher: str | Path | None = None,
                student: str | Path | None = None, max_frames: int = 0,
                reset_velocity: float | None = None, reset_balance_speed: float | None = None,
                start_velocity: float | None = None, fall_head_drop: float | None = None,
                hfov_deg: float | None = None) -> list[dict]:
    """``video`` through the whole runtime once per mode (BlazePose runs once: the first mode's recording
    is replayed for the others); per mode the fall resets and :func:`recording_metrics` on the same ticks:
    those on which the first (live) run had its camera model.  A replay knows the camera from its first
    tick, the live run only once its estimate is ready (~2 s in), so each mode's own ticks would differ.
    ``MODE@kin-view`` (after a first live mode) replays MODE on :func:`kin_view_recording`'s copy of the live
    recording — the motion Kin reconstructed, seen without detector error — scored against the live run's
    detector keypoints: what of a mode's error the detector's observations cause and what the motion does."""
    from physhmr.runtime.pipeline import Pipeline, PipelineConfig, open_source
    from physhmr.runtime.recording import load_recording

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(modes):  # every name checked before anything runs
        view = name.partition("@")[2]
        if view and view != KIN_VIEW:
            raise ValueError(f"video mode {name!r}: unknown input {view!r} (expected MODE or MODE@{KIN_VIEW})")
        if view and k == 0:
            raise ValueError(f"video mode {name!r}: a live mode must come first (its recording is what is viewed)")
    rows, first, live, ticks, kin_view = [], None, None, None, None  # live: the first run's recording, loaded once
    for name in modes:
        mode, _, view = name.partition("@")
        rec = out / f"{name}.npz"
        cfg = PipelineConfig(mode=mode, record=str(rec), telemetry=str(out / f"{name}.jsonl"), progress=False,
                             max_frames=max_frames,
                             policy=str(student) if (student and mode == "v2a") else None,
                             teacher=str(teacher) if teacher else None)
        if reset_velocity is not None:
            cfg.reset_velocity = reset_velocity
        if reset_balance_speed is not None:
            cfg.reset_balance_speed = reset_balance_speed
        if start_velocity is not None:
            cfg.start_velocity = start_velocity
        if fall_head_drop is not None:
            cfg.fall_head_drop = fall_head_drop
        if hfov_deg is not None:
            cfg.hfov_deg = hfov_deg
        if view and kin_view is None:
            kin_view = kin_view_recording(live, out / f"input@{KIN_VIEW}.npz")
        src = open_source(str(kin_view if view else (first or video)), cfg)
        s = Pipeline(src, cfg).run()
        recorded = load_recording(rec)
        if first is None:
            first, live, ticks = rec, recorded, camera_ticks(recorded)
        rows.append({"mode": name, "ticks_total": s.ticks, "resets": s.resets, "early_falls": s.early_falls,
                     "moving_starts": s.moving_starts,
                     "diverged": s.diverged,
                     "nan_skipped": s.nan_skipped,
                     **recording_metrics(recorded, ticks, keypoints_of=live if view else None)})
    return rows
