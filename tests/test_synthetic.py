"""training/synthetic.py and training/noise_model.py: cameras, projection, noise, the runtime's estimators."""

from __future__ import annotations

import math

import numpy as np
import pytest

from physhmr.runtime import synthetic_view as sv
from physhmr.runtime.sources import SyntheticSource, VirtualCamera
from physhmr.sim import procedural
from physhmr.sim import skeleton as sk
from physhmr.training import synthetic as S
from physhmr.training.noise_model import NoiseModel, ar1, residual, sg_residual


@pytest.fixture(scope="module")
def walk():
    return procedural.walk(3.0)


def test_runtime_synthetic_source_and_training_views_agree(walk):
    K = sv.intrinsics_matrix(640, 480, 70.0)
    T = sv.camera_from_placement(5.0, 1.2, 0.5, 5.0, walk.root_pos[45, :2])
    src = SyntheticSource(walk.site_pos, sk.SITE_NAMES, VirtualCamera(K, T, (640, 480)))
    v = sv.view_sites(walk.site_pos, K, T, (640, 480))
    assert np.abs(src.keypoints - v.landmarks_px[:, sk.SITE_BLAZEPOSE]).max() < 1e-9
    assert np.array_equal(src.visible, v.in_view[:, sk.SITE_BLAZEPOSE])


def test_world_landmarks_are_hip_centred_and_camera_aligned(walk):
    K = sv.intrinsics_matrix(640, 480, 70.0)
    T = sv.camera_from_placement(4.0, 2.0, -1.0, 15.0, walk.root_pos[0, :2])
    v = sv.view_sites(walk.site_pos, K, T, (640, 480), world_scale=1.1)
    w = v.world[:, sk.SITE_BLAZEPOSE]
    hips = w[:, [sk.SITE_INDEX["left_hip"], sk.SITE_INDEX["right_hip"]]].mean(1)
    assert np.abs(hips).max() < 1e-12
    # camera-aligned: the same vectors as the sites' relative positions rotated into the camera
    rel = walk.site_pos[:, 5] - walk.site_pos[:, 0]
    assert np.allclose(1.1 * rel @ T[:3, :3], w[:, 5] - w[:, 0])


def test_camera_placement_and_look_at():
    T = sv.camera_from_placement(3.0, 1.5, 0.0, 20.0)
    assert np.allclose(T[:3, 3], [3.0, 0.0, 1.5])
    fwd = T[:3, 2]
    assert math.degrees(math.asin(-fwd[2])) == pytest.approx(20.0)  # pitched down 20°
    assert fwd[0] < 0  # looking back at the origin
    with pytest.raises(ValueError, match="straight up or down"):
        sv.look_at([0, 0, 2], [0, 0, 0])


def test_sampled_cameras_follow_the_distribution():
    rng = np.random.default_rng(0)
    d = S.CameraDistribution()
    for _ in range(40):
        hfov, size, Ts, p = S.sample_camera(rng, d, np.zeros(2), 10, 30.0)
        assert 50 <= hfov <= 90 and 0.5 <= p["height"] <= 2.5 and 2.0 <= p["distance"]
        assert -25 <= p["tilt"] <= 25 and size in S.IMAGE_SIZES
        if not p["moving"]:
            assert np.allclose(Ts[0], Ts[-1])


def test_self_occlusion_hides_the_far_side():
    clip = procedural.stand(0.2)
    # a camera on the humanoid's right (-y), at knee height: the left knee is behind the right leg,
    # the right hip behind the hanging right forearm; the right knee and the nose are in plain view
    cam = np.repeat([[0.0, -4.0, 0.5]], len(clip), 0)
    occ = S.self_occlusion(clip.body_pos, clip.site_pos, cam)
    assert occ[:, sk.SITE_INDEX["left_knee"]].all()
    assert occ[:, sk.SITE_INDEX["right_hip"]].all()
    assert not occ[:, sk.SITE_INDEX["right_knee"]].any()
    assert not occ[:, sk.SITE_INDEX["nose"]].any()
    # from the front the knees, the nose and the shoulders are visible
    front = S.self_occlusion(clip.body_pos, clip.site_pos, np.repeat([[4.0, 0.0, 1.0]], len(clip), 0))
    assert not front[:, [sk.SITE_INDEX[n] for n in ("left_knee", "right_knee", "nose", "left_shoulder")]].any()


