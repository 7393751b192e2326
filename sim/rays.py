"""Pixel-as-ray geometry (PhysHMR eqs. 1-4), one implementation for numpy and torch.

A 2D keypoint (u, v) with intrinsics K and camera-to-world transform T̂_c2w (4 x 4, OpenCV camera
axes: x right, y down, z forward; world Z-up) defines a ray

    o = t_c2w,   d = R_c2w K^-1 (u, v, 1)^T / |.|                              (eqs. 1-2)

and the humanoid's keypoint site p gets the perpendicular displacement to its ray

    delta = (o + ((p - o) . d) d) - p        (from the site to the ray's nearest point)  (eq. 3)

expressed in the humanoid's heading frame (the root's yaw only) and followed by the keypoint
confidence:  obs = [R_heading^T delta, conf]                                    (eq. 4)

Every function takes arrays from one namespace, numpy or torch, and returns the same kind; the
namespace is chosen from the arguments (torch is never imported here). Shapes broadcast: a leading
batch (environments) and the joint axis J in front of the last one, e.g. keypoints (B, J, 2),
K (3, 3) or (B, 3, 3), T_c2w (4, 4) or (B, 4, 4), sites (B, J, 3), root_quat (B, 4) as (w, x, y, z).
"""

from __future__ import annotations

import sys
from types import SimpleNamespace
from typing import Any

import numpy as np

Array = Any


def namespace(*arrays: Array) -> SimpleNamespace:
    """The array functions this module needs, for numpy or torch arrays (mixed → error)."""
    is_torch = [type(a).__module__.startswith("torch") for a in arrays if a is not None]
    if any(is_torch):
        if not all(is_torch):
            raise TypeError("sim.rays: mix of torch tensors and non-torch arrays; pass one kind")
        torch = sys.modules["torch"]
        return SimpleNamespace(
            stack=lambda xs, axis: torch.stack(xs, dim=axis),
            concat=lambda xs, axis: torch.cat(xs, dim=axis),
            atan2=torch.atan2, cos=torch.cos, sin=torch.sin, sqrt=torch.sqrt,
            inv=torch.linalg.inv, zeros_like=torch.zeros_like, ones_like=torch.ones_like,
        )
    return SimpleNamespace(
        stack=lambda xs, axis: np.stack(xs, axis=axis),
        concat=lambda xs, axis: np.concatenate(xs, axis=axis),
        atan2=np.arctan2, cos=np.cos, sin=np.sin, sqrt=np.sqrt,
        inv=np.linalg.inv, zeros_like=np.zeros_like, ones_like=np.ones_like,
    )


def _as_array(x: Array, like: Array) -> Array:
    """Numpy inputs stay numpy (float64 unless already floating); torch is left to the caller."""
    if type(like).__module__.startswith("torch"):
        return x
    x = np.asarray(x)
    return x if np.issubdtype(x.dtype, np.floating) else x.astype(np.float64)


def ray_directions(keypoints_px: Array, K: Array, T_c2w: Array) -> tuple[Array, Array]:
    """World ray origins (..., 1, 3) and unit directions (..., J, 3) of pixel keypoints (..., J, 2)."""
    xp = namespace(keypoints_px, K, T_c2w)
    kp, K, T = (_as_array(a, keypoints_px) for a in (keypoints_px, K, T_c2w))
    ones = xp.ones_like(kp[..., :1])
    pix = xp.concat([kp, ones], -1)  # (..., J, 3)
    k_inv = xp.inv(K)  # (..., 3, 3)
    r = T[..., :3, :3]
    cam = pix @ _mT(k_inv)  # K^-1 p for every joint, as rows
    world = cam @ _mT(r)
    d = world / xp.sqrt((world * world).sum(-1))[..., None]
    o = T[..., None, :3, 3]
    return o, d


def _mT(m: Array) -> Array:
    """Transpose of the last two axes, numpy or torch."""
    return m.swapaxes(-1, -2) if isinstance(m, np.ndarray) else m.transpose(-1, -2)


