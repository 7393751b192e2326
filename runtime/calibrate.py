"""``physhmr calibrate``: camera intrinsics from ChArUco board images or video.

Print a board (``physhmr calibrate --write-board board.png``), film it from 10-40 different
angles and distances, filling the corners of the image too, then::

    physhmr calibrate board.mp4 --out camera.toml
    physhmr calibrate shots/ --squares 7x5 --square-mm 40 --marker-mm 30 --out camera.toml

Inputs may be image files, folders of images or video files. The result is the intrinsics file
``runtime.camera.load_intrinsics`` reads (OpenCV pinhole + 5 distortion coefficients).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np
from tqdm import tqdm

from physhmr.runtime.camera import Intrinsics, save_intrinsics
from physhmr.runtime.sources import IMAGE_SUFFIXES, ImageFolderSource, SourceError, VideoFileSource


class CalibrationError(RuntimeError):
    """The inputs do not allow a calibration (no board found, too few views, ...)."""


@dataclass
class BoardSpec:
    """A ChArUco board (OpenCV's layout)."""

    squares_x: int = 7
    """Chessboard squares along x."""
    squares_y: int = 5
    """Chessboard squares along y."""
    square_m: float = 0.04
    """Square side (metres); sets the unit of the board poses, not of the intrinsics."""
    marker_m: float = 0.03
    """ArUco marker side (metres), smaller than the square."""
    dictionary: str = "DICT_5X5_100"
    """OpenCV predefined ArUco dictionary name."""
    legacy: bool = False
    """Boards made by OpenCV < 4.6 with an even number of rows use the legacy pattern."""

    def __post_init__(self):
        if self.squares_x < 2 or self.squares_y < 2:
            raise ValueError(f"board needs at least 2x2 squares, got {self.squares_x}x{self.squares_y}")
        if not 0 < self.marker_m < self.square_m:
            raise ValueError(f"marker size {self.marker_m} must be positive and smaller than the square {self.square_m}")
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50, DICT_5X5_100)")

    def board(self) -> "cv2.aruco.CharucoBoard":
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)
        b.setLegacyPattern(self.legacy)
        return b

    def image(self, px_per_square: int = 200, margin_px: int = 40) -> np.ndarray:
        """The board to print, exactly ``px_per_square`` pixels per square plus a white margin."""
        size = (self.squares_x * px_per_square + 2 * margin_px, self.squares_y * px_per_square + 2 * margin_px)
        return self.board().generateImage(size, marginSize=margin_px, borderBits=1)


@dataclass
class CalibrationResult:
    intrinsics: Intrinsics
    views: int
    """Views used."""
    rms_px: float
    per_view_rms_px: np.ndarray


