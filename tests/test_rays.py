"""Pixel-as-ray geometry: zero on the ray, offsets across it, yaw invariance, numpy == torch."""

from __future__ import annotations

import numpy as np
import pytest

from physhmr.runtime.synthetic_view import look_at
from physhmr.sim import rotations as rot
from physhmr.sim.rays import heading_yaw, project_points, ray_directions, ray_displacements


def intrinsics(f=600.0, w=640, h=480) -> np.ndarray:
    return np.array([[f, 0, (w - 1) / 2], [0, f * 1.01, (h - 1) / 2 + 3], [0, 0, 1]])


def scene(rng, batch=5, joints=12):
    """Cameras around people standing near the origin, random root orientations."""
    T = np.stack([look_at([3 * np.cos(a), 3 * np.sin(a), 1.2 + 0.3 * rng.standard_normal()],
                          [0, 0, 0.9]) for a in rng.uniform(0, 2 * np.pi, batch)])
    sites = rng.normal([0, 0, 0.9], [0.25, 0.25, 0.5], (batch, joints, 3))
    quat = rot.normalize(rng.standard_normal((batch, 4)))
    conf = rng.uniform(0, 1, (batch, joints))
    return intrinsics(), T, sites, quat, conf


def test_projected_sites_give_zero_and_conf_is_appended():
    rng = np.random.default_rng(0)
    K, T, sites, quat, conf = scene(rng)
    px, depth = project_points(sites, K, T)
    assert np.all(depth > 0)
    obs = ray_displacements(px, conf, K, T, sites, quat)
    assert obs.shape == (5, 12, 4)
    np.testing.assert_allclose(obs[..., :3], 0.0, atol=1e-9)
    np.testing.assert_array_equal(obs[..., 3], conf)


def test_moving_along_the_ray_stays_zero_across_gives_the_offset():
    rng = np.random.default_rng(1)
    K, T, sites, quat, conf = scene(rng)
    px, _ = project_points(sites, K, T)
    o, d = ray_directions(px, K, T)
    along = sites + rng.uniform(-0.8, 0.8, sites.shape[:-1] + (1,)) * d
    np.testing.assert_allclose(ray_displacements(px, conf, K, T, along, quat)[..., :3], 0.0, atol=1e-9)
    # a perpendicular offset v: the displacement from the moved site back to its ray is -v,
    # rotated into the heading frame
    v = np.cross(d, rng.standard_normal(d.shape))
    v *= 0.1 / np.linalg.norm(v, axis=-1, keepdims=True)
    got = ray_displacements(px, conf, K, T, sites + v, quat)[..., :3]
    yaw = rot.heading_angle(quat)
    expect = rot.quat_rotate(rot.quat_from_axis("z", -yaw)[:, None, :].repeat(12, 1), -v)
    np.testing.assert_allclose(got, expect, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 0.1, atol=1e-9)
    assert np.abs(got[..., 2]).max() > 1e-3  # heading frame keeps the vertical component


def test_invariant_under_yaw_of_world_and_heading():
    rng = np.random.default_rng(2)
    K, T, sites, quat, conf = scene(rng)
    px, _ = project_points(sites, K, T)
    moved = sites + rng.normal(0, 0.05, sites.shape)  # off the rays
    base = ray_displacements(px, conf, K, T, moved, quat)
    for phi in (0.7, -2.1, np.pi):
        qz = rot.quat_from_axis("z", np.array(phi))
        Rz = rot.quat_to_mat(qz)
        T2 = T.copy()
        T2[:, :3, :3] = Rz @ T[:, :3, :3]
        T2[:, :3, 3] = T[:, :3, 3] @ Rz.T
        moved2 = moved @ Rz.T
        quat2 = rot.quat_mul(np.broadcast_to(qz, quat.shape), quat)
        np.testing.assert_allclose(ray_displacements(px, conf, K, T2, moved2, quat2), base, atol=1e-9)


