"""End to end: synthetic humanoid -> retarget -> safety -> driver -> protocol fakes.

Tracking and the velocity clamp are checked from the fakes' own logs (what the motors
received), faults are injected into the fakes, and a separate runtime process is killed to
show the servos stop by their own watchdog.
"""

import logging
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from physhmr.drivers import controller as ctl
from physhmr.drivers import dynamixel_tables as dxt
from physhmr.drivers.controller import RigController
from physhmr.drivers.fake_dynamixel import FakeDynamixelBus
from physhmr.drivers.synthetic import SyntheticMotion
from physhmr.drivers.rig import load_rig
from physhmr.drivers.testing import rig_variant

pytestmark = pytest.mark.realtime  # drives the fakes in real time (tests/conftest.py: a loaded host)

RAMP_S = 0.5
# This machine's 2 cores are shared (load average ~4 while tests run): the bundled rigs' 100 ms
# staleness/watchdog budgets are for a dedicated host.  The tests keep every mechanism and scale
# the budgets so a scheduler hiccup is not mistaken for a fault; timings asserted below are read
# back from the rig.
TOLERANT = {"stale_after_ms": 250, "hold_after_ms": 250, "safe_after_ms": 800, "motor_watchdog_ms": 300}


def make(name, **safety):
    rig = rig_variant(name, safety={"ramp_s": RAMP_S, **TOLERANT, **safety})
    rig, fake = ctl.start_fakes(rig)
    return RigController(rig, fake=fake), fake


def drive(rc, motion, seconds, t_offset=0.0, hist=None, **flags):
    """The runtime's 30 Hz loop: one humanoid frame per tick; returns [(monotonic time, joint targets)]."""
    hist = [] if hist is None else hist
    t0 = time.monotonic()
    k = 0
    while (now := time.monotonic()) - t0 < seconds:
        q = rc.update(motion.frame(t_offset + k / 30.0, **flags))
        hist.append((now, q))
        k += 1
        time.sleep(max(0.0, t0 + k / 30.0 - time.monotonic()))
    return hist


def motor_log(rc, fake, i):
    """(times, joint-space position at arrival, joint-space commanded position) from the fake's log."""
    j = rc.rig.joints[i]
    if rc.rig.bus == "dynamixel":
        log = list(fake.servos[j.id].goal_log)
        t = np.array([g.t for g in log])
        pos = np.array([j.from_motor(dxt.ticks_to_rad(g.position)) for g in log])
        cmd = np.array([j.from_motor(dxt.ticks_to_rad(g.goal)) for g in log])
    else:
        log = list(fake.motors[j.id].log)
        t = np.array([g.t for g in log])
        pos = np.array([j.from_motor(g.position) for g in log])
        cmd = np.array([j.from_motor(g.p_des) for g in log])
    return t, pos, cmd


def stalled(t, stream, max_gap, settle=0.3):
    """Mask of times t inside a gap of ``stream`` longer than max_gap, or within ``settle`` after it."""
    stream = np.asarray(stream)
    d = np.diff(stream)
    mask = np.zeros(len(t), dtype=bool)
    for a, b in zip(stream[:-1][d > max_gap], stream[1:][d > max_gap]):
        mask |= (t > a) & (t < b + settle)
    return mask


def check_velocity_clamp(rc, fake, since):
    """Every commanded step the motors received respects max_velocity (per step and over windows)."""
    quant = (2 * math.pi / 4096) if rc.rig.bus == "dynamixel" else 25 / 65535
    any_at_limit = False
    for i, j in enumerate(rc.rig.joints):
        t, _, cmd = motor_log(rc, fake, i)
        sel = t > since
        t, cmd = t[sel], cmd[sel]
        step = np.abs(np.diff(cmd))
        # the safety layer moves at most vmax * dt per cycle with dt capped at 2 periods
        assert (step <= j.max_velocity * 2.0 / rc.rig.rate_hz + 2 * quant).all(), j.name
        # over any 300 ms window the average speed stays below vmax (30 ms allowance for delivery jitter
        # on this loaded machine; without the clamp a target jump would arrive in one step)
        k = max(1, int(0.3 * rc.rig.rate_hz))
        dq = np.abs(cmd[k:] - cmd[:-k])
        dt = t[k:] - t[:-k]
        assert (dq <= j.max_velocity * (dt + 0.03) + 2 * quant).all(), j.name
        any_at_limit |= bool((step > 0.8 * j.max_velocity / rc.rig.rate_hz).any())
    return any_at_limit


