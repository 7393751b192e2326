"""Luxonis OAK cameras as a frame Source (depthai 3.x).

Colour at 30 fps (BGR, device timestamps), intrinsics from the device calibration rescaled to
the output size (the Camera node's resize mode: crop by default), and the camera's
orientation from the IMU: the fused rotation vector where the IMU has one (BNO08x), or a
low-passed accelerometer for boards with a BMI270 (gravity only, heading set to 0).  The IMU
orientation is carried to the camera frame with the calibration's IMU-to-camera extrinsics.

Frames (``physhmr.runtime.sources.Frame``) use the OpenCV camera convention (x right, y down,
z forward).  ``Frame.imu_rotation`` is ``R_world_cam``: camera-frame vectors to a
gravity-aligned world frame (z up), as the runtime's Frame documents.

With no device attached, :class:`OakSource` raises :class:`OakUnavailable` at once (device
enumeration takes well under a second) instead of blocking in ``dai.Device()``.  Host-only
pipelines (``replay=`` a video file) run everything except the device nodes; tests use them.
"""

from __future__ import annotations

import datetime
import logging
import math
import time

import numpy as np

log = logging.getLogger("physhmr.drivers.oak")
GRAVITY = 9.80665

from physhmr.runtime.sources import Frame, Source, SourceError


class OakUnavailable(SourceError):
    """No OAK device can be used (none attached, or depthai cannot reach it)."""


def rescale_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int],
                       mode: str = "crop") -> np.ndarray:
    """Intrinsics at ``src_size`` (w, h) -> at ``dst_size`` after the ISP's resize.

    crop: scale by max(sx, sy) and cut the excess centrally; stretch: scale x and y apart;
    letterbox: scale by min(sx, sy) and pad centrally.  Pixel centres follow the
    continuous convention (x' = s·x + offset).
    """
    K = np.asarray(K, dtype=np.float64)
    (sw, sh), (dw, dh) = src_size, dst_size
    sx, sy = dw / sw, dh / sh
    out = K.copy()
    if mode == "stretch":
        out[0, :] *= sx
        out[1, :] *= sy
        out[2] = [0, 0, 1]
        return out
    if mode not in ("crop", "letterbox"):
        raise ValueError(f"resize mode {mode!r}: expected 'crop', 'stretch' or 'letterbox'")
    s = max(sx, sy) if mode == "crop" else min(sx, sy)
    out[:2, :] *= s
    out[0, 2] += (dw - sw * s) / 2.0
    out[1, 2] += (dh - sh * s) / 2.0
    out[2] = [0, 0, 1]
    return out


