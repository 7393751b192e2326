"""RigController: retarget -> safety -> driver, with its own control thread.

The runtime calls, from its 30 Hz loop::

    rig = RigController.from_file("drivers/rigs/upper_body_dynamixel.toml", fake=False)
    rig.start()                 # connect, enable, ramp in from the measured pose
    rig.update(frame)           # each tick: a HumanoidFrame
    rig.hold(); rig.resume()    # hold the current pose / carry on (ramps back in)
    rig.estop()                 # always wins, latched
    rig.status()                # state, faults, per-motor staleness
    rig.close()                 # safe state, torque off / damping, release the bus

The control thread runs at the rig's ``rate_hz``: safety step (interpolating the latest
30 Hz targets) -> driver command -> driver read.  Every driver error becomes a fault and a
safe state; nothing the bus does raises out of ``update`` or the thread.  ``fake=True`` starts
the protocol-level fakes in-process and points the driver at them (``--fake-hardware``).
"""

from __future__ import annotations

import itertools
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from .base import Driver, DriverError, Feedback
from .retarget import HumanoidFrame, Retargeter
from .rig import RigConfig, load_rig
from .safety import FaultKind, FaultRecord, SafetyLayer, State

log = logging.getLogger("physhmr.drivers.controller")
_fake_channels = itertools.count()


@dataclass(frozen=True)
class MotorStatus:
    name: str
    id: int
    position: float  # joint space, rad (from the last fresh reply)
    velocity: float
    effort: float
    age_s: float  # seconds since this motor's last fresh reply (inf if never)
    stale: bool
    error: int
    error_text: str
    command: float  # last commanded position, rad


@dataclass(frozen=True)
class RigStatus:
    rig: str
    state: str
    reason: str
    estopped: bool
    bus_lost: bool
    motors: tuple[MotorStatus, ...]
    faults: tuple[FaultRecord, ...]
    cycles: int
    cycle_p50_ms: float
    cycle_p99_ms: float
    clamp_events: int
    dropped_frames: int
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.state in ("ramp", "active", "hold") and not self.estopped

    def summary(self) -> str:
        stale = [m.name for m in self.motors if m.stale]
        return (f"{self.rig}: {self.state} ({self.reason}); cycles {self.cycles}, p50 {self.cycle_p50_ms:.2f} ms, "
                f"p99 {self.cycle_p99_ms:.2f} ms" + (f"; stale {stale}" if stale else ""))


def make_driver(rig: RigConfig) -> Driver:
    if rig.bus == "dynamixel":
        from .dynamixel import DynamixelDriver
        return DynamixelDriver(rig)
    from .can_mit import CanMitDriver
    return CanMitDriver(rig)


