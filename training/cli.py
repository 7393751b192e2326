"""``physhmr train|eval|plot|export`` subcommands (torch is imported only when a command needs it)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def _overrides(items: list[str]) -> dict:
    from .config import parse_overrides
    try:
        return parse_overrides(items)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


def _train_teacher(args) -> int:
    from .config import load_config
    from .runner import TeacherRunner
    cfg = load_config(args.config, _overrides(args.set))
    runner = TeacherRunner(cfg, resume=args.resume)
    row = runner.train()
    print(f"checkpoint: {runner.checkpoint_path}\nlog: {runner.log_path}")
    if row:
        print(f"last iteration {row['iteration']}: reward {row['reward/total']}, success {row['episode/success']}, "
              f"{row['steps']:,} steps")
    if args.export:
        from .export import export_teacher_bundle
        export_teacher_bundle(runner.model, args.export, cfg, runner.steps, train_clips=runner.bank.names)
        print(f"exported {args.export}")
    return 0


def _export_teacher(args) -> int:
    import torch

    from physhmr.sim import obs_spec, skeleton as sk
    from physhmr.sim.tomlconfig import merge_into

    from .config import TeacherConfig
    from .export import export_teacher_bundle, onnx_parity
    from .ppo import ActorCritic
    ck = torch.load(Path(args.run) / "checkpoint.pt", map_location="cpu", weights_only=False)
    cfg = merge_into(TeacherConfig(), ck["config"], "checkpoint.config")
    model = ActorCritic(obs_spec.TEACHER.size, sk.NUM_HINGES, cfg.ppo)
    model.load_state_dict(ck["model"])
    metrics = {}
    if args.metrics:
        metrics = json.loads(Path(args.metrics).read_text())
    folder = export_teacher_bundle(model, args.out, cfg, ck["steps"], metrics=metrics,
                                   train_clips=ck.get("clip_names"))
    err = onnx_parity(model, folder / "policy.onnx", obs_spec.TEACHER.size)
    print(f"exported {folder} ({ck['steps']:,} steps); torch vs onnxruntime max |Δ| = {err:.2e}")
    return 0


def _eval_teacher(args) -> int:
    import numpy as np

    from physhmr.policies.bundle import load_bundle
    from physhmr.sim.motion import MotionLibrary, read_split_file

    from .config import EnvConfig
    from .evaluate import evaluate, write_report
    from .reference import ReferenceBank
    from .runner import default_split_file, resolve

    bundle = load_bundle(args.bundle, kind="teacher")
    sess = bundle.session("policy", threads=args.threads)
    res = bundle.manifest.get("residual", {})
    env_cfg = EnvConfig(residual_base=res.get("base", "pd_ff"), action_scale=float(res.get("multiplier", 1.0)))
    lib = MotionLibrary.load(resolve(args.library))
    split = Path(args.split_file) if args.split_file else default_split_file()
    test = {Path(n).stem for n in read_split_file(split)} if split.is_file() else set()
    if args.split == "test":
        clips = [c for c in lib if Path(c.name).stem in test]
    else:
        clips = [c for c in lib if Path(c.name).stem not in test]
    if args.contents:
        clips = [c for c in clips if str(c.meta.get("content", "")).startswith(tuple(args.contents))]
    if args.max_clips:
        clips = clips[:args.max_clips]
    if not clips:
        raise SystemExit(f"no {args.split} clips found in {args.library}")
    bank = ReferenceBank.from_clips(clips)

    def policy(obs):
        return sess.run(None, {"obs": obs.astype(np.float32)})[0]

    if args.rest_velocity and args.rest_at is None:
        raise SystemExit("--rest-velocity needs --rest-at")
    if args.rest_tilt and args.rest_at is None:
        raise SystemExit("--rest-tilt needs --rest-at")
    if not 0.0 <= args.rest_tilt <= 30.0:
        raise SystemExit(f"--rest-tilt {args.rest_tilt}: expected degrees in [0, 30]")
    tilt = float(np.radians(args.rest_tilt))
    results = evaluate(bank, policy, env_cfg, rest_at=args.rest_at, rest_velocity=args.rest_velocity,
                       causal_delay=args.causal_delay, rest_tilt=tilt)
    out = Path(args.out)
    if args.render:
        import os
        os.environ.setdefault("MUJOCO_GL", "egl")
        from .evaluate import render_side_by_side, rollout_clips
        if args.render not in bank.names:
            raise SystemExit(f"--render {args.render!r}: not among the evaluated clips")
        c = bank.names.index(args.render)
        (_, qpos, _), = rollout_clips(bank, policy, env_cfg, np.array([c]), progress=False,
                                      rest_at=args.rest_at, rest_velocity=args.rest_velocity,
                                      rest_tilt=tilt).values()
        clip = clips[c]
        ref_q = np.concatenate([clip.root_pos, clip.root_quat, clip.hinges], axis=1)[-len(qpos):]
        path = render_side_by_side(qpos, ref_q, out / f"{args.render}.mp4")
        print(f"rendered {path}")
    start = f", from rest {args.rest_at:g} s in" if args.rest_at is not None else ""
    if args.rest_velocity:
        start += f" with {args.rest_velocity:g} of the reference velocities"
    if args.rest_tilt:
        start += f", tilted {args.rest_tilt:g} deg (std per axis)"
    summ = write_report(results, out, f"Teacher on the {args.split} split ({len(results)} clips{start})")
    print((out / "table.md").read_text())
    print(json.dumps(summ["all"], indent=2))
    return 0


def _train_student(args) -> int:
    from .config import StudentConfig, load_config
    from .student import StudentRunner, export_from_runner
    cfg = load_config(args.config, _overrides(args.set), cls=StudentConfig)
    runner = StudentRunner(cfg, resume=args.resume)
    row = runner.train()
    print(f"checkpoint: {runner.checkpoint_path}\nlog: {runner.log_path}")
    if row:
        print(f"last iteration {row['iteration']} ({row['phase']}): reward {row['reward/total']}, "
              f"distill rmse {row['distill/rmse_rad']} rad, success {row['episode/success']}, {row['steps']:,} steps")
    if args.export:
        folder = export_from_runner(runner, args.export)
        print(f"exported {folder}")
    return 0


def _train_streams(args) -> int:
    from .config import StudentConfig, load_config
    from .student import prebuild_streams
    cfg = load_config(args.config, _overrides(args.set), cls=StudentConfig)
    r = prebuild_streams(cfg, workers=args.workers)
    print(f"{r['streams']} streams of {r['clips']} clips: {r['built']} built, {r['on_disk']} already on disk "
          f"({r['folder']})")
    return 0


def _export_student(args) -> int:
    from .student import export_from_checkpoint, run_snapshots
    average = None
    metrics = json.loads(Path(args.metrics).read_text()) if args.metrics else None
    if args.average and args.average_from is not None:
        raise SystemExit("give --average (checkpoint files) or --average-from (the run's snapshots), not both")
    if args.average:
        average = [Path(a) for a in args.average]
        # the sources are named in the manifest: the steps alone do not say which runs they came from
        metrics = {**(metrics or {}), "weights_averaged_from": [str(a) for a in average]}
    if args.average_from is not None:
        average = run_snapshots(args.run, int(round(args.average_from * 1e6)))
        if not average:
            raise SystemExit(f"no snapshots at or after {args.average_from} M steps in {Path(args.run) / 'snapshots'} "
                             "(the run keeps them with run.keep_checkpoints = true)")
    base = average[-1] if args.average else Path(args.run) / "checkpoint.pt"
    try:
        folder = export_from_checkpoint(base, args.out, metrics, average=average)
    except (FileNotFoundError, ValueError) as exc:  # read_checkpoint names a missing file; other shapes than the last
        raise SystemExit(str(exc)) from None
    print(f"exported {folder}" + (f" (the average of {len(average)} checkpoints)" if average else ""))
    return 0


def _plot(args) -> int:
    from .plots import plot_training_log
    out = plot_training_log(args.log, args.out)
    print(f"wrote {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    tr = sub.add_parser("train", help="train policies")
    ts = tr.add_subparsers(dest="train_what", required=True, metavar="WHAT")
    t = ts.add_parser("teacher", help="PPO motion-imitation teacher (resumable)")
    t.add_argument("--config", default=None, help="TOML config (default: built-in defaults)")
    t.add_argument("--resume", action="store_true", help="continue from <out_dir>/checkpoint.pt")
    t.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON", help="override a config field")
    t.add_argument("--export", default=None, metavar="DIR", help="export the bundle here when done")
    t.set_defaults(func=_train_teacher)

    t = ts.add_parser("student", help="visual-to-action student: DAgger distillation + PPO/AMP (resumable)")
    t.add_argument("--config", default=None, help="TOML config (e.g. configs/student.toml)")
    t.add_argument("--resume", action="store_true", help="continue from <out_dir>/checkpoint.pt (or run.seed_checkpoint)")
    t.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON", help="override a config field")
    t.add_argument("--export", default=None, metavar="DIR", help="export the bundle here when done (e.g. policies/default)")
    t.set_defaults(func=_train_student)

    t = ts.add_parser("streams", help="build a student config's training streams into its disk cache, in parallel")
    t.add_argument("--config", default=None, help="TOML config (e.g. configs/student.toml)")
    t.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=JSON", help="override a config field")
    t.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    t.set_defaults(func=_train_streams)

    from physhmr.runtime.cli import command_group
    es = command_group(sub, "export", "export trained policies as bundles, runs as BVH / SMPL")
    e = es.add_parser("teacher", help="checkpoint -> ONNX bundle")
    e.add_argument("--run", default="runs/teacher", help="run folder with checkpoint.pt")
    e.add_argument("--out", default=str(REPO_ROOT / "policies" / "teacher"))
    e.add_argument("--metrics", default=None, help="summary.json from `physhmr eval teacher` to embed")
    e.set_defaults(func=_export_teacher)
    e = es.add_parser("student", help="student checkpoint -> bundle (encoder + policy + manifest)")
    e.add_argument("--run", default="runs/student", help="run folder with checkpoint.pt")
    e.add_argument("--out", default=str(REPO_ROOT / "policies" / "default"))
    e.add_argument("--metrics", default=None, help="JSON of metrics to embed in the manifest")
    e.add_argument("--average-from", type=float, default=None, metavar="M",
                   help="export the average of the run's snapshots (run.keep_checkpoints) from M million steps on")
    e.add_argument("--average", nargs="+", default=None, metavar="CHECKPOINT",
                   help="export the uniform average of these checkpoints' weights instead of --run's (a weight soup of "
                        "one lineage, e.g. a bundle's checkpoint.pt and a continuation's; normalisers, counters and "
                        "config are the last one's)")
    e.set_defaults(func=_export_student)

    ev = sub.add_parser("eval", help="evaluate policies")
    vs = ev.add_subparsers(dest="eval_what", required=True, metavar="WHAT")
    v = vs.add_parser("teacher", help="full clips, no early termination, mean action")
    v.add_argument("--bundle", default=str(REPO_ROOT / "policies" / "teacher"))
    v.add_argument("--library", default="data/bandai_lib.npz")
    v.add_argument("--split", choices=["test", "train"], default="test")
    v.add_argument("--split-file", default=None)
    v.add_argument("--contents", nargs="*", default=None, help="content prefixes to keep (e.g. walk)")
    v.add_argument("--max-clips", type=int, default=0)
    v.add_argument("--threads", type=int, default=1)
    v.add_argument("--out", default="runs/eval_teacher")
    v.add_argument("--render", default=None, metavar="CLIP", help="also render this clip beside its reference (mp4)")
    v.add_argument("--rest-at", type=float, default=None, metavar="SECONDS",
                   help="recovery: start each clip this far in, at the reference pose at rest (a runtime reset)")
    v.add_argument("--rest-velocity", type=float, default=0.0, metavar="U",
                   help="with --rest-at: keep this share of the reference velocities (0 = at rest)")
    v.add_argument("--rest-tilt", type=float, default=0.0, metavar="DEG",
                   help="with --rest-at: tilt each start as a whole about its lowest point, Gaussian with this std "
                        "(degrees) per horizontal axis, seeded by the clip's name (Kin's root tilt error)")
    v.add_argument("--causal-delay", type=int, default=None, metavar="D",
                   help="give the policy the causal reference (frame t - D extrapolated one tick, Track's input) "
                        "instead of the true frame t + 1")
    v.set_defaults(func=_eval_teacher)

    p = sub.add_parser("plot", help="training curve PNG from a log.csv")
    p.add_argument("log")
    p.add_argument("--out", default=None, help="PNG path (default: beside the log)")
    p.set_defaults(func=_plot)
