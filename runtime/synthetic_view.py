"""What a camera sees of the humanoid: virtual cameras and BlazePose-shaped keypoints from site positions.

One implementation shared by the runtime's :class:`~physhmr.runtime.sources.SyntheticSource`, the
training's synthetic observation streams (``training/synthetic.py``, which adds the noise model)
and the quality benchmark.  No torch here.

Conventions: camera axes are OpenCV's (x right, y down, z forward), the world is Z-up with the
floor at z = 0, ``T_c2w`` (4 x 4) maps camera to world coordinates (``runtime/camera.py``).

BlazePose gives 33 landmarks; the humanoid carries 19 of them as sites (``sim.skeleton.SITE_NAMES``,
BlazePose indices ``SITE_BLAZEPOSE``).  The other 14 (eyes, mouth, fingers) are filled from the
nearest site (eyes and mouth from the nose, fingers from the wrist) so arrays have BlazePose's
shape; nothing in the project reads them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from physhmr.sim import skeleton as sk
from physhmr.sim.rays import project_points

NUM_LANDMARKS = 33
# BlazePose index -> index into the 19 sites that stands in for it
_LANDMARK_FROM_SITE = np.empty(NUM_LANDMARKS, np.int64)
_SITE_OF = {int(b): i for i, b in enumerate(sk.SITE_BLAZEPOSE)}
for _i in range(NUM_LANDMARKS):
    if _i in _SITE_OF:
        _LANDMARK_FROM_SITE[_i] = _SITE_OF[_i]
    elif _i <= 10:  # eyes, mouth
        _LANDMARK_FROM_SITE[_i] = _SITE_OF[0]
    else:  # 17..22 fingers: odd left, even right -> that side's wrist (15 / 16)
        _LANDMARK_FROM_SITE[_i] = _SITE_OF[15 if _i % 2 == 1 else 16]
LANDMARK_FROM_SITE = _LANDMARK_FROM_SITE
LEFT_HIP, RIGHT_HIP = sk.SITE_INDEX["left_hip"], sk.SITE_INDEX["right_hip"]


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_c2w (4 x 4) of a camera at ``eye`` looking at ``target``, no roll (OpenCV axes)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError(f"look_at: eye {eye} and target {target} coincide")
    z /= n
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("look_at: viewing direction is parallel to up (camera looks straight up or down)")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def camera_from_placement(distance: float, height: float, yaw: float, tilt_deg: float,
                          target_xy=(0.0, 0.0), roll_deg: float = 0.0) -> np.ndarray:
    """T_c2w of a camera ``distance`` m from ``target_xy`` (horizontally), ``height`` m above the floor,
    at azimuth ``yaw`` (radians; 0 = on the +x side), pitched down by ``tilt_deg`` (negative: up),
    rolled by ``roll_deg`` about its optical axis."""
    tx, ty = float(target_xy[0]), float(target_xy[1])
    eye = np.array([tx + distance * math.cos(yaw), ty + distance * math.sin(yaw), height])
    fwd_h = np.array([-math.cos(yaw), -math.sin(yaw), 0.0])  # towards the target, horizontal
    t = math.radians(tilt_deg)
    fwd = math.cos(t) * fwd_h + np.array([0.0, 0.0, -math.sin(t)])
    T = look_at(eye, eye + fwd)
    if roll_deg:
        r = math.radians(roll_deg)
        c, s = math.cos(r), math.sin(r)
        T[:3, :3] = T[:3, :3] @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return T


def intrinsics_matrix(width: int, height: int, hfov_deg: float) -> np.ndarray:
    """K of square pixels, centred principal point, horizontal field of view (as ``intrinsics_from_fov``)."""
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


@dataclass
class KeypointView:
    """BlazePose-shaped observations of a site trajectory through one camera (T frames).

    landmarks_px (T, 33, 2), confidence (T, 33), world (T, 33, 3) hip-centred camera-aligned metres,
    box (T, 4) x0 y0 x1 y1 of the landmarks, in_view (T, 33) bool, depth (T, 33) camera z.
    """

    landmarks_px: np.ndarray
    confidence: np.ndarray
    world: np.ndarray
    box: np.ndarray
    in_view: np.ndarray
    depth: np.ndarray


def view_sites(site_pos: np.ndarray, K: np.ndarray, T_c2w: np.ndarray, size: tuple[int, int],
               world_scale: float | np.ndarray = 1.0) -> KeypointView:
    """Project sites (T, 19, 3) (``sim.skeleton.SITE_NAMES`` order) through K, T_c2w (each (3,3)/(4,4) or
    per frame (T,3,3)/(T,4,4)); world landmarks are the sites hip-centred in the camera's axes times
    ``world_scale`` (BlazePose's own size estimate of the person)."""
    sp = np.asarray(site_pos, float)
    if sp.ndim != 3 or sp.shape[1:] != (len(sk.SITE_NAMES), 3):
        raise ValueError(f"view_sites: site_pos must be (T, {len(sk.SITE_NAMES)}, 3), got {sp.shape}")
    T_c2w = np.asarray(T_c2w, float)
    px, depth = project_points(sp, K, T_c2w)
    w, h = size
    inside = (depth > 1e-3) & (px[..., 0] >= 0) & (px[..., 0] <= w - 1) & (px[..., 1] >= 0) & (px[..., 1] <= h - 1)
    hip = 0.5 * (sp[:, LEFT_HIP] + sp[:, RIGHT_HIP])
    R = T_c2w[..., :3, :3]
    rel = sp - hip[:, None]
    world = rel @ R if R.ndim == 2 else np.einsum("tsi,tij->tsj", rel, R)  # R^T rel as rows
    world = world * np.asarray(world_scale, float).reshape(-1, 1, 1)
    idx = LANDMARK_FROM_SITE
    lpx, lw, lin, ld = px[:, idx], world[:, idx], inside[:, idx], depth[:, idx]
    conf = np.where(lin, 0.99, 0.05)
    box = np.concatenate([px.min(1), px.max(1)], axis=-1)
    return KeypointView(lpx, conf, lw, box, lin, ld)
