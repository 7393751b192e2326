"""Camera model: intrinsics files and FOV guess; static camera-to-world on synthetic cameras."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from physhmr.runtime.camera import (
    FOOT_SITE_HEIGHT,
    Intrinsics,
    StaticCameraConfig,
    StaticCameraEstimator,
    humanoid_standing_sites,
    intrinsics_from_fov,
    load_intrinsics,
    resolve_intrinsics,
    save_intrinsics,
)
from physhmr.runtime.pose import LANDMARK_INDEX
from physhmr.sim import rotations as rot
from physhmr.sim.rays import project_points

# ------------------------------------------------------------------ intrinsics


def test_fov_guess_hand_computed():
    intr = intrinsics_from_fov(640, 480, 90.0)
    assert intr.fx == pytest.approx(320.0) and intr.fy == pytest.approx(320.0)
    assert (intr.cx, intr.cy) == (319.5, 239.5)
    with pytest.raises(ValueError, match="field of view"):
        intrinsics_from_fov(640, 480, 180.0)


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_intrinsics_file_round_trip_and_scaling(tmp_path, suffix):
    intr = Intrinsics(1280, 720, 910.5, 909.5, 641.25, 358.75, np.array([0.1, -0.2, 0.001, 0.002, 0.05]), 0.31, "board.mp4")
    path = save_intrinsics(intr, tmp_path / f"cam{suffix}")
    back = load_intrinsics(path)
    np.testing.assert_allclose(back.K, intr.K)
    np.testing.assert_allclose(back.distortion, intr.distortion)
    assert back.rms_px == pytest.approx(0.31) and back.source == "board.mp4"
    half = resolve_intrinsics(640, 360, calibration=path)
    assert half.fx == pytest.approx(455.25) and half.cx == pytest.approx((641.25 + 0.5) / 2 - 0.5)
    with pytest.raises(ValueError, match="different aspect ratio"):
        resolve_intrinsics(640, 480, calibration=path)


def test_intrinsics_file_errors_name_file_and_field(tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.toml"):
        load_intrinsics(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[intrinsics]\nwidth = 640\nheight = 480\nfx = 500\nfy = 500\ncx = 320\n")
    with pytest.raises(ValueError, match=r"bad.toml: \[intrinsics\] lacks cy"):
        load_intrinsics(bad)
    bad.write_text("[intrinsics]\nwidth = 640\nheight = 480\nfx = -5\nfy = 500\ncx = 320\ncy = 240\n")
    with pytest.raises(ValueError, match="bad.toml: intrinsics fx must be a positive number, got -5"):
        load_intrinsics(bad)
    bad.write_text("[intrinsics]\nwidth = 640\nheight = 480\nfx = 'x'\nfy = 500\ncx = 320\ncy = 240\n")
    with pytest.raises(ValueError, match="fx must be a number"):
        load_intrinsics(bad)
    bad.write_text("width = [")
    with pytest.raises(ValueError, match="bad.toml: not valid TOML"):
        load_intrinsics(bad)
    j = tmp_path / "c.json"
    j.write_text(json.dumps({"camera": {}}))
    with pytest.raises(ValueError, match=r"c.json: missing \[intrinsics\]"):
        load_intrinsics(j)
    yaml = tmp_path / "x.yaml"
    yaml.write_text("")
    with pytest.raises(ValueError, match="must end in .toml or .json"):
        load_intrinsics(yaml)


def test_undistort_points_inverts_distortion():
    import cv2

    intr = Intrinsics(640, 480, 500, 500, 319.5, 239.5, np.array([-0.2, 0.05, 0.0, 0.0, 0.0]))
    ideal = np.array([[100.0, 80.0], [320.0, 240.0], [600.0, 400.0]])
    norm = (ideal - [319.5, 239.5]) / 500
    distorted, _ = cv2.projectPoints(np.c_[norm, np.ones(3)], np.zeros(3), np.zeros(3), intr.K, intr.distortion)
    np.testing.assert_allclose(intr.undistort_points(distorted.reshape(-1, 2)), ideal, atol=0.05)


def test_foot_site_height_matches_humanoid():
    sites = humanoid_standing_sites()
    for n in ("left_heel", "right_heel", "left_foot_index", "right_foot_index"):
        assert sites[n][2] == pytest.approx(FOOT_SITE_HEIGHT, abs=0.004), n


# ------------------------------------------------------------------ static camera pose


def look(eye, yaw, tilt, roll) -> np.ndarray:
    """Camera-to-world: looking along heading ``yaw``, pitched down by ``tilt``, rolled by ``roll``."""
    fwd = np.array([math.cos(yaw) * math.cos(tilt), math.sin(yaw) * math.cos(tilt), -math.sin(tilt)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd], axis=1)
    c, s = math.cos(roll), math.sin(roll)
    R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, eye
    return T


K_SYN = np.array([[520.0, 0, 639.5], [0, 520.0, 359.5], [0, 0, 1]])
SIZE = (1280, 720)


def synthetic_person_frames(rng, T_c2w, person_xy, facing, n=61, scale=1.0, px_noise=0.7, w_noise=0.02,
                            w_bias_deg=3.0):
    """Standing humanoid (sites) with a little sway, seen by the camera: BlazePose-like arrays.

    The world landmarks get BlazePose-like errors: a wrong overall scale, a constant orientation
    bias of ``w_bias_deg`` about a random axis, and per-landmark noise.
    """
    axis = rng.normal(size=3)
    bias = rot.quat_to_mat(rot.axis_angle_to_quat(axis / np.linalg.norm(axis) * math.radians(w_bias_deg)))
    sites = humanoid_standing_sites()
    names = list(sites)
    base = np.stack([sites[k] for k in names])
    R = rot.quat_to_mat(rot.quat_from_axis("z", np.array(facing)))
    out = []
    for k in range(n):
        sway = 0.01 * np.array([math.sin(k / 9), math.cos(k / 13), 0])
        world = base @ R.T + [person_xy[0], person_xy[1], 0.0] + sway
        px, depth = project_points(world, K_SYN, T_c2w)
        kp = np.zeros((33, 2))
        conf = np.zeros(33)
        wl = np.zeros((33, 3))
        idx = [LANDMARK_INDEX[nm] for nm in names]
        kp[idx] = px + rng.normal(0, px_noise, px.shape)
        conf[idx] = 0.95
        hips = world[[names.index("left_hip"), names.index("right_hip")]].mean(0)
        cam = (world - hips) @ T_c2w[:3, :3]  # camera-aligned, hip-centred
        wl[idx] = scale * cam @ bias.T + rng.normal(0, w_noise, cam.shape)
        inside = (depth > 0).all() and (px[:, 0] > 0).all() and (px[:, 0] < SIZE[0] - 1).all() \
            and (px[:, 1] > 0).all() and (px[:, 1] < SIZE[1] - 1).all()
        out.append((kp, conf, wl, k / 30, inside))
    return out


def random_setups(n, seed):
    rng = np.random.default_rng(seed)
    setups = []
    while len(setups) < n:
        tilt = math.radians(rng.uniform(-25, 25))
        height = rng.uniform(0.5, 2.5)
        roll = math.radians(rng.uniform(-8, 8))
        dist = rng.uniform(2.5, 7.0)
        yaw = rng.uniform(-math.pi, math.pi)
        T = look([0.0, 0.0, height], yaw, tilt, roll)
        # the person stands on the camera's heading, facing it give or take 40 degrees
        xy = np.array([math.cos(yaw), math.sin(yaw)]) * dist
        facing = yaw + math.pi + math.radians(rng.uniform(-40, 40))
        frames = synthetic_person_frames(rng, T, xy, facing, scale=rng.uniform(0.85, 1.15))
        if all(f[4] for f in frames):
            setups.append((T, height, frames))
    return setups


def run_estimator(frames, **cfg):
    est = StaticCameraEstimator(K_SYN, StaticCameraConfig(**cfg))
    for kp, conf, wl, t, _ in frames:
        assert est.add(kp, conf, wl, t)
    assert est.ready()
    return est.estimate()


def gravity_error_deg(pose, T_true):
    g_true = T_true[:3, :3].T @ [0, 0, 1.0]
    return math.degrees(math.acos(np.clip(pose.gravity_cam @ g_true, -1, 1)))


def test_static_camera_accuracy_on_50_synthetic_cameras():
    grav, height = [], []
    for T, h, frames in random_setups(50, seed=3):
        pose = run_estimator(frames)
        assert pose.units == "humanoid" and not pose.from_imu
        grav.append(gravity_error_deg(pose, T))
        height.append(abs(pose.camera_height - h) / h)
        # the estimated world is gravity-aligned with the camera at the estimated height
        assert pose.T_hat_c2w[2, 3] == pytest.approx(pose.camera_height)
    grav, height = np.array(grav), np.array(height)
    print(f"\n50 synthetic cameras: gravity error median {np.median(grav):.2f} deg (max {grav.max():.2f}), "
          f"camera height error median {100 * np.median(height):.2f} % (max {100 * height.max():.2f} %)")
    assert np.median(grav) <= 2.0
    assert np.median(height) <= 0.05


def test_static_camera_world_places_person_on_floor_and_rays_hit():
    (T, h, frames), = random_setups(1, seed=11)
    pose = run_estimator(frames)
    sites = humanoid_standing_sites()
    # the person's feet, seen through the estimated camera, land on the estimated floor: intersect the
    # heel rays with z = FOOT_SITE_HEIGHT and compare their separation with the humanoid's
    from physhmr.sim.rays import ray_directions

    kp = frames[0][0][[LANDMARK_INDEX["left_heel"], LANDMARK_INDEX["right_heel"]]]
    o, d = ray_directions(kp, K_SYN, pose.T_hat_c2w)
    lam = (FOOT_SITE_HEIGHT - o[0, 2]) / d[:, 2]
    feet = o + lam[:, None] * d
    sep = np.linalg.norm(feet[0] - feet[1])
    assert sep == pytest.approx(np.linalg.norm(sites["left_heel"] - sites["right_heel"]), rel=0.25)
    assert np.linalg.norm(feet.mean(0)[:2]) < 0.3  # world origin under the person's feet (heels: 12 cm behind)
    assert pose.sway < 0.05


def test_known_camera_height_gives_metres_and_same_rays():
    (T, h, frames), = random_setups(1, seed=5)
    humanoid = run_estimator(frames)
    metric = run_estimator(frames, camera_height_m=h * 1.1)  # the person is 10 % taller than the humanoid
    assert metric.units == "metre" and metric.T_c2w[2, 3] == pytest.approx(h * 1.1)
    # person scale = metric size / humanoid size: camera height in metres over that in humanoid units
    assert metric.person_scale == pytest.approx(1.1 * h / humanoid.camera_height, rel=1e-9)
    assert metric.person_scale == pytest.approx(1.1, rel=0.05)
    np.testing.assert_allclose(metric.T_hat_c2w, humanoid.T_hat_c2w, atol=1e-9)


def test_imu_rotation_replaces_body_axis():
    (T, h, frames), = random_setups(1, seed=7)
    est = StaticCameraEstimator(K_SYN)
    for kp, conf, wl, t, _ in frames:
        # a person leaning: the body axis is useless, the IMU is exact
        est.add(kp, conf, wl @ rot.quat_to_mat(rot.quat_from_axis("x", np.array(0.3))).T, t, imu_rotation=T[:3, :3])
    pose = est.estimate()
    assert pose.from_imu and gravity_error_deg(pose, T) < 1e-6


def test_estimator_refuses_too_little_data():
    est = StaticCameraEstimator(K_SYN)
    assert not est.add(np.zeros((33, 2)), np.zeros(33), np.zeros((33, 3)), 0.0)
    with pytest.raises(RuntimeError, match="needs 10 usable frames"):
        est.estimate()
    with pytest.raises(ValueError, match=r"expected keypoints \(33, 2\)"):
        est.add(np.zeros((17, 2)), np.zeros(33), np.zeros((33, 3)), 0.0)


def test_static_camera_on_real_photo_of_standing_person(capsys):
    """basketball1's standing player, as a still 'video': a plausible, printed estimate."""
    import os
    from pathlib import Path

    import cv2

    from physhmr.runtime.camera import STAND_STILL_PROMPT, estimate_static_camera
    from physhmr.runtime.pose import PoseEstimator
    from physhmr.runtime.sources import Frame

    shared = Path(os.environ.get("PHYSHMR_SHARED", Path(__file__).resolve().parents[1] / ".." / "shared"))
    path = shared / "video" / "basketball1.png"
    if not path.is_file():
        pytest.skip(f"shared test image {path} absent (set PHYSHMR_SHARED)")
    img = cv2.imread(str(path))
    intr = intrinsics_from_fov(img.shape[1], img.shape[0], 60.0)
    frames = (Frame(img, k / 30, k) for k in range(200))
    model = estimate_static_camera(frames, PoseEstimator(), intr)
    out = capsys.readouterr().out
    assert STAND_STILL_PROMPT in out and "camera: height" in out
    pose = model.pose
    print(pose.describe())
    # an indoor shot from about chest height, roughly level, upright
    assert 0.5 < pose.camera_height < 2.5
    assert abs(pose.tilt_deg()) < 25 and abs(pose.roll_deg()) < 10
    assert pose.frames >= 10 and pose.sway < 0.05
