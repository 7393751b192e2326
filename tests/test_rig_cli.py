"""``physhmr rig check|zero|demo`` and the runtime's --rig helper, against the fakes."""

import argparse

import pytest

from physhmr.drivers import cli
from physhmr.drivers import dynamixel_tables as dxt
from physhmr.drivers.rig import RigConfigError, bundled_rig, load_rig
from physhmr.drivers.testing import rig_dict

pytestmark = pytest.mark.realtime  # drives the fakes in real time (tests/conftest.py: a loaded host)


def test_check_passes_on_fakes(capsys):
    for name in ("upper_body_dynamixel", "legs_can_mit"):
        assert cli.main(["rig", "check", str(bundled_rig(name)), "--fake-hardware"]) == 0
        out = capsys.readouterr().out
        assert out.rstrip().endswith("OK")
    assert "bus load at 200 Hz: 66.2 %" in out


def test_check_flags_factory_settings_and_says_how_to_fix(capsys):
    rig = load_rig(bundled_rig("upper_body_dynamixel"))
    # servos with the factory 500 µs return delay
    code = cli.check_rig(rig, fake=True, fake_kwargs={"return_delay": dxt.FACTORY_RETURN_DELAY})
    out = capsys.readouterr().out
    assert code == 1 and "return delay 500 µs -> set addr 9 = 0" in out and "FAIL" in out
    # --fix writes Return Delay Time 0
    assert cli.check_rig(rig, fake=True, fix=True, fake_kwargs={"return_delay": dxt.FACTORY_RETURN_DELAY}) == 0
    assert "(fixed)" in capsys.readouterr().out
    # two servos still at the factory 57600 baud do not answer at 1 Mbps
    code = cli.check_rig(rig, fake=True, fake_kwargs={"servo_baud": {3: 57600, 7: 57600}})
    out = capsys.readouterr().out
    assert code == 1
    assert "id 3 ('l_shoulder_yaw')" in out and "id 7 ('r_shoulder_yaw')" in out
    assert "Baud Rate (addr 8) = 3 (1 Mbps) and Return Delay Time (addr 9) = 0" in out


def test_rig_file_below_1mbps_is_refused(tmp_path, capsys):
    text = bundled_rig("upper_body_dynamixel").read_text().replace("baud = 1000000", "baud = 57600")
    p = tmp_path / "slow.toml"
    p.write_text(text)
    with pytest.raises(RigConfigError, match=r"rig\.baud = 57600: must be >= 1000000: .* takes 62 ms"):
        load_rig(p)
    with pytest.raises(SystemExit) as e:
        cli.main(["rig", "check", str(p)])
    assert e.value.code == 2 and "slow.toml: rig.baud = 57600" in capsys.readouterr().err


def test_zero_needs_yes_and_zeroes(capsys):
    path = str(bundled_rig("legs_can_mit"))
    assert cli.main(["rig", "zero", path, "--fake-hardware"]) == 2
    assert "--yes" in capsys.readouterr().out
    assert cli.main(["rig", "zero", path, "--fake-hardware", "--yes"]) == 0
    out = capsys.readouterr().out
    assert out.count("zeroed") == 12 and "OK" in out
    assert cli.main(["rig", "zero", str(bundled_rig("upper_body_dynamixel")), "--fake-hardware", "--yes"]) == 0
    assert capsys.readouterr().out.count("homing offset") == 10


def test_demo_and_runtime_helper(capsys):
    code = cli.main(["rig", "demo", str(bundled_rig("legs_can_mit")), "--fake-hardware", "--seconds", "0.5"])
    out = capsys.readouterr().out
    # the bundled rig's 100 ms motor watchdog: on a loaded shared host a stall can end the demo in
    # the safe state, which it then reports (exit 1); anything else must run clean
    assert code == 0 or (code == 1 and "fault host_stall" in out), out
    parser = argparse.ArgumentParser()
    cli.add_rig_arguments(parser)
    assert cli.open_rig_from_args(parser.parse_args([])) is None
    args = parser.parse_args(["--rig", str(bundled_rig("upper_body_dynamixel")), "--fake-hardware"])
    rig = cli.open_rig_from_args(args)
    try:
        assert rig.connected and rig.status().state == "idle"  # connected, torque off until start()
        assert not any(s.torque for s in rig.fake.servos.values())
        from physhmr.drivers.synthetic import SyntheticMotion
        rig.update(SyntheticMotion().frame(0.0))
        assert rig.start().ok
        assert all(s.torque for s in rig.fake.servos.values())
    finally:
        rig.close()
    bad = parser.parse_args(["--rig", "/nonexistent/rig.toml"])
    with pytest.raises(SystemExit) as e:
        cli.open_rig_from_args(bad)
    assert e.value.code == 2
    assert rig_dict("legs_can_mit")["rig"]["bus"] == "can_mit"


def test_estop_key_on_a_terminal():
    import os
    import time

    from physhmr.drivers.controller import RigController, estop_key_thread
    rig = RigController.from_file(bundled_rig("upper_body_dynamixel"), fake=True)
    master, slave = os.openpty()
    stream = os.fdopen(slave, "r")
    try:
        assert rig.start().ok
        assert estop_key_thread(rig, stream=open(os.devnull)) is None  # not a terminal: no key watcher
        t = estop_key_thread(rig, stream=stream)
        assert t is not None
        os.write(master, b"hello\n")  # other input is ignored
        time.sleep(0.1)
        assert not rig.status().estopped
        os.write(master, b"e\n")
        t.join(2.0)
        st = rig.status()
        assert st.estopped and st.state == "estop" and "e-stop (key)" in st.reason
        t0 = time.monotonic()  # the torque-off packet is on its way to the fake servos
        while any(s.torque for s in rig.fake.servos.values()) and time.monotonic() - t0 < 0.5:
            time.sleep(0.005)
        assert not any(s.torque for s in rig.fake.servos.values())
    finally:
        rig.close()
        stream.close()
        os.close(master)


def test_control_thread_realtime_priority(caplog):
    import logging
    import os
    import time

    from physhmr.drivers import controller as ctl
    from physhmr.drivers.controller import RigController
    from physhmr.drivers.synthetic import SyntheticMotion
    from physhmr.drivers.testing import rig_variant
    caplog.set_level(logging.INFO, logger="physhmr.drivers")
    rig, fake = ctl.start_fakes(rig_variant("legs_can_mit", rig={"realtime_priority": 10}))
    rc = RigController(rig, fake=fake)
    try:
        rc.update(SyntheticMotion().frame(0.0))
        assert rc.start().ok
        tid = rc._thread.native_id
        for _ in range(100):
            if "SCHED_FIFO" in caplog.text or "refused" in caplog.text:
                break
            time.sleep(0.01)
        if "refused" in caplog.text:  # no CAP_SYS_NICE here: it says so and runs normally
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER and rc.status().ok
        else:
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == 10
    finally:
        rc.close()
