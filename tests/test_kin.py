"""Kin (runtime/kin.py): site FK, ray root solve, the causal estimator on procedural motions."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from physhmr.runtime import synthetic_view as sv
from physhmr.runtime.kin import (EncoderPose, KinConfig, KinematicEstimator, fk_sites, ik_sites, image_rotation,
                                 root_from_rays)
from physhmr.sim import procedural
from physhmr.sim import rotations as rot
from physhmr.sim import skeleton as sk
from physhmr.sim.rays import project_points

W, H = 1280, 720
RAW = dict(smooth_min_cutoff_hz=1000.0, ik_smooth_min_cutoff_hz=1000.0, pos_accel_std=1e4)  # smoothing (nearly) off


@pytest.fixture(scope="module")
def walk():
    return procedural.walk(3.0)


def _camera(clip, yaw=0.4, dist=5.0, height=1.4, tilt=8.0):
    K = sv.intrinsics_matrix(W, H, 60.0)
    T = sv.camera_from_placement(dist, height, yaw, tilt, target_xy=clip.root_pos[len(clip) // 2, :2])
    return SimpleNamespace(K=K, T_hat_c2w=T)


def _poses(clip, cam, world_scale=1.0):
    v = sv.view_sites(clip.site_pos, cam.K, cam.T_hat_c2w, (W, H), world_scale)
    return [SimpleNamespace(found=True, landmarks_px=v.landmarks_px[t], confidence=v.confidence[t],
                            world=v.world[t]) for t in range(len(clip))]


def test_site_fk_equals_mujoco(walk):
    _, _, _, sp = fk_sites(walk.root_pos, rot.quat_to_mat(walk.root_quat), walk.hinges)
    assert np.abs(sp - walk.site_pos).max() < 1e-9


def test_root_from_rays_is_exact_on_exact_rays():
    rng = np.random.default_rng(1)
    offsets = rng.normal(0, 0.4, (12, 3))
    root = np.array([0.3, -0.2, 0.95])
    T = sv.look_at([4.0, 1.0, 1.5], [0.0, 0.0, 1.0])
    K = sv.intrinsics_matrix(W, H, 70.0)
    px, _ = project_points(root + offsets, K, T)
    x = root_from_rays(offsets, px, np.ones(12), K, T)
    assert np.abs(x - root).max() < 1e-8
    # with a floor term that agrees with the truth the answer is unchanged
    x2 = root_from_rays(offsets, px, np.ones(12), K, T, sole_offset=-root[2], floor_weight=5.0)
    assert np.abs(x2 - root).max() < 1e-8
    with pytest.raises(ValueError, match="usable keypoints"):
        root_from_rays(offsets, px, np.r_[1.0, np.zeros(11)], K, T)


def test_ik_fits_sites_of_a_random_pose():
    clip = procedural.random_motion(seed=4, duration=0.2, amplitude=0.5)
    t = 3
    target = clip.site_pos[t:t + 1] - clip.root_pos[t]
    rp, R, q, rms = ik_sites(target, np.ones((1, 19)), np.zeros((1, 3)), rot.quat_to_mat(clip.root_quat[t:t + 1]),
                             np.zeros((1, 69)), np.zeros((1, 69)), iterations=30, prior_prev=0.0, prior_zero=1e-6)
    assert rms[0] < 0.005  # 19 sites within 5 mm RMS from the zero pose
    assert np.abs(rp[0]).max() < 0.02


def test_kin_tracks_a_walk_in_world(walk):
    cam = _camera(walk)
    kin = KinematicEstimator(cam, KinConfig(**RAW))
    err = []
    for t, p in enumerate(_poses(walk, cam, world_scale=1.12)):  # BlazePose's scale is off by 12 %
        f = kin.update(p, t / 30.0)
        assert f.valid and f.root_quat.shape == (4,) and f.hinges.shape == (69,)
        err.append(np.linalg.norm(f.body_pos - walk.body_pos[t], axis=-1).mean())
    err = 1000 * np.array(err)
    assert err.mean() < 50.0, err.mean()  # mm, world-frame mean body error
    # floor: the estimate's soles never go below z = 0
    assert (f.site_pos[:, 2] >= 0.0).all()


def test_kin_smoothing_reduces_jitter(walk):
    cam = _camera(walk)
    rng = np.random.default_rng(0)
    poses = _poses(walk, cam)
    for p in poses:
        p.landmarks_px = p.landmarks_px + rng.normal(0, 2.0, p.landmarks_px.shape)
        p.world = p.world + rng.normal(0, 0.015, p.world.shape)

    def jitter(cfg):
        kin = KinematicEstimator(cam, cfg)
        bp = np.array([kin.update(p, t / 30.0).body_pos for t, p in enumerate(poses)])
        acc = np.diff(bp - walk.body_pos, 2, axis=0)
        return np.linalg.norm(acc, axis=-1).mean()

    assert jitter(KinConfig(ik_smooth_min_cutoff_hz=2.0)) < 0.5 * jitter(KinConfig(**RAW))


def test_kin_holds_when_lost_and_restarts(walk):
    cam = _camera(walk)
    kin = KinematicEstimator(cam, KinConfig(**RAW))
    poses = _poses(walk, cam)
    f0 = kin.update(poses[0], 0.0)
    lost = SimpleNamespace(found=False, landmarks_px=np.zeros((33, 2)), confidence=np.zeros(33), world=np.zeros((33, 3)))
    f1 = kin.update(lost, 1 / 30)
    assert not f1.valid and f1.confidence == 0.0 and np.array_equal(f1.root_pos, f0.root_pos)
    low = SimpleNamespace(**{**poses[1].__dict__, "confidence": np.full(33, 0.1)})
    assert not kin.update(low, 2 / 30).valid
    f3 = kin.update(poses[60], 2.0)  # after a 2 s gap the track restarts from this frame alone
    assert f3.valid and np.linalg.norm(f3.root_pos - walk.root_pos[60]) < 0.1


def test_kin_encoder_mode_uses_encoder_pose(walk):
    cam = _camera(walk)
    kin = KinematicEstimator(cam, KinConfig(**RAW))
    R_w2c = cam.T_hat_c2w[:3, :3].T
    err = []
    for t, p in enumerate(_poses(walk, cam)):
        root_cam = R_w2c @ rot.quat_to_mat(walk.root_quat[t])
        enc = EncoderPose(root_rot_cam=rot.quat_to_6d(rot.mat_to_quat(root_cam)),
                          local_rot=rot.quat_to_6d(walk.local_quat[t]))
        f = kin.update(p, t / 30.0, encoder_out=enc)
        err.append(np.linalg.norm(f.body_pos - walk.body_pos[t], axis=-1).mean())
        assert np.abs(f.hinges - walk.hinges[t]).max() < 0.01  # rad (the near-transparent filter)
    assert 1000 * np.mean(err) < 25.0


def test_image_rotation_recovers_a_turn_of_a_moved_scaled_layout():
    rng = np.random.default_rng(3)
    a = rng.normal(0, 50, (8, 2))
    for ang in (-0.3, 0.05, 0.7):
        c, s = np.cos(ang), np.sin(ang)
        b = 1.7 * a @ np.array([[c, s], [-s, c]]) + [200.0, -40.0]  # rows: (u, v) turned from +u toward +v
        assert abs(image_rotation(a, b, np.ones(8)) - ang) < 1e-9
        w = np.r_[np.ones(6), 0.0, 0.0]
        b[6:] += 500.0  # points without weight do not count
        assert abs(image_rotation(a, b, w) - ang) < 1e-9


def test_kin_image_roll_removes_an_encoder_tilt_seen_in_the_image(walk):
    """An encoder root orientation off by 6 degrees about the camera's optical axis (a sideways lean as the
    camera sees it): with kin.image_roll = 1 the estimate's root is turned back to within a degree."""
    cam = _camera(walk, tilt=0.0)
    R_w2c = cam.T_hat_c2w[:3, :3].T
    off = rot.quat_to_mat(rot.axis_angle_to_quat(np.array([0.0, 0.0, np.radians(6.0)])))  # about camera z

    def root_errors(roll):
        kin = KinematicEstimator(cam, KinConfig(**RAW, image_roll=roll))
        errs = []
        for t, p in enumerate(_poses(walk, cam)):
            root_cam = off @ R_w2c @ rot.quat_to_mat(walk.root_quat[t])
            enc = EncoderPose(root_rot_cam=rot.quat_to_6d(rot.mat_to_quat(root_cam)),
                              local_rot=rot.quat_to_6d(walk.local_quat[t]))
            f = kin.update(p, t / 30.0, encoder_out=enc)
            e = rot.quat_to_axis_angle(rot.quat_mul(f.root_quat, rot.quat_conj(walk.root_quat[t])))
            errs.append(np.degrees(np.linalg.norm(e)))
        return np.array(errs)

    assert np.median(root_errors(0.0)) > 5.0
    assert np.median(root_errors(1.0)) < 1.0
    assert 2.0 < np.median(root_errors(0.5)) < 4.0


