"""The safety layer: every command to every driver passes through here.

It turns 30 Hz joint targets into per-cycle motor commands at the driver's rate and decides,
every cycle, which state the rig is in.  States and the defined safe state of each fault:

=====================  =====================================================================
state                  what the motors get
=====================  =====================================================================
``ramp``               from the pose measured at enable (or the held pose) to the target, over
                       ``ramp_s`` (smoothstep), velocity-clamped
``active``             the targets, interpolated between 30 Hz frames, clamped to joint limits
                       and ``max_velocity``; kp/kd/torque clamped to the rig file's values
``hold``               the last commanded pose (position control)
``safe``  (latched)    ``safe_mode``: torque off (servos) or kp = 0 damping (legs); only
                       :meth:`SafetyLayer.start` leaves it
``estop`` (latched)    the same safe mode, immediately; nothing but ``reset_estop`` + ``start``
                       leaves it and nothing overrides it
=====================  =====================================================================

======================  ============================================================  ==========
fault                   reaction                                                      run
======================  ============================================================  ==========
command timeout         no fresh target for ``hold_after_ms`` -> hold; for             continues
                        ``safe_after_ms`` -> safe
stale feedback (motor)  any motor silent for ``stale_after_ms`` -> hold; silent for     continues
                        ``safe_after_ms`` -> safe; recovers by ramping if it answers
                        again while holding
hardware error          a motor reports a fault (Dynamixel Hardware Error Status, MIT  continues
                        fault state) -> safe at once                                   (safe)
bus lost / driver       serial port gone, CAN bus-off, send failure -> safe (best      continues
error                   effort; the motors' own watchdog stops them), reconnect tries  (safe)
host stall              no bus traffic for longer than the motors' own watchdog:       continues
                        they stopped themselves -> safe                                (safe)
non-finite target       the frame is dropped and counted (-> command timeout if it     continues
                        persists)
e-stop                  safe mode at once, latched                                     continues
======================  ============================================================  ==========

"Continues" means the runtime keeps running and ``RigController.status()`` reports the fault;
nothing raises.  A software e-stop is not an e-stop: see docs/hardware.md.
"""

from __future__ import annotations

import enum
import logging
import threading
from dataclasses import dataclass

import numpy as np

from .base import Feedback, Mode, MotorCommand
from .rig import RigConfig

log = logging.getLogger("physhmr.drivers.safety")


class State(enum.Enum):
    IDLE = "idle"
    RAMP = "ramp"
    ACTIVE = "active"
    HOLD = "hold"
    SAFE = "safe"
    ESTOP = "estop"


class FaultKind(enum.Enum):
    COMMAND_TIMEOUT = "command_timeout"
    STALE_FEEDBACK = "stale_feedback"
    HARDWARE_ERROR = "hardware_error"
    BUS_LOST = "bus_lost"
    DRIVER_ERROR = "driver_error"
    HOST_STALL = "host_stall"
    NON_FINITE_TARGET = "non_finite_target"
    ESTOP = "estop"
    INTERNAL = "internal_error"


@dataclass(frozen=True)
class FaultRecord:
    kind: FaultKind
    message: str
    t: float  # monotonic
    motors: tuple[str, ...] = ()


def _smoothstep(a: float) -> float:
    a = min(max(a, 0.0), 1.0)
    return a * a * (3.0 - 2.0 * a)


