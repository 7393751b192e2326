"""Rendering outputs: offscreen avatar render, the ``--out`` overlay video, the passive viewer.

The overlay frame is the input frame (2D keypoints as white dots, the simulated keypoint sites
reprojected through the camera model as coloured crosses, a status line) beside an offscreen
MuJoCo render of the avatar (tracking camera, shadows and reflections off).  Offscreen rendering
needs ``MUJOCO_GL=egl`` or ``osmesa`` set before mujoco is first imported (the CLI sets egl).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from physhmr.runtime.pose import SKELETON_EDGES
from physhmr.sim.rays import project_points


class RenderError(RuntimeError):
    """Offscreen rendering or video writing is unavailable (the message says how to fix it)."""


class AvatarRenderer:
    """Offscreen render of a humanoid MjData with a camera following the pelvis."""

    def __init__(self, model, width: int = 480, height: int = 480, distance: float = 3.2,
                 azimuth: float = 160.0, elevation: float = -12.0):
        import mujoco
        self.mujoco = mujoco
        self.model = model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        model.vis.headlight.ambient[:] = 0.45
        model.vis.headlight.diffuse[:] = 0.6
        try:
            self.renderer = mujoco.Renderer(model, height, width)
        except Exception as exc:  # several exception types when no GL context can be made
            raise RenderError(f"offscreen rendering unavailable with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: "
                              f"{exc}; set MUJOCO_GL=egl or osmesa (apt-get install libegl1 libosmesa6)") from None
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.distance, self.cam.azimuth, self.cam.elevation = distance, azimuth, elevation
        self.opt = mujoco.MjvOption()
        self.size = (width, height)

    def render(self, data) -> np.ndarray:
        """BGR uint8 (H, W, 3)."""
        mj = self.mujoco
        self.cam.lookat[:] = [data.qpos[0], data.qpos[1], 0.85]
        self.renderer.update_scene(data, camera=self.cam, scene_option=self.opt)
        self.renderer.scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        return np.ascontiguousarray(self.renderer.render()[:, :, ::-1])

    def close(self) -> None:
        self.renderer.close()


def draw_input(image: np.ndarray, keypoints_px: np.ndarray | None, conf: np.ndarray | None,
               sites_world: np.ndarray | None, K: np.ndarray | None, T_c2w: np.ndarray | None,
               status: str = "", min_conf: float = 0.5) -> np.ndarray:
    """The input frame with the 2D keypoints and the reprojected simulated sites."""
    out = image.copy()
    if keypoints_px is not None and conf is not None:
        p = np.round(np.asarray(keypoints_px, np.float64) * 16).astype(np.int64)
        ok = np.asarray(conf) >= min_conf
        for a, b in SKELETON_EDGES:
            if ok[a] and ok[b]:
                cv2.line(out, tuple(map(int, p[a])), tuple(map(int, p[b])), (200, 200, 200), 1, cv2.LINE_AA, shift=4)
        for i in np.nonzero(ok)[0]:
            cv2.circle(out, tuple(map(int, p[i])), 3 * 16, (255, 255, 255), -1, cv2.LINE_AA, shift=4)
    if sites_world is not None and K is not None and T_c2w is not None and np.all(np.isfinite(T_c2w)):
        px, depth = project_points(np.asarray(sites_world, np.float64), K, T_c2w)
        for (u, v), z in zip(px, depth):
            if z > 1e-3 and np.isfinite(u) and np.isfinite(v) and -1e4 < u < 1e4 and -1e4 < v < 1e4:
                c = (int(round(u)), int(round(v)))
                cv2.drawMarker(out, c, (0, 220, 255), cv2.MARKER_CROSS, 9, 2, cv2.LINE_AA)
    if status:
        cv2.putText(out, status, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, status, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def side_by_side(left: np.ndarray, right: np.ndarray | None, height: int) -> np.ndarray:
    """Both images scaled to ``height`` and concatenated (right may be None: left only)."""
    def fit(img):
        h, w = img.shape[:2]
        if h == height:
            return img
        return cv2.resize(img, (max(1, int(round(w * height / h))), height), interpolation=cv2.INTER_AREA)
    parts = [fit(left)] + ([fit(right)] if right is not None else [])
    return np.concatenate(parts, axis=1)


class VideoOut:
    """cv2.VideoWriter opened on the first frame ('mp4v' for .mp4, 'MJPG' for .avi)."""

    def __init__(self, path: str | Path, fps: float):
        self.path = Path(path)
        if self.path.suffix.lower() not in (".mp4", ".avi"):
            raise RenderError(f"{self.path}: overlay video must end in .mp4 or .avi")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self.writer = None
        self.size = None
        self.frames = 0

    def write(self, img: np.ndarray) -> None:
        if self.writer is None:
            self.size = (img.shape[1], img.shape[0])
            fourcc = "MJPG" if self.path.suffix.lower() == ".avi" else "mp4v"
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*fourcc), self.fps, self.size)
            if not self.writer.isOpened():
                raise RenderError(f"{self.path}: OpenCV cannot open a {fourcc!r} video writer")
        if (img.shape[1], img.shape[0]) != self.size:
            img = cv2.resize(img, self.size)
        self.writer.write(img)
        self.frames += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None


def display_available() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
