"""Rig files: the two bundled rigs load; every kind of bad input names file, field and value."""

import copy
import math

import pytest

from physhmr.drivers.rig import (CAN_FRAME_BITS, HingeSource, LimbSource, RigConfigError, RotationSource, load_rig,
                                 parse_rig)
from physhmr.drivers.testing import rig_dict


def test_bundled_dynamixel_rig_loads():
    from physhmr.drivers.rig import bundled_rig
    rig = load_rig(bundled_rig("upper_body_dynamixel"))
    assert rig.bus == "dynamixel" and rig.baud == 1_000_000 and len(rig.joints) == 10
    assert [j.id for j in rig.joints] == list(range(1, 11))
    assert sum(isinstance(j.source, LimbSource) for j in rig.joints) == 8
    assert sum(isinstance(j.source, RotationSource) for j in rig.joints) == 2
    assert rig.safety.safe_mode == "torque_off" and rig.safety.motor_watchdog_ms == 100
    # 10 servos: sync write 14 + 10*5 = 64 B, sync read 14 + 10 = 24 B, 10 replies of 11 + 16 = 27 B
    # = 358 B = 3580 bits
    assert rig.dynamixel_cycle_s() == pytest.approx(3580 / 1e6)
    # factory 57600 baud and 500 µs return delay: 3580/57600 + 10 * 0.5 ms = 67.2 ms > 33.3 ms (30 Hz)
    assert rig.dynamixel_cycle_s(57600, 500) == pytest.approx(3580 / 57600 + 0.005)
    assert rig.dynamixel_cycle_s(57600, 500) > 1 / 30


def test_bundled_can_rig_loads():
    from physhmr.drivers.rig import bundled_rig
    rig = load_rig(bundled_rig("legs_can_mit"))
    assert rig.bus == "can_mit" and len(rig.joints) == 12 and rig.rate_hz == 200
    assert {j.model for j in rig.joints} == {"DM8009", "DM4340"}
    assert rig.mit_models["DM8009"].t_max == 54.0
    assert all(j.master_id == j.id + 0x10 for j in rig.joints)
    assert isinstance(rig.joints[3].source, HingeSource) and rig.joints[3].source.hinge == "L_Knee_y"
    # 200 Hz * 24 frames * 138 bits / 1e6 = 0.6624
    assert CAN_FRAME_BITS == 138
    assert rig.can_bus_load() == pytest.approx(0.6624)
    assert rig.safety.safe_mode == "damping"


def _bad(raw, match):
    with pytest.raises(RigConfigError, match=match) as e:
        parse_rig(raw, "bad_rig.toml")
    assert str(e.value).startswith("bad_rig.toml:")
    return str(e.value)


def _dxl():
    return copy.deepcopy(rig_dict("upper_body_dynamixel"))


def _can():
    return copy.deepcopy(rig_dict("legs_can_mit"))


def test_errors_name_file_field_and_value():
    raw = _dxl()
    raw["joint"][2]["source"] = {"hinge": "L_Elbo_z"}
    msg = _bad(raw, r"joint\[2\] 'l_shoulder_yaw'\.source\.hinge = 'L_Elbo_z'")
    assert "not a humanoid hinge" in msg

    raw = _dxl()
    raw["joint"][0]["model"] = "XM999"
    _bad(raw, r"joint\[0\] 'l_shoulder_pitch'\.model = 'XM999': unknown Dynamixel model")

    raw = _dxl()
    raw["joint"][1]["id"] = 1
    _bad(raw, r"joint\[1\] 'l_shoulder_roll'\.id = 1: duplicate motor id \(also joint 'l_shoulder_pitch'\)")

    raw = _dxl()
    raw["joint"][0]["limits_deg"] = [10, -10]
    _bad(raw, r"limits_deg = \[10, -10\]: lower must be below upper")

    raw = _dxl()
    raw["joint"][0]["limits_deg"] = [-190, 175]
    _bad(raw, r"outside the single-turn range")

    raw = _dxl()
    raw["joint"][0]["max_velocity_deg_s"] = 400
    _bad(raw, r"max_velocity_deg_s = 400.0: the XM430-W350 reaches at most 276 deg/s")

    raw = _dxl()
    raw["rig"]["baud"] = 1234
    _bad(raw, r"rig\.baud = 1234: not a Dynamixel X baud rate")

    raw = _dxl()
    raw["rig"]["bus"] = "ethercat"
    _bad(raw, r"rig\.bus = 'ethercat'")

    raw = _dxl()
    raw["safety"]["motor_watchdog_ms"] = 90
    _bad(raw, r"safety\.motor_watchdog_ms = 90.0: the Dynamixel Bus Watchdog counts 20 ms units")

    raw = _dxl()
    raw["safety"]["safe_after_ms"] = 50
    _bad(raw, r"safety\.safe_after_ms = 50.0: must be larger than hold_after_ms")

    raw = _dxl()
    raw["joint"][0]["sign"] = 2
    _bad(raw, r"sign = 2.0: expected 1 or -1")

    raw = _dxl()
    raw["joint"][0]["gains"] = 3
    _bad(raw, r"joint\[0\] has unknown field\(s\) \['gains'\]")

    raw = _dxl()
    raw["joint"][0]["source"] = {"limb": "left_leg", "dof": "elbow"}
    _bad(raw, r"source\.limb = 'left_leg': no \[\[limb\]\] with that name")

    raw = _dxl()
    raw["joint"][9]["source"]["order"] = "xxz"
    _bad(raw, r"source\.order = 'xxz'")

    raw = _dxl()
    raw["rig"]["rate_hz"] = 400
    # 10 servos at 1 Mbps take 3.58 ms: at most 0.8 / 3.58 ms = 223 Hz
    _bad(raw, r"rig\.rate_hz = 400.0: .* use at most 223 Hz")

    raw = _dxl()
    del raw["rig"]["port"]
    _bad(raw, r"rig\.port is missing")


