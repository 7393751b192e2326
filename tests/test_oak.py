"""OAK Source: no-device detection, host-only replay pipeline, intrinsics rescaling, IMU orientation."""

import dataclasses
import math
import time

import cv2
import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from physhmr.drivers.oak import (Frame, ImuOrientation, OakSource, OakUnavailable, gravity_rotation,  # noqa: E402
                                 rescale_intrinsics)
from physhmr.runtime.sources import Source  # noqa: E402

K_FULL = np.array([[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]])


def test_no_device_is_reported_at_once():
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK device is attached")
    t = time.monotonic()
    with pytest.raises(OakUnavailable, match="no OAK device found"):
        OakSource()
    assert time.monotonic() - t < 5.0  # dai.Device() alone would block ~11 s


def test_rescale_intrinsics_hand_checked():
    # crop 1920x1080 -> 640x480: s = max(1/3, 4/9) = 4/9; fx = 444.4; cx = 960 * 4/9 + (640 - 853.3) / 2 = 320
    k = rescale_intrinsics(K_FULL, (1920, 1080), (640, 480), "crop")
    np.testing.assert_allclose(k, [[4000 / 9, 0, 320], [0, 4000 / 9, 240], [0, 0, 1]], atol=1e-9)
    # stretch: fx * 1/3, fy * 4/9
    k = rescale_intrinsics(K_FULL, (1920, 1080), (640, 480), "stretch")
    np.testing.assert_allclose(k, [[1000 / 3, 0, 320], [0, 4000 / 9, 240], [0, 0, 1]], atol=1e-9)
    # letterbox: s = 1/3, padded vertically: cy = 540/3 + (480 - 360) / 2 = 240
    k = rescale_intrinsics(K_FULL, (1920, 1080), (640, 480), "letterbox")
    np.testing.assert_allclose(k, [[1000 / 3, 0, 320], [0, 1000 / 3, 240], [0, 0, 1]], atol=1e-9)
    # an off-centre principal point moves with the scale
    k0 = K_FULL.copy()
    k0[0, 2] = 1000.0
    assert rescale_intrinsics(k0, (1920, 1080), (1280, 720))[0, 2] == pytest.approx(1000 * 2 / 3)
    with pytest.raises(ValueError, match="resize mode 'zoom'"):
        rescale_intrinsics(K_FULL, (1920, 1080), (640, 480), "zoom")


def _video(path, n=24, size=(320, 240)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, size)
    for i in range(n):
        im = np.zeros((size[1], size[0], 3), np.uint8)
        im[:, :, 2] = 40 + 8 * i  # red ramps with the frame index (BGR: channel 2)
        w.write(im)
    w.release()


def _calibration():
    c = dai.CalibrationHandler()
    c.setCameraIntrinsics(dai.CameraBoardSocket.CAM_A, K_FULL.tolist(), 1920, 1080)
    # IMU rotated 90 deg about the camera's z axis (p_cam = R p_imu), 2 cm off
    c.setImuExtrinsics(dai.CameraBoardSocket.CAM_A, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], [2.0, 0.0, 0.0])
    return c


def test_replay_pipeline_frames(tmp_path):
    path = tmp_path / "clip.mp4"
    _video(path)
    with OakSource(size=(320, 240), fps=30, replay=str(path), calibration=_calibration()) as src:
        assert isinstance(src, Source)
        frames = list(src)
    assert len(frames) == 24
    f0 = frames[0]
    assert {f.name for f in dataclasses.fields(Frame)} >= {"image", "timestamp", "index", "K", "imu_rotation"}
    assert f0.image.shape == (240, 320, 3) and f0.image.dtype == np.uint8
    assert [f.index for f in frames] == list(range(24))
    assert [f.source_index for f in frames] == list(range(24))  # a replay blocks: no frame dropped
    # colour order is BGR: the red ramp sits in channel 2
    reds = [float(f.image[..., 2].mean()) for f in frames]
    assert reds[0] < reds[-1] and float(frames[-1].image[..., 0].mean()) < 10
    # device timestamps at 30 fps
    ts = np.array([f.timestamp for f in frames])
    dt = np.diff(ts)
    assert ts[0] == 0.0 and np.all(dt > 0) and abs(np.median(dt) - 1 / 30) < 0.01
    assert src.end_reason == "OAK: stream ended after 24 frames"
    # intrinsics from the calibration, rescaled to 320x240 (crop): s = 2/9, cx = 160, cy = 120
    np.testing.assert_allclose(f0.K, [[2000 / 9, 0, 160], [0, 2000 / 9, 120], [0, 0, 1]], atol=1e-4)
    assert f0.imu_rotation is None  # no IMU packets in a replay


def test_rotation_vector_to_camera_orientation():
    c = _calibration()
    t_imu_cam = np.array(c.getImuToCameraExtrinsics(dai.CameraBoardSocket.CAM_A, False))
    np.testing.assert_allclose(t_imu_cam[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    o = ImuOrientation(t_imu_cam)
    # IMU rotated 30 deg about world z: quaternion (cos 15, 0, 0, sin 15)
    pkt = dai.IMUPacket()
    rv = dai.IMUReportRotationVectorWAcc()
    rv.real, rv.i, rv.j, rv.k = math.cos(math.radians(15)), 0.0, 0.0, math.sin(math.radians(15))
    pkt.rotationVector = rv
    data = dai.IMUData()
    data.packets = [pkt]
    o.add_packets(data)
    c30, s30 = math.cos(math.radians(30)), math.sin(math.radians(30))
    r_world_imu = np.array([[c30, -s30, 0], [s30, c30, 0], [0, 0, 1]])
    r_cam_imu = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(o.camera_rotation(), r_world_imu @ r_cam_imu.T, atol=1e-6)


def test_bmi270_accelerometer_lowpass_gravity():
    rng = np.random.default_rng(0)
    o = ImuOrientation(None, use_rotation_vector=False, lowpass_tau_s=0.3)
    # the IMU tilted 20 deg about its x axis: "up" in IMU coordinates is (0, sin 20, cos 20)
    up = np.array([0.0, math.sin(math.radians(20)), math.cos(math.radians(20))])
    for k in range(200):
        o.add_accelerometer(9.81 * up + rng.normal(0, 0.5, 3), k * 0.01)
    z_world_in_imu = o.camera_rotation()[2]  # identity extrinsics: camera = IMU frame
    assert math.degrees(math.acos(np.clip(z_world_in_imu @ up, -1, 1))) < 1.0
    before = o.camera_rotation().copy()
    # a 5 g knock is not gravity: ignored
    o.add_accelerometer(np.array([49.0, 0.0, 0.0]), 2.0)
    np.testing.assert_allclose(o.camera_rotation(), before)
    # a real tilt is followed with the low-pass time constant: after 5 tau the error is < 1 deg
    up2 = np.array([math.sin(math.radians(10)), 0.0, math.cos(math.radians(10))])
    for k in range(150):
        o.add_accelerometer(9.81 * up2, 2.0 + (k + 1) * 0.01)
    assert math.degrees(math.acos(np.clip(o.camera_rotation()[2] @ up2, -1, 1))) < 1.0
    r = gravity_rotation(up)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
