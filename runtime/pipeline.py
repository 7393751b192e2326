"""The streaming runtime: Source → pose → camera model → (encoder) → Kin → policy → ShadowSim, 30 Hz.

Python API (the CLI uses exactly this)::

    from physhmr.runtime.pipeline import Pipeline, PipelineConfig, open_source
    opened = open_source("video.mp4", PipelineConfig())
    pipe = Pipeline(opened, PipelineConfig(mode="auto", out="overlay.mp4", record="run.npz"))
    summary = pipe.run()          # RunSummary: ticks, latency percentiles, drops, plausibility ...

Timing modes
  * replay (default for files): every frame becomes one tick, as fast as the machine allows; a
    producer thread decodes and runs the pose stage one frame ahead of the control tick (both
    cores work: onnxruntime releases the GIL), so the output is bit-for-bit deterministic.
  * real time (live sources, ``realtime=True``): a capture thread keeps only the newest frame, a
    pose worker keeps only its newest result, the control loop ticks once per 30 Hz wall-clock slot,
    each tick as soon as a new result is there within half a period of its slot (``tick_window``);
    stale frames are dropped and counted, a tick lasting more than a period is an overrun, and when
    the loop falls behind the schedule jumps ahead (latency never accumulates).  Rendering is the
    first thing dropped when a tick has no slack.

Policy modes: ``kinematic`` (the avatar is the Kin pose, no physics), ``track`` (the teacher tracks
Kin with a causally extrapolated t+1 reference), ``v2a`` (the student bundle), ``auto`` (the best
bundle present: student, else teacher, else kinematic).

Recovery: no person → the teacher tracks a standing reference at the avatar's place and heading
(zeros are never fed to the student); when the person is found again the reference blends back
over ``blend_ticks``.  Fall (or a MuJoCo divergence) → the avatar is teleported to the current
Kin pose lifted clear of the floor; only the output (render, recording, VMC, rig) is blended
from the pre-reset pose, and rigs are told to hold while it lasts, then ramp in.  A NaN/inf in
any model output skips the tick: counted, logged, the avatar holds its last PD targets.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from physhmr.policies.bundle import BundleError
from physhmr.runtime import recording as recmod
from physhmr.runtime.outputs import Outputs
from physhmr.runtime.pose import PoseResult
from physhmr.runtime.sources import Frame, Source, SourceError
from physhmr.runtime.stages import (BlazePoseStage, CameraStage, CameraStageConfig, KinState, NonFiniteOutput, Pose,
                                    ReferenceState, StudentPolicy, TeacherPolicy, as_kin_state, blend_pose,
                                    check_finite, estimator_kin_factory, extrapolate, find_bundles, fixed_camera,
                                    kin_finite, FALL_HEAD_DROP_M, FALL_HEAD_TICKS, FallWatch, KinMotion, PendingStart,
                                    reset_plan, standing_pose, student_fields)
from physhmr.runtime.telemetry import LatencyStats, PlausibilityMeter
from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import HINGE_QPOS, ROOT_POS, ROOT_QUAT
from physhmr.sim.motion import Kinematics
from physhmr.sim.observations import BodyState
from physhmr.sim.physics_spec import PHYSICS_SPEC
from physhmr.sim.shadow import RESET_LIFT
from physhmr.sim.tomlconfig import merge_into, read_toml

log = logging.getLogger("physhmr.runtime")

MODES = ("auto", "v2a", "track", "kinematic")
SKIP_WAITED_S = 0.002
"""Real time: a pose result that waited longer than this for its tick is dropped for its successor when
that one is due before the tick's window closes (see ``_run_realtime``)."""


class PipelineError(RuntimeError):
    """Bad input to the runtime (source, bundle, config); the message names it."""


