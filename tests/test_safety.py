"""SafetyLayer: clamps, ramp-in, watchdog, e-stop, staleness, per-fault safe states (explicit clocks)."""

import math

import numpy as np
import pytest

from physhmr.drivers.base import Feedback, Mode
from physhmr.drivers.safety import FaultKind, SafetyLayer, State
from physhmr.drivers.testing import rig_variant

DT = 0.01  # 100 Hz driver loop


@pytest.fixture
def dxl():
    return rig_variant("upper_body_dynamixel", safety={"ramp_s": 1.0})


@pytest.fixture
def legs():
    return rig_variant("legs_can_mit", safety={"ramp_s": 1.0})


def fresh(n, now, pos=None):
    fb = Feedback.empty(n)
    fb.stamp[:] = now
    if pos is not None:
        fb.position[:] = pos
    return fb


def run(s, t0, t1, fb_pos=None, target=None, target_every=1 / 30):
    """Step from t0 to t1 at DT, feeding fresh feedback and (optionally) a fresh target each 1/30 s."""
    cmds = []
    t = t0
    next_target = t0
    while t < t1 - 1e-9:
        if target is not None and t >= next_target:
            s.set_target(target(t) if callable(target) else target, t)
            next_target += target_every
        cmds.append((t, s.step(t, fresh(s.n, t, fb_pos))))
        t += DT
    return cmds


def test_ramp_in_from_measured_pose(dxl):
    s = SafetyLayer(dxl)
    n = s.n
    measured = np.full(n, 0.3)
    measured[3] = 1.0  # elbow
    target = np.zeros(n)
    target[3] = 0.5
    s.set_target(target, 0.0)
    s.start(0.0, measured)
    assert s.state is State.RAMP
    cmds = run(s, 0.0, 1.5, target=target)
    first = cmds[0][1]
    np.testing.assert_allclose(first.position, measured, atol=1e-12)  # no jump at enable
    mid = min(cmds, key=lambda c: abs(c[0] - 0.5))[1]
    # smoothstep(0.5) = 0.5: halfway between measured and target
    np.testing.assert_allclose(mid.position, measured + 0.5 * (target - measured), atol=0.05)
    assert s.state is State.ACTIVE
    np.testing.assert_allclose(cmds[-1][1].position, target, atol=1e-9)
    assert all(c.mode is Mode.POSITION for _, c in cmds)


def test_joint_and_velocity_clamps(dxl):
    s = SafetyLayer(dxl)
    s.start(0.0, np.zeros(s.n))
    run(s, 0.0, 1.1, target=np.zeros(s.n))
    assert s.state is State.ACTIVE
    big = np.full(s.n, 10.0)  # far beyond every upper limit
    cmds = run(s, 1.1, 4.0, target=big)
    upper = np.array([j.upper for j in dxl.joints])
    vmax = np.array([j.max_velocity for j in dxl.joints])
    np.testing.assert_allclose(cmds[-1][1].position, upper, atol=1e-9)
    assert s.clamp_events > 0
    pos = np.array([c.position for _, c in cmds])
    steps = np.abs(np.diff(pos, axis=0))
    assert (steps <= vmax * DT + 1e-9).all()
    # the clamp is active: some step runs exactly at max velocity
    assert np.isclose(steps, vmax * DT).any()
    assert (np.abs(np.array([c.velocity for _, c in cmds])) <= vmax + 1e-9).all()


def test_gain_and_torque_clamps_from_rig_file(legs):
    s = SafetyLayer(legs)
    s.start(0.0, np.zeros(s.n))
    cmd = run(s, 0.0, 0.2, target=np.zeros(s.n))[-1][1]
    np.testing.assert_array_equal(cmd.kp, [j.kp for j in legs.joints])
    np.testing.assert_array_equal(cmd.kd, [j.kd for j in legs.joints])
    assert (np.abs(cmd.torque) <= np.array([j.max_torque for j in legs.joints])).all()


@pytest.mark.parametrize("name", ["dxl", "legs"])
def test_command_watchdog_hold_then_safe(name, request):
    rig = request.getfixturevalue(name)
    s = SafetyLayer(rig)
    s.start(0.0, np.zeros(s.n))
    run(s, 0.0, 1.2, target=np.full(s.n, 0.05))
    assert s.state is State.ACTIVE
    last = s.cmd_pos.copy()
    # targets stop at t = 1.2 (last one at ~1.2); hold after 100 ms, safe after 600/500 ms
    cmds = run(s, 1.2, 2.0)
    hold = [c for t, c in cmds if 1.2 + rig.safety.hold_after_ms / 1e3 + 0.04 < t < 1.2 + rig.safety.safe_after_ms / 1e3 - 0.04]
    assert hold and all(c.mode is Mode.POSITION for c in hold)
    np.testing.assert_allclose(hold[-1].position, last, atol=1e-9)
    assert s.state is State.SAFE and s.faults[-1].kind is FaultKind.COMMAND_TIMEOUT
    safe = cmds[-1][1]
    if name == "dxl":
        assert safe.mode is Mode.TORQUE_OFF
    else:
        assert safe.mode is Mode.DAMPING and (safe.kp == 0).all() and (safe.kd == rig.safety.damping_kd).all()
    # latched: fresh targets do not bring it back, only start()
    run(s, 2.0, 2.3, target=np.zeros(s.n))
    assert s.state is State.SAFE
    s.start(2.3, np.zeros(s.n))
    assert s.state is State.RAMP


