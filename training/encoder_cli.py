"""``physhmr encoder train|export|noise-model|tune-kin`` (torch is imported only by train/export)."""

from __future__ import annotations

import json
import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def _shared() -> Path:
    return Path(os.environ.get("PHYSHMR_SHARED", str(REPO_ROOT.parent / "shared")))


def _train(args) -> int:
    from .encoder import EncoderConfig, EncoderTrainer, export_bundle

    overrides: dict = {"encoder": {}}
    for item in args.set:
        k, _, v = item.partition("=")
        if not _:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        try:
            overrides["encoder"][k] = json.loads(v)
        except json.JSONDecodeError:
            overrides["encoder"][k] = v
    cfg = EncoderConfig.load(args.config, overrides)
    tr = EncoderTrainer(cfg, resume=args.resume)
    row = tr.train()
    print(f"checkpoint: {tr.ckpt_path}\nlog: {tr.log_path}\nlast: {json.dumps(row)}")
    if args.export:
        export_bundle(tr, args.export, metrics={k: v for k, v in row.items() if k.startswith("val/")})
        print(f"exported {args.export}")
    return 0


def _export(args) -> int:
    from .encoder import export_bundle, last_val_metrics, plot_log

    ck = Path(args.checkpoint)
    log = ck.parent / "log.csv"
    out = export_bundle(ck, args.out, metrics=last_val_metrics(log))
    print(f"exported {out}")
    if args.png and log.is_file():
        print(f"wrote {plot_log(log, args.png)}")
    return 0


def _refit(args) -> int:
    from .encoder import refit_bundle

    split = Path(args.split_file) if args.split_file else _shared() / "mocap/bandai-namco/test_split.txt"
    if not split.is_file():
        raise SystemExit(f"encoder refit-local: test split file not found: {split} (set PHYSHMR_SHARED or --split-file)")
    rec = refit_bundle(args.checkpoint, args.out, args.library, split, windows=args.windows, seed=args.seed,
                       ridge=args.ridge, students=args.student)
    b, a = rec["joint_median_deg_before"], rec["joint_median_deg_after"]
    print("joint          median error (deg) before -> after")
    for j in b:
        print(f"  {j:12s} {b[j]:6.1f} -> {a[j]:6.1f}")
    print(f"validation: {json.dumps(rec['val_before'])} -> {json.dumps(rec['val_after'])}")
    print(f"exported {args.out}" + (f"; encoder replaced in {', '.join(args.student)}" if args.student else ""))
    return 0


def _noise(args) -> int:
    import numpy as np

    from .noise_model import CONFIG_PATH, Measurements, NoiseModel, fit, measure, plot_real_vs_synthetic

    video = Path(args.video) if args.video else _shared() / "video/tennis.mp4"
    stills = [Path(p) for p in args.stills] if args.stills else [_shared() / "video/messi5.jpg",
                                                                 _shared() / "video/basketball1.png"]
    for p in [video, *stills]:
        if not p.is_file():
            raise SystemExit(f"noise model: input not found: {p}")
    cache = Path(args.measurements)
    if cache.is_file() and not args.remeasure:
        m = Measurements.load(cache)
    else:
        m = measure(video, stills)
        cache.parent.mkdir(parents=True, exist_ok=True)
        m.save(cache)
    nm = fit(m, NoiseModel.load(CONFIG_PATH) if CONFIG_PATH.is_file() else None)
    out = nm.save(args.out)
    print(f"wrote {out}: {json.dumps(nm.measured)}")
    if args.png:
        from .noise_model import synthetic_measurements

        syn = synthetic_measurements(nm, m, np.random.default_rng(0))
        print(f"wrote {plot_real_vs_synthetic(m, syn, args.png)}")
    return 0


