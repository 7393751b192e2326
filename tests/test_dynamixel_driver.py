"""DynamixelDriver against the fake pty bus: lifecycle, registers, per-servo staleness, faults."""

import math
import time

import numpy as np
import pytest

from physhmr.drivers import dynamixel_tables as dxt
from physhmr.drivers.base import DriverError, Mode, MotorCommand
from physhmr.drivers.dynamixel import DynamixelDriver
from physhmr.drivers.fake_dynamixel import FakeDynamixelBus
from physhmr.drivers.rig import bundled_rig, load_rig

pytestmark = pytest.mark.realtime  # drives the fakes in real time (tests/conftest.py: a loaded host)


@pytest.fixture
def rig():
    return load_rig(bundled_rig("upper_body_dynamixel"))


def start(rig, servos=None, **kw):
    fake = FakeDynamixelBus(servos or {j.id: j.model for j in rig.joints}, baud=rig.baud, **kw).start()
    return fake, DynamixelDriver(rig.with_port(fake.port))


def test_connect_lists_every_missing_id_and_wrong_model(rig):
    servos = {j.id: j.model for j in rig.joints if j.id not in (4, 9)}
    servos[10] = "XM430-W350"  # rig file says XL430-W250
    fake, drv = start(rig, servos)
    try:
        with pytest.raises(DriverError) as e:
            drv.connect()
        msg = str(e.value)
        assert "id 4 ('l_elbow')" in msg and "id 9 ('neck_yaw')" in msg and "after 3 pings" in msg
        assert "id 10 ('neck_pitch') is model 1020 (XM430-W350), rig file says XL430-W250 (1060)" in msg
        assert set(e.value.motors) == {"l_elbow", "neck_yaw", "neck_pitch"}
    finally:
        drv.close()
        fake.stop()


def test_enable_configures_servos_and_arms_bus_watchdog(rig):
    fake, drv = start(rig, initial_ticks={1: 2300.0})
    try:
        drv.connect()
        fake.servos[2].set_reg("operating_mode", 1)  # velocity mode: enable must switch to position
        drv.enable()
        for j in rig.joints:
            s = fake.servos[j.id]
            assert s.torque and s.reg("operating_mode") == dxt.OP_MODE_POSITION
            assert s.reg("bus_watchdog") == 5  # 100 ms / 20 ms units
            assert s.reg("position_p_gain") == int(j.kp)
            lo, hi = sorted(dxt.rad_to_ticks(j.to_motor(x)) for x in (j.lower, j.upper))
            assert (s.reg("min_position_limit"), s.reg("max_position_limit")) == (lo, hi)
        assert fake.servos[1].reg("goal_position") == 2300  # goal = present before torque on: no jump
        # EEPROM is locked with torque on: the driver's error names register, id, joint and tries
        with pytest.raises(DriverError, match=r"write operating_mode \(addr 11\) = 1 to id 3 \('l_shoulder_yaw'\) "
                                              r"failed after 3 tries"):
            drv.write(3, "operating_mode", 1)
    finally:
        drv.close()
        fake.stop()
    assert not any(s.torque for s in fake.servos.values())  # close() turned torque off


def test_command_and_read_track_in_joint_space(rig):
    fake, drv = start(rig)
    try:
        drv.connect()
        drv.enable()
        cmd = MotorCommand.zeros(drv.n, Mode.POSITION)
        cmd.position[:] = [0.3, 0.2, -0.2, 0.5, 0.3, -0.2, 0.2, 0.5, 0.1, -0.1]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            drv.command(cmd)
            fb = drv.read()
            if np.allclose(fb.position, cmd.position, atol=2 * 2 * math.pi / 4096) and (fb.stamp > t0).all():
                break
            time.sleep(0.005)
        np.testing.assert_allclose(fb.position, cmd.position, atol=2 * 2 * math.pi / 4096)
        assert (fb.stamp > t0).all() and (time.monotonic() - fb.stamp < 0.2).all()
        # sign = -1 joints (right roll/yaw) reach the mirrored motor ticks
        j = rig.joints[5]
        assert j.sign == -1
        assert fake.servos[j.id].reg("goal_position") == dxt.rad_to_ticks(-0.2 * -1)
        assert drv.stats["rx_corrupt"] == 0
    finally:
        drv.close()
        fake.stop()