def test_estop_always_wins(legs):
    s = SafetyLayer(legs)
    s.start(0.0, np.zeros(s.n))
    run(s, 0.0, 0.5, target=np.full(s.n, 0.1))
    s.estop(0.5, "test")
    cmds = run(s, 0.5, 1.0, target=np.full(s.n, 0.2))  # fresh targets keep coming
    assert all(c.mode is Mode.DAMPING and (c.kp == 0).all() for _, c in cmds)
    assert s.state is State.ESTOP
    s.start(1.0, np.zeros(s.n))  # refused while latched
    assert s.state is State.ESTOP
    s.fault(FaultKind.COMMAND_TIMEOUT, "late", 1.0)  # no other fault overrides the e-stop
    assert s.state is State.ESTOP
    s.reset_estop()
    assert s.state is State.SAFE
    s.start(1.0, np.zeros(s.n))
    assert s.state is State.RAMP


def test_stale_feedback_hold_recover_then_safe(dxl):
    s = SafetyLayer(dxl)
    s.start(0.0, np.zeros(s.n))
    run(s, 0.0, 1.2, target=np.zeros(s.n))
    t = 1.2
    # motor 4 stops answering at t = 1.2
    for k in range(20):  # 200 ms: stale after 100 ms -> hold
        if k % 3 == 0:
            s.set_target(np.zeros(s.n), t)
        fb = fresh(s.n, t)
        fb.stamp[4] = 1.2
        cmd = s.step(t, fb)
        t += DT
    assert s.state is State.HOLD and "r_shoulder_pitch" in s.reason and cmd.mode is Mode.POSITION
    # it answers again: ramp back in, then active
    run(s, t, t + 1.2, target=np.zeros(s.n))
    assert s.state is State.ACTIVE
    # silent for good: safe after 600 ms, the fault names the motor
    t0 = t = t + 1.2
    while t < t0 + 0.8:
        s.set_target(np.zeros(s.n), t)
        fb = fresh(s.n, t)
        fb.stamp[9] = t0
        s.step(t, fb)
        t += DT
    assert s.state is State.SAFE
    f = s.faults[-1]
    assert f.kind is FaultKind.STALE_FEEDBACK and f.motors == ("neck_pitch",)


def test_hardware_error_goes_safe_at_once(dxl):
    s = SafetyLayer(dxl)
    s.start(0.0, np.zeros(s.n))
    run(s, 0.0, 0.3, target=np.zeros(s.n))
    fb = fresh(s.n, 0.3)
    fb.error[2] = 0x20
    fb.error_text[2] = "hardware error: overload"
    cmd = s.step(0.3, fb)
    assert cmd.mode is Mode.TORQUE_OFF and s.state is State.SAFE
    assert s.faults[-1].kind is FaultKind.HARDWARE_ERROR and "'l_shoulder_yaw': hardware error: overload" in s.reason


def test_non_finite_target_is_dropped(dxl):
    s = SafetyLayer(dxl)
    s.start(0.0, np.zeros(s.n))
    run(s, 0.0, 1.2, target=np.full(s.n, 0.1))
    before = s.cmd_pos.copy()
    bad = np.full(s.n, 0.1)
    bad[0] = math.nan
    assert not s.set_target(bad, 1.2)
    cmd = s.step(1.21, fresh(s.n, 1.21))
    assert np.isfinite(cmd.position).all() and s.state is State.ACTIVE
    np.testing.assert_allclose(cmd.position, before, atol=1e-9)
    assert s.dropped_frames == 1 and s.faults[-1].kind is FaultKind.NON_FINITE_TARGET


def test_holding_and_resetting_flags(dxl):
    s = SafetyLayer(dxl)
    s.start(0.0, np.zeros(s.n))
    run(s, 0.0, 1.2, target=np.zeros(s.n))
    held = s.cmd_pos.copy()
    t = 1.2
    for _ in range(10):
        s.set_target(np.full(s.n, 0.3), t, resetting=True)
        cmd = s.step(t, fresh(s.n, t))
        t += DT
    assert s.state is State.HOLD and s.reason == "avatar resetting"
    np.testing.assert_allclose(cmd.position, held)
    run(s, t, t + 0.05, target=np.full(s.n, 0.3))
    assert s.state is State.RAMP  # ramps in again, never jumps
    run(s, t + 0.05, t + 1.5, target=np.full(s.n, 0.3))
    assert s.state is State.ACTIVE
