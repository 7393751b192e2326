"""``physhmr run`` (the streaming runtime), ``physhmr demo`` (synthetic, no camera, no data) and
``physhmr export bvh|smpl`` (recorded runs)."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("physhmr.runtime")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


def _config_from_args(args):
    from physhmr.runtime.pipeline import PipelineConfig, load_config
    cfg = load_config(args.config) if args.config else PipelineConfig()
    for name in ("mode", "policy", "teacher", "calib", "out", "record", "telemetry", "vmc"):
        v = getattr(args, name, None)
        if v is not None:
            setattr(cfg, name, str(v))
    if args.mirror:
        cfg.mirror = True
    if args.view:
        cfg.view = True
    if args.max_frames:
        cfg.max_frames = args.max_frames
    if args.no_progress:
        cfg.progress = False
    if args.no_avatar:
        cfg.render_avatar = False
    return cfg


def _run(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from physhmr.runtime.cli import CLIError
    from physhmr.runtime.pipeline import Pipeline, PipelineError, open_source
    _setup_logging(args.verbose)
    try:
        cfg = _config_from_args(args)
        live = str(args.source).startswith(("webcam", "oak"))
        cfg.realtime = args.timing == "realtime" or (args.timing is None and (live or cfg.realtime))
        opened = open_source(args.source, cfg)
    except PipelineError as exc:
        raise CLIError(str(exc)) from None
    rig = None
    try:
        if args.rig:
            from physhmr.drivers.cli import open_rig_from_args
            rig = open_rig_from_args(args)
        pipe = Pipeline(opened, cfg, rig=rig)
    except BaseException as exc:  # the rig is closed (safe state) whatever stopped the start-up
        opened.source.close()
        if rig is not None:
            rig.close()
        if isinstance(exc, PipelineError):
            raise CLIError(str(exc)) from None
        raise
    print(f"physhmr run: {opened.description}, mode {pipe.mode}, kin {pipe.kin_name}, "
          f"{'real time' if cfg.realtime else 'replay'}", file=sys.stderr)
    summary = pipe.run()  # Ctrl-C: outputs are closed and the rig made safe before it propagates
    print(summary.describe())
    return 1 if summary.error else 0


# ----------------------------------------------------------------------------------- demo

@dataclass
class DemoResult:
    motion: str
    summary: object
    mpjpe_mm: float
    global_mm: float
    overlay: Path
    recording: Path


def demo_camera(clip, size=(640, 480), hfov_deg: float = 65.0):
    """A virtual camera beside the motion's path, looking at its middle (OpenCV axes)."""
    from physhmr.runtime.sources import VirtualCamera
    from physhmr.runtime.synthetic_view import look_at
    root = clip.root_pos[:, :2]
    centre = 0.5 * (root.min(0) + root.max(0))
    extent = float(np.linalg.norm(root.max(0) - root.min(0)))
    w, h = size
    f = (w / 2) / np.tan(np.radians(hfov_deg) / 2)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    dist = max(3.5, 1.2 * extent + 2.5)
    a = np.radians(-55.0)  # in front of the performer (who faces +x at the start), to the right
    eye = [centre[0] + dist * np.cos(a), centre[1] + dist * np.sin(a), 1.4]
    return VirtualCamera(K, look_at(eye, [centre[0], centre[1], 0.85]), size)


def demo_clips(seconds: float):
    from physhmr.sim import procedural
    return {"walk": procedural.walk(seconds), "turn": procedural.turn(seconds), "wave": procedural.wave(seconds)}