def heading_yaw(root_quat: Array) -> Array:
    """Yaw (radians) of the root's +x axis on the floor; root_quat (..., 4) as (w, x, y, z)."""
    xp = namespace(root_quat)
    q = _as_array(root_quat, root_quat)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    fwd_x = 1 - 2 * (y * y + z * z)
    fwd_y = 2 * (x * y + w * z)
    return xp.atan2(fwd_y, fwd_x)


def to_heading_frame(vectors: Array, root_quat: Array) -> Array:
    """Rotate world vectors (..., J, 3) by the inverse root yaw (root_quat (..., 4))."""
    xp = namespace(vectors, root_quat)
    yaw = heading_yaw(root_quat)[..., None]
    c, s = xp.cos(yaw), xp.sin(yaw)
    vx, vy, vz = vectors[..., 0], vectors[..., 1], vectors[..., 2]
    return xp.stack([c * vx + s * vy, -s * vx + c * vy, vz], -1)


def ray_displacements(keypoints_px: Array, confidence: Array, K: Array, T_c2w: Array,
                      site_pos: Array, root_quat: Array) -> Array:
    """PhysHMR ray observation (..., J, 4): heading-frame displacement site → ray, then confidence.

    keypoints_px (..., J, 2) pixels; confidence (..., J); K (..., 3, 3); T_c2w (..., 4, 4) already
    scale-corrected (T̂_c2w); site_pos (..., J, 3) world positions of the humanoid's keypoint sites;
    root_quat (..., 4) the root orientation (w, x, y, z).
    """
    xp = namespace(keypoints_px, confidence, K, T_c2w, site_pos, root_quat)
    p = _as_array(site_pos, site_pos)
    o, d = ray_directions(keypoints_px, K, T_c2w)
    rel = p - o
    along = (rel * d).sum(-1)[..., None]
    delta = along * d - rel  # (o + along d) - p
    local = to_heading_frame(delta, root_quat)
    conf = _as_array(confidence, confidence)[..., None]
    return xp.concat([local, conf + xp.zeros_like(local[..., :1])], -1)


def project_points(points_world: Array, K: Array, T_c2w: Array) -> tuple[Array, Array]:
    """Pixels (..., N, 2) and camera depth (..., N) of world points (..., N, 3)."""
    xp = namespace(points_world, K, T_c2w)
    p, K, T = (_as_array(a, points_world) for a in (points_world, K, T_c2w))
    r = T[..., :3, :3]
    t = T[..., None, :3, 3]
    cam = (p - t) @ r  # R^T (p - t) as rows
    z = cam[..., 2]
    uvw = cam @ _mT(K)
    return xp.stack([uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]], -1), z


def split_ray_obs(obs: Array) -> tuple[Array, Array]:
    """(..., J, 4) from :func:`ray_displacements` → the student's "rays" (..., 3 J, site-major xyz)
    and "ray_conf" (..., J) fields (sim.obs_spec order)."""
    rays = obs[..., :3]
    return rays.reshape(tuple(rays.shape[:-2]) + (rays.shape[-2] * 3,)), obs[..., 3]


def ray_keypoints_from_blazepose(landmarks_px: Array, confidence: Array) -> tuple[Array, Array]:
    """The 12 ray keypoints (``skeleton.RAY_SITE_NAMES`` order) from BlazePose's 33 landmarks.

    landmarks_px (..., 33, 2), confidence (..., 33) → (..., 12, 2), (..., 12).
    """
    from physhmr.sim.skeleton import RAY_SITE_BLAZEPOSE

    if landmarks_px.shape[-2:] != (33, 2) or confidence.shape[-1:] != (33,):
        raise ValueError(f"expected BlazePose landmarks (..., 33, 2) and confidence (..., 33), got "
                         f"{tuple(landmarks_px.shape)} and {tuple(confidence.shape)}")
    idx = [int(i) for i in RAY_SITE_BLAZEPOSE]
    return landmarks_px[..., idx, :], confidence[..., idx]