def test_noise_free_stream_is_exact_and_the_camera_estimate_is_close(walk):
    rng = np.random.default_rng(5)
    cams = S.CameraDistribution(hfov_deg=(60.0, 60.0), moving_fraction=0.0)  # the FOV guess is right
    st = S.make_stream(walk, rng, cams, S.Noise(enabled=False))
    v = sv.view_sites(walk.site_pos, st.K_true, st.T_c2w_true, st.image_size)
    assert np.abs(st.landmarks_px - v.landmarks_px).max() < 1e-9
    assert st.found.all() and st.received.all() and st.delay == 0
    assert np.linalg.norm(st.T_hat_c2w[:3, 3] - st.T_c2w_true[0, :3, 3]) < 0.1  # m
    c = (np.trace(st.T_hat_c2w[:3, :3].T @ st.T_c2w_true[0, :3, :3]) - 1) / 2
    assert math.degrees(math.acos(min(1.0, c))) < 1.5
    x = st.encoder_inputs()
    assert x.shape == (len(walk), 119) and np.isfinite(x).all()


def test_noisy_stream_has_drops_dropout_and_delay():
    clip = procedural.walk(6.0)
    rng = np.random.default_rng(2)
    nm = NoiseModel(dropout_rate=0.05, swap_rate=0.0)
    st = S.make_stream(clip, rng, noise=S.Noise(model=nm))
    assert 0.88 < st.received.mean() < 0.995  # 5 % drops
    assert (~st.found).any() and st.delay in (1, 2)
    gaps = st.dt[st.received][1:] * 30
    assert np.all(np.isclose(gaps, np.round(gaps))) and gaps.max() >= 2
    assert (st.confidence[~st.found] == 0).all()


def test_noise_model_toml_round_trip_and_errors(tmp_path):
    nm = NoiseModel(dynamic_jitter=0.01, measured={"x": 1.0})
    p = nm.save(tmp_path / "n.toml")
    back = NoiseModel.load(p)
    assert back.dynamic_jitter == pytest.approx(0.01) and back.measured == {"x": 1.0}
    p.write_text(p.read_text().replace("dynamic_jitter", "dynamic_jiter"))
    with pytest.raises(ValueError, match="dynamic_jiter"):
        NoiseModel.load(p)
    with pytest.raises(ValueError, match="jitter_rho"):
        NoiseModel(jitter_rho=1.5).validate()


def test_residual_filters_remove_smooth_motion_and_keep_noise():
    t = np.arange(200)[:, None] / 30.0
    smooth = 0.3 * t ** 3 - t ** 2 + 2 * t
    assert np.abs(sg_residual(smooth)).max() < 1e-9
    assert np.abs(residual(2 * t)).max() < 1e-12
    n = ar1(np.random.default_rng(0), (20000, 1), 0.0)
    assert n.std() == pytest.approx(1.0, rel=0.03)
    assert residual(n).var() == pytest.approx(1.5, rel=0.05)  # 1.5 - 2 rho + rho^2 / 2 at rho = 0


def test_confidence_sampling_keeps_the_histogram():
    nm = NoiseModel()
    c = nm.sample_confidence(np.random.default_rng(0), (4000, 19))
    q = np.quantile(c, [0.25, 0.5, 0.75])
    want = np.interp([0.25, 0.5, 0.75], np.linspace(0, 1, 21), nm.confidence_quantiles)
    assert np.abs(q - want).max() < 0.05
    occ = np.ones((100, 19), bool)
    assert nm.sample_confidence(np.random.default_rng(1), (100, 19), occ).max() <= nm.occluded_confidence_max