def run_demo(out_dir: str | Path, motions=("walk", "turn", "wave"), seconds: float = 4.0, mode: str = "auto",
             progress: bool = True, render_avatar: bool = True, policy: str | None = None,
             teacher: str | None = None) -> tuple[list[DemoResult], Path]:
    """Each motion through the whole loop (synthetic source, virtual camera); returns the results
    and the report path (report.md + report.json in ``out_dir``)."""
    from physhmr.runtime.pipeline import OpenedSource, Pipeline, PipelineConfig
    from physhmr.runtime.recording import load_recording
    from physhmr.runtime.sources import SyntheticSource
    from physhmr.runtime.stages import ReferenceKin, SyntheticPoseStage, estimator_kin_factory, fixed_camera
    from physhmr.sim import metrics
    from physhmr.sim import skeleton as sk
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    clips = demo_clips(seconds)
    has_estimator = estimator_kin_factory() is not None
    results = []
    for name in motions:
        if name not in clips:
            raise ValueError(f"demo motion {name!r}: expected one of {', '.join(clips)}")
        clip = clips[name]
        cam = demo_camera(clip)
        src = SyntheticSource(clip.site_pos, sk.SITE_NAMES, cam, rate=clip.fps)
        opened = OpenedSource(src, f"synthetic {name} ({clip.num_frames} frames)", SyntheticPoseStage(src),
                              fixed_camera(cam.K, cam.T_c2w, cam.size, "virtual camera"),
                              kin=None if has_estimator else ReferenceKin(clip), frames=clip.num_frames)
        cfg = PipelineConfig(mode=mode, policy=policy, teacher=teacher, out=str(out_dir / f"{name}.mp4"), record=str(out_dir / f"{name}.npz"),
                             telemetry=str(out_dir / f"{name}.jsonl"), progress=progress, render_avatar=render_avatar)
        summary = Pipeline(opened, cfg).run()
        rec = load_recording(out_dir / f"{name}.npz")
        idx = np.clip(np.round(rec["frame_time"] * clip.fps).astype(int), 0, clip.num_frames - 1)
        gt = clip.body_pos[idx]
        pred = rec["body_pos"]
        results.append(DemoResult(name, summary, metrics.mpjpe(pred, gt), float(metrics.per_frame_global_error(pred, gt).mean()),
                                  out_dir / f"{name}.mp4", out_dir / f"{name}.npz"))
    report = _write_report(out_dir, results, has_estimator)
    return results, report