def test_kin_image_roll_skips_sites_behind_the_camera(walk):
    """Body sites at or behind the camera (a person walking past it) give no in-image rotation: no NaN reaches
    the estimate; with fewer than 3 sites in front the frame is left unturned."""
    cam = _camera(walk)
    kin = KinematicEstimator(cam, KinConfig(**RAW, image_roll=1.0))
    p = _poses(walk, cam)[0]
    f = kin.update(p, 0.0)
    rel = f.site_pos - f.root_pos
    behind = cam.T_hat_c2w[:3, 3] - 0.5 * cam.T_hat_c2w[:3, 2]  # half a metre behind the camera's centre
    assert kin._image_turn(behind, rel, p.landmarks_px[sk.SITE_BLAZEPOSE], np.ones(19)) is None
    G = kin._image_turn(f.root_pos, rel, p.landmarks_px[sk.SITE_BLAZEPOSE], np.ones(19))
    assert G is None or (np.all(np.isfinite(G)) and abs(np.linalg.det(G) - 1.0) < 1e-9)


def test_kin_config_errors(tmp_path):
    p = tmp_path / "kin.toml"
    p.write_text("[kin]\nfloor_weigth = 1.0\n")
    with pytest.raises(ValueError, match="floor_weigth"):
        KinConfig.from_toml(p)
    p.write_text("[kin]\nsmooth_beta = -1\n")
    with pytest.raises(ValueError, match="smooth_beta"):
        KinConfig.from_toml(p)
    p.write_text("[kin]\nimage_roll = 1.5\n")
    with pytest.raises(ValueError, match="image_roll"):
        KinConfig.from_toml(p)
    p.write_text("[kinn]\n")
    with pytest.raises(ValueError, match=r"missing \[kin\]"):
        KinConfig.from_toml(p)
    with pytest.raises(ValueError, match="T_hat_c2w"):
        KinematicEstimator(SimpleNamespace(K=np.eye(3), T_hat_c2w=np.eye(3)))


