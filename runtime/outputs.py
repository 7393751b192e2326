"""The loop's outputs, opened and closed together: recording, telemetry, VMC stream, rig, overlay
video, avatar render and passive viewer.  Rendering is the lowest priority: in real time it runs
only when the tick has slack and is otherwise dropped (counted); the overlay then reuses the last
avatar image so the video keeps its timing.  Closing never raises and always puts a rig in its
safe state (torque off / damping) and closes the recording."""

from __future__ import annotations

import logging
import time

import numpy as np

from physhmr.runtime import recording as recmod
from physhmr.runtime.telemetry import TelemetryWriter
from physhmr.sim import skeleton as sk
from physhmr.sim.humanoid import HINGE_QPOS

log = logging.getLogger("physhmr.runtime")


class Outputs:
    def __init__(self, pipe, cfg, rig=None):
        from physhmr.runtime.pipeline import PipelineError
        self.pipe, self.cfg, self.rig = pipe, cfg, rig
        self.recorder = self.telemetry = self.vmc = self.video = self.avatar = self.viewer = None
        self.drops_render = 0
        self.render_ms = 0.0
        self.avatar_img = None
        self.render_error = ""
        model = pipe.sim.model
        try:
            if cfg.record:
                meta = {"source": pipe.opened.description, "mode": pipe.mode, "kin": pipe.kin_name,
                        "timing": "realtime" if cfg.realtime else "replay",
                        "student": str(pipe.student.bundle.folder) if pipe.student else None,
                        "teacher": str(pipe.teacher.bundle.folder) if pipe.teacher else None,
                        "mirror": cfg.mirror, "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
                self.recorder = recmod.Recorder(cfg.record, meta, pipe.fps, background=cfg.realtime)
            if cfg.telemetry:
                self.telemetry = TelemetryWriter(cfg.telemetry)
            if cfg.vmc:
                from physhmr.runtime.vmc import VmcSender
                self.vmc = VmcSender.from_spec(cfg.vmc)
            if cfg.out:
                from physhmr.runtime.render import VideoOut
                self.video = VideoOut(cfg.out, pipe.fps)
            if (cfg.out and cfg.render_avatar) or cfg.view:
                import mujoco
                self.render_data = mujoco.MjData(model)
            if cfg.out and cfg.render_avatar:
                from physhmr.runtime import render
                try:
                    self.avatar = render.AvatarRenderer(model, cfg.render_height, cfg.render_height)
                except render.RenderError as exc:  # no GL here: the overlay still shows the input side
                    log.warning("%s; the overlay shows the input and reprojected sites only", exc)
                    self.render_error = str(exc)
            if cfg.view:
                from physhmr.runtime.render import display_available
                if display_available():
                    import mujoco.viewer
                    self.viewer = mujoco.viewer.launch_passive(model, self.render_data)
                else:
                    log.warning("--view: no display (DISPLAY/WAYLAND_DISPLAY unset); use --out for an offscreen overlay")
        except (OSError, ValueError, RuntimeError) as exc:
            self.close()
            raise PipelineError(str(exc)) from None

    def command(self, qpos, bpos, bquat, person, flags) -> None:
        """The tick's pose to what acts on it (rig, VMC stream): right after the sim step, before bookkeeping."""
        t = self.pipe._tick_index * self.pipe.dt
        if self.vmc is not None:
            self.vmc.send(bpos, bquat, t)
        if self.rig is not None:
            from physhmr.drivers.retarget import HumanoidFrame
            self.rig.update(HumanoidFrame(qpos[HINGE_QPOS], bpos, bquat, t, holding=not person,
                                          resetting=bool(flags & (recmod.FLAG_RESET | recmod.FLAG_BLENDING))))

    def tick(self, frame, pose, cam, kin, qpos, bpos, bquat, sites, person, flags, mode_code, fresh) -> None:
        """Recording (after :meth:`command`)."""
        if self.recorder is not None:
            nan = np.nan
            self.recorder.append(
                tick=self.pipe._tick_index, frame_index=frame.index, frame_time=frame.timestamp, new_frame=fresh,
                qpos=qpos, body_pos=bpos, body_quat=bquat, site_pos=sites, pose_found=pose.found,
                keypoints_px=pose.landmarks_px, keypoints_conf=pose.confidence, keypoints_world=pose.world,
                person=person, kin_root_pos=kin.root_pos if kin else np.full(3, nan),
                kin_root_quat=kin.root_quat if kin else np.full(4, nan),
                kin_hinges=kin.hinges if kin else np.full(sk.NUM_HINGES, nan), mode=mode_code, flags=flags,
                camera_K=cam.K if cam else np.full((3, 3), nan), camera_T=cam.T_hat_c2w if cam else np.full((4, 4), nan),
                image_size=(frame.image.shape[1], frame.image.shape[0]))

    def render(self, frame, pose, cam, qpos, sites, person, deadline) -> None:
        if self.video is None and self.viewer is None:
            return
        import mujoco
        if deadline is not None:  # real time: render only with slack
            slack_ms = (deadline - time.monotonic()) * 1e3
            if slack_ms < 1.5 * self.render_ms + 2.0:
                self.drops_render += 1
                if self.video is not None and (self.avatar_img is not None or self.avatar is None):
                    self._overlay(frame, pose, cam, sites, person)
                return
        t0 = time.perf_counter()
        d = self.render_data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.pipe.sim.model, d)
        if self.avatar is not None:
            self.avatar_img = self.avatar.render(d)
        if self.viewer is not None and self.viewer.is_running():
            self.viewer.sync()
        if self.video is not None:
            self._overlay(frame, pose, cam, sites, person)
        ms = (time.perf_counter() - t0) * 1e3
        self.render_ms = 0.8 * self.render_ms + 0.2 * ms if self.render_ms else ms
        self.pipe.stats.add("render", ms)

    def _overlay(self, frame, pose, cam, sites, person) -> None:
        import cv2
        from physhmr.runtime.render import draw_input, side_by_side
        img = cv2.flip(frame.image, 1) if self.cfg.mirror else frame.image
        p = self.pipe
        status = f"{p.mode} | t {p._tick_index * p.dt:5.2f} s | {'person' if person else 'no person'}"
        left = draw_input(img, pose.landmarks_px if pose.found else None, pose.confidence, sites,
                          cam.K if cam else None, cam.T_hat_c2w if cam else None, status)
        self.video.write(side_by_side(left, self.avatar_img, self.cfg.render_height))

    def close(self, summary: dict | None = None) -> None:
        """Close everything; never raises (a failing output is logged, the others still close)."""
        for name in ("recorder", "telemetry"):
            obj = getattr(self, name, None)
            if obj is not None:
                try:
                    obj.close(summary)
                except Exception as exc:  # noqa: BLE001 - keep closing the rest
                    log.error("closing %s: %s", name, exc)
        for name in ("vmc", "video", "avatar", "viewer"):
            obj = getattr(self, name, None)
            if obj is not None:
                try:
                    obj.close()
                except Exception as exc:  # noqa: BLE001
                    log.error("closing %s: %s", name, exc)
        if self.rig is not None:
            try:
                self.rig.close()  # safe state: torque off / damping, bus released
            except Exception as exc:  # noqa: BLE001
                log.error("closing the rig: %s", exc)
