"""MIT-mode CAN: golden frames, packing in bit widths and model ranges, the driver on the virtual bus."""

import itertools
import time

import can
import numpy as np
import pytest

from physhmr.drivers.base import DriverError, Mode, MotorCommand
from physhmr.drivers.can_mit import (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, CanMitDriver, float_to_uint,
                                     pack_command, pack_feedback, uint_to_float, unpack_command, unpack_feedback)
from physhmr.drivers.fake_can import FakeMitBus, fake_motors_for
from physhmr.drivers.rig import MitModel, bundled_rig, load_rig

pytestmark = pytest.mark.realtime  # drives the fakes in real time (tests/conftest.py: a loaded host)

DM4310 = MitModel("DM4310", p_max=12.5, v_max=30.0, t_max=10.0, kp_max=500.0, kd_max=5.0)
_ch = itertools.count()


def test_special_frames_golden():
    assert ENTER_MOTOR_MODE == bytes.fromhex("FF FF FF FF FF FF FF FC")
    assert EXIT_MOTOR_MODE == bytes.fromhex("FF FF FF FF FF FF FF FD")
    assert SET_ZERO == bytes.fromhex("FF FF FF FF FF FF FF FE")


def test_command_packing_golden():
    # all zero: p -> int(12.5 * 65535 / 25) = 32767 = 0x7FFF; v -> int(30 * 4095 / 60) = 2047 = 0x7FF;
    # kp, kd -> 0; t -> int(10 * 4095 / 20) = 0x7FF
    assert pack_command(DM4310, 0, 0, 0, 0, 0) == bytes.fromhex("7F FF 7F F0 00 00 07 FF")
    # range ends: p 0xFFFF, v 0x000, kp 0xFFF, kd 0xFFF, t 0xFFF
    assert pack_command(DM4310, 12.5, -30, 500, 5, 10) == bytes.fromhex("FF FF 00 0F FF FF FF FF")
    # p = 1.0: int(13.5 * 65535 / 25) = 35388 = 0x8A3C; v = 3: int(33 * 4095 / 60) = 2252 = 0x8CC;
    # kp = 50: int(50 * 4095 / 500) = 409 = 0x199; kd = 1: int(819) = 0x333; t = -2: int(8 * 4095 / 20) = 1638 = 0x666
    assert pack_command(DM4310, 1.0, 3.0, 50.0, 1.0, -2.0) == bytes.fromhex("8A 3C 8C C1 99 33 36 66")
    # out-of-range values saturate at the range ends instead of wrapping
    assert pack_command(DM4310, 99, 99, 9999, 99, 99) == pack_command(DM4310, 12.5, 30, 500, 5, 10)


def test_feedback_parse_golden():
    # id 3, state 1 (enabled), p = 0x8A3C (1.0 rad), v = 0x8CC, t = 0x666, T_mos 40, T_rotor 35
    data = bytes.fromhex("13 8A 3C 8C C6 66 28 23")
    mid, state, p, v, t, tm, tr = unpack_feedback(DM4310, data)
    assert (mid, state, tm, tr) == (3, 1, 40, 35)
    assert p == pytest.approx(1.0, abs=25 / 65535)
    assert v == pytest.approx(3.0, abs=60 / 4095)
    assert t == pytest.approx(-2.0, abs=20 / 4095)
    assert pack_feedback(DM4310, 3, 1, p, v, t, 40, 35) == data
    with pytest.raises(ValueError, match="8 data bytes"):
        unpack_feedback(DM4310, data[:5])


def test_quantisation_roundtrip_within_one_step():
    rng = np.random.default_rng(0)
    for bits, lo, hi in ((16, -12.5, 12.5), (12, -30, 30), (12, 0, 500)):
        step = (hi - lo) / ((1 << bits) - 1)
        for x in rng.uniform(lo, hi, 200):
            u = float_to_uint(x, lo, hi, bits)
            assert 0 <= u < (1 << bits)
            assert 0 <= x - uint_to_float(u, lo, hi, bits) < step + 1e-12
    d = pack_command(DM4310, 0.7, -4.0, 120.0, 2.5, 3.0)
    np.testing.assert_allclose(unpack_command(DM4310, d), [0.7, -4.0, 120.0, 2.5, 3.0],
                               atol=max(25 / 65535, 60 / 4095, 500 / 4095, 5 / 4095, 20 / 4095))


@pytest.fixture
def setup():
    rig = load_rig(bundled_rig("legs_can_mit"))
    channel = f"test-can-{next(_ch)}"
    rig = rig.with_port(channel, "virtual")
    fake = FakeMitBus(channel, fake_motors_for(rig)).start()
    drv = CanMitDriver(rig)
    yield rig, fake, drv
    drv.close()
    fake.stop()


def _run(drv, cmd, seconds):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        drv.command(cmd)
        fb = drv.read()
        time.sleep(0.004)
    return fb