@dataclass
class PipelineConfig:
    """Options of a run.  Also readable from a TOML file's ``[run]`` table (:func:`load_config`)."""

    mode: str = "auto"
    """auto | v2a | track | kinematic."""
    realtime: bool = False
    """Real-time timing (newest frame, drops, deadlines); False: replay every frame deterministically."""
    policy: str | None = None
    """Bundle folder for v2a (student) or track (a teacher bundle); default policies/default."""
    teacher: str | None = None
    """Teacher bundle for track mode and the no-person recovery; default policies/teacher."""
    calib: str | None = None
    """Camera intrinsics file (TOML/JSON from ``physhmr calibrate``)."""
    hfov_deg: float = 60.0
    """Field-of-view guess when neither the source nor a calibration gives intrinsics."""
    camera_height_m: float | None = None
    """Known camera height (metres) for the static camera estimate."""
    mirror: bool = False
    """Selfie view: flip frames and swap left/right."""
    max_frames: int = 0
    """Stop after this many frames (0: the whole source)."""
    record: str | None = None
    """Incremental recording (.npz)."""
    out: str | None = None
    """Overlay video (.mp4/.avi): input with keypoints and reprojected sites, beside the avatar."""
    telemetry: str | None = None
    """Telemetry JSON lines."""
    vmc: str | None = None
    """HOST:PORT for the VMC/OSC pose stream."""
    render_avatar: bool = True
    """Render the avatar beside the input in the overlay."""
    render_height: int = 360
    """Overlay height in pixels."""
    view: bool = False
    """MuJoCo passive viewer (needs a display)."""
    pose_threads: int = 0
    """onnxruntime threads of each pose model; 0: two in real time (the pose stage runs while the tick waits
    for its result, so it can have both cores), one in replay (there it overlaps the tick)."""
    policy_threads: int = 1
    """onnxruntime threads of the policy."""
    kin_encoder: bool = True
    """In kinematic/track mode, feed the causal encoder (policies/encoder, when present) to Kin: its pose
    refined by IK beats IK alone on every position and foot metric (docs/encoder.md)."""
    no_person_ticks: int = 3
    """Ticks without a person before the standing-reference recovery starts."""
    blend_ticks: int = 10
    """Ticks over which the reference (re-acquire) and the output (reset) are blended."""
    reset_lift: float = RESET_LIFT
    """Clearance (m) above the floor of the lowest keypoint site after a fall reset."""
    reset_balance_speed: float = 0.4
    """A fall reset while Kin's root moves slower than this (m/s, horizontally, over its last 0.33 s:
    ``stages.KinMotion``) tips the pose over its feet first (``sim.shadow.balanced_root``) and starts at
    rest: Kin's small joint errors put a standing person's centre of mass 10-15 cm off their feet, and a
    humanoid reset there topples.  Speed unknown (just acquired): only a standing stance is tipped.  0:
    never (session 12, committed student, the harness's 16 gesture clips: 17 fall resets -> 5)."""
    reset_velocity: float = 0.5
    """Share of Kin's velocity (between its last two estimates, capped: ``stages.reset_velocities``) a
    fall reset of a moving person (not tipped over the feet) starts with; 0: at rest (session 12, 16
    walks: 14 -> 11 fall resets with the balance gate; on all 46 test walks 50 -> 45 alone)."""
    start_velocity: float = 1.0
    """The moving start: an avatar put down at rest where a person was just found (speed unknown) is
    re-placed ``stages.START_SETTLE_S`` (0.3 s) later at Kin's pose with this share of Kin's least-squares
    velocities over its last 0.33 s (``stages.start_plan``) when the person walks: Kin's root at
    ``reset_balance_speed`` or faster and the feet moved against each other by ``stages.START_STEP_M``.  A
    walker caught mid-stride and put down at rest stands while the person walks off, and falls (session 13,
    16.03 M student, 46 test walks x 3 cameras: 153 -> 113 fall resets).  0: off."""
    fall_head_drop: float = FALL_HEAD_DROP_M
    """The early fall test (``stages.FallWatch``): a tracked avatar whose head is this far (m) below the head
    of Kin's pose for ``fall_head_ticks`` ticks in a row is reset as fallen then, not ~20 ticks later when it
    lies on the floor (head below 0.55 m: ``sim.shadow.FallConfig``); Kin's own head low (a bow, a squat) is
    no fall.  Session 14, 25.65 M student, 3 cameras per test clip: walks MPJPE 115.1 -> 100.0 mm (fall
    resets 104 -> 115), gestures 66.3 -> 62.4 (34 -> 43).  0: off."""
    fall_head_ticks: int = FALL_HEAD_TICKS
    """Consecutive ticks the early fall test must hold."""
    teleport_distance: float = 0.5
    """A person (re)acquired farther than this (m, horizontally) from the avatar: the avatar is
    reset to them (physics modes) instead of the teacher walking over."""
    camera_frames: int = 90
    """Frames tried for the static camera estimate before the default camera is used."""
    progress: bool = True
    """Progress bar (replay) / status line (real time)."""
    status_every_s: float = 1.0
    """Status line refresh period."""
    tick_window: float = 0.5
    """Real time: a tick runs as soon as a new pose result is there, within this fraction of a period of its
    30 Hz slot (and at least 1 - this after the previous tick if that one had a new result); 0: strictly on
    the 30 Hz slots."""


def load_config(path: str | Path, base: PipelineConfig | None = None) -> PipelineConfig:
    """A PipelineConfig from a TOML file's ``[run]`` table; unknown keys or wrong types are an error
    naming them (``sim.tomlconfig``)."""
    data = read_toml(path, what="config file", error=PipelineError)
    table = data.get("run", {})
    if not isinstance(table, dict):
        raise PipelineError(f"{path}: [run] must be a table")
    try:
        return merge_into(base or PipelineConfig(), table, f"{path}: [run]")
    except ValueError as exc:
        raise PipelineError(str(exc)) from None


# ------------------------------------------------------------------------------ sources

@dataclass
class OpenedSource:
    """A source with the stages that fit it."""

    source: Source
    description: str
    pose_stage: Any = None
    """None: BlazePose."""
    camera: Any = None
    """A fixed CameraModel, or None: estimated."""
    kin: Any = None
    """A Kin instance for this source (reference clips), or None: the estimator."""
    frames: int | None = None
    live: bool = False


class RecordingSource(Source):
    """Replays the frames a recording consumed (blank images of the recorded size; the pose comes
    from :class:`~physhmr.runtime.stages.RecordedPoseStage`)."""

    def __init__(self, rec):
        super().__init__(fps=None)
        self.rec = rec
        self.rows = list(recmod.recorded_frames(rec))

    def _raw(self):
        blank = {}
        for i in self.rows:
            w, h = (int(v) for v in self.rec["image_size"][i])
            img = blank.setdefault((w, h), np.zeros((h, w, 3), np.uint8))
            yield Frame(img, float(self.rec["frame_time"][i]), int(self.rec["frame_index"][i]), source_index=i)
        self._end(f"{self.rec.path}: end of recording after {len(self.rows)} frames")


