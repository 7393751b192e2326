"""physhmr calibrate: ChArUco boards rendered under a known K are calibrated back to it."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from physhmr.runtime.calibrate import BoardSpec, CalibrationError, calibrate, iter_inputs
from physhmr.runtime.camera import load_intrinsics
from physhmr.runtime.cli import main as cli_main

W, H = 640, 480
K_TRUE = np.array([[610.0, 0, 326.5], [0, 606.0, 236.0], [0, 0, 1]])


def _rot(ax, ay, az):
    rx = cv2.Rodrigues(np.array([ax, 0, 0.0]))[0]
    ry = cv2.Rodrigues(np.array([0, ay, 0.0]))[0]
    rz = cv2.Rodrigues(np.array([0, 0, az]))[0]
    return rz @ ry @ rx


def render_views(spec: BoardSpec, n: int, seed: int = 0, px_per_square: int = 120, margin: int = 30):
    """The printed board seen by a pinhole camera K_TRUE from n random poses (grey surround)."""
    board_img = spec.image(px_per_square, margin)
    s = spec.square_m / px_per_square
    A = np.array([[s, 0, (0.5 - margin) * s], [0, s, (0.5 - margin) * s], [0, 0, 1]])  # board px -> metres
    centre = np.array([spec.squares_x * spec.square_m / 2, spec.squares_y * spec.square_m / 2, 0])
    rng = np.random.default_rng(seed)
    views = []
    while len(views) < n:
        R = _rot(*np.radians(rng.uniform([-35, -35, -20], [35, 35, 20])))
        t = rng.uniform([-0.08, -0.06, 0.38], [0.08, 0.06, 0.65]) - R @ centre
        Hm = K_TRUE @ np.column_stack([R[:, 0], R[:, 1], t])
        img = cv2.warpPerspective(board_img, Hm @ A, (W, H), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=90)
        corners = (Hm @ np.array([[0, 0, 1], [2 * centre[0], 0, 1], [0, 2 * centre[1], 1], [2 * centre[0], 2 * centre[1], 1]]).T)
        uv = corners[:2] / corners[2]
        if uv.min() < 5 or uv[0].max() > W - 5 or uv[1].max() > H - 5:
            continue  # keep the whole board in view
        img = cv2.GaussianBlur(img, (3, 3), 0.6)
        noise = rng.normal(0, 2.0, img.shape)
        views.append(np.clip(img + noise, 0, 255).astype(np.uint8))
    return [cv2.cvtColor(v, cv2.COLOR_GRAY2BGR) for v in views]


def test_calibration_recovers_known_intrinsics():
    spec = BoardSpec(7, 5, 0.04, 0.03, "DICT_5X5_100")
    views = render_views(spec, 12)
    res = calibrate(((f"v{i}", v) for i, v in enumerate(views)), spec)
    k = res.intrinsics
    print(f"\ncalibrated fx {k.fx:.2f} fy {k.fy:.2f} cx {k.cx:.2f} cy {k.cy:.2f} rms {res.rms_px:.3f} px")
    assert res.views == 12 and res.rms_px < 0.5
    assert k.fx == pytest.approx(610.0, rel=0.01) and k.fy == pytest.approx(606.0, rel=0.01)
    assert abs(k.cx - 326.5) < 3 and abs(k.cy - 236.0) < 3
    # no lens distortion was rendered: the fitted model moves points by under 1.5 px where views were
    gu, gv = np.meshgrid(np.linspace(0.15 * W, 0.85 * W, 9), np.linspace(0.15 * H, 0.85 * H, 7))
    grid = np.stack([gu.ravel(), gv.ravel()], 1)
    shift = np.linalg.norm(k.undistort_points(grid) - grid, axis=1)
    assert shift.max() < 1.5, f"spurious distortion moves points by {shift.max():.2f} px"


def test_cli_calibrates_folder_and_video(tmp_path):
    spec = BoardSpec(6, 4, 0.05, 0.035, "DICT_4X4_50")
    views = render_views(spec, 8, seed=1)
    folder = tmp_path / "shots"
    folder.mkdir()
    for i, v in enumerate(views):
        cv2.imwrite(str(folder / f"shot{i}.png"), v)
    out = tmp_path / "cam.toml"
    rc = cli_main(["calibrate", str(folder), "--squares", "6x4", "--square-mm", "50", "--marker-mm", "35",
                   "--dictionary", "DICT_4X4_50", "--out", str(out)])
    assert rc == 0
    k = load_intrinsics(out)
    assert (k.width, k.height) == (W, H)
    assert k.fx == pytest.approx(610.0, rel=0.02)
    video = tmp_path / "board.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H))
    for v in views:
        for _ in range(2):
            vw.write(v)
    vw.release()
    assert len(list(iter_inputs([video], every=2))) == 8
    out2 = tmp_path / "cam.json"
    assert cli_main(["calibrate", str(video), "--every", "2", "--squares", "6x4", "--square-mm", "50",
                     "--marker-mm", "35", "--dictionary", "DICT_4X4_50", "--out", str(out2)]) == 0
    assert load_intrinsics(out2).fx == pytest.approx(610.0, rel=0.03)


def test_write_board_and_errors(tmp_path, capsys):
    png = tmp_path / "board.png"
    assert cli_main(["calibrate", "--write-board", str(png)]) == 0
    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (5 * 200 + 80, 7 * 200 + 80)
    # grey images: no board anywhere
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        cv2.imwrite(str(blank / f"{i}.png"), np.full((100, 100, 3), 128, np.uint8))
    assert cli_main(["calibrate", str(blank), "--out", str(tmp_path / "x.toml")]) == 2
    assert "found in 0 of 3 images" in capsys.readouterr().err
    with pytest.raises(CalibrationError, match="differs from the first"):
        calibrate([("a", np.zeros((10, 10, 3), np.uint8)), ("b", np.zeros((12, 10, 3), np.uint8))])
    assert cli_main(["calibrate", str(tmp_path / "nothing.mp4")]) == 2
    assert "not found" in capsys.readouterr().err
    with pytest.raises(ValueError, match="smaller than the square"):
        BoardSpec(marker_m=0.05, square_m=0.04)
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        BoardSpec(dictionary="DICT_9X9")