def quat_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def gravity_rotation(up_in_imu: np.ndarray) -> np.ndarray:
    """R_world_imu from the 'up' direction measured in the IMU frame (heading fixed at 0)."""
    z = np.asarray(up_in_imu, dtype=np.float64)
    z = z / max(np.linalg.norm(z), 1e-9)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - z * (ref @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: world axes in IMU coordinates -> R_world_imu


class ImuOrientation:
    """Keeps R_world_cam from IMU packets (rotation vector, or low-passed accelerometer)."""

    def __init__(self, imu_to_cam: np.ndarray | None = None, *, use_rotation_vector: bool = True,
                 lowpass_tau_s: float = 0.5):
        t = np.eye(4) if imu_to_cam is None else np.asarray(imu_to_cam, dtype=np.float64)
        self.r_cam_imu = t[:3, :3]
        self.use_rotation_vector = use_rotation_vector
        self.tau = lowpass_tau_s
        self._acc: np.ndarray | None = None
        self._t_acc: float | None = None
        self.r_world_imu: np.ndarray | None = None

    def add_rotation_vector(self, w: float, x: float, y: float, z: float) -> None:
        self.r_world_imu = quat_to_matrix(w, x, y, z)

    def add_accelerometer(self, a: np.ndarray, t: float) -> None:
        """Low-pass the accelerometer; samples far from 1 g (knocks, fast motion) are not gravity."""
        a = np.asarray(a, dtype=np.float64)
        if abs(np.linalg.norm(a) - GRAVITY) > 0.25 * GRAVITY:
            self._t_acc = t if self._t_acc is not None else None
            return
        if self._acc is None:
            self._acc = a.copy()
        else:
            dt = max(t - self._t_acc, 0.0)
            alpha = 1.0 - math.exp(-dt / self.tau)
            self._acc += alpha * (a - self._acc)
        self._t_acc = t
        if np.linalg.norm(self._acc) > 1e-3:
            self.r_world_imu = gravity_rotation(self._acc)  # at rest the accelerometer reads +g upward

    def add_packets(self, imu_data) -> None:
        for p in imu_data.packets:
            if self.use_rotation_vector:
                rv = p.rotationVector
                self.add_rotation_vector(rv.real, rv.i, rv.j, rv.k)
            else:
                a = p.acceleroMeter
                self.add_accelerometer(np.array([a.x, a.y, a.z]), a.getTimestampDevice().total_seconds())

    def camera_rotation(self) -> np.ndarray | None:
        if self.r_world_imu is None:
            return None
        return self.r_world_imu @ self.r_cam_imu.T


def available_devices() -> list:
    import depthai as dai
    return list(dai.Device.getAllAvailableDevices())


class OakSource(Source):
    """Frames from an OAK colour camera (or, with ``replay=``, from a video through a host pipeline).

    A ``physhmr.runtime.sources.Source``: iterate it (resampled to ``fps`` by timestamp), or call
    :meth:`read` for the next captured frame.  Timestamps are the device clock, in seconds since
    the first frame (``t0_device`` keeps the device time of that frame).
    """

    def __init__(self, size: tuple[int, int] = (1280, 720), fps: float = 30.0, *, device_id: str | None = None,
                 imu: bool = True, replay: str | None = None, calibration=None, resize_mode: str = "crop",
                 frame_timeout_s: float = 1.0, resample_fps: float | None = None):
        super().__init__(fps=resample_fps, realtime=False)
        import depthai as dai
        self.dai = dai
        self.t0_device: float | None = None
        self.size = (int(size[0]), int(size[1]))
        self.camera_fps = float(fps)
        self.frame_timeout_s = frame_timeout_s
        self.index = 0
        self.device = None
        self._imu_q = None
        self.imu_kind = None
        self.K: np.ndarray | None = None
        self.orientation: ImuOrientation | None = None
        if replay is None:
            t0 = time.monotonic()
            devs = available_devices()
            if device_id is not None:
                devs = [d for d in devs if device_id in (d.getDeviceId(), d.name)]
            if not devs:
                which = f" with id {device_id!r}" if device_id else ""
                raise OakUnavailable(f"no OAK device{which} found ({time.monotonic() - t0:.1f} s search): check the "
                                     "USB-3 cable / PoE link and the udev rule (see docs/hardware.md)")
            self.device = dai.Device(devs[0])
            self.pipeline = dai.Pipeline(self.device)
            calibration = self.device.readCalibration()
            cam = self.pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
            mode = {"crop": dai.ImgResizeMode.CROP, "stretch": dai.ImgResizeMode.STRETCH,
                    "letterbox": dai.ImgResizeMode.LETTERBOX}[resize_mode]
            out = cam.requestOutput(self.size, dai.ImgFrame.Type.BGR888i, mode, self.camera_fps)
            if imu:
                self.imu_kind = self.device.getConnectedIMU()
                node = self.pipeline.create(dai.node.IMU)
                use_rv = "BMI" not in str(self.imu_kind).upper()
                sensor = dai.IMUSensor.ROTATION_VECTOR if use_rv else dai.IMUSensor.ACCELEROMETER_RAW
                node.enableIMUSensor(sensor, 100)
                node.setBatchReportThreshold(1)
                node.setMaxBatchReports(10)
                self._imu_q = node.out.createOutputQueue(maxSize=50, blocking=False)
                self.orientation = ImuOrientation(self._imu_to_cam(calibration), use_rotation_vector=use_rv)
        else:
            self.pipeline = dai.Pipeline(createImplicitDevice=False)
            node = self.pipeline.create(dai.node.ReplayVideo)
            node.setReplayVideoFile(replay)
            node.setOutFrameType(dai.ImgFrame.Type.BGR888i)
            node.setLoop(False)
            node.setFps(self.camera_fps)
            node.setSize(self.size)
            out = node.out
            if calibration is not None:
                self.orientation = ImuOrientation(self._imu_to_cam(calibration))
        if calibration is not None:
            self.K = self._intrinsics(calibration, resize_mode)
        # live: a short non-blocking queue keeps the newest frames (a slow consumer drops old ones, and the
        # sequence numbers say so); a replay blocks instead, so every frame of the recording is delivered
        self._q = out.createOutputQueue(maxSize=4, blocking=replay is not None)
        self._seq0: int | None = None
        self.pipeline.start()

    def _imu_to_cam(self, calibration) -> np.ndarray | None:
        try:
            return np.array(calibration.getImuToCameraExtrinsics(self.dai.CameraBoardSocket.CAM_A, False))
        except RuntimeError as e:
            log.warning("no IMU-to-camera extrinsics in the calibration (%s); assuming identity", e)
            return None

    def _intrinsics(self, calibration, resize_mode: str) -> np.ndarray:
        sock = self.dai.CameraBoardSocket.CAM_A
        cam = calibration.getEepromData().cameraData[sock]
        K = np.array(calibration.getCameraIntrinsics(sock))
        return rescale_intrinsics(K, (cam.width, cam.height), self.size, resize_mode)

    def read(self) -> Frame | None:
        """Next frame, or None at the end of a replay / after ``frame_timeout_s`` without one."""
        deadline = time.monotonic() + self.frame_timeout_s
        msg = None
        while msg is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                msg = self._q.get(datetime.timedelta(seconds=min(remaining, 0.1)))
            except self.dai.MessageQueue.QueueException:
                return None  # the pipeline stopped: end of a replay, or the device went away
            if msg is not None and not hasattr(msg, "getCvFrame"):
                msg = None
        if self._imu_q is not None and self.orientation is not None:
            for m in self._imu_q.tryGetAll():
                self.orientation.add_packets(m)
        image = msg.getCvFrame()
        if image.ndim != 3 or image.shape[2] != 3:
            raise SourceError(f"OAK frame {self.index}: shape {image.shape}, expected (H, W, 3) BGR")
        t_dev = msg.getTimestampDevice().total_seconds()
        seq = int(msg.getSequenceNum())
        if self.t0_device is None:
            self.t0_device = t_dev
            self._seq0 = seq
        frame = Frame(image=np.ascontiguousarray(image, dtype=np.uint8),
                      timestamp=t_dev - self.t0_device,
                      index=self.index,
                      K=None if self.K is None else self.K.copy(),
                      imu_rotation=None if self.orientation is None else self.orientation.camera_rotation(),
                      source_index=seq - self._seq0)
        self.index += 1
        return frame

    def _raw(self):
        while True:
            f = self.read()
            if f is None:
                self._end(f"OAK: stream ended after {self.index} frames")
                return
            yield f

    def close(self) -> None:
        try:
            self.pipeline.stop()
        except RuntimeError:
            pass
        if self.device is not None:
            self.device.close()
            self.device = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


__all__ = ["OakSource", "OakUnavailable", "Frame", "ImuOrientation", "rescale_intrinsics", "gravity_rotation",
           "available_devices"]