class SafetyLayer:
    """State machine + clamps.  ``set_target`` may be called from any thread; ``step`` from one."""

    def __init__(self, rig: RigConfig):
        self.rig = rig
        s = rig.safety
        self.n = n = len(rig.joints)
        self.names = rig.joint_names
        self.lower = np.array([j.lower for j in rig.joints])
        self.upper = np.array([j.upper for j in rig.joints])
        self.vmax = np.array([j.max_velocity for j in rig.joints])
        self.kp = np.array([j.kp for j in rig.joints])
        self.kd = np.array([j.kd for j in rig.joints])
        self.tmax = np.array([j.max_torque for j in rig.joints])
        self.safe_mode = Mode.DAMPING if s.safe_mode == "damping" else Mode.TORQUE_OFF
        self.hold_s = s.hold_after_ms / 1e3
        self.safe_s = s.safe_after_ms / 1e3
        self.stale_s = s.stale_after_ms / 1e3
        self.ramp_s = s.ramp_s
        self.max_dt = 2.0 / rig.rate_hz
        self._lock = threading.Lock()
        self.state = State.IDLE
        self.reason = "not started"
        self.faults: list[FaultRecord] = []
        self.estopped = False
        self.hold_requested = False
        self._frame_hold = False
        self._resetting = False
        self._target: np.ndarray | None = None
        self._target_from: np.ndarray | None = None
        self._target_t = -np.inf
        self._period = 1.0 / 30.0
        self.cmd_pos = np.zeros(n)
        self.cmd_vel = np.zeros(n)
        self._t_last = None
        self._ramp_from = np.zeros(n)
        self._ramp_t0 = 0.0
        self._stale_since: float | None = None
        self.clamp_events = 0
        self.dropped_frames = 0

    # --- inputs from the runtime -------------------------------------------------------------
    def _interp(self, now: float) -> np.ndarray | None:
        if self._target is None:
            return None
        a = min(max((now - self._target_t) / self._period, 0.0), 1.0)
        return self._target_from + a * (self._target - self._target_from)

    def set_target(self, q: np.ndarray, now: float, *, holding: bool = False, resetting: bool = False) -> bool:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (self.n,) or not np.isfinite(q).all():
            self.dropped_frames += 1
            self.fault(FaultKind.NON_FINITE_TARGET, f"target dropped: shape {q.shape}, finite={np.isfinite(q).all()}",
                       now, latch=False)
            return False
        clipped = np.clip(q, self.lower, self.upper)
        if (clipped != q).any():
            self.clamp_events += 1
        with self._lock:
            cur = self._interp(now)
            if self._target is not None and np.isfinite(self._target_t):
                gap = now - self._target_t
                if 1.0 / 240.0 < gap < 0.25:
                    self._period = min(max(0.8 * self._period + 0.2 * gap, 1.0 / 120.0), 0.1)
            self._target_from = clipped.copy() if cur is None else cur
            self._target = clipped
            self._target_t = now
            self._frame_hold = bool(holding)
            self._resetting = bool(resetting)
        return True

    def fault(self, kind: FaultKind, message: str, now: float, motors: tuple[str, ...] = (), *,
              latch: bool = True) -> None:
        """Record a fault; ``latch`` sends the rig to its safe state at once."""
        rec = FaultRecord(kind, message, now, tuple(motors))
        if not self.faults or (self.faults[-1].kind, self.faults[-1].message) != (kind, message):
            self.faults.append(rec)
            del self.faults[:-100]
            (log.error if latch else log.warning)("%s: %s: %s", self.rig.name, kind.value, message)
        if latch and self.state not in (State.ESTOP, State.IDLE):
            self._enter(State.SAFE, f"{kind.value}: {message}")

    def estop(self, now: float, source: str = "api") -> None:
        self.estopped = True
        self.fault(FaultKind.ESTOP, f"e-stop ({source})", now, latch=False)
        self._enter(State.ESTOP, f"e-stop ({source})")

    def reset_estop(self) -> None:
        self.estopped = False
        if self.state is State.ESTOP:
            self._enter(State.SAFE, "e-stop reset; call start() to ramp in again")

    def _enter(self, state: State, reason: str) -> None:
        if state is not self.state:
            lvl = logging.INFO if state in (State.RAMP, State.ACTIVE) else logging.WARNING
            log.log(lvl, "%s: %s -> %s (%s)", self.rig.name, self.state.value, state.value, reason)
        self.state = state
        self.reason = reason

    def start(self, now: float, measured: np.ndarray) -> None:
        """Leave IDLE/SAFE: ramp from the measured pose.  Refused while e-stopped."""
        if self.estopped:
            log.error("%s: start refused: e-stop is latched (reset_estop() first)", self.rig.name)
            return
        m = np.clip(np.asarray(measured, dtype=np.float64), self.lower, self.upper)
        self.cmd_pos = m.copy()
        self.cmd_vel[:] = 0.0
        self._ramp_from = m.copy()
        self._ramp_t0 = now
        self._t_last = now
        self._stale_since = None
        with self._lock:
            if self._target is None or now - self._target_t > self.hold_s:
                # no live target yet: ramp toward the current pose (hold) until frames arrive
                self._target = m.copy()
                self._target_from = m.copy()
                self._target_t = now
        self._enter(State.RAMP, "enabled: ramping in from the measured pose")

    # --- the per-cycle decision --------------------------------------------------------------
    def safe_command(self) -> MotorCommand:
        z = np.zeros(self.n)
        kd = np.full(self.n, self.rig.safety.damping_kd) if self.safe_mode is Mode.DAMPING else z.copy()
        return MotorCommand(self.safe_mode, self.cmd_pos.copy(), z.copy(), z.copy(), kd, z.copy())

    def step(self, now: float, fb: Feedback) -> MotorCommand:
        dt = 0.0 if self._t_last is None else min(max(now - self._t_last, 0.0), self.max_dt)
        self._t_last = now
        if self.estopped or self.state is State.ESTOP:
            self.state = State.ESTOP
            return self.safe_command()
        if self.state in (State.IDLE, State.SAFE):
            return self.safe_command()

        # motor faults
        bad = np.nonzero(fb.error != 0)[0]
        if len(bad):
            names = tuple(self.names[i] for i in bad)
            msg = "; ".join(f"'{self.names[i]}': {fb.error_text[i] or fb.error[i]}" for i in bad)
            self.fault(FaultKind.HARDWARE_ERROR, msg, now, names)
            return self.safe_command()
        age = now - fb.stamp
        stale = np.nonzero(age > self.stale_s)[0]
        with self._lock:
            target = self._interp(now)
            cmd_age = now - self._target_t
            frame_hold, resetting = self._frame_hold, self._resetting
        hold_reason = None
        if len(stale):
            if self._stale_since is None:
                self._stale_since = now
            names = tuple(self.names[i] for i in stale)
            worst = float(np.max(np.minimum(age[stale], 1e9)))
            if now - self._stale_since + self.stale_s > self.safe_s:
                self.fault(FaultKind.STALE_FEEDBACK, f"no feedback from {list(names)} for {1e3 * worst:.0f} ms", now,
                           names)
                return self.safe_command()
            hold_reason = f"stale feedback from {list(names)} ({1e3 * worst:.0f} ms)"
        else:
            self._stale_since = None
        if cmd_age > self.safe_s:
            self.fault(FaultKind.COMMAND_TIMEOUT, f"no fresh target for {1e3 * cmd_age:.0f} ms", now)
            return self.safe_command()
        if hold_reason is None and cmd_age > self.hold_s:
            hold_reason = f"no fresh target for {1e3 * cmd_age:.0f} ms"
        if hold_reason is None and (self.hold_requested or frame_hold or resetting):
            hold_reason = "hold requested" if not resetting else "avatar resetting"

        if hold_reason is not None:
            self._enter(State.HOLD, hold_reason)
            goal = self.cmd_pos.copy()
        else:
            if self.state is State.HOLD:
                self._ramp_from = self.cmd_pos.copy()
                self._ramp_t0 = now
                self._enter(State.RAMP, "cause of hold cleared: ramping back in")
            if self.state is State.RAMP:
                a = (now - self._ramp_t0) / self.ramp_s
                goal = self._ramp_from + _smoothstep(a) * (target - self._ramp_from)
                if a >= 1.0:
                    self._enter(State.ACTIVE, "ramp complete")
            else:
                goal = target
        goal = np.clip(goal, self.lower, self.upper)
        step = np.clip(goal - self.cmd_pos, -self.vmax * dt, self.vmax * dt)
        new = np.clip(self.cmd_pos + step, self.lower, self.upper)
        self.cmd_vel = (new - self.cmd_pos) / dt if dt > 0 else np.zeros(self.n)
        self.cmd_pos = new
        return MotorCommand(Mode.POSITION, new.copy(), self.cmd_vel.copy(), self.kp.copy(), self.kd.copy(),
                            np.clip(np.zeros(self.n), -self.tmax, self.tmax))


__all__ = ["SafetyLayer", "State", "FaultKind", "FaultRecord"]