class HostStalled(Exception):
    """The host stalled so often that tracking cannot be judged (not a tracking failure)."""


@pytest.mark.parametrize("name", ["upper_body_dynamixel", "legs_can_mit"])
def test_end_to_end_tracking_and_velocity_clamp(name):
    # up to three runs, only when the machine stalled too often to judge; any tracking, clamp or
    # state failure fails at once
    for attempt in range(3):
        try:
            return _tracking_run(name)
        except HostStalled as e:
            last = e
    pytest.fail(f"{last} in 3 runs")


def _tracking_run(name):
    rc, fake = make(name)
    try:
        _tracking_checks(rc, fake, name)
    except AssertionError as e:
        # the rig did what it must when the host stalls (hold, then safe): not a tracking result
        if any(f.kind.value == "host_stall" for f in rc.status().faults):
            raise HostStalled(f"the control loop stalled past the motor watchdog ({name}): {e}") from None
        raise
    finally:
        rc.close()
    if name == "upper_body_dynamixel":
        assert not any(s.torque for s in fake.servos.values())


def _usable(rc, fake, T, t_after):
    """Per joint: the motor-log samples where tracking can be judged, and the log itself.

    A loaded host can stall the process for hundreds of ms (the rig then holds, as it should);
    tracking is judged where commands flowed: drop 0.3 s after any gap of > 4 cycles (runtime
    frames or motor commands), the test's own 30 Hz loop included."""
    out = []
    for i in range(len(rc.rig.joints)):
        t, pos, _ = motor_log(rc, fake, i)
        near_gap = stalled(t, t, 4.0 / rc.rig.rate_hz) | stalled(t, T, 2.5 / 30.0)
        out.append(((t > t_after) & (t < T[-1]) & ~near_gap, t, pos))
    return out


def _tracking_checks(rc, fake, name):
    motion = SyntheticMotion(freq_hz=0.2)
    rc.update(motion.frame(0.0))
    st = rc.start()
    assert st.ok, st.faults
    hist = drive(rc, motion, RAMP_S + 3.0)
    t_after = hist[0][0] + RAMP_S + 0.3
    # judged on 1.6 s' worth of usable motor samples per joint; a loaded host (a shared CI machine)
    # leaves fewer in 3 s, so the run goes on, 3 s at a time, until it has them (at most 9 s more)
    need = int(1.6 * rc.rig.rate_hz)
    for extra in range(4):
        st = rc.status()
        assert st.state in ("active", "ramp", "hold") and not st.estopped, st.summary()  # nothing latched
        T = np.array([h[0] for h in hist])
        usable = _usable(rc, fake, T, t_after)
        n_usable = min(int(sel.sum()) for sel, _, _ in usable)
        if n_usable >= need:
            break
        if extra == 3:
            raise HostStalled(f"host stalled too often to judge tracking ({name}: {n_usable} usable samples "
                              f"in {T[-1] - t_after:.1f} s, {need} needed)")
        drive(rc, motion, 3.0, t_offset=len(hist) / 30.0, hist=hist)
    Q = np.array([h[1] for h in hist])
    rms = []
    for i, (sel, t, pos) in enumerate(usable):
        err = pos[sel] - np.interp(t[sel], T, Q[:, i])
        rms.append(math.degrees(math.sqrt(np.mean(err ** 2))))
    assert max(rms) < 3.0, dict(zip(rc.rig.joint_names, np.round(rms, 2)))
    check_velocity_clamp(rc, fake, T[0])
    # a jump in the target (the avatar teleports to another phase) is slewed at max velocity
    t_end = len(hist) / 30.0
    drive(rc, motion, 0.1, t_offset=t_end)
    t_jump = time.monotonic()
    jump = {"L_Knee_y": 1.0, "R_Knee_y": 1.0, "L_Shoulder_x": 0.7, "R_Shoulder_x": -0.7, "L_Elbow_z": -0.6,
            "R_Elbow_z": 0.6, "Neck_z": 0.6}
    for k in range(24):  # 0.8 s holding a pose far from the current one
        rc.update(motion.frame(t_end + 0.1, offsets=jump))
        time.sleep(1 / 30)
    assert check_velocity_clamp(rc, fake, t_jump)
    assert rc.status().state != "safe"


