"""Compare physhmr's BlazePose pipeline with MediaPipe's own (mediapipe==0.10.21), landmark by landmark.

The parity tests compare the ONNX models with the original tflite models under *our* pre- and
post-processing. This one-off check compares the whole pipeline (letterbox, anchors, NMS, ROI,
crop, heatmap refinement, projection, tracking) with MediaPipe's legacy ``solutions.pose`` graph.
mediapipe pins numpy < 2, so it runs in two steps and two environments::

    python3 -m venv /work/venv-mp && /work/venv-mp/bin/pip install mediapipe==0.10.21
    /work/venv-mp/bin/python tools/compare_mediapipe.py reference --out /tmp/mp_ref.json \
        ../shared/video/messi5.jpg ../shared/video/basketball1.png --video ../shared/video/tennis.mp4
    python tools/compare_mediapipe.py compare /tmp/mp_ref.json

``reference`` needs only mediapipe, numpy and OpenCV; ``compare`` needs the project. Pixel
coordinates on both sides are MediaPipe's normalised coordinates times the image size.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def reference(images: list[Path], video: Path | None, frames: int, out: Path) -> None:
    import cv2
    import mediapipe as mp
    from mediapipe.python.solution_base import SolutionBase
    from mediapipe.python.solutions import pose as mp_pose

    data: dict = {"mediapipe": mp.__version__, "images": {}, "video": None}
    for path in images:
        img = cv2.imread(str(path))
        if img is None:
            raise FileNotFoundError(f"cannot read image {path}")
        h, w = img.shape[:2]
        graph = SolutionBase(
            binary_graph_path=mp_pose._BINARYPB_FILE_PATH,
            side_inputs={"model_complexity": 1, "smooth_landmarks": False, "enable_segmentation": False,
                         "smooth_segmentation": False, "use_prev_landmarks": False},
            outputs=["pose_landmarks", "pose_world_landmarks", "pose_detection", "pose_rect_from_detection"])
        r = graph.process({"image": cv2.cvtColor(img, cv2.COLOR_BGR2RGB)})
        graph.close()
        if r.pose_landmarks is None:
            data["images"][str(path)] = None
            continue
        roi = r.pose_rect_from_detection
        data["images"][str(path)] = {
            "px": [[p.x * w, p.y * h] for p in r.pose_landmarks.landmark],
            "visibility": [p.visibility for p in r.pose_landmarks.landmark],
            "world": [[p.x, p.y, p.z] for p in r.pose_world_landmarks.landmark],
            "detection_score": float(r.pose_detection.score[0]),
            "detection_keypoints": [[k.x * w, k.y * h] for k in r.pose_detection.location_data.relative_keypoints],
            "roi": [roi.x_center * w, roi.y_center * h, roi.width * w, roi.rotation],
        }
    if video is not None:
        cap = cv2.VideoCapture(str(video))
        seq = []
        with mp_pose.Pose(static_image_mode=False, model_complexity=1, smooth_landmarks=False,
                          enable_segmentation=False) as pose:
            while len(seq) < frames:
                ok, f = cap.read()
                if not ok:
                    break
                h, w = f.shape[:2]
                r = pose.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
                seq.append(None if r.pose_landmarks is None else [[p.x * w, p.y * h] for p in r.pose_landmarks.landmark])
        cap.release()
        data["video"] = {"path": str(video), "px": seq}
    out.write_text(json.dumps(data))
    print(f"wrote {out}")


def compare(ref_path: Path) -> None:
    import cv2

    from physhmr.runtime.pose import PoseEstimator
    from physhmr.runtime.sources import VideoFileSource

    ref = json.loads(ref_path.read_text())
    pe = PoseEstimator()
    print(f"reference: mediapipe {ref['mediapipe']}")
    print("| input | mean px | median px | max px | world max m | detection score (ours / MediaPipe) | detection keypoints max px |")
    print("|---|---|---|---|---|---|---|")
    for path, r in ref["images"].items():
        img = cv2.imread(path)
        if img is None or r is None:
            print(f"| {Path(path).name} | skipped: {'unreadable' if img is None else 'MediaPipe found nobody'} |")
            continue
        pe.reset()
        ours = pe.process(img, 0.0)
        det = pe.detect(img)
        e = np.linalg.norm(ours.landmarks_px - np.array(r["px"]), axis=1)
        wmax = float(np.abs(ours.world - np.array(r["world"])).max())
        kp = float(np.abs(det[0].keypoints - np.array(r["detection_keypoints"])).max())
        print(f"| {Path(path).name} (first frame) | {e.mean():.2f} | {np.median(e):.2f} | {e.max():.2f} | {wmax:.3f} | "
              f"{det[0].score:.4f} / {r['detection_score']:.4f} | {kp:.2f} |")
    if ref.get("video"):
        v = ref["video"]
        pe.reset()
        errs, missing = [], 0
        for frame, rp in zip(VideoFileSource(v["path"], fps=None), v["px"]):
            ours = pe.process(frame.image, frame.timestamp)
            if rp is None or not ours.found:
                missing += 1
                continue
            errs.append(np.linalg.norm(ours.landmarks_px - np.array(rp), axis=1))
        e = np.array(errs)
        print(f"| {Path(v['path']).name} ({len(v['px'])} frames, tracking) | {e.mean():.2f} | {np.median(e):.2f} | "
              f"{e.max():.2f} | - | - | - |")
        if missing:
            print(f"({missing} frames where one side found nobody)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("reference", help="run MediaPipe (in a venv with mediapipe==0.10.21), write JSON")
    r.add_argument("images", nargs="*", type=Path)
    r.add_argument("--video", type=Path)
    r.add_argument("--frames", type=int, default=90)
    r.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("compare", help="run physhmr's pipeline on the same inputs and print a table")
    c.add_argument("reference_json", type=Path)
    a = p.parse_args(argv)
    if a.cmd == "reference":
        reference(a.images, a.video, a.frames, a.out)
    else:
        compare(a.reference_json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