def _write_report(out_dir: Path, results: list[DemoResult], has_estimator: bool) -> Path:
    lines = ["# physhmr demo", "",
             f"{time.strftime('%Y-%m-%d %H:%M:%S')}: procedural motions seen through a virtual camera "
             "(synthetic source, exact 2D keypoints), through the whole loop.", ""]
    if not has_estimator:
        lines += ["Kin: **reference** — the kinematic estimator (physhmr.runtime.kin, issue 5) is not installed, so "
                  "the Kin stage plays the procedural motion itself; the errors below then measure the loop and "
                  "the policy, not perception.", ""]
    lines += ["| motion | mode | ticks | person % | tick p50 / p99 (ms) | MPJPE (mm) | global error (mm) | "
              "FS (mm/frame) | penetration (mm) | resets | overlay |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    js = []
    for r in results:
        s = r.summary
        lat = s.latency_ms.get("tick", {})
        pl = s.plausibility
        lines.append(f"| {r.motion} | {s.mode} | {s.ticks} | {100 * s.person_ticks / max(1, s.ticks):.0f} | "
                     f"{lat.get('p50', float('nan')):.2f} / {lat.get('p99', float('nan')):.2f} | {r.mpjpe_mm:.1f} | "
                     f"{r.global_mm:.1f} | {pl.get('fs_mm', float('nan')):.2f} | {pl.get('pen_mm', float('nan')):.2f} | "
                     f"{s.resets} | {r.overlay.name} |")
        js.append({"motion": r.motion, "mpjpe_mm": r.mpjpe_mm, "global_mm": r.global_mm, "overlay": str(r.overlay),
                   "recording": str(r.recording), "summary": s.to_dict()})
    (out_dir / "report.json").write_text(json.dumps(js, indent=2, default=float) + "\n")
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _demo(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    from physhmr.runtime.cli import CLIError
    from physhmr.runtime.pipeline import PipelineError
    _setup_logging(args.verbose)
    motions = ("walk", "turn", "wave") if args.motion == "all" else (args.motion,)
    try:
        results, report = run_demo(args.out, motions, args.seconds, args.mode, progress=not args.no_progress,
                                   policy=args.policy, teacher=args.teacher)
    except PipelineError as exc:
        raise CLIError(str(exc)) from None
    for r in results:
        print(r.summary.describe())
        print(f"  MPJPE {r.mpjpe_mm:.1f} mm, global {r.global_mm:.1f} mm")
    print(f"\noverlays: {', '.join(str(r.overlay) for r in results)}")
    print(f"report:   {report}")
    return 0


# ------------------------------------------------------------------------------------ argparse

def register(sub) -> None:
    from physhmr.runtime.cli import command_group
    from physhmr.runtime.export import register_export

    p = sub.add_parser("run", help="the real-time runtime: camera / video / images / recording -> simulated avatar",
                       description="Source -> pose -> camera -> Kin -> policy -> ShadowSim at 30 Hz. Ctrl-C closes "
                                   "the recording and puts any rig in its safe state.")
    p.add_argument("--source", required=True, help="webcam:N | oak | VIDEO | IMAGE_FOLDER | run.npz")
    p.add_argument("--config", default=None, help="TOML with a [run] table of PipelineConfig fields")
    p.add_argument("--policy", default=None, help="bundle folder (student for v2a, teacher for track)")
    p.add_argument("--teacher", default=None, help="teacher bundle (track mode, no-person recovery)")
    p.add_argument("--mode", choices=("auto", "v2a", "track", "kinematic"), default=None)
    p.add_argument("--calib", default=None, help="camera intrinsics file (physhmr calibrate)")
    p.add_argument("--mirror", action="store_true", help="selfie view: flip and swap left/right")
    p.add_argument("--view", action="store_true", help="MuJoCo passive viewer (needs a display)")
    p.add_argument("--out", default=None, help="overlay video (.mp4 / .avi)")
    p.add_argument("--no-avatar", action="store_true", help="overlay without the avatar render")
    p.add_argument("--record", default=None, help="incremental recording run.npz")
    p.add_argument("--telemetry", default=None, help="telemetry JSON lines")
    p.add_argument("--vmc", default=None, metavar="HOST:PORT", help="VMC/OSC pose stream over UDP")
    t = p.add_mutually_exclusive_group()
    t.add_argument("--realtime", dest="timing", action="store_const", const="realtime",
                   help="newest frame, drops, deadlines (default for webcam/oak)")
    t.add_argument("--replay", dest="timing", action="store_const", const="replay",
                   help="every frame, deterministic (default for files)")
    p.add_argument("--max-frames", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("-v", "--verbose", action="store_true")
    from physhmr.drivers.cli import add_rig_arguments
    add_rig_arguments(p)
    p.set_defaults(func=_run, timing=None)

    d = sub.add_parser("demo", help="synthetic demo: procedural walk/turn/wave through the whole loop (no camera, no data)")
    d.add_argument("--out", default="out/demo", help="output folder (overlays, recordings, report)")
    d.add_argument("--motion", choices=("all", "walk", "turn", "wave"), default="all")
    d.add_argument("--seconds", type=float, default=4.0)
    d.add_argument("--mode", choices=("auto", "v2a", "track", "kinematic"), default="auto")
    d.add_argument("--policy", default=None, help="bundle folder (default: policies/default when present)")
    d.add_argument("--teacher", default=None, help="teacher bundle (default: policies/teacher when present)")
    d.add_argument("--no-progress", action="store_true")
    d.add_argument("-v", "--verbose", action="store_true")
    d.set_defaults(func=_demo)

    register_export(command_group(sub, "export", "export trained policies as bundles, runs as BVH / SMPL"))