def detect_board(detector: "cv2.aruco.CharucoDetector", board: "cv2.aruco.CharucoBoard", image: np.ndarray,
                 min_corners: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Object points (N, 3) and image points (N, 2) of the ChArUco corners found, or None."""
    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    corners, ids, _, _ = detector.detectBoard(gray)
    if corners is None or ids is None or len(ids) < min_corners:
        return None
    if board.checkCharucoCornersCollinear(ids):
        return None
    obj, img = board.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


def iter_inputs(paths: Iterable[str | Path], every: int = 1) -> Iterator[tuple[str, np.ndarray]]:
    """(label, BGR image) from image files, folders of images and video files."""
    for p in map(Path, paths):
        if p.is_dir():
            for f in ImageFolderSource(p, fps=None):
                yield f"{p}/{f.index}", f.image
        elif p.suffix.lower() in IMAGE_SUFFIXES:
            img = cv2.imread(str(p))
            if img is None:
                raise CalibrationError(f"{p}: cannot be read as an image")
            yield str(p), img
        elif p.is_file():
            for f in VideoFileSource(p, fps=None):
                if f.index % every == 0:
                    yield f"{p}#{f.index}", f.image
        else:
            raise FileNotFoundError(f"calibration input not found: {p}")


def calibrate(images: Iterable[tuple[str, np.ndarray]], spec: BoardSpec | None = None, min_corners: int = 8,
              min_views: int = 5, max_views: int = 40, progress: bool = False) -> CalibrationResult:
    """Detect the board in every image and calibrate K and distortion (k1 k2 p1 p2 k3)."""
    spec = spec or BoardSpec()
    board = spec.board()
    detector = cv2.aruco.CharucoDetector(board)
    views: list[tuple[str, np.ndarray, np.ndarray]] = []
    size = None
    seen = 0
    for label, img in tqdm(images, desc="detecting board", unit="img", disable=not progress):
        seen += 1
        s = (img.shape[1], img.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise CalibrationError(f"{label}: image size {s[0]}x{s[1]} differs from the first image's {size[0]}x{size[1]}")
        found = detect_board(detector, board, img, min_corners)
        if found is not None:
            views.append((label, *found))
    if seen == 0:
        raise CalibrationError("no images in the calibration inputs")
    if len(views) < min_views:
        raise CalibrationError(f"the board ({spec.squares_x}x{spec.squares_y} {spec.dictionary}) was found in "
                               f"{len(views)} of {seen} images; need at least {min_views} with {min_corners}+ corners")
    if len(views) > max_views:
        keep = np.linspace(0, len(views) - 1, max_views).round().astype(int)
        views = [views[i] for i in keep]
    obj = [v[1] for v in views]
    pts = [v[2] for v in views]
    w, h = size
    K0 = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]], float)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, pts, size, K0, np.zeros(5),
                                                     flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    per_view = []
    for o, p, r, t in zip(obj, pts, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p) ** 2, axis=1)))))
    intr = Intrinsics(w, h, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), dist.reshape(-1)[:5],
                      float(rms), source=f"ChArUco {spec.squares_x}x{spec.squares_y}, {len(views)} views")
    return CalibrationResult(intr, len(views), float(rms), np.array(per_view))


def _parse_squares(text: str) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--squares must look like 7x5, got {text!r}") from None
    return x, y


def run(args: argparse.Namespace) -> int:
    from physhmr.runtime.cli import CLIError

    try:
        sx, sy = args.squares
        spec = BoardSpec(sx, sy, args.square_mm / 1000, args.marker_mm / 1000, args.dictionary, args.legacy)
        if args.write_board:
            img = spec.image()
            if not cv2.imwrite(str(args.write_board), img):
                raise CLIError(f"cannot write {args.write_board}")
            print(f"wrote {args.write_board}: print it at {spec.square_m * 1000:g} mm squares "
                  f"({spec.squares_x}x{spec.squares_y}, {spec.dictionary})")
            if not args.inputs:
                return 0
        if not args.inputs:
            raise CLIError("give calibration images, folders or videos (or --write-board PATH)")
        result = calibrate(iter_inputs(args.inputs, args.every), spec, args.min_corners, progress=True)
    except (CalibrationError, SourceError, FileNotFoundError, ValueError) as exc:
        raise CLIError(str(exc)) from exc
    k = result.intrinsics
    save_intrinsics(k, args.out)
    print(f"{result.views} views, reprojection RMS {result.rms_px:.3f} px (worst view {result.per_view_rms_px.max():.3f})")
    print(f"fx {k.fx:.2f}  fy {k.fy:.2f}  cx {k.cx:.2f}  cy {k.cy:.2f}  distortion {np.round(k.distortion, 4).tolist()}")
    print(f"wrote {args.out}")
    if result.rms_px > 1.0:
        print("warning: RMS above 1 px; check the board measurements and use sharper, more varied views",
              file=sys.stderr)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="camera intrinsics from ChArUco board images or video",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("inputs", nargs="*", help="image files, folders of images, or video files")
    p.add_argument("--out", type=Path, default=Path("camera.toml"), help="intrinsics file to write (.toml or .json)")
    p.add_argument("--squares", type=_parse_squares, default=(7, 5), help="board squares, e.g. 7x5")
    p.add_argument("--square-mm", type=float, default=40.0, help="square side in mm")
    p.add_argument("--marker-mm", type=float, default=30.0, help="marker side in mm")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary (OpenCV name)")
    p.add_argument("--legacy", action="store_true", help="board from OpenCV < 4.6 (legacy pattern)")
    p.add_argument("--every", type=int, default=5, help="use every N-th video frame")
    p.add_argument("--min-corners", type=int, default=8, help="ChArUco corners a view needs")
    p.add_argument("--write-board", type=Path, help="write a printable board image and exit if no inputs")
    p.set_defaults(func=run)
