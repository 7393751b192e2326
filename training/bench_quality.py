"""``physhmr bench quality``: the motion-quality benchmark (the paper's Table 1) and a real-video mode.

Synthetic mode: the test split (``test_split.txt``) cut into 100-frame clips, each seen through a
camera drawn with ``camera_seed`` (never used in training: the encoder's data uses seeds 1 and 1001)
with the fitted noise model and the runtime's own estimators (``training/synthetic.py``).  A method
is "keypoint stream -> world joints": ``METHODS`` maps a name to a factory ``f(context) ->
callable(stream) -> (T, 24, 3)`` in the clip's world (the estimated camera's world, gauge-aligned;
only estimation errors remain).  The runtime's tick semantics apply: a dropped frame gives no new
estimate (the last one is held) and every output is ``stream.delay`` ticks late.

Metrics: ``sim.metrics.clip_metrics`` (one implementation) on the 24 bodies: PA-MPJPE, WA-MPJPE,
MPJPE (mm), ACC (m/s²), VEL (mm/frame), FS (mm/frame), HV (mm²), penetration (mm); SR with both
thresholds (clip PA-MPJPE < 100 mm; < 50 mm on every frame).  Means are over each method's own
successes (PA < 100 mm) and over the clips every method succeeded on.  The ``gt`` row replays the
mocap (zero position errors; FS/HV the mocap's own).

Real-video mode (``--video``): BlazePose -> static camera estimate -> Kin, and the metrics that need
no ground truth: reprojection error of the estimate's sites against the detector's keypoints (px),
FS on the motion's own contacts, HV, penetration, jitter.

Outputs (``--out``): ``table.md``, ``table.csv``, ``chart.png``, ``per_clip.csv``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from physhmr.sim import metrics as M
from physhmr.sim import skeleton as sk

REPO_ROOT = Path(__file__).resolve().parent.parent
CAMERA_SEED = 90210
DEFAULT_ENCODER = REPO_ROOT / "policies" / "encoder"


@dataclass
class Context:
    """What method factories may use."""

    fps: float
    encoder_path: Path | None
    kin_config: object | None
    teacher_path: Path | None = None
    """Teacher bundle of the ``track`` row (default policies/teacher)."""
    student_path: Path | None = None
    """Student bundle of the ``v2a`` rows (default policies/default)."""
    reset_balance_speed: float = 0.0
    """Physics rows: resets below this Kin root speed (m/s) tipped over the feet (the runtime's ``reset_balance_speed``)."""
    reset_velocity: float = 0.0
    """Physics rows: share of Kin's velocity a fall reset starts with (the runtime's ``reset_velocity``)."""
    start_velocity: float = 0.0
    """Physics rows: share of Kin's velocities the moving start gives (the runtime's ``start_velocity``; 0: none)."""
    fall_head_drop: float = 0.0
    """Physics rows: the early fall test's margin (m; the runtime's ``fall_head_drop``, ``stages.FallWatch``; 0: off)."""
    placement: str = "kin"
    """Physics rows: where a placement puts the avatar -- "kin" (Kin's estimate, as the runtime) or "truth" (the
    clip's true state of the tick: a diagnostic separating the falls the placed state causes from the policy's
    own; ``bench_policies.PLACEMENTS``)."""


def _tick_output(per_frame: list[np.ndarray | None], received: np.ndarray, delay: int) -> np.ndarray:
    """Tick t shows the estimate of the newest received frame <= t - delay (held over drops)."""
    T = len(received)
    out = np.empty((T,) + per_frame[0].shape)
    last = per_frame[0]
    est = []
    for t in range(T):
        if received[t] and per_frame[t] is not None:
            last = per_frame[t]
        est.append(last)
    for t in range(T):
        out[t] = est[max(0, t - delay)]
    return out


def kin_method(ctx: Context, use_encoder: bool = False, refine: bool = True) -> Callable:
    """Kin as the runtime runs it; ``refine=False`` turns off the IK refinement of the encoder's pose."""
    import dataclasses

    from physhmr.runtime.kin import KinematicEstimator, default_config

    from .synthetic import pose_frame, runtime_camera

    enc = None
    if use_encoder:
        from physhmr.runtime.encoder import CausalEncoder

        if ctx.encoder_path is None or not (Path(ctx.encoder_path) / "encoder.onnx").is_file():
            raise FileNotFoundError(f"kin needs an encoder bundle: {ctx.encoder_path}/encoder.onnx not found")
        enc = CausalEncoder(ctx.encoder_path)

    def run(stream) -> np.ndarray:
        cfg = ctx.kin_config or default_config()
        if not refine:
            cfg = dataclasses.replace(cfg, encoder_ik_iterations=0)
        kin = KinematicEstimator(runtime_camera(stream), cfg)
        if enc is not None:
            enc.reset()
        frames: list[np.ndarray | None] = []
        for t in range(len(stream.found)):
            if not stream.received[t]:
                frames.append(None)
                continue
            pr = pose_frame(stream, t)
            eo = enc.step(pr, stream.K, float(stream.dt[t])) if enc is not None else None
            frames.append(kin.update(pr, t / ctx.fps, encoder_out=eo if pr.found else None).body_pos)
        return _tick_output(frames, stream.received, stream.delay)

    return run


METHODS: dict[str, Callable[[Context], Callable]] = {
    "kin": lambda ctx: kin_method(ctx, True),  # the runtime's Kin: encoder pose refined on the landmarks, rays
    "kin-enc": lambda ctx: kin_method(ctx, True, refine=False),  # the paper's Kin: the encoder's pose as is
    "kin-ik": lambda ctx: kin_method(ctx, False),  # the fallback without an encoder: IK of world landmarks
    "track": lambda ctx: _policies().track_method(ctx),  # the teacher tracking Kin (the paper's "x PHC+" row)
    "v2a": lambda ctx: _policies().v2a_method(ctx),  # the student
    "v2a-nofeat": lambda ctx: _policies().v2a_method(ctx, "nofeat"),  # the student with F_t zeroed
    "v2a-shuffle": lambda ctx: _policies().v2a_method(ctx, "shuffle"),  # rays from another clip's stream
}
"""Method registry (physics rows in ``training/bench_policies.py``)."""
PHYSICS_METHODS = ("track", "v2a", "v2a-nofeat", "v2a-shuffle")
"""The rows that simulate the humanoid (``run(stream, truth=clip)``: ``Context.placement``)."""


def _policies():
    from . import bench_policies
    return bench_policies


# ------------------------------------------------------------------------------ synthetic mode


def test_clips(library: Path, split_file: Path, clip_len: int = 100, max_clips: int | None = None,
               contents: list[str] | None = None):
    """(name, MotionClip) of the test split cut into ``clip_len``-frame pieces (remainders dropped);
    ``contents``: keep only clips whose content starts with one of these prefixes (e.g. ["walk"])."""
    from physhmr.sim.motion import MotionLibrary

    lib = MotionLibrary.load(library)
    _, test = lib.split_names(split_file)
    out = []
    for n in test:
        c = lib[n]
        if contents and not str(c.meta.get("content", "")).startswith(tuple(contents)):
            continue
        for s in range(0, c.num_frames - clip_len + 1, clip_len):
            out.append((f"{Path(n).stem}@{s}", c, s))
    if max_clips:
        idx = np.linspace(0, len(out) - 1, min(max_clips, len(out))).round().astype(int)
        out = [out[i] for i in sorted(set(idx))]
    return [(name, c.slice(s, s + clip_len)) for name, c, s in out]


def window_seed(name: str) -> int:
    """A stable 32-bit number of a window's name (``clip@start``): its camera under ``camera_by_window``."""
    import zlib

    return zlib.crc32(name.encode("utf-8"))


def run_synthetic(clips, methods: list[str], ctx: Context, camera_seed: int | Sequence[int] = CAMERA_SEED, noise=None,
                  camera_by_window: bool = False):
    """Per clip and method the metric dict; the gt row is always included.  ``camera_seed``: one seed, or
    several (each clip is then run once per seed, under another camera and detector noise, and named
    ``clip#seed``): the physics rows' falls are chaotic -- a small change re-rolls which clips fall -- so
    comparing two policies needs more trials than one camera per clip gives.  Each run's camera and noise are
    drawn from ``[seed, i]``, ``i`` the clip's index in ``clips`` (every published row), so one window gets
    another camera in another selection; ``camera_by_window`` draws them from ``[seed, window_seed(name)]``
    instead: a window's run is then the same in any selection (``--contents walk`` and the whole split agree)."""
    from tqdm import tqdm

    from .synthetic import Noise, make_stream
    from .noise_model import NoiseModel

    seeds = [int(camera_seed)] if np.isscalar(camera_seed) else [int(s) for s in camera_seed]
    if not seeds:
        raise ValueError("run_synthetic: no camera seed")
    noise = noise or Noise(model=NoiseModel.load())
    runners = {m: METHODS[m](ctx) for m in methods}
    rows = []
    timing = {m: 0.0 for m in methods}
    trials = [(seed, i, name, clip) for seed in seeds for i, (name, clip) in enumerate(clips)]
    for seed, i, name, clip in tqdm(trials, desc="bench quality", unit="clip"):
        rng = np.random.default_rng([seed, window_seed(name) if camera_by_window else i])
        if len(seeds) > 1:
            name = f"{name}#{seed}"
        st = make_stream(clip, rng, noise=noise, name=name)
        gt = clip.body_pos
        rows.append({"clip": name, "method": "gt", **M.clip_metrics(gt, gt, clip.fps), "resets": 0, "moving_starts": 0,
                     "early_falls": 0, "first_fall_tick": math.nan, "fall_after_placement": math.nan})
        for m, run in runners.items():
            t0 = time.perf_counter()
            before, starts, early = getattr(run, "resets", 0), getattr(run, "starts", 0), getattr(run, "early", 0)
            pred = run(st, truth=clip) if m in PHYSICS_METHODS else run(st)
            timing[m] += time.perf_counter() - t0
            falls = getattr(run, "fall_ticks", [])  # physics rows (set per run): (tick, ticks since the last placement)
            rows.append({"clip": name, "method": m, **M.clip_metrics(pred, gt, clip.fps),
                         "resets": getattr(run, "resets", 0) - before,  # physics rows: fall resets
                         "moving_starts": getattr(run, "starts", 0) - starts,
                         "early_falls": getattr(run, "early", 0) - early,
                         "first_fall_tick": float(falls[0][0]) if falls else math.nan,
                         "fall_after_placement": float(np.median([f[1] for f in falls])) if falls else math.nan})
    frames = len(seeds) * sum(len(c) for _, c in clips)
    return rows, {m: 1000 * timing[m] / max(frames, 1) for m in methods}


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval (%, %) of a rate of ``k`` in ``n`` (the SR's uncertainty: 14 of 16 is
    62-97 %)."""
    if n <= 0:
        return math.nan, math.nan
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return 100 * max(0.0, c - h), 100 * min(1.0, c + h)


def summarise(rows: list[dict]) -> list[dict]:
    """Per method: SR (both), means on own successes and on shared successes."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    clips = list(dict.fromkeys(r["clip"] for r in rows))
    by = {(r["clip"], r["method"]): r for r in rows}
    shared = [c for c in clips if all(by[(c, m)]["success_pa100"] for m in methods)]
    out = []
    for m in methods:
        mine = [by[(c, m)] for c in clips]
        own = [r for r in mine if r["success_pa100"]]
        sh = [by[(c, m)] for c in shared]
        row = {"method": m, "clips": len(mine), "sr_pa100": 100 * np.mean([r["success_pa100"] for r in mine]),
               "sr_pa50_all": 100 * np.mean([r["success_pa50_all"] for r in mine]), "shared_clips": len(sh)}
        for k in M.METRIC_NAMES:
            row[f"{k}"] = float(np.nanmean([r[k] for r in sh])) if sh else math.nan
            row[f"{k}_own"] = float(np.nanmean([r[k] for r in own])) if own else math.nan
            row[f"{k}_all"] = float(np.nanmean([r[k] for r in mine]))
        row["resets"] = int(sum(r.get("resets", 0) for r in mine))
        row["fell_pct"] = 100 * float(np.mean([r.get("resets", 0) > 0 for r in mine]))
        row["moving_starts"] = int(sum(r.get("moving_starts", 0) for r in mine))
        row["early_falls"] = int(sum(r.get("early_falls", 0) for r in mine))
        for k in ("first_fall_tick", "fall_after_placement"):  # medians over the runs with a fall
            v = [x for x in (r.get(k, math.nan) for r in mine) if np.isfinite(x)]
            row[k] = float(np.median(v)) if v else math.nan
        k = sum(bool(r["success_pa100"]) for r in mine)
        row["sr_pa100_lo"], row["sr_pa100_hi"] = wilson_interval(k, len(mine))
        mp = np.array([r["mpjpe"] for r in mine], np.float64)
        row["mpjpe_all_se"] = float(mp.std(ddof=1) / math.sqrt(len(mp))) if len(mp) > 1 else math.nan
        out.append(row)
    return out


def write_outputs(summary: list[dict], rows: list[dict], out: Path, title: str, extra: dict | None = None) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    keys = list(summary[0])
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(summary)
    with open(out / "per_clip.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cols = ["pa_mpjpe", "wa_mpjpe", "mpjpe", "acc", "vel", "fs", "hv", "penetration"]
    head = "| method | SR PA<100 (%) | SR PA<50 all (%) | " + " | ".join(
        f"{c.upper()} ({M.METRIC_UNITS[c]})" for c in cols) + " |"
    lines = [f"# {title}", "", f"On the {summary[0]['shared_clips']} clips every method succeeded on "
             "(PA-MPJPE < 100 mm); own-success means in brackets.", "", head,
             "|" + "---|" * (3 + len(cols))]
    for r in summary:
        cells = [f"{r[c]:.1f} ({r[c + '_own']:.1f})" for c in cols]
        lines.append(f"| {r['method']} | {r['sr_pa100']:.1f} | {r['sr_pa50_all']:.1f} | " + " | ".join(cells) + " |")
    lines += ["", "Means over all clips, successes or not (physics rows: fall resets to Kin counted; SR with its 95 % "
              "Wilson interval, MPJPE +- its standard error over the clips; of the clips with a fall, the median tick "
              "of the first and the median ticks from the avatar's last placement -- start, moving start or reset -- "
              "to a fall):", "",
              "| method | resets | of them early | clips with a reset (%) | first fall (tick) | fall after a placement "
              "(ticks) | moving starts | SR PA<100 (%) [95 %] | "
              + " | ".join(f"{c.upper()} ({M.METRIC_UNITS[c]})" for c in cols) + " |",
              "|" + "---|" * (8 + len(cols))]
    for r in summary:
        cells = [f"{r[c + '_all']:.1f}" + (f" ± {r['mpjpe_all_se']:.1f}" if c == "mpjpe" else "") for c in cols]
        timing = [f"{r.get(c, math.nan):.0f}" if np.isfinite(r.get(c, math.nan)) else "–"
                  for c in ("first_fall_tick", "fall_after_placement")]
        lines.append(f"| {r['method']} | {r.get('resets', 0)} | {r.get('early_falls', 0)} | {r['fell_pct']:.1f} | "
                     f"{timing[0]} | {timing[1]} | {r.get('moving_starts', 0)} | "
                     f"{r['sr_pa100']:.1f} "
                     f"[{r['sr_pa100_lo']:.0f}-{r['sr_pa100_hi']:.0f}] | " + " | ".join(cells) + " |")
    if extra:
        lines += ["", "```", json.dumps(extra, indent=2), "```"]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    _chart(summary, out / "chart.png", cols)
    return out / "table.md"


def _chart(summary: list[dict], path: Path, cols: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(cols) + 1, figsize=(2.3 * (len(cols) + 1), 3.4))
    names = [r["method"] for r in summary]
    colors = plt.cm.tab10(np.arange(len(names)))
    for ax, c in zip(axes, cols):
        ax.bar(names, [r[c] for r in summary], color=colors)
        ax.set_title(f"{c.upper()}\n({M.METRIC_UNITS[c]})", fontsize=9)
        ax.tick_params(axis="x", labelrotation=45, labelsize=8)
    axes[-1].bar(names, [r["sr_pa100"] for r in summary], color=colors)
    axes[-1].set_title("SR PA<100\n(%)", fontsize=9)
    axes[-1].tick_params(axis="x", labelrotation=45, labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------ real video


def run_video(video: Path, out: Path, ctx: Context, hfov: float = 60.0, use_encoder: bool = False,
              threads: int = 1, calibration_frames: int = 60) -> dict:
    """Kin on a real video without ground truth; writes table.md/table.csv; returns the metrics."""
    from tqdm import tqdm

    from physhmr.runtime.camera import CameraModel, StaticCameraConfig, StaticCameraEstimator, intrinsics_from_fov
    from physhmr.runtime.kin import KinematicEstimator, default_config
    from physhmr.runtime.pose import PoseConfig, PoseEstimator
    from physhmr.runtime.sources import VideoFileSource
    from physhmr.sim.rays import project_points

    pe = PoseEstimator(PoseConfig(threads=threads))
    results, size = [], None
    for f in tqdm(VideoFileSource(video), desc=f"BlazePose {video.name}", unit="frame"):
        size = (f.image.shape[1], f.image.shape[0])
        results.append(pe.process(f.image, f.timestamp))
    if not results:
        raise RuntimeError(f"{video}: no frames")
    intr = intrinsics_from_fov(size[0], size[1], hfov)
    est = StaticCameraEstimator(intr.K, StaticCameraConfig(duration_s=calibration_frames / 30.0 - 1e-3))
    for t, r in enumerate(results[:calibration_frames]):
        if r.found:
            est.add(r.landmarks_px, r.confidence, r.world, t / 30.0)
    cam = CameraModel(intr, est.estimate())
    enc = None
    if use_encoder:
        from physhmr.runtime.encoder import CausalEncoder

        enc = CausalEncoder(ctx.encoder_path)
    kin = KinematicEstimator(cam, ctx.kin_config or default_config())
    joints, reproj, sites_px = [], [], []
    for t, r in enumerate(results):
        eo = enc.step(r, intr.K, 1 / 30.0) if enc is not None else None
        k = kin.update(r, t / 30.0, encoder_out=eo if r.found else None)
        joints.append(k.body_pos)
        px, _ = project_points(k.site_pos, intr.K, cam.T_hat_c2w)
        sites_px.append(px)
        if r.found and k.valid:
            reproj.append(M.reprojection_error(px, r.landmarks_px[sk.SITE_BLAZEPOSE], r.confidence[sk.SITE_BLAZEPOSE]))
    joints = np.array(joints)
    res = {"video": video.name, "frames": len(results), "found": int(sum(r.found for r in results)),
           "method": "kin" if enc is not None else "kin-ik", "reprojection_px": float(np.nanmean(reproj)),
           **M.plausibility(joints, 30.0), "camera": cam.pose.describe()}
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(res))
        w.writeheader()
        w.writerow(res)
    lines = [f"# {video.name}: {res['method']} without ground truth", "", res["camera"], "",
             "| method | frames (found) | reprojection (px) | FS (mm/frame) | HV (mm²) | penetration (mm) | jitter (m/s³) |",
             "|---|---|---|---|---|---|---|",
             f"| {res['method']} | {res['frames']} ({res['found']}) | {res['reprojection_px']:.1f} | {res['fs']:.1f} | "
             f"{res['hv']:.1f} | {res['penetration']:.1f} | {res['jitter']:.1f} |"]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    np.savez(out / "motion.npz", joints=joints, sites_px=np.array(sites_px))
    return res


# ------------------------------------------------------------------------------------- CLI


def _shared() -> Path:
    return Path(os.environ.get("PHYSHMR_SHARED", str(REPO_ROOT.parent / "shared")))


def parse_hfovs(text: str | float) -> list[float]:
    """``--hfov``: one horizontal FOV guess (degrees) or a comma list of them, each in (1, 179)."""
    vals = []
    for part in str(text).split(","):
        if not part.strip():
            continue
        try:
            v = float(part)
        except ValueError:
            raise SystemExit(f"--hfov {text!r}: {part!r} is not a number of degrees") from None
        if not 1.0 < v < 179.0:
            raise SystemExit(f"--hfov {text!r}: {v:g} is outside (1, 179) degrees")
        vals.append(v)
    if not vals:
        raise SystemExit(f"--hfov {text!r}: no field of view given")
    return vals


VIDEO_COLS = ("ticks", "resets", "resets_scored", "reprojection_px", "fs", "hv", "penetration", "jitter")


def video_modes_table(name: str, runs: dict[float, list[dict]]) -> str:
    """``video_modes`` rows per FOV guess as markdown: each mode's row (with its reprojection as a multiple of
    the kinematic mode's on the same run, when that ran) and, for several guesses, per mode the mean and
    spread over them -- one run of a chaotic system is one draw (session 24: v2a's fall resets on tennis.mp4
    were 7-12 over guesses 50-70 degrees)."""
    lines = [f"# {name} through the whole pipeline, per mode (no ground truth)", "",
             "Every mode scored on the same ticks: those with the live run's camera model (`ticks`); "
             "`resets`: the whole run's fall resets, `resets_scored`: those on the scored ticks; "
             "`x_kin`: reprojection as a multiple of the kinematic mode's.", ""]
    cols = ("hfov",) + VIDEO_COLS + ("x_kin",)
    lines += ["| mode | " + " | ".join(cols) + " |", "|" + "---|" * (1 + len(cols))]
    per_mode: dict[str, list[dict]] = {}
    for h, rows in runs.items():
        kin = next((r for r in rows if r["mode"] == "kinematic"), None)
        for r in rows:
            r = {**r, "hfov": h, "x_kin": r["reprojection_px"] / kin["reprojection_px"]
                 if kin and kin["reprojection_px"] > 0 else math.nan}
            per_mode.setdefault(r["mode"], []).append(r)
            lines.append("| " + r["mode"] + " | " + " | ".join(
                f"{r[c]:.2f}" if c == "x_kin" else (f"{r[c]:.1f}" if isinstance(r[c], float) else str(r[c]))
                for c in cols) + " |")
    if len(runs) > 1:
        lines += ["", f"Over the {len(runs)} FOV guesses ({', '.join(f'{h:g}' for h in runs)} degrees): mean ± std "
                  "(min-max).", "", "| mode | resets | resets_scored | reprojection_px | x_kin | fs | hv |",
                  "|---|---|---|---|---|---|---|"]
        for m, rs in per_mode.items():
            def agg(c, fmt="{:.1f}"):
                v = np.array([r[c] for r in rs], float)
                return f"{fmt.format(np.nanmean(v))} ± {fmt.format(np.nanstd(v))} ({fmt.format(np.nanmin(v))}-{fmt.format(np.nanmax(v))})"
            lines.append(f"| {m} | {agg('resets')} | {agg('resets_scored')} | {agg('reprojection_px')} | "
                         f"{agg('x_kin', '{:.2f}')} | {agg('fs')} | {agg('hv')} |")
    return "\n".join(lines) + "\n"


def _run_cli(args) -> int:
    from physhmr.runtime.kin import KinConfig, default_config
    from physhmr.runtime.pipeline import PipelineConfig

    if args.reset_velocity is None:
        args.reset_velocity = PipelineConfig().reset_velocity
    if args.reset_balance_speed is None:
        args.reset_balance_speed = PipelineConfig().reset_balance_speed
    if args.start_velocity is None:
        args.start_velocity = PipelineConfig().start_velocity
    if args.fall_head_drop is None:
        args.fall_head_drop = PipelineConfig().fall_head_drop
    if not 0.0 <= args.fall_head_drop <= 2.0:
        raise SystemExit(f"--fall-head-drop {args.fall_head_drop}: expected metres in [0, 2]")
    for flag, v in (("--reset-velocity", args.reset_velocity), ("--start-velocity", args.start_velocity)):
        if not 0.0 <= v <= 1.5:
            raise SystemExit(f"{flag} {v}: expected a share in [0, 1.5]")

    kin_cfg = KinConfig.from_toml(args.kin_config) if args.kin_config else default_config()
    enc = Path(args.encoder) if args.encoder else DEFAULT_ENCODER
    ctx = Context(30.0, enc if (enc / "encoder.onnx").is_file() else None, kin_cfg,
                  Path(args.teacher) if args.teacher else None, Path(args.student) if args.student else None,
                  args.reset_balance_speed, args.reset_velocity, args.start_velocity, args.fall_head_drop,
                  args.placement)
    out = Path(args.out)
    if args.video and args.placement != "kin":
        raise SystemExit(f"--placement {args.placement}: a real video has no true state to place the avatar in")
    if args.video and args.exact_keypoints:
        raise SystemExit("--exact-keypoints: a real video's keypoints are the detector's")
    if args.delay_ticks is not None and (args.video or args.exact_keypoints):
        raise SystemExit("--delay-ticks: synthetic streams with the detector's noise only (not with --video or "
                         "--exact-keypoints)")
    if args.video and args.video_modes:
        from .bench_policies import video_modes
        video = Path(args.video)
        if not video.is_file():
            raise SystemExit(f"video not found: {video}")
        hfovs = parse_hfovs(args.hfov)
        runs = {}
        for h in hfovs:  # one FOV: the run itself; several: the same runs under each guess (the falls are chaotic)
            runs[h] = video_modes(video, out if len(hfovs) == 1 else out / f"hfov{h:g}",
                                  [m for m in args.video_modes.split(",") if m], args.teacher, args.student,
                                  reset_velocity=args.reset_velocity, reset_balance_speed=args.reset_balance_speed,
                                  start_velocity=args.start_velocity, fall_head_drop=args.fall_head_drop,
                                  hfov_deg=h)
        (out / "table.md").write_text(video_modes_table(video.name, runs))
        print((out / "table.md").read_text())
        return 0
    if args.video:
        video = Path(args.video)
        if not video.is_file():
            raise SystemExit(f"video not found: {video}")
        hfovs = parse_hfovs(args.hfov)
        if len(hfovs) > 1:
            raise SystemExit("--hfov: several guesses are for --video-modes (the whole pipeline)")
        res = run_video(video, out, ctx, hfov=hfovs[0], use_encoder=args.video_encoder and ctx.encoder_path is not None)
        print((out / "table.md").read_text())
        return 0
    methods = [m for m in args.methods.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise SystemExit(f"unknown method(s) {unknown}; known: {sorted(METHODS)}")
    if ctx.encoder_path is None:
        for m in ("kin", "kin-enc"):
            if m in methods:
                print(f"note: no encoder at {enc}; dropping {m}")
                methods.remove(m)
    lib = Path(args.library)
    if not lib.is_absolute():
        lib = REPO_ROOT / lib
    split = Path(args.split_file) if args.split_file else _shared() / "mocap/bandai-namco/test_split.txt"
    for p, what in ((lib, "motion library"), (split, "test split file")):
        if not p.is_file():
            raise SystemExit(f"{what} not found: {p}")
    contents = [c for c in (args.contents or "").split(",") if c]
    clips = test_clips(lib, split, args.clip_len, args.max_clips, contents or None)
    if not clips:
        raise SystemExit(f"no test clips of {args.clip_len} frames" + (f" with content {contents}" if contents else ""))
    try:
        seeds = [int(x) for x in str(args.camera_seed).split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"--camera-seed {args.camera_seed!r}: expected an integer or a comma list of integers")
    if not seeds or len(set(seeds)) != len(seeds):
        raise SystemExit(f"--camera-seed {args.camera_seed!r}: expected distinct integer seeds")
    noise = None
    if args.exact_keypoints:
        from .synthetic import Noise
        noise = Noise(enabled=False)
    elif args.delay_ticks is not None:
        from .synthetic import delayed_noise
        try:
            noise = delayed_noise(args.delay_ticks.split(","), "--delay-ticks", lo_min=0)  # the runtime is causal
        except ValueError as exc:
            raise SystemExit(str(exc))
    rows, ms = run_synthetic(clips, methods, ctx, seeds, noise=noise, camera_by_window=args.camera_by_window)
    summary = summarise(rows)
    subset = f" ({','.join(contents)})" if contents else ""
    what = f"camera seed {seeds[0]}" if len(seeds) == 1 else f"camera seeds {','.join(map(str, seeds))} ({len(seeds) * len(clips)} runs)"
    if args.camera_by_window:
        what += "; each window's camera drawn by its name (--camera-by-window: the same in any selection)"
    if args.placement != "kin":
        what += "; physics rows placed in the clip's TRUE state (a diagnostic, not the runtime)"
    if args.exact_keypoints:
        what += "; EXACT keypoints (no detector noise, drops or delay: a diagnostic)"
    elif noise is not None:
        what += f"; observation delay {noise.delay_ticks[0]}-{noise.delay_ticks[1]} ticks (the runtime's: 1-2)"
    md = write_outputs(summary, rows, out, f"Quality benchmark: test split{subset}, {len(clips)} clips of {args.clip_len} frames, "
                       f"{what}", extra={"ms_per_frame": ms})
    print(md.read_text())
    print(f"wrote {out}/table.md, table.csv, chart.png, per_clip.csv")
    return 0


# --------------------------------------------------------------------------------------------------------
# Paired comparison of two runs (``physhmr bench compare``)

COMPARE_METRICS = ("mpjpe", "pa_mpjpe", "fs", "hv", "resets")
"""Per-run quantities ``paired_compare`` reports (per_clip.csv columns)."""


def read_per_clip(path: Path) -> list[dict]:
    """Rows of a ``per_clip.csv`` (a run folder or the file), numbers parsed; errors name the file."""
    path = Path(path)
    if path.is_dir():
        path = path / "per_clip.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no per_clip.csv (a `physhmr bench quality --out` folder is expected)")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or "clip" not in rows[0] or "method" not in rows[0]:
        raise ValueError(f"{path}: not a bench quality per_clip.csv (no clip / method columns)")
    for i, r in enumerate(rows):
        for k, v in list(r.items()):
            if k in ("clip", "method"):
                continue
            if v in ("True", "False"):
                r[k] = v == "True"
                continue
            try:
                r[k] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{path}: row {i + 2}, column {k!r}: {v!r} is not a number") from None
    return rows


def paired_compare(rows_a: list[dict], rows_b: list[dict], method_a: str = "v2a", method_b: str | None = None,
                   metrics: Sequence[str] = COMPARE_METRICS) -> dict:
    """B against A on the same runs (clip x camera seed): per metric the means and the mean paired
    difference B - A with its standard error -- what ranks two policies when the runs' own spread (which
    walk falls) is far larger than their difference.  Also the share of runs with a fall reset and the
    number of runs B is better / worse on MPJPE.  The two runs must hold the same clips."""
    method_b = method_b or method_a
    a = {r["clip"]: r for r in rows_a if r["method"] == method_a}
    b = {r["clip"]: r for r in rows_b if r["method"] == method_b}
    if not a:
        raise ValueError(f"run A has no rows of method {method_a!r} "
                         f"(it has {sorted({r['method'] for r in rows_a})})")
    if not b:
        raise ValueError(f"run B has no rows of method {method_b!r} "
                         f"(it has {sorted({r['method'] for r in rows_b})})")
    if set(a) != set(b):
        only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
        raise ValueError(f"the runs hold different clips ({len(only_a)} only in A, e.g. {only_a[:2]}; "
                         f"{len(only_b)} only in B, e.g. {only_b[:2]}): run both with the same --contents, "
                         "--max-clips, --clip-len and --camera-seed")
    clips = list(a)
    out = {"runs": len(clips), "method_a": method_a, "method_b": method_b, "metrics": {}}
    for k in metrics:
        if k not in a[clips[0]] or k not in b[clips[0]]:
            raise ValueError(f"column {k!r} is missing from per_clip.csv")
        x = np.array([float(a[c][k]) for c in clips])
        y = np.array([float(b[c][k]) for c in clips])
        d = y - x
        ok = np.isfinite(d)
        n = int(ok.sum())
        se = float(d[ok].std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
        out["metrics"][k] = {"a": float(np.nanmean(x)), "b": float(np.nanmean(y)),
                             "diff": float(d[ok].mean()) if n else math.nan, "se": se, "n": n}
    fa = [float(a[c].get("resets", 0)) > 0 for c in clips]
    fb = [float(b[c].get("resets", 0)) > 0 for c in clips]
    out["fell_pct_a"], out["fell_pct_b"] = 100 * float(np.mean(fa)), 100 * float(np.mean(fb))
    if "mpjpe" in metrics:
        d = np.array([float(b[c]["mpjpe"]) - float(a[c]["mpjpe"]) for c in clips])
        out["b_better"], out["b_worse"] = int((d < 0).sum()), int((d > 0).sum())
    return out


def compare_table(res: dict, name_a: str, name_b: str) -> str:
    """Markdown of ``paired_compare``'s result."""
    lines = [f"# {name_b} against {name_a} ({res['method_b']} vs {res['method_a']}), {res['runs']} paired runs", "",
             "| metric | A | B | B - A (± SE) |", "|---|---:|---:|---:|"]
    for k, m in res["metrics"].items():
        unit = M.METRIC_UNITS.get(k, "per run")
        lines.append(f"| {k} ({unit}) | {m['a']:.2f} | {m['b']:.2f} | {m['diff']:+.2f} ± {m['se']:.2f} |")
    lines.append(f"| runs with a fall (%) | {res['fell_pct_a']:.1f} | {res['fell_pct_b']:.1f} | "
                 f"{res['fell_pct_b'] - res['fell_pct_a']:+.1f} |")
    if "b_better" in res:
        lines += ["", f"B's MPJPE lower on {res['b_better']} runs, higher on {res['b_worse']}."]
    return "\n".join(lines) + "\n"


def _compare_cli(args) -> int:
    ra, rb = read_per_clip(Path(args.a)), read_per_clip(Path(args.b))
    res = paired_compare(ra, rb, args.method_a, args.method_b)
    text = compare_table(res, args.a, args.b)
    print(text, end="")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        out.with_suffix(".json").write_text(json.dumps(res, indent=2))
    return 0


# --------------------------------------------------------------------------------------------------------
# Rows by motion style (``physhmr bench styles``)

STYLE_METRICS = ("mpjpe", "fs", "hv")


def clip_styles(library: Path, split_file: Path) -> tuple[dict[str, str], set[str]]:
    """(clip stem -> its style, the styles the train split holds) from a motion library's header and the
    test split file: a style no train clip has (Bandai-Namco's "giant" and "musical") is unseen in training,
    so its test clips measure generalisation, the others held-out takes of styles trained on."""
    from physhmr.sim.motion import in_split, library_meta, read_split_file

    test = read_split_file(split_file)
    styles, train = {}, set()
    for name, meta in library_meta(library):
        style = str(meta.get("style", "") or "?")
        styles[Path(name).stem] = style
        if not in_split(name, meta.get("source", ""), test):
            train.add(style)
    return styles, train


def _run_stem(run_name: str) -> str:
    """``dataset-1_walk_giant_001@100#90210`` -> ``dataset-1_walk_giant_001`` (a per_clip.csv run's clip)."""
    return run_name.split("#", 1)[0].split("@", 1)[0]


def style_rows(rows: list[dict], styles: dict[str, str], train_styles: set[str]) -> list[dict]:
    """Per method, the runs of the styles trained on, of the unseen ones, and of each style: runs, fall
    resets, runs with a fall (%), SR (%), MPJPE / FS / HV means over all runs and, where a ``kin`` (and
    ``track``) row covers the same runs, the ratio of MPJPE to Kin's and the change of FS / HV against
    Kin's and Track's (%) -- the targets' terms, per group.  ``rows``: per_clip rows, possibly of several
    runs (a clip x method seen twice is an error: two runs of the same method cannot be pooled)."""
    by: dict[tuple[str, str], dict] = {}
    for r in rows:
        if r["method"] == "gt":
            continue
        key = (r["clip"], r["method"])
        if key in by:
            raise ValueError(f"run {r['clip']!r} of method {r['method']!r} appears twice: give each method's run once")
        by[key] = r
    missing = sorted({_run_stem(c) for c, _ in by if _run_stem(c) not in styles})
    if missing:
        raise ValueError(f"{len(missing)} clip(s) not in the motion library, e.g. {missing[:2]}: "
                         "pass the --library the runs were made from")
    methods = list(dict.fromkeys(m for _, m in by))
    groups: list[tuple[str, Callable[[str], bool]]] = [
        ("styles trained on", lambda st: st in train_styles),
        ("unseen styles", lambda st: st not in train_styles)]
    groups += [(f"style {st}", (lambda st0: lambda st: st == st0)(st))
               for st in sorted({styles[_run_stem(c)] for c, _ in by})]
    out = []
    for label, keep in groups:
        for m in methods:
            runs = [c for c, mm in by if mm == m and keep(styles[_run_stem(c)])]
            if not runs:
                continue
            mine = [by[(c, m)] for c in runs]
            row = {"group": label, "method": m, "runs": len(runs),
                   "resets": int(sum(float(r.get("resets", 0)) for r in mine)),
                   "fell_pct": 100 * float(np.mean([float(r.get("resets", 0)) > 0 for r in mine])),
                   "sr_pa100": 100 * float(np.mean([bool(r["success_pa100"]) for r in mine]))}
            for k in STYLE_METRICS:
                row[k] = float(np.nanmean([float(r[k]) for r in mine]))
            for ref in ("kin", "track"):
                if ref == m or not all((c, ref) in by for c in runs):
                    continue
                base = {k: float(np.nanmean([float(by[(c, ref)][k]) for c in runs])) for k in STYLE_METRICS}
                if ref == "kin":
                    row["mpjpe_vs_kin"] = row["mpjpe"] / base["mpjpe"]
                for k in ("fs", "hv"):
                    row[f"{k}_vs_{ref}_pct"] = 100 * (row[k] / base[k] - 1)
            out.append(row)
    return out


def style_table(srows: list[dict], title: str) -> str:
    """Markdown of ``style_rows``."""
    def cell(r, k, fmt):
        return fmt.format(r[k]) if k in r and np.isfinite(r[k]) else "–"

    lines = [f"# {title}", "", "Means over all runs of each group; MPJPE against Kin's and FS / HV against Kin's "
             "and Track's on the same runs (– where that row is not given).", "",
             "| group | method | runs | resets | runs with a fall (%) | SR (%) | MPJPE (mm) | × Kin's | FS (mm/frame) "
             "| vs Kin | vs Track | HV (mm²) | vs Kin | vs Track |", "|---|---|" + "---:|" * 12]
    for r in srows:
        lines.append(f"| {r['group']} | {r['method']} | {r['runs']} | {r['resets']} | {r['fell_pct']:.1f} | "
                     f"{r['sr_pa100']:.1f} | {r['mpjpe']:.1f} | {cell(r, 'mpjpe_vs_kin', '{:.2f}')} | {r['fs']:.1f} | "
                     f"{cell(r, 'fs_vs_kin_pct', '{:+.0f} %')} | {cell(r, 'fs_vs_track_pct', '{:+.0f} %')} | "
                     f"{r['hv']:.1f} | {cell(r, 'hv_vs_kin_pct', '{:+.0f} %')} | {cell(r, 'hv_vs_track_pct', '{:+.0f} %')} |")
    return "\n".join(lines) + "\n"


def _styles_cli(args) -> int:
    lib = Path(args.library)
    if not lib.is_absolute() and not lib.is_file():
        lib = REPO_ROOT / lib
    split = Path(args.split_file) if args.split_file else _shared() / "mocap/bandai-namco/test_split.txt"
    for p, what in ((lib, "motion library"), (split, "test split file")):
        if not p.is_file():
            raise SystemExit(f"{what} not found: {p}")
    styles, train = clip_styles(lib, split)
    rows = [r for run in args.runs for r in read_per_clip(Path(run))]
    try:
        srows = style_rows(rows, styles, train)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    unseen = sorted({r["group"][6:] for r in srows if r["group"].startswith("style ")} - train)
    text = style_table(srows, f"By style: {', '.join(map(str, args.runs))} (unseen in training: "
                              f"{', '.join(unseen) or 'none'})")
    print(text, end="")
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        with open(out.with_suffix(".csv"), "w", newline="") as f:
            keys = list(dict.fromkeys(k for r in srows for k in r))
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(srows)
    return 0


def register(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks")
    bs = b.add_subparsers(dest="bench_what", required=True, metavar="WHAT")
    q = bs.add_parser("quality", help="motion-quality benchmark (Table 1) or a real video without ground truth")
    q.add_argument("--methods", default="kin,kin-enc,kin-ik", help=f"comma list of {sorted(METHODS)} (gt is always in)")
    q.add_argument("--library", default="data/bandai_lib.npz")
    q.add_argument("--split-file", default=None, help="default: $PHYSHMR_SHARED/mocap/bandai-namco/test_split.txt")
    q.add_argument("--clip-len", type=int, default=100)
    q.add_argument("--max-clips", type=int, default=None, help="evenly spaced subset of the test clips")
    q.add_argument("--camera-seed", default=str(CAMERA_SEED),
                   help="camera / noise seed, or a comma list: each clip runs once per seed, pooled (physics rows' "
                        "falls are chaotic; compare policies over several seeds)")
    q.add_argument("--camera-by-window", action="store_true",
                   help="draw each run's camera and noise from its window's name instead of its index in the "
                        "selection, so a window runs the same under any --contents / --max-clips (the published "
                        "rows use the index)")
    q.add_argument("--contents", default=None, help="comma list of content prefixes to keep (e.g. walk)")
    q.add_argument("--encoder", default=None, help=f"encoder bundle folder (default {DEFAULT_ENCODER})")
    q.add_argument("--kin-config", default=None, help="kin TOML (default: the shipped tuned one)")
    q.add_argument("--teacher", default=None, help="teacher bundle of the track row (default policies/teacher)")
    q.add_argument("--student", default=None, help="student bundle of the v2a rows (default policies/default)")
    q.add_argument("--video", default=None, help="real-video mode (no ground truth)")
    q.add_argument("--video-encoder", action="store_true", help="real-video mode: Kin with the encoder")
    q.add_argument("--video-modes", default=None, help="real-video mode through the whole pipeline, once per mode "
                   "(e.g. kinematic,track,v2a): fall resets, FS/HV/penetration, reprojection of the avatar's sites; "
                   "MODE@kin-view (after the live first mode): MODE on an exact view of the live run's own avatar "
                   "(in kinematic mode Kin's reconstruction) -- the motion without the detector's errors")
    q.add_argument("--hfov", default="60", help="real-video mode: guessed horizontal FOV (degrees); with "
                   "--video-modes a comma list runs every mode under each guess and adds their mean and spread")
    q.add_argument("--reset-balance-speed", type=float, default=None,
                   help="physics rows: resets while Kin's root is slower than this (m/s) are tipped over the feet "
                        "(default: the runtime's, PipelineConfig.reset_balance_speed; 0: never, 100: always)")
    q.add_argument("--reset-velocity", type=float, default=None,
                   help="physics rows: share of Kin's velocity a fall reset starts with (default: the runtime's, "
                        "PipelineConfig.reset_velocity)")
    q.add_argument("--start-velocity", type=float, default=None,
                   help="physics rows: share of Kin's velocities a moving start gives, 0.3 s after the start at rest "
                        "(default: the runtime's, PipelineConfig.start_velocity; 0: none)")
    q.add_argument("--fall-head-drop", type=float, default=None,
                   help="physics rows: the early fall test -- reset when the avatar's head is this far (m) below "
                        "Kin's for 2 ticks (default: the runtime's, PipelineConfig.fall_head_drop; 0: off)")
    q.add_argument("--placement", choices=("kin", "truth"), default="kin",
                   help="physics rows: place the avatar (start, moving start, fall reset) at Kin's estimate, as the "
                        "runtime does (default), or in the clip's true state of that tick (a diagnostic)")
    q.add_argument("--exact-keypoints", action="store_true",
                   help="synthetic mode: the detector's keypoints exact (no noise model, drops or delay; a diagnostic)")
    q.add_argument("--delay-ticks", default=None, metavar="LO,HI",
                   help="synthetic mode: the streams' observation delay, drawn per stream from [LO, HI] ticks "
                        "(default the runtime's 1,2; the cameras and detector noise stay those of the seeds, so "
                        "runs pair across delays; a diagnostic)")
    q.add_argument("--out", default="runs/bench_quality")
    q.set_defaults(func=_run_cli)
    c = bs.add_parser("compare", help="two bench quality runs paired by clip and camera: mean differences +- SE")
    c.add_argument("a", help="run folder (or per_clip.csv) A, the baseline")
    c.add_argument("b", help="run folder (or per_clip.csv) B")
    c.add_argument("--method-a", default="v2a", help="method row of A (default v2a)")
    c.add_argument("--method-b", default=None, help="method row of B (default: --method-a)")
    c.add_argument("--out", default=None, help="also write the table here (.md) and the numbers beside it (.json)")
    c.set_defaults(func=_compare_cli)
    y = bs.add_parser("styles", help="bench quality runs by motion style: the styles trained on, the unseen ones, each")
    y.add_argument("runs", nargs="+", help="run folders (or per_clip.csv files), e.g. a kin, a track and a v2a run "
                   "of the same clips and camera seeds (each method once)")
    y.add_argument("--library", default="data/bandai_lib.npz", help="the motion library the runs were made from")
    y.add_argument("--split-file", default=None, help="default: $PHYSHMR_SHARED/mocap/bandai-namco/test_split.txt")
    y.add_argument("--out", default=None, help="also write the table here (.md) and its rows beside it (.csv)")
    y.set_defaults(func=_styles_cli)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="bench_quality")
    register(p.add_subparsers(dest="command"))
    a = p.parse_args(argv)
    return a.func(a)