def test_heading_yaw_matches_rotations_module():
    q = rot.normalize(np.random.default_rng(3).standard_normal((100, 4)))
    np.testing.assert_allclose(heading_yaw(q), rot.heading_angle(q), atol=1e-12)


def test_batched_equals_per_environment():
    rng = np.random.default_rng(4)
    K, T, sites, quat, conf = scene(rng, batch=4)
    px, _ = project_points(sites + 0.03, K, T)
    Kb = np.stack([intrinsics(f) for f in (500, 600, 700, 800)])
    batched = ray_displacements(px, conf, Kb, T, sites, quat)
    for b in range(4):
        one = ray_displacements(px[b], conf[b], Kb[b], T[b], sites[b], quat[b])
        np.testing.assert_allclose(batched[b], one, atol=1e-12)


def test_torch_equals_numpy():
    torch = pytest.importorskip("torch", reason="torch (training extra) not installed")
    rng = np.random.default_rng(5)
    K, T, sites, quat, conf = scene(rng, batch=8)
    px, _ = project_points(sites + rng.normal(0, 0.05, sites.shape), K, T)
    ref = ray_displacements(px, conf, K, T, sites, quat)
    t = [torch.as_tensor(a) for a in (px, conf, K, T, sites, quat)]
    got = ray_displacements(*t)
    assert isinstance(got, torch.Tensor) and got.shape == (8, 12, 4)
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-10)
    got32 = ray_displacements(*[a.float() for a in t])
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.numpy(), ref, atol=1e-4)
    uv_t, _ = project_points(t[4], t[2], t[3])
    np.testing.assert_allclose(uv_t.numpy(), project_points(sites, K, T)[0], atol=1e-9)


def test_mixed_array_kinds_are_refused():
    torch = pytest.importorskip("torch", reason="torch (training extra) not installed")
    rng = np.random.default_rng(6)
    K, T, sites, quat, conf = scene(rng)
    px, _ = project_points(sites, K, T)
    with pytest.raises(TypeError, match="mix of torch"):
        ray_displacements(torch.as_tensor(px), conf, K, T, sites, quat)


def test_split_matches_obs_spec_fields():
    from physhmr.sim import obs_spec, skeleton
    from physhmr.sim.rays import split_ray_obs

    rng = np.random.default_rng(8)
    nr = len(skeleton.RAY_SITE_NAMES)
    K, T, sites, quat, conf = scene(rng, batch=3, joints=nr)
    px, _ = project_points(sites + 0.02, K, T)
    obs = ray_displacements(px, conf, K, T, sites, quat)
    rays, rc = split_ray_obs(obs)
    sizes = {f.name: f.size for f in obs_spec.STUDENT.fields}
    assert rays.shape == (3, sizes["rays"]) and rc.shape == (3, sizes["ray_conf"])
    np.testing.assert_array_equal(rays[:, 3:6], obs[:, 1, :3])  # site-major
    np.testing.assert_array_equal(rc, conf)


def test_ray_keypoints_from_blazepose_picks_the_12_sites():
    from physhmr.runtime.pose import LANDMARK_INDEX
    from physhmr.sim import skeleton
    from physhmr.sim.rays import ray_keypoints_from_blazepose

    lm = np.arange(33 * 2, dtype=float).reshape(1, 33, 2)
    conf = np.arange(33, dtype=float)[None] / 33
    kp, c = ray_keypoints_from_blazepose(lm, conf)
    assert kp.shape == (1, 12, 2) and c.shape == (1, 12)
    for j, name in enumerate(skeleton.RAY_SITE_NAMES):
        np.testing.assert_array_equal(kp[0, j], lm[0, LANDMARK_INDEX[name]])
        assert c[0, j] == conf[0, LANDMARK_INDEX[name]]
    with pytest.raises(ValueError, match=r"\(\.\.\., 33, 2\)"):
        ray_keypoints_from_blazepose(np.zeros((17, 2)), np.zeros(17))