def _tune_kin(args) -> int:
    from physhmr.runtime.kin import DEFAULT_CONFIG_PATH, KinConfig
    from physhmr.sim.motion import MotionLibrary

    from .encoder import split_names
    from .tune_kin import tune, write_config

    lib_path = Path(args.library) if Path(args.library).is_absolute() else REPO_ROOT / args.library
    lib = MotionLibrary.load(lib_path)
    split = Path(args.split_file) if args.split_file else _shared() / "mocap/bandai-namco/test_split.txt"
    _, val, _ = split_names(lib, split, 0.1)
    clips = []
    for n in val:
        c = lib[n]
        for s in range(0, c.num_frames - 100 + 1, 100):
            clips.append(c.slice(s, s + 100))
    rng = __import__("numpy").random.default_rng(0)
    clips = [clips[i] for i in sorted(rng.choice(len(clips), min(args.clips, len(clips)), replace=False))]
    base = KinConfig.from_toml(DEFAULT_CONFIG_PATH) if DEFAULT_CONFIG_PATH.is_file() and not args.from_defaults else KinConfig()
    enc = Path(args.encoder) if args.encoder else None
    if args.encoder_mode:
        enc = enc or REPO_ROOT / "policies" / "encoder"
        if not (enc / "encoder.onnx").is_file():
            raise SystemExit(f"tune-kin --encoder-mode: no encoder at {enc}")
    cfg, start, best = tune(clips, base, sweeps=args.sweeps, use_encoder=args.encoder_mode, encoder_path=enc)
    out = write_config(cfg, Path(args.out), f"{'encoder' if args.encoder_mode else 'IK'} mode tuned last; objective MPJPE + WA-MPJPE + 2 FS on {len(clips)} validation clips: "
                       f"{start:.1f} -> {best:.1f}")
    print(f"wrote {out} (objective {start:.1f} -> {best:.1f})")
    return 0


def register(sub) -> None:
    e = sub.add_parser("encoder", help="causal encoder: train, export, noise model, Kin tuning")
    es = e.add_subparsers(dest="encoder_what", required=True, metavar="WHAT")
    t = es.add_parser("train", help="train the encoder on synthetic streams (resumable)")
    t.add_argument("--config", default=str(REPO_ROOT / "configs/encoder.toml"))
    t.add_argument("--resume", action="store_true")
    t.add_argument("--set", action="append", default=[], metavar="KEY=JSON")
    t.add_argument("--export", default=None, help="export the bundle here when done (e.g. policies/encoder)")
    t.set_defaults(func=_train)
    x = es.add_parser("export", help="export a checkpoint to an encoder bundle")
    x.add_argument("--checkpoint", default="runs/encoder/checkpoint.pt")
    x.add_argument("--out", default="policies/encoder")
    x.add_argument("--png", default="docs/figures/encoder_training.png", help="training-curve PNG ('' for none)")
    x.set_defaults(func=_export)
    r = es.add_parser("refit-local", help="re-fit the joint-rotation head to the current motion library "
                                          "(F_t and the root outputs bit for bit unchanged)")
    r.add_argument("--checkpoint", default="policies/encoder/checkpoint.pt")
    r.add_argument("--out", default="policies/encoder")
    r.add_argument("--library", default="data/bandai_lib.npz")
    r.add_argument("--split-file", default=None)
    r.add_argument("--windows", type=int, default=3000, help="synthetic training windows to fit on")
    r.add_argument("--seed", type=int, default=24)
    r.add_argument("--ridge", type=float, default=1e-3)
    r.add_argument("--student", action="append", default=[], metavar="BUNDLE",
                   help="student bundle whose encoder copy is replaced (refused unless what it reads is unchanged)")
    r.set_defaults(func=_refit)
    n = es.add_parser("noise-model", help="measure BlazePose on real video, fit the noise model, plot real vs synthetic")
    n.add_argument("--video", default=None)
    n.add_argument("--stills", nargs="*", default=None)
    n.add_argument("--measurements", default="runs/noise/measurements.npz")
    n.add_argument("--remeasure", action="store_true")
    n.add_argument("--out", default=str(REPO_ROOT / "training/configs/noise.toml"))
    n.add_argument("--png", default="docs/figures/noise_real_vs_synthetic.png")
    n.set_defaults(func=_noise)
    k = es.add_parser("tune-kin", help="tune Kin's smoothing on the validation split")
    k.add_argument("--library", default="data/bandai_lib.npz")
    k.add_argument("--split-file", default=None)
    k.add_argument("--clips", type=int, default=16)
    k.add_argument("--sweeps", type=int, default=2)
    k.add_argument("--from-defaults", action="store_true")
    k.add_argument("--encoder-mode", action="store_true", help="tune Kin with the encoder's outputs (the runtime's default path)")
    k.add_argument("--encoder", default=None, help="encoder bundle (default policies/encoder)")
    k.add_argument("--out", default=str(REPO_ROOT / "runtime/configs/kin.toml"))
    k.set_defaults(func=_tune_kin)
