"""Fake MIT-mode CAN motors on python-can's ``virtual`` bus.

Each motor answers the same frames a Damiao / mini-cheetah motor does (enter/exit motor mode,
set zero, MIT command -> feedback on its master id), simulates a rigid joint (inertia ``J``,
viscous friction ``b``) driven by ``tau = kp (p_des - p) + kd (v_des - v) + t_ff`` clipped to the
model's torque range, and disables itself when no command arrives within its CAN timeout
(state 0xD "communication lost"; enter-motor-mode re-enables it).  Other fault states (set
``motor.state`` to 0x8..0xE) persist: the motor refuses to enable and keeps reporting them.

Faults (:meth:`FakeMitBus.inject`): ``"silence"`` (one motor is gone: no replies, no actions),
``"bad_frames"`` (one motor's replies are followed by malformed frames), ``"bus_off"`` (the
whole bus: an error frame with the bus-off class, then nothing gets through for
``duration_s``).  Every command is logged with the fake's monotonic time (``log``).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np

from .can_mit import (CAN_ERR_BUSOFF, ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO, STATE_DISABLED, STATE_ENABLED,
                      pack_feedback, unpack_command)
from .rig import MitModel

STATE_TIMEOUT = 0xD


@dataclass
class CommandSample:
    t: float
    p_des: float
    v_des: float
    kp: float
    kd: float
    t_ff: float
    position: float  # motor position when the command arrived


@dataclass
class FakeMotor:
    id: int
    master_id: int
    model: MitModel
    position: float = 0.0  # rad, motor side, after zero offset
    velocity: float = 0.0
    torque: float = 0.0
    inertia: float = 0.02
    friction: float = 0.05
    timeout_s: float = 0.1
    state: int = STATE_DISABLED
    target: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)  # p, v, kp, kd, t
    last_cmd: float = 0.0
    timed_out_at: float | None = None
    faults: dict = field(default_factory=dict)
    log: list[CommandSample] = field(default_factory=list)


class FakeMitBus:
    def __init__(self, channel: str, motors: list[FakeMotor], *, substep_s: float = 5e-4, tick_s: float = 0.005):
        self.channel = channel
        self.motors = {m.id: m for m in motors}
        self.substep_s = substep_s
        self.tick_s = tick_s
        self._lock = threading.RLock()
        self._bus = can.Bus(interface="virtual", channel=channel)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last = time.monotonic()
        self._bus_off_until = 0.0
        self.stats = {"frames_in": 0, "frames_out": 0, "dropped_bus_off": 0}

    def start(self) -> "FakeMitBus":
        self._last = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="fake-can", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._bus.shutdown()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def inject(self, motor_id: int | None, fault: str, **kw) -> None:
        with self._lock:
            if fault == "bus_off":
                self._bus_off_until = time.monotonic() + kw.get("duration_s", 0.5)
                err = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8))
                self._bus.send(err)
                return
            if fault not in ("silence", "bad_frames"):
                raise ValueError(f"unknown fake CAN fault {fault!r}")
            self.motors[motor_id].faults[fault] = kw

    def clear(self, motor_id: int, fault: str | None = None) -> None:
        with self._lock:
            m = self.motors[motor_id]
            if fault is None:
                m.faults.clear()
            else:
                m.faults.pop(fault, None)

    def positions(self) -> dict[int, float]:
        with self._lock:
            self._advance(time.monotonic())
            return {i: m.position for i, m in self.motors.items()}

    # --- simulation -------------------------------------------------------------------------
    def _advance(self, now: float) -> None:
        dt_total = now - self._last
        if dt_total <= 0:
            return
        self._last = now
        for m in self.motors.values():
            if m.state == STATE_ENABLED and now - m.last_cmd > m.timeout_s:
                m.state = STATE_TIMEOUT
                m.timed_out_at = now
        steps = max(1, int(np.ceil(dt_total / self.substep_s)))
        h = dt_total / steps
        for m in self.motors.values():
            active = m.state == STATE_ENABLED
            p_des, v_des, kp, kd, t_ff = m.target
            p, v = m.position, m.velocity
            tau = 0.0
            for _ in range(steps):
                tau = (kp * (p_des - p) + kd * (v_des - v) + t_ff) if active else 0.0
                tau = max(-m.model.t_max, min(m.model.t_max, tau))
                v += h * (tau - m.friction * v) / m.inertia
                p += h * v
            m.position, m.velocity, m.torque = p, v, tau

    def _reply(self, m: FakeMotor) -> None:
        data = pack_feedback(m.model, m.id, m.state, m.position, m.velocity, m.torque)
        self._bus.send(can.Message(arbitration_id=m.master_id, data=data, is_extended_id=False))
        self.stats["frames_out"] += 1
        if "bad_frames" in m.faults:
            self._bus.send(can.Message(arbitration_id=m.master_id, data=data[:5], is_extended_id=False))
            self._bus.send(can.Message(arbitration_id=m.master_id, data=bytes((0xF0 | ((m.id + 1) & 0xF),)) + data[1:],
                                       is_extended_id=False))
            self._bus.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=self.tick_s)
            except can.CanError:
                return
            now = time.monotonic()
            if msg is not None and msg.timestamp:
                # act at the frame's send time (the virtual bus stamps it with the wall clock): a fake
                # thread that the host scheduler held back must not see its queue as silence
                now = min(now, max(self._last, now - (time.time() - msg.timestamp)))
            with self._lock:
                self._advance(now)
                if msg is None or msg.is_error_frame:
                    continue
                self.stats["frames_in"] += 1
                if now < self._bus_off_until:
                    self.stats["dropped_bus_off"] += 1
                    continue
                m = self.motors.get(msg.arbitration_id)
                if m is None or "silence" in m.faults or len(msg.data) != 8:
                    continue
                data = bytes(msg.data)
                fault = m.state not in (STATE_DISABLED, STATE_ENABLED, STATE_TIMEOUT)  # persists until power-cycle
                if data == ENTER_MOTOR_MODE and not fault:
                    m.state = STATE_ENABLED
                    m.timed_out_at = None
                    m.target = (m.position, 0.0, 0.0, 0.0, 0.0)
                    m.last_cmd = now
                elif data == EXIT_MOTOR_MODE:
                    if not fault:
                        m.state = STATE_DISABLED
                elif data == SET_ZERO:
                    if m.state != STATE_ENABLED:
                        m.position = 0.0
                elif data not in (ENTER_MOTOR_MODE, SET_ZERO):
                    if m.state == STATE_ENABLED:
                        m.target = unpack_command(m.model, data)
                        m.last_cmd = now
                        m.log.append(CommandSample(now, *m.target, m.position))
                self._reply(m)


def fake_motors_for(rig, *, inertia: float = 0.02, initial: dict[int, float] | None = None) -> list[FakeMotor]:
    """One fake motor per joint of a CAN rig, with the rig's ids, models and CAN timeout."""
    return [FakeMotor(j.id, j.master_id, rig.mit_models[j.model], position=(initial or {}).get(j.id, 0.0),
                      inertia=inertia, timeout_s=rig.safety.motor_watchdog_ms / 1e3) for j in rig.joints]