def test_can_specific_validation():
    raw = _can()
    raw["rig"]["rate_hz"] = 250
    # 250 Hz * 24 * 138 / 1e6 = 82.8 % > 70 %; max = 0.7e6 / (24 * 138) = 211 Hz
    _bad(raw, r"rig\.rate_hz = 250.0: 12 motors at 250 Hz load the 1000000 bit/s bus to 83 % \(cap 70 %\): "
              r"use at most 211 Hz")

    raw = _can()
    raw["joint"][0]["kp"] = 600
    _bad(raw, r"joint\[0\] 'l_hip_yaw'\.kp = 600.0: above the DM8009 kp range 0..500")

    raw = _can()
    raw["joint"][4]["max_velocity_deg_s"] = 600
    _bad(raw, r"above the DM4340 velocity range ±8.0 rad/s")

    raw = _can()
    raw["joint"][0]["model"] = "DM6006"
    _bad(raw, r"model = 'DM6006': no \[mit_models.DM6006\] table")

    raw = _can()
    raw["joint"][0]["master_id"] = 2
    _bad(raw, r"master_id = 2: collides")

    raw = _can()
    del raw["mit_models"]["DM4340"]["kd_max"]
    _bad(raw, r"mit_models\.DM4340\.kd_max is missing")

    raw = _can()
    raw["joint"][3]["gear"] = 9.0  # knee 150 deg * 9 = 23.6 rad > 12.5
    _bad(raw, r"outside the DM8009 position range")


def test_file_level_errors(tmp_path):
    with pytest.raises(RigConfigError, match=r"nope\.toml: cannot read rig file"):
        load_rig(tmp_path / "nope.toml")
    p = tmp_path / "broken.toml"
    p.write_text("[rig\nname = 1\n")
    with pytest.raises(RigConfigError, match=r"broken\.toml: not valid TOML"):
        load_rig(p)
    p.write_text('[rig]\nname = "x"\nbus = "dynamixel"\nport = "/dev/null"\nbaud = 1000000\n')
    with pytest.raises(RigConfigError, match=r"no \[\[joint\]\] tables"):
        load_rig(p)


def test_joint_motor_conversion_roundtrip():
    raw = _dxl()
    raw["joint"][0].update(sign=-1, offset_deg=30.0, gear=2.0, limits_deg=[-60, 60], max_velocity_deg_s=90)
    rig = parse_rig(raw, "x.toml")
    j = rig.joints[0]
    assert j.to_motor(0.0) == pytest.approx(math.radians(30))
    assert j.to_motor(math.radians(10)) == pytest.approx(math.radians(30 - 20))
    assert j.from_motor(j.to_motor(0.37)) == pytest.approx(0.37)


def test_realtime_priority_field():
    raw = _dxl()
    assert parse_rig(raw, "x.toml").realtime_priority == 0
    raw["rig"]["realtime_priority"] = 50
    assert parse_rig(raw, "x.toml").realtime_priority == 50
    raw["rig"]["realtime_priority"] = 120
    _bad(raw, r"rig\.realtime_priority = 120: SCHED_FIFO priorities are 1..99")
