"""Benchmark the streaming runtime (docs/runtime.md holds the measured tables).

    python bench/runtime.py                        # ../shared/video/tennis.mp4 + synthetic runs
    python bench/runtime.py --frames 300 --long-seconds 600 --json out.json

1. replay of a video (BlazePose -> static camera -> Kin -> policy -> sim), rendering off: per-stage
   latency p50/p99, throughput (ticks/s) beside its bound 1000 / pose_ms, CPU use (cores busy);
2. the same video in real time (paced at 30 fps), rendering off: capture -> command latency
   (frame capture to the PD targets handed to the driver), drops, overruns, achieved tick rate;
2b. the loop's own real-time latency: a synthetic source with a pose stage of fixed time (--pose-ms);
3. sim + policy per tick in track mode (synthetic walk; the teacher bundle of policies/teacher,
   or a random MLP of the teacher's shape 934-512-256-69 SiLU when none is exported yet);
4. resident memory over a long replay (synthetic, track mode), sampled every 1000 ticks.

Parts needing the kinematic estimator (physhmr.runtime.kin) or the video are skipped with a note.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_VIDEO = Path(os.environ.get("PHYSHMR_SHARED", REPO / ".." / "shared")) / "video" / "tennis.mp4"


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def busy_cores_s() -> float:
    """CPU seconds all processes of the machine spent busy so far (/proc/stat)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return (sum(v) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")


class OtherLoad:
    """Cores that other processes kept busy while a part ran (the machine state of its figures)."""

    def __enter__(self):
        self.b0, self.c0, self.t0 = busy_cores_s(), cpu_s(), time.monotonic()
        return self

    def __exit__(self, *exc):
        wall = time.monotonic() - self.t0
        self.cores = max(0.0, (busy_cores_s() - self.b0) - (cpu_s() - self.c0)) / wall


def mlp_teacher_bundle(folder: Path) -> Path:
    """A teacher-shaped bundle (934-512-256-69, SiLU, random weights) for timing only."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from physhmr.policies.bundle import write_manifest
    from physhmr.sim import obs_spec
    from physhmr.sim import skeleton as sk
    rng = np.random.default_rng(0)
    dims = [obs_spec.TEACHER.size, 512, 256, sk.NUM_HINGES]
    nodes, inits, x = [], [], "obs"
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        inits += [numpy_helper.from_array((rng.normal(size=(a, b)) * 0.3 / np.sqrt(a)).astype(np.float32), f"W{i}"),
                  numpy_helper.from_array(np.zeros(b, np.float32), f"b{i}")]
        nodes += [helper.make_node("MatMul", [x, f"W{i}"], [f"m{i}"]), helper.make_node("Add", [f"m{i}", f"b{i}"], [f"z{i}"])]
        x = f"z{i}"
        if i < len(dims) - 2:
            nodes += [helper.make_node("Sigmoid", [x], [f"s{i}"]), helper.make_node("Mul", [x, f"s{i}"], [f"h{i}"])]
            x = f"h{i}"
    nodes.append(helper.make_node("Tanh", [x], ["actions"]))
    g = helper.make_graph(nodes, "teacher", [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", dims[0]])],
                          [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["batch", dims[-1]])], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    folder.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(folder / "policy.onnx"))
    write_manifest(folder, "teacher", "residual", {"policy": "policy.onnx"}, {"policy": ["teacher"]},
                   extra={"residual": {"base": "pd_ff", "multiplier": 0.2}})
    return folder


def synthetic_opened(clip, repeat: int = 1):
    from physhmr.runtime.pipeline import OpenedSource
    from physhmr.runtime.run_cli import demo_camera
    from physhmr.runtime.sources import SyntheticSource
    from physhmr.runtime.stages import ReferenceKin, SyntheticPoseStage, fixed_camera
    from physhmr.sim import skeleton as sk
    from physhmr.sim.motion import MotionClip
    if repeat > 1:  # a long clip: the motion repeated, each copy continuing where the last ended
        T = clip.num_frames - 1
        shift = clip.root_pos[-1] - clip.root_pos[0]
        shift[2] = 0.0
        rp = np.concatenate([clip.root_pos[:T] + k * shift for k in range(repeat)])
        clip = MotionClip.from_hinges("long", clip.fps, rp, np.tile(clip.root_quat[:T], (repeat, 1)),
                                      np.tile(clip.hinges[:T], (repeat, 1)))
    cam = demo_camera(clip.slice(0, min(clip.num_frames, 120)))
    src = SyntheticSource(clip.site_pos, sk.SITE_NAMES, cam, rate=clip.fps)
    # the camera follows nothing: the long walk leaves the image; the pose stage reports it as lost
    return OpenedSource(src, f"synthetic {clip.name}", SyntheticPoseStage(src), fixed_camera(cam.K, cam.T_c2w, cam.size),
                        kin=ReferenceKin(clip), frames=clip.num_frames), clip


class FixedDelayPose:
    """The synthetic pose stage taking a fixed time (BlazePose's cost without its variance)."""

    def __init__(self, inner, delay_s: float):
        self.inner, self.delay_s = inner, delay_s

    def process(self, frame):
        t_end = time.perf_counter() + self.delay_s
        r = self.inner.process(frame)
        time.sleep(max(0.0, t_end - time.perf_counter()))
        return r


def run_video(video: Path, frames: int, realtime: bool, teacher: Path | None) -> dict:
    from physhmr.runtime.pipeline import Pipeline, PipelineConfig, open_source
    cfg = PipelineConfig(mode="track" if teacher else "kinematic", teacher=str(teacher) if teacher else None,
                         max_frames=frames, realtime=realtime, progress=False)
    c0, t0 = cpu_s(), time.monotonic()
    with OtherLoad() as other:
        s = Pipeline(open_source(str(video), cfg), cfg).run()
    wall = time.monotonic() - t0
    return {"summary": s.to_dict(), "cpu_cores": (cpu_s() - c0) / wall, "wall_s": wall, "other_cores": other.cores}


def main(argv=None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--video", type=Path, default=DEFAULT_VIDEO)
    ap.add_argument("--frames", type=int, default=240, help="video frames per run")
    ap.add_argument("--long-seconds", type=float, default=120.0, help="simulated seconds of the memory run")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--only-memory", action="store_true", help="only part 4")
    ap.add_argument("--pose-ms", type=float, default=19.0, help="pose time of the fixed-delay real-time run")
    args = ap.parse_args(argv)

    from physhmr.runtime.pipeline import Pipeline, PipelineConfig
    from physhmr.runtime.stages import DEFAULT_TEACHER, estimator_kin_factory
    from physhmr.sim import procedural
    out: dict = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
                 "load": os.getloadavg()}
    tmp = Path(tempfile.mkdtemp(prefix="physhmr-bench-"))
    teacher = DEFAULT_TEACHER if (DEFAULT_TEACHER / "manifest.json").is_file() else mlp_teacher_bundle(tmp / "teacher")
    out["teacher"] = str(teacher)

    if args.only_memory:
        pass
    elif estimator_kin_factory() is None or not args.video.is_file():
        print(f"note: video runs skipped ({'no physhmr.runtime.kin' if estimator_kin_factory() is None else args.video})")
    else:
        for realtime in (False, True):
            key = "video_realtime" if realtime else "video_replay"
            r = run_video(args.video, args.frames, realtime, teacher)
            out[key] = r
            s = r["summary"]
            lat = s["latency_ms"]
            print(f"\n## {key}: {s['ticks']} ticks, {s['fps']:.1f} ticks/s, {r['cpu_cores']:.2f} cores busy "
                  f"(other processes {r['other_cores']:.2f}), mode {s['mode']}")
            print("| stage | p50 ms | p99 ms |\n|---|---:|---:|")
            for k, v in lat.items():
                print(f"| {k} | {v['p50']:.2f} | {v['p99']:.2f} |")
            if not realtime:
                print(f"replay {s['fps']:.1f} fps vs bound 1000 / pose_p50 = {1000 / lat['pose']['p50']:.1f} fps")
            else:
                c = s["capture_to_command_ms"]
                print(f"capture->command p50 {c['p50']:.1f} ms p99 {c['p99']:.1f} ms; drops capture {s['drops_capture']} "
                      f"pose {s['drops_pose']}; overruns {s['overruns']}; schedule skips {s['schedule_skips']}")

    # the loop's own latency in real time: a pose stage taking BlazePose's idle-machine time
    if not args.only_memory:
        opened, _ = synthetic_opened(procedural.wave(6.0))
        opened.source.realtime = True
        opened.pose_stage = FixedDelayPose(opened.pose_stage, args.pose_ms / 1e3)
        with OtherLoad() as other:
            s = Pipeline(opened, PipelineConfig(mode="track", teacher=str(teacher), realtime=True, progress=False)).run()
        out["realtime_fixed_pose"] = s.to_dict() | {"other_cores": other.cores}
        c = s.capture_to_command_ms
        w = s.latency_ms.get("wait", {})
        print(f"\n## real time, synthetic, pose stage {args.pose_ms:g} ms: {s.fps:.1f} ticks/s, capture->command "
              f"p50 {c['p50']:.1f} p99 {c['p99']:.1f} ms (result waits for its tick p50 {w.get('p50', float('nan')):.1f} "
              f"p99 {w.get('p99', float('nan')):.1f} ms), drops {s.drops_capture}, overruns {s.overruns} "
              f"(other processes {other.cores:.2f} cores)")

    # sim + policy per tick (track mode, synthetic walk)
    if not args.only_memory:
        opened, _ = synthetic_opened(procedural.walk(4.0))
        s = Pipeline(opened, PipelineConfig(mode="track", teacher=str(teacher), progress=False)).run()
        lat = s.latency_ms
        out["track_synthetic"] = s.to_dict()
        print(f"\n## track mode, synthetic walk: policy p50 {lat['policy']['p50']:.2f} p99 {lat['policy']['p99']:.2f} ms, "
              f"sim p50 {lat['sim']['p50']:.2f} p99 {lat['sim']['p99']:.2f} ms, tick p50 {lat['tick']['p50']:.2f} ms, "
              f"{s.fps:.0f} ticks/s")

    # memory over a long replay
    walk = procedural.walk(4.0)
    repeat = max(1, int(np.ceil(args.long_seconds * walk.fps / (walk.num_frames - 1))))
    opened, clip = synthetic_opened(walk, repeat)
    p = Pipeline(opened, PipelineConfig(mode="track", teacher=str(teacher), progress=False,
                                        record=str(tmp / "long.npz"), telemetry=str(tmp / "long.jsonl")))
    samples = []
    orig = p.meter.update

    def sampled(*a, **kw):  # called once per tick
        if p._tick_index % 1000 == 0:
            samples.append((p._tick_index, rss_mb()))
        return orig(*a, **kw)
    p.meter.update = sampled
    s = p.run()
    samples.append((s.ticks, rss_mb()))
    out["long_replay"] = {"ticks": s.ticks, "fps": s.fps, "rss_mb": samples}
    print(f"\n## long replay: {s.ticks} ticks ({s.ticks / 30:.0f} s simulated) at {s.fps:.0f} ticks/s; RSS MB "
          + ", ".join(f"{t}: {m:.0f}" for t, m in samples))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