def test_driver_frames_on_the_bus(setup):
    rig, fake, drv = setup
    spy = can.Bus(interface="virtual", channel=rig.port)
    try:
        drv.connect()
        drv.enable()
        seen = {}
        while (msg := spy.recv(timeout=0.05)) is not None:
            seen.setdefault(msg.arbitration_id, []).append(bytes(msg.data))
        for j in rig.joints:
            # connect: exit (a disabled motor answers with its state); enable: exit again (clears a
            # CAN-timeout state), enter motor mode
            assert seen[j.id][:3] == [EXIT_MOTOR_MODE, EXIT_MOTOR_MODE, ENTER_MOTOR_MODE]
            # then a damping hold: kp = 0, kd = damping_kd, at the measured position
            p, v, kp, kd, t = unpack_command(rig.mit_models[j.model], seen[j.id][3])
            assert kp == 0 and kd == pytest.approx(rig.safety.damping_kd, abs=5 / 4095) and t == pytest.approx(0, abs=0.03)
            assert seen[j.master_id]  # every motor answered on its feedback id
        assert all(m.state == 1 for m in fake.motors.values())
    finally:
        spy.shutdown()


def test_connect_names_missing_motors(setup):
    rig, fake, drv = setup
    fake.inject(5, "silence")
    fake.inject(12, "silence")
    with pytest.raises(DriverError, match=r"no feedback within 100 ms from id 0x5 \('l_ankle_pitch', feedback id "
                                          r"0x15\), id 0xC \('r_ankle_roll', feedback id 0x1C\)"):
        drv.connect()


def test_driver_tracks_and_converts_joint_space(setup):
    rig, fake, drv = setup
    drv.connect()
    drv.enable()
    cmd = MotorCommand(Mode.POSITION, np.full(12, 0.2), np.zeros(12), np.array([j.kp for j in rig.joints]),
                       np.array([j.kd for j in rig.joints]), np.zeros(12))
    t0 = time.monotonic()
    while time.monotonic() - t0 < 3.0:  # ~0.3 s to settle; longer when the host starves the fake
        fb = _run(drv, cmd, 0.1)
        if np.allclose(fb.position, 0.2, atol=0.01):
            break
    np.testing.assert_allclose(fb.position, 0.2, atol=0.01)
    assert (time.monotonic() - fb.stamp < 0.2).all()
    assert drv.stats["bad_frames"] == 0 and drv.stats["received"] >= drv.stats["sent"] - 12


def test_faults_silence_bad_frames_bus_off_and_motor_timeout(setup):
    rig, fake, drv = setup
    drv.connect()
    drv.enable()
    cmd = MotorCommand(Mode.POSITION, np.zeros(12), np.zeros(12), np.full(12, 30.0), np.full(12, 1.0), np.zeros(12))
    _run(drv, cmd, 0.1)
    # silence: only that motor goes stale, and it disables itself by its CAN timeout
    fake.inject(2, "silence")
    _run(drv, cmd, 0.02)  # replies already in flight still arrive
    t = time.monotonic()
    fb = _run(drv, cmd, 0.2)
    assert fb.stamp[1] < t and (np.delete(fb.stamp, 1) > t).all()
    assert fake.motors[2].state == 0xD
    fake.clear(2)
    # bad frames: counted and dropped, tracking goes on
    fake.inject(3, "bad_frames")
    n0 = drv.stats["bad_frames"]
    t = time.monotonic()
    fb = _run(drv, cmd, 0.1)
    assert drv.stats["bad_frames"] - n0 >= 3 and (fb.stamp[[0, 2, 3]] > t).all()
    fake.clear(3)
    # bus-off: an error frame with the bus-off class -> DriverError(bus_lost)
    fake.inject(None, "bus_off", duration_s=0.3)
    with pytest.raises(DriverError, match="bus-off") as e:
        _run(drv, cmd, 1.0)  # raises as soon as the error frame is read
    assert e.value.bus_lost
    # nothing gets through during bus-off: every motor's own CAN timeout (100 ms) disables it
    time.sleep(0.3)
    fake.positions()
    assert all(m.state == 0xD for m in fake.motors.values())
    assert all(m.timed_out_at is not None for m in fake.motors.values())


def test_motor_fault_state_reported(setup):
    rig, fake, drv = setup
    drv.connect()
    fake.motors[4].state = 0xA  # over-current
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.0:  # replies can take a few cycles on a loaded host
        drv.command(MotorCommand.zeros(12, Mode.TORQUE_OFF))
        fb = drv.read()
        if fb.error[3]:
            break
    assert fb.error[3] == 0xA and fb.error_text[3] == "over-current"
    with pytest.raises(DriverError, match="'l_knee': over-current"):
        drv.enable()


def test_set_zero(setup):
    rig, fake, drv = setup
    fake.motors[1].position = 0.8
    drv.connect()
    assert drv.fb.position[0] == pytest.approx(0.8, abs=1e-3)
    assert drv.set_zero() == set(range(12))
    assert fake.motors[1].position == 0.0 and drv.fb.position[0] == pytest.approx(0.0, abs=1e-3)
