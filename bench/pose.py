"""Benchmark the BlazePose pipeline on a video: detector, landmark model and whole pipeline.

    python bench/pose.py                      # ../shared/video/tennis.mp4, 1 and 2 threads
    python bench/pose.py --video clip.mp4 --threads 1 2 4 --frames 200 --json out.json

Per thread count it reports milliseconds per frame (median and 90th percentile) and FPS of
- ``detector``: letterbox + detector + decoding + NMS on every frame,
- ``landmark``: crop + landmark model + post-processing on the tracked ROI of every frame,
- ``pipeline``: ``PoseEstimator.process`` in tracking mode (the detector runs only when lost),
and prints a Markdown table (docs/perception.md holds the measured one).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from physhmr.runtime.pose import PoseConfig, PoseEstimator
from physhmr.runtime.sources import VideoFileSource

REPO = Path(__file__).resolve().parents[1]
DEFAULT_VIDEO = Path(os.environ.get("PHYSHMR_SHARED", REPO / ".." / "shared")) / "video" / "tennis.mp4"


@dataclass
class Timing:
    stage: str
    threads: int
    median_ms: float
    p90_ms: float
    fps: float
    frames: int


def _timing(stage: str, threads: int, ms: list[float]) -> Timing:
    a = np.asarray(ms)
    return Timing(stage, threads, float(np.median(a)), float(np.percentile(a, 90)), float(1000.0 / a.mean()), len(a))


def bench(frames: list[np.ndarray], threads: int, warmup: int = 5) -> list[Timing]:
    pe = PoseEstimator(PoseConfig(threads=threads))
    for f in frames[:warmup]:
        pe.process(f, 0.0)
    pe.reset()
    det_ms, lm_ms, pipe_ms, rois = [], [], [], []
    detections = 0
    for k, f in enumerate(tqdm(frames, desc=f"pipeline, {threads} thread(s)", unit="frame", leave=False)):
        t0 = time.perf_counter()
        r = pe.process(f, k / 30)
        pipe_ms.append((time.perf_counter() - t0) * 1e3)
        rois.append(r.roi)
        detections += r.detected
    for f in tqdm(frames, desc=f"detector, {threads} thread(s)", unit="frame", leave=False):
        t0 = time.perf_counter()
        pe.detect(f)
        det_ms.append((time.perf_counter() - t0) * 1e3)
    for f, roi in tqdm(list(zip(frames, rois)), desc=f"landmark, {threads} thread(s)", unit="frame", leave=False):
        if roi is None:
            continue
        t0 = time.perf_counter()
        pe.landmarks(f, roi)
        lm_ms.append((time.perf_counter() - t0) * 1e3)
    print(f"  {threads} thread(s): detector ran on {detections} of {len(frames)} frames in tracking mode",
          file=sys.stderr)
    return [_timing("detector", threads, det_ms), _timing("landmark", threads, lm_ms),
            _timing("pipeline (tracking)", threads, pipe_ms)]


def table(results: list[Timing]) -> str:
    lines = ["| stage | threads | median ms/frame | p90 ms/frame | FPS (mean) |", "|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r.stage} | {r.threads} | {r.median_ms:.1f} | {r.p90_ms:.1f} | {r.fps:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--video", type=Path, default=DEFAULT_VIDEO)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--frames", type=int, default=150, help="frames to use from the start of the video")
    p.add_argument("--json", type=Path, help="also write the results as JSON")
    a = p.parse_args(argv)
    if not a.video.is_file():
        print(f"video not found: {a.video} (set PHYSHMR_SHARED or pass --video)", file=sys.stderr)
        return 2
    frames = []
    for f in VideoFileSource(a.video, fps=None):
        frames.append(f.image)
        if len(frames) >= a.frames:
            break
    h, w = frames[0].shape[:2]
    print(f"{a.video.name}: {len(frames)} frames {w}x{h}; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.2f}", file=sys.stderr)
    results = []
    for t in a.threads:
        results += bench(frames, t)
    print(table(results))
    if a.json:
        a.json.write_text(json.dumps([asdict(r) for r in results], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