def open_source(spec: str, cfg: PipelineConfig) -> OpenedSource:
    """``webcam:N`` | ``oak`` | a video file | an image folder | a ``run.npz`` recording."""
    from physhmr.runtime.sources import ImageFolderSource, VideoFileSource, WebcamSource
    from physhmr.runtime.stages import RecordedPoseStage
    s = str(spec)
    try:
        if s.startswith("webcam:") or s == "webcam":
            idx = s.split(":", 1)[1] if ":" in s else "0"
            if not idx.isdigit():
                raise PipelineError(f"source {s!r}: webcam index must be a number (webcam:0)")
            return OpenedSource(WebcamSource(int(idx)), f"webcam {idx}", live=True)
        if s == "oak":
            from physhmr.drivers.oak import OakSource, OakUnavailable
            try:
                return OpenedSource(OakSource(), "OAK camera", live=True)
            except OakUnavailable as exc:
                raise PipelineError(f"source 'oak': {exc}") from None
        p = Path(s)
        if p.suffix.lower() == ".npz":
            try:
                rec = recmod.load_recording(p)
            except recmod.RecordingError as exc:
                raise PipelineError(str(exc)) from None
            cam = None
            ok = np.nonzero(np.isfinite(rec["camera_T"][:, 0, 0]))[0]
            if len(ok):
                i = ok[0]
                cam = fixed_camera(rec["camera_K"][i], rec["camera_T"][i], tuple(rec["image_size"][i]), "recording")
            src = RecordingSource(rec)
            return OpenedSource(src, f"recording {p} ({len(src.rows)} frames)", RecordedPoseStage(rec), cam,
                                frames=len(src.rows))
        if p.is_dir():
            src = ImageFolderSource(p)
            return OpenedSource(src, f"images {p}", frames=len(src.files))
        if p.is_file():
            src = VideoFileSource(p, realtime=cfg.realtime)
            return OpenedSource(src, f"video {p}", frames=src.frame_count if src.frame_count > 0 else None)
    except SourceError as exc:
        raise PipelineError(str(exc)) from None
    except FileNotFoundError as exc:
        raise PipelineError(str(exc)) from None
    raise PipelineError(f"unknown source {s!r}: expected webcam:N, oak, a video file, an image folder "
                        "or a run.npz recording (no such file or folder)")


# ---------------------------------------------------------------------------------- loop

@dataclass
class Item:
    frame: Frame
    pose: PoseResult
    capture_wall: float
    pose_ms: float
    done_wall: float = 0.0
    """When the pose result was ready (monotonic s)."""


class Latest:
    """A one-slot mailbox: put overwrites (counting a drop if unread), get takes the newest."""

    def __init__(self):
        self._cv = threading.Condition()
        self._item = None
        self._fresh = False
        self.drops = 0
        self.closed = False

    def put(self, item) -> None:
        with self._cv:
            if self._fresh:
                self.drops += 1
            self._item, self._fresh = item, True
            self._cv.notify_all()

    def count_drop(self) -> None:
        """An item taken but superseded before use."""
        with self._cv:
            self.drops += 1

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()

    def get(self, timeout: float | None) -> tuple[Any, bool]:
        """(newest item, whether it is new); waits up to ``timeout`` for a new one."""
        with self._cv:
            if not self._fresh and not self.closed and (timeout is None or timeout > 0):
                self._cv.wait(timeout)
            fresh = self._fresh
            self._fresh = False
            return self._item, fresh


@dataclass
class RunSummary:
    source: str
    mode: str
    kin: str
    timing: str
    ticks: int = 0
    frames: int = 0
    wall_s: float = 0.0
    fps: float = 0.0
    person_ticks: int = 0
    drops_capture: int = 0
    drops_pose: int = 0
    drops_render: int = 0
    overruns: int = 0
    schedule_skips: int = 0
    nan_skipped: int = 0
    resets: int = 0
    moving_starts: int = 0
    early_falls: int = 0
    """Of the resets: those the early fall test (``stages.FallWatch``) made."""
    diverged: int = 0
    camera: str = ""
    end_reason: str = ""
    error: str = ""
    latency_ms: dict = field(default_factory=dict)
    capture_to_command_ms: dict = field(default_factory=dict)
    plausibility: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        lat = self.latency_ms.get("tick", {})
        c2c = self.capture_to_command_ms
        pl = self.plausibility
        lines = [f"{self.source}: {self.ticks} ticks from {self.frames} frames in {self.wall_s:.1f} s "
                 f"({self.fps:.1f} ticks/s, {self.timing}), mode {self.mode}, kin {self.kin}",
                 f"  person in {100 * self.person_ticks / max(1, self.ticks):.0f} % of ticks; camera: {self.camera}",
                 f"  tick p50 {lat.get('p50', float('nan')):.2f} ms p99 {lat.get('p99', float('nan')):.2f} ms"
                 + (f"; capture->command p50 {c2c['p50']:.1f} ms p99 {c2c['p99']:.1f} ms" if c2c else ""),
                 f"  drops: capture {self.drops_capture}, pose {self.drops_pose}, render {self.drops_render}; "
                 f"overruns {self.overruns}; NaN-skipped {self.nan_skipped}; resets {self.resets}"
                 + (f" ({self.early_falls} by the early fall test)" if self.early_falls else "")]
        if pl:
            lines.append(f"  plausibility: foot sliding {pl['fs_mm']:.2f} mm/frame, foot height var "
                         f"{pl['hv_mm2']:.2f} mm², penetration {pl['pen_mm']:.2f} mm")
        for k, v in self.outputs.items():
            lines.append(f"  {k}: {v}")
        if self.end_reason:
            lines.append(f"  {self.end_reason}")
        if self.error:
            lines.append(f"  error: {self.error}")
        return "\n".join(lines)