def test_kin_refines_a_noisy_encoder_pose_on_the_landmarks(walk):
    cam = _camera(walk)
    R_w2c = cam.T_hat_c2w[:3, :3].T
    rng = np.random.default_rng(4)
    poses = _poses(walk, cam)
    bias = rot.axis_angle_to_quat(rng.normal(0, 0.15, (23, 3)))  # a 0.15 rad error on every joint

    def run(iters):
        kin = KinematicEstimator(cam, KinConfig(**RAW, encoder_ik_iterations=iters))
        err = []
        for t, p in enumerate(poses):
            root_cam = R_w2c @ rot.quat_to_mat(walk.root_quat[t])
            enc = EncoderPose(rot.quat_to_6d(rot.mat_to_quat(root_cam)),
                              rot.quat_to_6d(rot.quat_mul(walk.local_quat[t], bias)))
            f = kin.update(p, t / 30.0, encoder_out=enc)
            err.append(np.linalg.norm(f.site_pos - walk.site_pos[t], axis=-1).mean())
        return 1000 * np.mean(err)

    raw, refined = run(0), run(3)
    assert refined < 0.6 * raw, (raw, refined)


def test_kin_encoder_and_benchmark_import_no_torch():
    import subprocess
    import sys

    code = ("import sys; import physhmr.runtime.kin, physhmr.runtime.encoder, physhmr.runtime.synthetic_view, "
            "physhmr.training.synthetic, physhmr.training.bench_quality; print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