def eventually(cond, timeout=1.0):
    """True once cond() holds (commands reach the fakes asynchronously); polls every 5 ms."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            return False
        time.sleep(0.005)
    return True


def settle(rc, motion, seconds=RAMP_S + 0.3):
    rc.update(motion.frame(0.0))
    assert rc.start().ok
    drive(rc, motion, seconds)
    assert rc.status().state == "active"


def wait_state(rc, motion, state, timeout=2.0, feed=True):
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < timeout:
        if feed:
            rc.update(motion.frame(k / 30.0))
        k += 1
        if rc.status().state == state:
            return time.monotonic() - t0
        time.sleep(1 / 30)
    raise AssertionError(f"state {rc.status().state!r} ({rc.status().reason}), wanted {state!r}")


@pytest.fixture
def motion():
    return SyntheticMotion()


@pytest.mark.parametrize("fault", ["silence", "crc", "slow"])
def test_dynamixel_comm_faults_hold_then_safe(fault, motion, caplog):
    caplog.set_level(logging.WARNING, logger="physhmr.drivers")
    rc, fake = make("upper_body_dynamixel")
    try:
        settle(rc, motion)
        fake.inject(4, fault, delay_ms=400)  # older than stale_after_ms
        wait_state(rc, motion, "hold", 1.0)
        st = rc.status()
        assert st.motors[3].stale and st.motors[3].name == "l_elbow"
        wait_state(rc, motion, "safe", 2.0)
        st = rc.status()
        assert any(f.kind.value == "stale_feedback" and "l_elbow" in f.motors for f in st.faults)
        # safe state: torque off on every servo that can still hear; the faulty one stopped by itself
        # (silent servo: bus watchdog; crc/slow servos still receive and obey torque off)
        for sid, s in fake.servos.items():
            if sid == 4 and fault == "silence":
                assert eventually(lambda: s.watchdog_tripped_at is not None)
            else:
                assert eventually(lambda: not s.torque), sid
        rc.update(motion.frame(5.0))  # the run continues: updates are accepted, nothing raises
        assert "stale_feedback" in caplog.text and "l_elbow" in caplog.text and "-> safe" in caplog.text
    finally:
        rc.close()


def test_dynamixel_hardware_error_goes_safe(motion, caplog):
    caplog.set_level(logging.WARNING, logger="physhmr.drivers")
    rc, fake = make("upper_body_dynamixel")
    try:
        settle(rc, motion)
        fake.inject(6, "hardware_error", bits=0x20)
        dt = wait_state(rc, motion, "safe", 1.0)
        st = rc.status()
        # the next cycle's read sees the alert bit: not a staleness timeout (that would take 1 s here)
        assert dt < 0.6 and st.faults[-1].kind.value == "hardware_error"
        assert st.motors[5].error == 0x20 and "overload" in st.motors[5].error_text
        assert eventually(lambda: not any(s.torque for s in fake.servos.values()))
        assert "hardware_error" in caplog.text and "r_shoulder_roll" in caplog.text
        # restarting is refused by the driver while the servo reports the error, still without raising
        st = rc.start()
        assert not st.ok and "hardware error" in st.faults[-1].message
    finally:
        rc.close()


@pytest.mark.parametrize("name", ["upper_body_dynamixel", "legs_can_mit"])
def test_command_timeout_and_estop(name, motion, caplog):
    caplog.set_level(logging.WARNING, logger="physhmr.drivers")
    rc, fake = make(name)
    try:
        settle(rc, motion)
        # the runtime stops sending frames: hold after 100 ms, safe state after safe_after_ms
        t_stop = time.monotonic()
        wait_state(rc, motion, "hold", 1.0, feed=False)
        wait_state(rc, motion, "safe", 2.0, feed=False)
        assert rc.status().faults[-1].kind.value == "command_timeout"
        assert time.monotonic() - t_stop < rc.rig.safety.safe_after_ms / 1e3 + 0.6
        if name == "upper_body_dynamixel":
            assert eventually(lambda: not any(s.torque for s in fake.servos.values()))
        else:  # legs: kp = 0 damping, motors still enabled (not free-falling)
            assert eventually(lambda: all(m.state == 1 and m.target[2] == 0.0 and m.target[3] > 0.5
                                          for m in fake.motors.values()))
        # e-stop wins over a restart and fresh frames
        assert rc.start().ok
        drive(rc, motion, 0.3)
        rc.estop()
        t_e = time.monotonic()
        drive(rc, motion, 0.2)
        st = rc.status()
        assert st.state == "estop" and st.estopped
        if name == "upper_body_dynamixel":
            assert not any(s.torque for s in fake.servos.values())
            assert all(s.goal_log[-1].t < t_e + 0.1 for s in fake.servos.values())  # no goals after the e-stop
        else:
            for m in fake.motors.values():
                assert m.target[2] == 0.0  # kp = 0 since the e-stop
                assert all(c.kp == 0.0 for c in m.log if c.t > t_e + 0.1)
        assert not rc.start().ok
        assert "e-stop" in caplog.text
    finally:
        rc.close()


@pytest.mark.parametrize("fault", ["silence", "bad_frames", "bus_off"])
def test_can_faults(fault, motion, caplog):
    caplog.set_level(logging.WARNING, logger="physhmr.drivers")
    rc, fake = make("legs_can_mit")
    try:
        settle(rc, motion)
        if fault == "bad_frames":
            fake.inject(3, "bad_frames")
            drive(rc, motion, 0.5)
            st = rc.status()
            assert st.state == "active" and st.extra["driver"]["bad_frames"] > 20  # counted, dropped, run goes on
            return
        if fault == "silence":
            fake.inject(9, "silence")
            wait_state(rc, motion, "hold", 1.0)
            assert rc.status().motors[8].stale
            wait_state(rc, motion, "safe", 2.0)
            assert any("r_hip_pitch" in f.motors for f in rc.status().faults)
            fake.positions()
            assert eventually(lambda: fake.motors[9].state == 0xD)  # the silent motor disabled itself
            assert eventually(lambda: all(m.state == 1 and m.target[2] == 0.0  # the others: damping
                                          for mid, m in fake.motors.items() if mid != 9))
        else:
            fake.inject(None, "bus_off", duration_s=0.4)
            wait_state(rc, motion, "safe", 1.0)
            st = rc.status()
            assert st.bus_lost and st.faults[-1].kind.value == "bus_lost"
            time.sleep(0.3)
            # nothing got through the bus-off: every motor's own CAN timeout disabled it
            assert all(m.timed_out_at is not None for m in fake.motors.values())
            # once the bus is back the controller reconnects, and stays safe until start()
            time.sleep(0.8)
            st = rc.status()
            assert not st.bus_lost and st.state == "safe"
            assert "reconnect" in caplog.text
            assert rc.start().ok
            drive(rc, motion, RAMP_S + 0.2)
            assert rc.status().state == "active"
        assert fault in caplog.text or "bus-off" in caplog.text or "stale_feedback" in caplog.text
    finally:
        rc.close()


@pytest.mark.parametrize("name", ["upper_body_dynamixel", "legs_can_mit"])
def test_host_stall_and_non_finite_frames(name, motion, caplog):
    caplog.set_level(logging.WARNING, logger="physhmr.drivers")
    rc, fake = make(name)
    try:
        settle(rc, motion)
        # NaN frames are dropped and counted; the rig goes on with the last good target
        bad = motion.frame(1.0)
        bad.hinges[10] = float("nan")
        bad.body_pos[15, 0] = float("nan")
        for _ in range(3):
            assert rc.update(bad) is None
            drive(rc, motion, 1 / 30)
        st = rc.status()
        assert st.dropped_frames == 3 and st.state == "active"
        assert st.faults[-1].kind.value == "non_finite_target"
        # the host stalls: nothing reaches the bus for longer than the motors' own watchdog
        with rc._bus_lock:
            time.sleep(rc.motor_watchdog_s + 0.15)
        if name == "upper_body_dynamixel":
            assert all(s.watchdog_tripped_at is not None for s in fake.servos.values())  # the servos stopped
        else:
            fake.positions()
            assert all(m.state == 0xD for m in fake.motors.values())  # the motors disabled themselves
        wait_state(rc, motion, "safe", 1.0)
        assert any(f.kind.value == "host_stall" for f in rc.status().faults)
        assert "host_stall" in caplog.text
        assert rc.start().ok  # start() re-arms the motors' watchdogs
        drive(rc, motion, RAMP_S + 0.3)
        assert rc.status().state == "active"
    finally:
        rc.close()


def test_dynamixel_port_lost(motion, caplog):
    caplog.set_level(logging.WARNING, logger="physhmr.drivers")
    rc, fake = make("upper_body_dynamixel")
    try:
        settle(rc, motion)
        rc.driver.port.ser.close()  # the USB adapter is unplugged under the driver
        wait_state(rc, motion, "safe", 1.0)
        assert any(f.kind.value == "bus_lost" for f in rc.status().faults)
        # updates go on; the controller reopens the port (the pty is still there). Reconnects are tried
        # every 0.5 s; on a loaded host one try can take longer, so drive until it happened (≤ 5 s).
        deadline = time.monotonic() + 5.0
        drive(rc, motion, 0.7)
        while ("bus reconnected" not in caplog.text or rc.status().bus_lost) and time.monotonic() < deadline:
            drive(rc, motion, 0.2)
        assert "bus reconnected" in caplog.text
        st = rc.status()
        assert st.state == "safe" and not st.bus_lost  # reconnected, but safe until start()
        assert not any(f.kind.value == "internal_error" for f in st.faults)
        assert rc.start().ok
    finally:
        rc.close()


def _runtime_script(tmp_path, port):
    """The bundled upper-body rig pointed at the fake's pty, with this machine's TOLERANT budgets."""
    from physhmr.drivers.rig import bundled_rig
    swap = {"port": f'"{port}"', "ramp_s": "0.3", **{k: str(v) for k, v in TOLERANT.items()}}
    lines = []
    for ln in bundled_rig("upper_body_dynamixel").read_text().splitlines():
        key = ln.split("=")[0].strip()
        lines.append(f"{key} = {swap[key]}" if "=" in ln and key in swap else ln)
    p = tmp_path / "rig.toml"
    p.write_text("\n".join(lines) + "\n")
    rig = load_rig(p)
    assert rig.port == port and rig.safety.motor_watchdog_ms == TOLERANT["motor_watchdog_ms"]
    return p


def _spawn(rig_path):
    return subprocess.Popen([sys.executable, "-m", "physhmr.drivers.cli", "rig", "demo", str(rig_path),
                             "--seconds", "30"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait_active(fake, proc, n_goals=30, timeout=30.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if min(len(s.goal_log) for s in fake.servos.values()) >= n_goals:
            return
        if proc.poll() is not None:
            raise AssertionError(f"runtime exited early: {proc.stdout.read()}")
        time.sleep(0.05)
    raise AssertionError("runtime never drove the servos")


def test_killed_runtime_process_servos_stop_by_their_own_watchdog(tmp_path):
    rig = rig_variant("upper_body_dynamixel")
    fake = FakeDynamixelBus({j.id: j.model for j in rig.joints}, baud=rig.baud).start()
    proc = _spawn(_runtime_script(tmp_path, fake.port))
    try:
        _wait_active(fake, proc)
        wd = TOLERANT["motor_watchdog_ms"]
        assert all(s.torque and s.reg("bus_watchdog") == wd // 20 for s in fake.servos.values())
        os.kill(proc.pid, signal.SIGKILL)  # no cleanup runs in the runtime
        t_kill = time.monotonic()
        proc.wait(5)
        assert eventually(lambda: all(s.watchdog_tripped_at is not None for s in fake.servos.values()),
                          timeout=wd / 1e3 + 1.0)
        for s in fake.servos.values():
            assert s.watchdog_tripped_at - t_kill < wd / 1e3 + 0.2  # the servo's own watchdog (+ slack)
            assert s.reg("bus_watchdog") == -1
        p1 = fake.positions()
        time.sleep(0.1)
        p2 = fake.positions()
        assert all(abs(p1[k] - p2[k]) < 0.5 for k in p1)  # stopped (within rounding of a tick)
    finally:
        if proc.poll() is None:
            proc.kill()
        fake.stop()


def test_estop_by_signal_in_runtime_process(tmp_path):
    rig = rig_variant("upper_body_dynamixel")
    fake = FakeDynamixelBus({j.id: j.model for j in rig.joints}, baud=rig.baud).start()
    proc = _spawn(_runtime_script(tmp_path, fake.port))
    try:
        _wait_active(fake, proc)
        os.kill(proc.pid, signal.SIGUSR1)
        t0 = time.monotonic()
        while any(s.torque for s in fake.servos.values()) and time.monotonic() - t0 < 1.0:
            time.sleep(0.005)
        assert not any(s.torque for s in fake.servos.values())
        assert time.monotonic() - t0 < 0.5
        assert proc.poll() is None  # the runtime keeps running, e-stopped
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        fake.stop()