def _cycle(drv, n=5):
    cmd = MotorCommand.zeros(drv.n, Mode.POSITION)
    for _ in range(n):
        drv.command(cmd)
        fb = drv.read()
    return fb


def test_faults_are_per_servo(rig):
    fake, drv = start(rig)
    try:
        drv.connect()
        drv.enable()
        _cycle(drv)
        # silence: only that servo goes stale
        fake.inject(3, "silence")
        _cycle(drv, 1)  # a reply already on its way still arrives
        t = time.monotonic()
        fb = _cycle(drv)
        assert fb.stamp[2] < t and (fb.stamp[[0, 1, 3, 4, 5, 6, 7, 8, 9]] > t).all()
        fake.clear(3)
        # corrupted replies: counted, that servo stale
        fake.inject(4, "crc")
        _cycle(drv, 1)
        t = time.monotonic()
        n0 = drv.stats["rx_corrupt"]
        fb = _cycle(drv)
        assert drv.stats["rx_corrupt"] > n0
        assert fb.stamp[3] < t and fb.stamp[0] > t
        fake.clear(4)
        # hardware error: bits decoded, others clean
        fake.inject(5, "hardware_error", bits=0x20 | 0x04)
        fb = _cycle(drv, 2)
        assert fb.error[4] == 0x24 and fb.error_text[4] == "hardware error: overheating, overload"
        assert (np.delete(fb.error, 4) == 0).all()
        # slow replies (past the read timeout): that servo goes stale, the ones before it stay fresh
        fake.inject(8, "slow", delay_ms=200)
        t = time.monotonic()
        fb = _cycle(drv, 30)
        now = time.monotonic()
        assert (np.delete(fb.stamp, 7) > t).all()
        # its replies arrive 200 ms late but carry the Realtime Tick of when they were sampled:
        # the stamp says how old the data really is
        assert now - fb.stamp[7] > 0.15 and \
            now - fb.stamp[7] > np.max(now - np.delete(fb.stamp, 7)) + 0.1
    finally:
        drv.close()
        fake.stop()


def test_bus_watchdog_stops_servos_when_host_goes_quiet(rig):
    fake, drv = start(rig)
    try:
        drv.connect()
        drv.enable()
        cmd = MotorCommand.zeros(drv.n, Mode.POSITION)
        cmd.position[0] = 1.0  # a long move for servo 1 (tau 15 ms, capped at 4.8 rad/s)
        drv.command(cmd)
        time.sleep(0.25)  # silence on the bus > 100 ms watchdog
        s = fake.servos[1]
        assert s.watchdog_tripped_at is not None
        assert s.reg("bus_watchdog") == -1
        p1 = fake.positions()[1]
        time.sleep(0.05)
        assert fake.positions()[1] == p1  # stopped
        # goal writes are refused until the watchdog is cleared
        with pytest.raises(DriverError, match="goal_position"):
            drv.write(1, "goal_position", 2048)
        drv.write(1, "bus_watchdog", 0)
        drv.write(1, "goal_position", 2048)
    finally:
        drv.close()
        fake.stop()


def test_lost_port_raises_bus_lost(rig):
    fake, drv = start(rig)
    drv.connect()
    drv.port.ser.close()  # the USB adapter vanished
    with pytest.raises(DriverError) as e:
        drv.read()
    assert e.value.bus_lost
    drv.close()
    fake.stop()
    # closed between the driver's check and the call: the descriptor goes stale under pyserial (tcflush
    # raises termios.error, not an OSError) — still a lost bus, not an internal error
    import os

    fake, drv = start(rig)
    drv.connect()
    os.close(drv.port.ser.fd)
    with pytest.raises(DriverError) as e:
        drv.read()
    assert e.value.bus_lost
    drv.port.ser.fd = None  # already closed above: pyserial must not close a reused descriptor number
    drv.close()
    fake.stop()
    bad = DynamixelDriver(rig.with_port("/dev/does-not-exist"))
    with pytest.raises(DriverError, match=r"/dev/does-not-exist: cannot open the Dynamixel port") as e:
        bad.connect()
    assert e.value.bus_lost