class Pipeline:
    """One run of the loop over one source.  See the module docstring."""

    def __init__(self, opened: OpenedSource, config: PipelineConfig | None = None, *, pose_stage=None,
                 kin=None, kin_factory: Callable | None = None, rig=None, encoder=None):
        self.cfg = cfg = config or PipelineConfig()
        if cfg.mode not in MODES:
            raise PipelineError(f"mode {cfg.mode!r}: expected one of {', '.join(MODES)}")
        try:  # FallWatch's own check, reported with the config's field names (the run makes its own)
            FallWatch(cfg.fall_head_drop, cfg.fall_head_ticks)
        except ValueError:
            raise PipelineError(f"fall_head_drop {cfg.fall_head_drop!r} / fall_head_ticks {cfg.fall_head_ticks!r}: "
                                "expected metres >= 0 (0: off) and ticks >= 1") from None
        self.opened = opened
        self.source = opened.source
        self.fps = PHYSICS_SPEC.control_hz
        self.dt = PHYSICS_SPEC.control_dt
        pose_threads = cfg.pose_threads or (min(2, os.cpu_count() or 1) if cfg.realtime else 1)
        self.pose_stage = pose_stage or opened.pose_stage or BlazePoseStage(pose_threads, cfg.mirror)
        self.camera = CameraStage(CameraStageConfig(Path(cfg.calib) if cfg.calib else None, cfg.hfov_deg,
                                                    cfg.camera_frames, camera_height_m=cfg.camera_height_m),
                                  fixed=opened.camera)
        if cfg.calib and not Path(cfg.calib).is_file():
            raise PipelineError(f"calibration file not found: {cfg.calib}")
        if cfg.calib:
            from physhmr.runtime.camera import load_intrinsics
            try:
                load_intrinsics(cfg.calib)
            except ValueError as exc:
                raise PipelineError(f"unreadable calibration file: {exc}") from None
        self.kin = kin if kin is not None else opened.kin
        self.kin_factory = kin_factory or estimator_kin_factory()
        if self.kin is None and self.kin_factory is None:
            raise PipelineError("no kinematic estimator: physhmr.runtime.kin (issue 5) is not installed and the "
                                "source brings no reference motion")
        self.kin_name = getattr(self.kin, "name", None) or ("reference" if self.kin is not None else "estimator")
        self.rig = rig
        self.encoder = encoder
        self._setup_policies()
        from physhmr.sim.shadow import ShadowSim
        self.sim = ShadowSim()
        self.fk = Kinematics(self.sim.model)
        self.ref_state = ReferenceState()
        self.stats = LatencyStats()
        self.meter = PlausibilityMeter()
        self.c2c: deque[float] = deque(maxlen=4096)  # recent capture -> command latencies (ms)
        self._stop = threading.Event()

    # ------------------------------------------------------------------------ setup
    def _setup_policies(self) -> None:
        cfg = self.cfg
        student_dir, teacher_dir = find_bundles(cfg.policy, cfg.teacher)
        self.student = self.teacher = None
        mode = cfg.mode
        try:
            if mode in ("auto", "v2a") and student_dir is not None:
                self.student = StudentPolicy(student_dir, cfg.policy_threads)
            if teacher_dir is not None and mode in ("auto", "track", "v2a"):
                self.teacher = TeacherPolicy(teacher_dir, cfg.policy_threads)
        except BundleError as exc:
            raise PipelineError(str(exc)) from None
        if mode == "v2a" and self.student is None:
            raise PipelineError(f"mode v2a needs a student bundle: none at {cfg.policy or 'policies/default'}")
        if mode == "track" and self.teacher is None:
            raise PipelineError(f"mode track needs a teacher bundle: none at {cfg.teacher or cfg.policy or 'policies/teacher'}")
        if mode == "auto":
            mode = "v2a" if self.student is not None else "track" if self.teacher is not None else "kinematic"
        if mode == "v2a" and self.encoder is None:
            try:
                from physhmr.runtime.encoder import CausalEncoder
            except ImportError:
                if cfg.mode == "v2a":
                    raise PipelineError("mode v2a needs the causal encoder (physhmr.runtime.encoder, issue 5)") from None
                log.warning("student bundle found but no causal encoder (physhmr.runtime.encoder): not using it")
                self.student = None
                self.mode = "track" if self.teacher is not None else "kinematic"
                return
            b = self.student.bundle
            path = b.path("encoder") if "encoder" in b.manifest.get("files", {}) else b.folder
            try:
                self.encoder = CausalEncoder(path, cfg.policy_threads)
            except (FileNotFoundError, ValueError) as exc:
                raise PipelineError(f"bundle {b.folder}: {exc}") from None
        if mode in ("kinematic", "track") and self.encoder is None and cfg.kin_encoder:
            from .stages import DEFAULT_ENCODER
            if (DEFAULT_ENCODER / "manifest.json").is_file():
                try:
                    from physhmr.runtime.encoder import CausalEncoder
                    self.encoder = CausalEncoder(DEFAULT_ENCODER, cfg.policy_threads)
                except (ImportError, FileNotFoundError, ValueError) as exc:
                    log.warning("encoder bundle %s not usable (%s): Kin runs on IK alone", DEFAULT_ENCODER, exc)
        self.mode = mode

    # ------------------------------------------------------------------------ producers
    def _replay_producer(self, q: queue.Queue) -> None:
        n = 0
        try:
            for frame in self.source:
                if self._stop.is_set():
                    break
                cap = time.monotonic()
                t0 = time.perf_counter()
                pose = self.pose_stage.process(frame)
                ms = (time.perf_counter() - t0) * 1e3
                while not self._stop.is_set():
                    try:
                        q.put(Item(frame, pose, cap, ms), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                n += 1
                if self.cfg.max_frames and n >= self.cfg.max_frames:
                    break
        except BaseException as exc:  # handed to the loop: it closes the outputs and reports it
            self._producer_error = exc
        finally:
            while True:
                try:
                    q.put(None, timeout=0.1)
                    break
                except queue.Full:
                    if self._stop.is_set():
                        break

    def _capture(self, slot: Latest) -> None:
        n = 0
        try:
            for frame in self.source:
                if self._stop.is_set():
                    break
                n += 1
                # a slot resampling filled by repeating the last frame brings nothing new: a tick without a
                # new result reuses the last one anyway, and the pose stage stays free for the next frame
                if not frame.repeated:
                    slot.put((frame, frame.wall if frame.wall is not None else time.monotonic()))
                if self.cfg.max_frames and n >= self.cfg.max_frames:
                    break
        except BaseException as exc:
            self._producer_error = exc
        finally:
            slot.close()

    def _pose_worker(self, frames: Latest, out: Latest) -> None:
        last_done = None
        try:
            while not self._stop.is_set():
                item, fresh = frames.get(0.1)
                if not fresh:
                    if frames.closed:
                        break
                    continue
                frame, cap = item
                t0 = time.perf_counter()
                pose = self.pose_stage.process(frame)
                done = time.monotonic()
                out.put(Item(frame, pose, cap, (time.perf_counter() - t0) * 1e3, done))
                if last_done is not None and done - last_done < 0.5:  # the interval between results (EMA)
                    dt = done - last_done
                    self._result_dt = dt if self._result_dt is None else self._result_dt + 0.1 * (dt - self._result_dt)
                last_done = done
        except BaseException as exc:
            self._producer_error = exc
        finally:
            out.close()

    # ------------------------------------------------------------------------ run
    def run(self) -> RunSummary:
        cfg = self.cfg
        self.summary = s = RunSummary(self.opened.description, self.mode, self.kin_name,
                                      "realtime" if cfg.realtime else "replay")
        self._producer_error: BaseException | None = None
        try:
            self.outputs = Outputs(self, cfg, self.rig)
        except PipelineError:
            self.source.close()
            raise
        self._init_state()
        if cfg.realtime:
            self._warmup()  # like loading the models: before the clock and the source start
        t_start = time.monotonic()
        interrupted = None
        try:
            if cfg.realtime:
                self._run_realtime()
            else:
                self._run_replay()
        except KeyboardInterrupt as exc:
            interrupted = exc
            s.end_reason = "interrupted (Ctrl-C)"
        finally:
            self._stop.set()
            s.wall_s = time.monotonic() - t_start
            self._finish(s)
        if interrupted is not None:
            raise interrupted
        return s

    def _run_replay(self) -> None:
        q: queue.Queue = queue.Queue(maxsize=2)
        th = threading.Thread(target=self._replay_producer, args=(q,), name="physhmr-pose", daemon=True)
        th.start()
        bar = self._bar(self.opened.frames if not self.cfg.max_frames else
                        min(self.cfg.max_frames, self.opened.frames or self.cfg.max_frames))
        try:
            while True:
                item = q.get()
                if item is None:
                    break
                self._tick(item, True, time.monotonic(), None)
                if bar is not None:
                    bar.update(1)
                    self._bar_status(bar)
        finally:
            self._stop.set()
            th.join(timeout=5.0)
            if bar is not None:
                bar.close()

    def _warmup(self) -> None:
        """Run every model once on blank inputs before the source starts: onnxruntime's first run of a session
        allocates and takes several times longer (the first frame's latency).  No state is touched."""
        warmup = getattr(self.pose_stage, "warmup", None)
        try:
            if warmup is not None:
                warmup()
        except Exception as exc:  # noqa: BLE001 - best effort: a broken stage fails on the first frame instead
            log.debug("warm-up of the pose stage skipped: %s", exc)
        dtypes = {"tensor(float)": np.float32, "tensor(double)": np.float64, "tensor(int64)": np.int64,
                  "tensor(int32)": np.int32, "tensor(bool)": np.bool_}
        for obj in (self.teacher, self.student, self.encoder):
            sess = getattr(obj, "session", None)
            if sess is None or not hasattr(sess, "get_inputs"):
                continue
            try:
                feeds = {i.name: np.zeros([d if isinstance(d, int) and d > 0 else 1 for d in i.shape],
                                          dtypes.get(i.type, np.float32)) for i in sess.get_inputs()}
                sess.run(None, feeds)
            except Exception as exc:  # noqa: BLE001 - best effort: the first tick is merely slower
                log.debug("warm-up of %s skipped: %s", type(obj).__name__, exc)

    def _run_realtime(self) -> None:
        self._result_dt: float | None = None  # the interval between pose results (the pose worker's EMA)
        frames, results = Latest(), Latest()
        cap = threading.Thread(target=self._capture, args=(frames,), name="physhmr-capture", daemon=True)
        pw = threading.Thread(target=self._pose_worker, args=(frames, results), name="physhmr-pose", daemon=True)
        cap.start()
        pw.start()
        self._frames_slot, self._results_slot = frames, results
        period = self.dt
        # tick k belongs to the slot t0 + k * period; it runs when a new pose result arrives inside the slot's
        # window (+- win), at least `gap` after the previous tick if that one had a new result, or at the
        # window's end with the last result (and then the next result need not wait for `gap`).
        # The rate stays exactly 30 Hz (each tick within win of its slot) while a result does not wait for a
        # fixed slot: a source whose phase drifts against the schedule (a 29.97 fps camera, a file at 29.83)
        # or a pose stage of varying time would otherwise make results wait up to a whole period.
        win = min(max(float(self.cfg.tick_window), 0.0), 0.5) * period
        gap = period - win
        bar = self._bar(None)
        last: Item | None = None
        t0 = None
        k = 0
        prev_start, prev_fresh = 0.0, True
        try:
            while True:
                if t0 is None:  # wait for the first pose result; the schedule starts there
                    item, fresh = results.get(0.5)
                    if not fresh:
                        if results.closed:
                            break
                        continue
                    t0 = time.monotonic()
                else:
                    slot = t0 + k * period
                    opens, closes = max(slot - win, prev_start + (gap if prev_fresh else 0.0)), slot + win
                    wait = opens - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    item, fresh = results.get(max(0.0, closes - time.monotonic()))
                    rdt = self._result_dt
                    if fresh and rdt is not None and time.monotonic() - item.done_wall > SKIP_WAITED_S \
                            and item.done_wall + rdt < closes - SKIP_WAITED_S:
                        # this result waited for the window to open (the source runs faster than 30 Hz, or the
                        # schedule started out of phase): its successor is due inside the window and will not
                        # wait; taking it moves the ticks back in phase with the results (one result dropped)
                        nxt, f2 = results.get(max(0.0, closes - time.monotonic()))
                        if f2:
                            item = nxt
                            results.count_drop()
                    if not fresh:
                        if results.closed:
                            break
                        item = last
                last, prev_fresh = item, fresh
                start = prev_start = time.monotonic()
                self._tick(item, fresh, start, start + period)
                end = time.monotonic()
                if end > start + period:
                    self.summary.overruns += 1
                k += 1
                # the next tick's window closed already: jump the schedule (latency never accumulates)
                behind = int((end - (t0 + k * period) - win) // period) + 1
                if behind > 0:
                    self.summary.schedule_skips += behind
                    k += behind
                if bar is not None:
                    bar.update(1)
                    self._bar_status(bar)
        finally:
            self._stop.set()
            cap.join(timeout=2.0)
            pw.join(timeout=5.0)
            self.summary.drops_capture = frames.drops
            self.summary.drops_pose = results.drops
            if bar is not None:
                bar.close()

    def _bar(self, total):
        if not self.cfg.progress:
            return None
        from tqdm import tqdm
        self._bar_last = 0.0
        return tqdm(total=total, unit="tick", desc=self.mode, dynamic_ncols=True, leave=False)

    def _bar_status(self, bar) -> None:
        now = time.monotonic()
        if now - self._bar_last < self.cfg.status_every_s:
            return
        self._bar_last = now
        st = self.stats
        c2c = st.recent_values.get("capture_to_command")
        pl = self.meter.last
        bar.set_postfix_str(
            f"person {'yes' if self._person else 'no '} | tick p50 {st.recent('tick', 50):.1f} "
            f"p99 {st.recent('tick', 99):.1f} ms"
            + (f" | lat p50 {st.recent('capture_to_command', 50):.0f} p99 {st.recent('capture_to_command', 99):.0f} ms"
               if c2c else "")
            + (f" | FS {pl.get('fs_mm') or 0:.1f} mm pen {pl.get('pen_mm') or 0:.1f} mm" if pl else ""), refresh=False)

    # ------------------------------------------------------------------------ state
    def _init_state(self) -> None:
        self.sim.standing()
        self._targets = self.sim.hinge_pos[0].copy()
        self._person = False
        self._lost_ticks = 10 ** 6
        self._found_ticks = 0
        self._kin: KinState | None = None
        self._kin_hist: list[tuple[float, Pose]] = []
        self._kin_motion = KinMotion()
        self._start = PendingStart()  # a start at rest awaiting its moving-start decision
        self._fall_watch = FallWatch(self.cfg.fall_head_drop, self.cfg.fall_head_ticks)
        self._kin_obj = self.kin
        self._out_blend: tuple[np.ndarray, int] | None = None  # (pre-reset qpos, ticks left)
        self._tick_index = 0
        self._frames = 0
        self._last_frame_index = -1
        self._warned: set[str] = set()
        self._ref_prev: Pose | None = None
        self._nan_last_log = -1e9
        self._enc_out = None
        self._enc_last_t = None

    def _current_pose(self) -> Pose:
        q = self.sim.qpos[0]
        return Pose(q[ROOT_POS].copy(), q[ROOT_QUAT].copy(), q[HINGE_QPOS].copy())

    def _warn_once(self, key: str, msg: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg)

    # ------------------------------------------------------------------------ tick
    def _tick(self, item: Item, fresh: bool, t_tick: float, deadline: float | None) -> None:
        s = self.summary
        tp = time.perf_counter
        t_a = tp()
        flags = 0
        frame, pose = item.frame, item.pose
        if fresh:
            s.frames += 1
            self.stats.add("pose", item.pose_ms)
            if item.done_wall:  # real time: how long the result waited for its tick
                self.stats.add("wait", (t_tick - item.done_wall) * 1e3)
        age_ms = (t_tick - item.capture_wall) * 1e3
        # camera
        t0 = tp()
        cam = self.camera.update(frame, pose) if fresh else self.camera.model
        self.stats.add("camera", (tp() - t0) * 1e3)
        if cam is None:
            flags |= recmod.FLAG_CAMERA_PENDING
        # kin (once per new pose result)
        t0 = tp()
        nan_skip = False
        if fresh and cam is not None:
            if self._kin_obj is None:
                self._kin_obj = self.kin_factory(cam)
            try:
                enc_out = self._encode(pose, cam, frame.timestamp) if self.encoder is not None else None
                k = as_kin_state(self._kin_obj.update(pose, frame.timestamp, enc_out))
                if k.valid and not kin_finite(k):
                    raise NonFiniteOutput("kin: non-finite pose")
                self._enc_out = enc_out
                self._kin = k
                if k.valid:
                    self._kin_hist = (self._kin_hist + [(frame.timestamp, Pose(k.root_pos, k.root_quat, k.hinges))])[-2:]
                    self._kin_motion.push(frame.timestamp, self._kin_hist[-1][1])
            except NonFiniteOutput as exc:
                nan_skip = True
                self._nan(str(exc))
        self.stats.add("kin", (tp() - t0) * 1e3)
        person = bool(cam is not None and pose.found and self._kin is not None and self._kin.valid and not nan_skip)
        if fresh or cam is None:
            self._person = person
        person = self._person
        if person:
            self._found_ticks += 1
            self._lost_ticks = 0
        else:
            self._lost_ticks += 1
            self._found_ticks = 0
        # policy + sim
        t0 = tp()
        mode_code = recmod.MODE_CODES[self.mode]
        reset = False
        if nan_skip:
            flags |= recmod.FLAG_NAN_SKIPPED
            if self.mode != "kinematic":
                self.sim.step1(self._targets)  # hold the last PD targets
            t_pol = t_sim = 0.0
        elif self.mode == "kinematic":
            t_pol = 0.0
            t1 = tp()
            if person:
                kp = self._kin_hist[-1][1]
                self.sim.reset_pose(kp.root_pos, kp.root_quat, kp.hinges)
            elif self._lost_ticks > self.cfg.no_person_ticks:
                flags |= recmod.FLAG_NO_PERSON
            t_sim = (tp() - t1) * 1e3
        else:
            t_pol, t_sim, flags2, mode_code, reset = self._physics_tick(person, pose, cam)
            flags |= flags2
        self.stats.add("policy", t_pol)
        self.stats.add("sim", t_sim)
        if reset:
            flags |= recmod.FLAG_RESET
        # output state (blended after a reset)
        qpos = self.sim.qpos[0]
        bpos, bquat, sites = self.sim.body_pos[0], self.sim.body_quat[0], self.sim.site_pos[0]
        if self._out_blend is not None:
            pre, left = self._out_blend
            w = 1.0 - left / (self.cfg.blend_ticks + 1)
            a = Pose(pre[ROOT_POS], pre[ROOT_QUAT], pre[HINGE_QPOS])
            b = Pose(qpos[ROOT_POS], qpos[ROOT_QUAT], qpos[HINGE_QPOS])
            m = blend_pose(a, b, w)
            qpos = np.concatenate([m.root_pos, m.root_quat, m.hinges])
            bp, bq, st = self.fk(m.root_pos[None], m.root_quat[None], m.hinges[None])
            bpos, bquat, sites = bp[0], bq[0], st[0]
            flags |= recmod.FLAG_BLENDING
            self._out_blend = (pre, left - 1) if left > 1 else None
        # the command: the rig / pose stream get this tick's pose first; bookkeeping follows
        t0 = tp()
        self.outputs.command(qpos, bpos, bquat, person, flags)
        t_cmd = time.monotonic()
        if fresh:
            c2c = (t_cmd - item.capture_wall) * 1e3
            self.stats.add("capture_to_command", c2c)
            self.c2c.append(c2c)
        # outputs
        plaus = self.meter.update(bpos)
        self.outputs.tick(frame, pose, cam, self._kin, qpos, bpos, bquat, sites, person, flags, mode_code, fresh)
        self.stats.add("output", (tp() - t0) * 1e3)
        # rendering: lowest priority
        self.outputs.render(frame, pose, cam, qpos, sites, person, deadline)
        s.ticks += 1
        s.person_ticks += int(person)
        self._tick_index += 1
        tick_ms = (tp() - t_a) * 1e3
        self.stats.add("tick", tick_ms)
        if self.outputs.telemetry is not None:
            self.outputs.telemetry.write({
                "tick": self._tick_index - 1, "t": round((self._tick_index - 1) * self.dt, 4),
                "frame": frame.index, "new_frame": fresh, "age_ms": round(age_ms, 2), "person": person,
                "mode": self.mode, "lat_ms": {k: round(v, 3) for k, v in self.stats.last.items()},
                "drops": {"capture": getattr(getattr(self, "_frames_slot", None), "drops", 0),
                          "pose": getattr(getattr(self, "_results_slot", None), "drops", 0),
                          "render": self.outputs.drops_render},
                "overruns": s.overruns, "skipped": s.nan_skipped, "resets": s.resets,
                "plaus": plaus, "flags": [n for b, n in recmod.FLAG_NAMES.items() if flags & b]})

    def _encode(self, pose: PoseResult, cam, timestamp: float):
        """One causal-encoder step on this frame (every frame: the encoder sees 'no person' too)."""
        from types import SimpleNamespace
        px = cam.intrinsics.undistort_points(pose.landmarks_px) if pose.found else pose.landmarks_px
        dt = timestamp - self._enc_last_t if self._enc_last_t is not None else self.dt
        out = self.encoder.step(SimpleNamespace(landmarks_px=px, confidence=pose.confidence, world=pose.world,
                                                found=pose.found), cam.K, dt)
        check_finite("encoder feature", np.asarray(out.feature))
        check_finite("encoder root_rot_next", np.asarray(out.root_rot_next))
        if pose.found:
            self._enc_last_t = timestamp
        return out

    def _nan(self, msg: str) -> None:
        self.summary.nan_skipped += 1
        now = time.monotonic()
        if now - self._nan_last_log > 1.0:
            log.warning("tick %d skipped: %s (%d so far); the avatar holds", self._tick_index, msg,
                        self.summary.nan_skipped)
            self._nan_last_log = now

    def _physics_tick(self, person: bool, pose: PoseResult, cam) -> tuple[float, float, int, int, bool]:
        """One control step of track / v2a mode with recovery. Returns (policy ms, sim ms, flags, mode, reset)."""
        tp = time.perf_counter
        flags = 0
        cur = self._current_pose()
        mode_code = recmod.MODE_CODES[self.mode]
        use_student = self.mode == "v2a" and person
        # reference for the teacher: Kin extrapolated to t+1, standing when nobody is there
        standing = self._lost_ticks > self.cfg.no_person_ticks or not self._kin_hist
        if standing:
            self._start.cancel()
            self._fall_watch.clear()
            flags |= recmod.FLAG_NO_PERSON
            mode_code = recmod.MODE_CODES["standing"]
            base = self._ref_prev if self._ref_prev is not None else standing_pose(cur)
            nxt = standing_pose(base)
            cur_ref = standing_pose(base)
        else:
            if len(self._kin_hist) == 2:
                (ta, pa), (tb, pb) = self._kin_hist
                span = max(tb - ta, 1e-3)
                cur_ref = pb
                nxt = extrapolate(pa, pb, self.dt / span)
            else:
                cur_ref = nxt = self._kin_hist[-1][1]
            far = float(np.linalg.norm(cur_ref.root_pos[:2] - cur.root_pos[:2]))
            if self._found_ticks == 1 and far > self.cfg.teleport_distance:
                # (re)acquired far from the avatar: start there instead of walking over
                t1 = tp()
                self._reset_to(cur_ref, cur, why=f"person found {far:.2f} m from the avatar")
                self._start.arm(self._kin_motion.newest_t)
                self._ref_prev = cur_ref.copy()
                return 0.0, (tp() - t1) * 1e3, flags, mode_code, True
            plan = self._start.due(self._kin_motion, self.cfg.reset_balance_speed, self.cfg.start_velocity)
            if plan is not None:
                self._moving_start(cur_ref, cur, plan)
                flags |= recmod.FLAG_MOVING_START
            if self._found_ticks <= self.cfg.blend_ticks and self._ref_prev is not None:
                w = self._found_ticks / (self.cfg.blend_ticks + 1)  # resume smoothly from standing
                nxt = blend_pose(standing_pose(self._ref_prev), nxt, w)
                cur_ref = blend_pose(standing_pose(self._ref_prev), cur_ref, w)
        t0 = tp()
        try:
            sim_state = BodyState.from_sim(self.sim)
            if use_student:
                fields_ = student_fields(sim_state, self.sim.site_pos[0], self._enc_out.feature,
                                         self._enc_out.root_rot_next, pose, cam)
                targets = self.student.targets(fields_)
            elif self.teacher is not None:
                ref = self.ref_state(cur_ref, nxt, self.dt)
                targets = self.teacher.targets(sim_state, ref, nxt.hinges, (nxt.hinges - cur_ref.hinges) / self.dt)
            else:
                self._warn_once("pd", "no teacher bundle: holding PD targets on the reference (no policy)")
                targets = nxt.hinges.copy()
            check_finite("PD targets", targets)
        except NonFiniteOutput as exc:
            self._nan(str(exc))
            t_pol = (tp() - t0) * 1e3
            t1 = tp()
            self.sim.step1(self._targets)
            return t_pol, (tp() - t1) * 1e3, flags | recmod.FLAG_NAN_SKIPPED, mode_code, False
        t_pol = (tp() - t0) * 1e3
        if not standing:
            self._ref_prev = nxt.copy()
        elif self._ref_prev is None:
            self._ref_prev = standing_pose(cur)
        t1 = tp()
        self._targets = targets
        diverged = self.sim.step1(targets)
        reset = False
        down = diverged or bool(self.sim.fallen()[0])
        falling = not down and not standing and self._fall_watch.update(self.sim.body_pos[0], cur_ref)
        if down or falling:
            if diverged:
                flags |= recmod.FLAG_DIVERGED
                self.summary.diverged += 1
            if falling:
                flags |= recmod.FLAG_FALLING
                self.summary.early_falls += 1
            why = (f"falling (head {self._fall_watch.drop:.2f} m or more below Kin's for "
                   f"{self._fall_watch.ticks} ticks)") if falling else "fall/divergence"
            self._reset_to(nxt if not standing else standing_pose(cur), cur, why=why, moving=not standing)
            reset = True
        return t_pol, (tp() - t1) * 1e3, flags, mode_code, reset

    def _reset_to(self, target: Pose, before: Pose, why: str = "fall/divergence", moving: bool = False) -> None:
        """Teleport to ``target`` lifted clear of the floor; the output blends from ``before``.  ``moving``
        (a fall while the person is tracked) or not, ``stages.reset_plan`` decides whether the pose is first
        tipped over its feet or keeps ``reset_velocity`` of Kin's velocity."""
        last_two = None
        if len(self._kin_hist) == 2:
            (ta, pa), (tb, pb) = self._kin_hist
            last_two = (pa, pb, tb - ta)
        plan = reset_plan(moving, self._kin_motion.speed(), last_two, self.cfg.reset_balance_speed,
                          self.cfg.reset_velocity)
        pos = self._teleport(target, before, plan)
        lift = float(pos[2] - target.root_pos[2])
        self._start.cancel()
        self._fall_watch.clear()
        self.summary.resets += 1
        self.meter.reset()
        log.info("tick %d: %s: reset to the Kin pose (lifted %.3f m)", self._tick_index, why, lift)

    def _teleport(self, target: Pose, before: Pose, plan: dict) -> np.ndarray:
        """``ShadowSim.place`` at ``target`` with ``plan``; PD targets at the new pose; the output blends from
        ``before`` over ``blend_ticks``.  Returns the root position used."""
        pos = self.sim.place(target.root_pos, target.root_quat, target.hinges, lift=self.cfg.reset_lift, **plan)
        self._targets = self.sim.hinge_pos[0]
        self._out_blend = (np.concatenate([before.root_pos, before.root_quat, before.hinges]), self.cfg.blend_ticks)
        return pos

    def _moving_start(self, target: Pose, before: Pose, plan: dict) -> None:
        """The moving start (``stages.start_plan``): re-placed at ``target`` with Kin's velocities; the
        output blends from ``before``; counted apart from the fall resets."""
        self._teleport(target, before, plan)
        self._fall_watch.clear()
        self.summary.moving_starts += 1
        log.info("tick %d: moving start: re-placed at the Kin pose with %.2f m/s", self._tick_index,
                 float(np.linalg.norm(plan["root_linvel"][:2])))

    def _finish(self, s: RunSummary) -> None:
        s.fps = s.ticks / s.wall_s if s.wall_s > 0 else 0.0
        s.latency_ms = self.stats.table()
        s.capture_to_command_ms = s.latency_ms.pop("capture_to_command", {})
        s.plausibility = self.meter.summary()
        s.camera = self.camera.how
        if not s.end_reason:
            s.end_reason = self.source.end_reason or ""
        if self._producer_error is not None:
            err = self._producer_error
            s.error = f"{type(err).__name__}: {err}"
            log.error("source/pose stage failed: %s", s.error)
        o = self.outputs
        for key, obj in (("recording", o.recorder), ("telemetry", o.telemetry), ("overlay", o.video)):
            if obj is not None:
                s.outputs[key] = str(obj.path)
        s.drops_render = o.drops_render
        self.source.close()
        o.close(s.to_dict())