def start_fakes(rig: RigConfig):
    """Start protocol-level fakes for a rig; returns (rig pointed at them, fake)."""
    if rig.bus == "dynamixel":
        from .fake_dynamixel import FakeDynamixelBus
        fake = FakeDynamixelBus({j.id: j.model for j in rig.joints}, baud=rig.baud,
                                return_delay=rig.dynamixel.return_delay_us // 2).start()
        return rig.with_port(fake.port), fake
    from .fake_can import FakeMitBus, fake_motors_for
    channel = f"physhmr-fake-{rig.name}-{next(_fake_channels)}"
    fake = FakeMitBus(channel, fake_motors_for(rig)).start()
    return rig.with_port(channel, "virtual"), fake


class RigController:
    def __init__(self, rig: RigConfig, driver: Driver | None = None, *, fake=None):
        self.rig = rig
        self.driver = driver if driver is not None else make_driver(rig)
        self.fake = fake
        self.retarget = Retargeter(rig)
        self.safety = SafetyLayer(rig)
        self.period = 1.0 / rig.rate_hz
        self.motor_watchdog_s = rig.safety.motor_watchdog_ms / 1e3
        self._bus_lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._fb = Feedback.empty(len(rig.joints))
        self._connected = False
        self.bus_lost = False
        self._cycles = 0
        self._lat = np.zeros(512)
        self._last_reconnect = 0.0
        self._last_io = time.monotonic()
        self.last_target = np.zeros(len(rig.joints))

    @classmethod
    def from_file(cls, path, fake: bool = False) -> "RigController":
        rig = load_rig(path)
        if fake:
            rig, fk = start_fakes(rig)
            return cls(rig, fake=fk)
        return cls(rig)

    # --- lifecycle ----------------------------------------------------------------------------
    def connect(self) -> RigStatus:
        """Open the bus and find every motor, torque still off (``start()`` does this too)."""
        try:
            with self._bus_lock:
                if not self._connected:
                    self.driver.connect()
                    self._connected = True
        except DriverError as e:
            self.bus_lost = e.bus_lost
            self.safety.fault(FaultKind.BUS_LOST if e.bus_lost else FaultKind.DRIVER_ERROR, f"connect failed: {e}",
                              time.monotonic(), e.motors, latch=False)
            self.safety.reason = f"connect failed: {e}"
        return self.status()

    @property
    def connected(self) -> bool:
        return self._connected

    def start(self, timeout_s: float = 2.0) -> RigStatus:
        """Connect (once), enable, wait for fresh feedback from every motor, ramp in.

        Never raises for bus or motor problems: the returned status says what failed.
        """
        now = time.monotonic()
        if self.safety.estopped:
            log.error("%s: start refused: e-stop latched", self.rig.name)
            return self.status()
        if self._thread is not None and self._thread.is_alive() and \
                self.safety.state in (State.RAMP, State.ACTIVE, State.HOLD):
            return self.status()  # already running: re-enabling would drop torque for a moment
        self._stop_thread()
        try:
            with self._bus_lock:
                if not self._connected:
                    self.driver.connect()
                    self._connected = True
                self.driver.enable()
                deadline = time.monotonic() + timeout_s
                while True:
                    fb = self.driver.read()
                    t = time.monotonic()
                    if (t - fb.stamp <= self.safety.stale_s).all() or t > deadline:
                        break
                self._fb = fb.copy()
                if not (t - fb.stamp <= self.safety.stale_s).all():
                    names = [self.rig.joints[i].name for i in np.nonzero(t - fb.stamp > self.safety.stale_s)[0]]
                    raise DriverError(f"no feedback from {names} after enable", tuple(names))
        except DriverError as e:
            self.bus_lost = e.bus_lost
            self.safety.state = State.SAFE
            self.safety.fault(FaultKind.BUS_LOST if e.bus_lost else FaultKind.DRIVER_ERROR, f"start failed: {e}",
                              now, e.motors)
            self._safe_now()
            return self.status()
        self.safety.start(time.monotonic(), self._fb.position)
        self.bus_lost = False
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name=f"rig-{self.rig.name}", daemon=True)
        self._thread.start()
        return self.status()

    def update(self, frame: HumanoidFrame) -> np.ndarray | None:
        """Retarget one humanoid frame and hand it to the safety layer; returns the joint targets."""
        now = time.monotonic()
        try:
            if not frame.finite():
                self.safety.set_target(np.full(len(self.rig.joints), np.nan), now)
                return None
            q = self.retarget(frame)
        except (ValueError, FloatingPointError) as e:
            self.safety.fault(FaultKind.NON_FINITE_TARGET, f"retargeting failed: {e}", now, latch=False)
            return None
        self.safety.set_target(q, now, holding=frame.holding, resetting=frame.resetting)
        self.last_target = q
        return q

    def hold(self) -> None:
        self.safety.hold_requested = True

    def resume(self) -> None:
        self.safety.hold_requested = False

    def estop(self, source: str = "api") -> None:
        """Latched e-stop: safe mode now, from this thread if the control thread does not answer."""
        self.safety.estop(time.monotonic(), source)
        if self._bus_lock.acquire(timeout=0.05):
            try:
                self._safe_now()
            finally:
                self._bus_lock.release()
        else:  # the control thread is stuck in I/O: it will send the safe state when it returns
            log.error("%s: e-stop: bus busy for 50 ms; safe state follows on the next cycle", self.rig.name)

    def reset_estop(self) -> None:
        self.safety.reset_estop()

    def close(self) -> None:
        """Safe state, disable, release the bus, stop fakes; never raises."""
        self._stop_thread()
        with self._bus_lock:
            try:
                if self._connected:
                    self.driver.disable(self.safety.safe_mode)
                    self.driver.close()
            except Exception as e:  # noqa: BLE001 - close must never raise
                log.error("%s: error while closing: %s", self.rig.name, e)
            self._connected = False
        if self.safety.state is not State.ESTOP:
            self.safety._enter(State.IDLE, "closed")
        if self.fake is not None:
            self.fake.stop()
            self.fake = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # --- status -------------------------------------------------------------------------------
    def status(self) -> RigStatus:
        now = time.monotonic()
        fb = self._fb
        sp = self.safety
        motors = tuple(MotorStatus(j.name, j.id, float(fb.position[i]), float(fb.velocity[i]), float(fb.effort[i]),
                                   float(now - fb.stamp[i]), bool(now - fb.stamp[i] > sp.stale_s), int(fb.error[i]),
                                   fb.error_text[i], float(sp.cmd_pos[i])) for i, j in enumerate(self.rig.joints))
        k = min(self._cycles, len(self._lat))
        lat = self._lat[:k] * 1e3
        p50, p99 = (float(np.percentile(lat, 50)), float(np.percentile(lat, 99))) if k else (float("nan"),) * 2
        return RigStatus(self.rig.name, sp.state.value, sp.reason, sp.estopped, self.bus_lost, motors,
                         tuple(sp.faults), self._cycles, p50, p99, sp.clamp_events, sp.dropped_frames,
                         {"driver": dict(getattr(self.driver, "stats", {}))})

    # --- the control thread -------------------------------------------------------------------
    def _stop_thread(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None

    def _safe_now(self) -> None:
        try:
            if self._connected:
                self.driver.disable(self.safety.safe_mode)
                self._last_io = time.monotonic()
        except Exception as e:  # noqa: BLE001 - the safe state is best effort by definition
            log.error("%s: could not send the safe state: %s", self.rig.name, e)

    def _cycle(self, now: float) -> None:
        if self.bus_lost:
            if now - self._last_reconnect > 0.5:
                self._last_reconnect = now
                log.warning("%s: trying to reconnect the bus", self.rig.name)
                if self.driver.reconnect():
                    self.bus_lost = False
                    log.warning("%s: bus reconnected; rig stays in its safe state until start()", self.rig.name)
            return
        cmd = self.safety.step(now, self._fb)
        t_send = time.monotonic()
        gap = t_send - self._last_io
        if gap > self.motor_watchdog_s and self.safety.state in (State.RAMP, State.ACTIVE, State.HOLD):
            # wherever the loop was held up (scheduler, GIL, a blocking call), the motors heard nothing
            self.safety.fault(FaultKind.HOST_STALL,
                              f"no command for {1e3 * gap:.0f} ms, longer than the motors' own watchdog "
                              f"({1e3 * self.motor_watchdog_s:.0f} ms): they stopped themselves", t_send)
            cmd = self.safety.safe_command()
        self.driver.command(cmd)
        self._last_io = time.monotonic()
        fb = self.driver.read()
        self._fb = fb.copy()

    def _realtime(self) -> None:
        prio = self.rig.realtime_priority
        if prio <= 0 or not hasattr(os, "sched_setscheduler"):
            return
        try:
            os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(prio))
            log.info("%s: control thread runs SCHED_FIFO priority %d", self.rig.name, prio)
        except OSError as e:
            log.warning("%s: realtime_priority %d refused (%s): needs CAP_SYS_NICE or an rtprio limit; "
                        "running with normal scheduling", self.rig.name, prio, e)

    def _loop(self) -> None:
        self._realtime()
        next_t = time.monotonic()
        self._last_io = next_t  # the time of the last command on the bus
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                with self._bus_lock:
                    self._cycle(time.monotonic())
            except DriverError as e:
                kind = FaultKind.BUS_LOST if e.bus_lost else FaultKind.DRIVER_ERROR
                self.safety.fault(kind, str(e), time.monotonic(), e.motors)
                self.bus_lost = self.bus_lost or e.bus_lost
                with self._bus_lock:
                    self._safe_now()
            except Exception as e:  # noqa: BLE001 - a bug must still end in the safe state, not a trace
                log.exception("%s: unexpected error in the control loop", self.rig.name)
                self.safety.fault(FaultKind.INTERNAL, f"{type(e).__name__}: {e}", time.monotonic())
                with self._bus_lock:
                    self._safe_now()
            t1 = time.monotonic()
            self._lat[self._cycles % len(self._lat)] = t1 - t0
            self._cycles += 1
            next_t += self.period
            if next_t < t1 - self.period:
                next_t = t1
            self._stop.wait(max(0.0, next_t - t1))


def install_estop_signal(rig: RigController, signals=(signal.SIGUSR1,)) -> None:
    """E-stop on a signal (main thread only), e.g. ``kill -USR1 <pid>`` from another terminal."""
    for s in signals:
        signal.signal(s, lambda signum, _frame: rig.estop(f"signal {signal.Signals(signum).name}"))


def estop_key_thread(rig: RigController, stream=None, key: str = "e") -> threading.Thread | None:
    """E-stop when ``key`` (or space) + Enter is typed on a terminal; blocking reads, no polling."""
    import sys
    stream = sys.stdin if stream is None else stream
    if not hasattr(stream, "isatty") or not stream.isatty():
        return None

    def watch():
        for line in stream:
            if line.strip().lower() in (key, "") or line.startswith(" "):
                rig.estop("key")
                return

    t = threading.Thread(target=watch, name="estop-key", daemon=True)
    t.start()
    return t


__all__ = ["RigController", "RigStatus", "MotorStatus", "make_driver", "start_fakes", "install_estop_signal",
           "estop_key_thread"]
