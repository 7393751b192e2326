"""A fake Dynamixel Protocol 2.0 bus on a pseudo-terminal.

The fake owns the master side of a pty; a real driver (``dynamixel_sdk.PortHandler``) opens
the slave path as if it were ``/dev/ttyUSB0``.  Every byte goes through the same framing a
real bus sees: header, byte stuffing, CRC-16.  Each servo has the X-series control-table
entries this project uses, first-order position dynamics (time constant ``tau_s``, capped at
the model's no-load speed), the Bus Watchdog (address 98, 20 ms units: on timeout the servo
stops and the register reads -1 until 0 is written), EEPROM write protection while torque is
on, the transfer time of every packet at the configured baud, and the Return Delay Time.

Injectable faults per servo (:meth:`FakeDynamixelBus.inject`):
``"silence"`` (the servo is gone: no replies, no actions), ``"crc"`` (its replies carry a bad
CRC), ``"hardware_error"`` (Hardware Error Status set, torque off, alert bit in every status),
``"slow"`` (its replies leave ``delay_ms`` late while the bus goes on: a late status packet carries
an old Realtime Tick, which is how the driver tells it from a fresh one).

Every accepted goal write is logged with the fake's monotonic time and the servo's position
then (``goal_log``), so tests can check velocity clamps and tracking from the servo's side.
"""

from __future__ import annotations

import heapq
import math
import os
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field

from . import dynamixel_tables as dxt

REG = dxt.REG


@dataclass
class GoalSample:
    t: float
    goal: int  # ticks as received
    position: float  # the servo's present position (ticks) at that moment


@dataclass
class FakeServo:
    id: int
    model: dxt.Model
    table: bytearray
    position: float  # actual ticks (Present Position = this + Homing Offset)
    velocity: float = 0.0  # ticks/s
    tau_s: float = 0.015
    last_comm: float = 0.0
    watchdog_tripped_at: float | None = None
    faults: dict = field(default_factory=dict)
    goal_log: list[GoalSample] = field(default_factory=list)

    def reg(self, name: str) -> int:
        r = REG[name]
        return dxt.from_le(self.table[r.address:r.address + r.size], r.signed)

    def set_reg(self, name: str, value: int) -> None:
        r = REG[name]
        self.table[r.address:r.address + r.size] = dxt.le(value, r.size)

    @property
    def torque(self) -> bool:
        return self.table[REG["torque_enable"].address] == 1


class FakeDynamixelBus:
    """A bus of fake X-series servos behind a pty; ``port`` is the path a driver opens."""

    def __init__(self, servos: dict[int, str], *, baud: int = 1_000_000, return_delay: int = 0,
                 tau_s: float = 0.015, initial_ticks: dict[int, float] | None = None, tick_s: float = 0.005,
                 servo_baud: dict[int, int] | None = None):
        """``servo_baud``: servos set to another baud than the bus (e.g. factory 57600) hear only noise."""
        self.baud = baud
        self.tick_s = tick_s
        self._lock = threading.RLock()
        self.servos: dict[int, FakeServo] = {}
        for sid, model_name in sorted(servos.items()):
            model = dxt.MODELS[model_name]
            table = bytearray(dxt.CONTROL_TABLE_SIZE)
            s = FakeServo(sid, model, table, float((initial_ticks or {}).get(sid, dxt.CENTER_TICK)), tau_s=tau_s)
            s.set_reg("model_number", model.number)
            s.set_reg("firmware_version", 48)
            s.set_reg("id", sid)
            s.set_reg("baud_rate", dxt.BAUD_INDEX[(servo_baud or {}).get(sid, baud)])
            s.set_reg("return_delay_time", return_delay)
            s.set_reg("operating_mode", dxt.OP_MODE_POSITION)
            s.set_reg("velocity_limit", dxt.rad_s_to_velocity(model.max_velocity))
            s.set_reg("max_position_limit", dxt.TICKS_PER_REV - 1)
            s.set_reg("min_position_limit", 0)
            s.set_reg("status_return_level", 2)
            s.set_reg("position_p_gain", 800)
            s.set_reg("goal_position", int(round(s.position)))
            s.set_reg("present_position", int(round(s.position)))
            s.set_reg("present_input_voltage", 120)
            s.set_reg("present_temperature", 30)
            s.last_comm = time.monotonic()
            self.servos[sid] = s
        self.stats = {"packets": 0, "crc_errors_in": 0, "replies": 0}
        self.raw_in: deque[bytes] = deque(maxlen=2000)  # every instruction packet as received
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        self.port = os.ttyname(self._slave)
        self._buf = bytearray()
        self._late: list[tuple[float, int, bytes]] = []  # (due, seq, packet) for slow servos
        self._pending_s = 0.0
        self._out = bytearray()
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_update = time.monotonic()

    # --- lifecycle --------------------------------------------------------------------------
    def start(self) -> "FakeDynamixelBus":
        self._thread = threading.Thread(target=self._run, name="fake-dynamixel", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # --- faults -----------------------------------------------------------------------------
    def inject(self, sid: int, fault: str, **kw) -> None:
        if fault not in ("silence", "crc", "hardware_error", "slow"):
            raise ValueError(f"unknown fake Dynamixel fault {fault!r}")
        with self._lock:
            s = self.servos[sid]
            s.faults[fault] = kw
            if fault == "hardware_error":
                s.set_reg("hardware_error_status", kw.get("bits", 0x20))
                s.set_reg("torque_enable", 0)

    def clear(self, sid: int, fault: str | None = None) -> None:
        with self._lock:
            s = self.servos[sid]
            if fault is None:
                s.faults.clear()
            else:
                s.faults.pop(fault, None)

    def positions(self) -> dict[int, float]:
        with self._lock:
            self._update(time.monotonic())
            return {sid: s.position + s.reg("homing_offset") for sid, s in self.servos.items()}

    # --- the servo loop ---------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            wait = self.tick_s
            if self._late:
                wait = max(0.0, min(wait, self._late[0][0] - time.monotonic()))
            try:
                r, _, _ = select.select([self._master], [], [], wait)
            except (OSError, ValueError):
                return
            if r:
                try:
                    chunk = os.read(self._master, 4096)
                except OSError:
                    chunk = b""
                self._buf += chunk
            while self._late and self._late[0][0] <= time.monotonic():
                _, _, late = heapq.heappop(self._late)
                self._write_out(late)
            # packets first: if this thread was held back by the host scheduler, what queued up meanwhile
            # is traffic, not silence; then the watchdogs
            while True:
                pkt = self._next_packet()
                if pkt is None:
                    break
                self._handle(pkt)
            with self._lock:
                self._update(time.monotonic(), watchdog=True)

    def _next_packet(self) -> bytes | None:
        buf = self._buf
        i = buf.find(dxt.HEADER)
        if i < 0:
            del buf[:max(0, len(buf) - 3)]
            return None
        del buf[:i]
        if len(buf) < 7:
            return None
        length = buf[5] | (buf[6] << 8)
        total = 7 + length
        if length < 3 or length > 1024:
            del buf[:1]
            return self._next_packet()
        if len(buf) < total:
            return None
        pkt = bytes(buf[:total])
        del buf[:total]
        return pkt

    def _update(self, now: float, watchdog: bool = False) -> None:
        dt = now - self._last_update
        if dt <= 0:
            return
        self._last_update = now
        for s in self.servos.values():
            wd = s.reg("bus_watchdog") if watchdog else 0  # a silent (cut-off) servo hears nothing either: its watchdog runs on
            if wd > 0 and s.watchdog_tripped_at is None and now - s.last_comm > wd * dxt.BUS_WATCHDOG_UNIT_MS / 1e3:
                s.watchdog_tripped_at = now
                s.set_reg("bus_watchdog", -1)
                s.set_reg("goal_position", int(round(s.position + s.reg("homing_offset"))))
            old = s.position
            homing = s.reg("homing_offset")
            if s.torque and s.reg("hardware_error_status") == 0 and s.watchdog_tripped_at is None:
                goal = min(max(s.reg("goal_position"), s.reg("min_position_limit")), s.reg("max_position_limit"))
                goal -= homing  # Present Position = actual + Homing Offset
                step = (goal - s.position) * (1.0 - math.exp(-dt / s.tau_s))
                vmax = s.model.max_velocity * dxt.TICKS_PER_REV / (2 * math.pi)
                s.position += max(-vmax * dt, min(vmax * dt, step))
            s.velocity = (s.position - old) / dt
            s.set_reg("present_position", int(round(s.position + homing)))
            s.set_reg("present_velocity", int(round(s.velocity * 60.0 / dxt.TICKS_PER_REV / dxt.VELOCITY_UNIT_RPM)))
            err = s.reg("goal_position") - homing - s.position if s.torque else 0.0
            s.set_reg("present_current", int(max(-1000, min(1000, 2.0 * err))))
            s.set_reg("moving", int(abs(s.velocity) > 20))
            s.set_reg("realtime_tick", int(now * 1000.0) % dxt.REALTIME_TICK_WRAP)

    def _write_out(self, pkt: bytes) -> None:
        try:
            os.write(self._master, pkt)
        except OSError:
            return
        self.stats["replies"] += 1

    def _reply(self, s: FakeServo, error: int, params: bytes = b"") -> None:
        if s.reg("hardware_error_status"):
            error |= dxt.ERR_ALERT
        pkt = bytearray(dxt.status_packet(s.id, error, params))
        if "crc" in s.faults:
            pkt[-1] ^= 0x5A
        if "slow" in s.faults:
            self._seq += 1
            heapq.heappush(self._late, (time.monotonic() + s.faults["slow"].get("delay_ms", 50.0) / 1e3, self._seq,
                                        bytes(pkt)))
            return
        # the reply goes out after the return delay and its own wire time; these add up on the bus and
        # are slept once per instruction (in _flush) to keep the fake's timing overhead small
        self._pending_s += s.reg("return_delay_time") * dxt.RETURN_DELAY_UNIT_US * 1e-6 + len(pkt) * 10.0 / self.baud
        self._out += pkt

    def _flush(self) -> None:
        if self._pending_s > 0:
            time.sleep(self._pending_s)
        self._pending_s = 0.0
        if self._out:
            self._write_out(bytes(self._out))
            self._out.clear()

    def _handle(self, pkt: bytes) -> None:
        self.stats["packets"] += 1
        self.raw_in.append(pkt)
        self._pending_s = len(pkt) * 10.0 / self.baud  # the instruction's own time on the wire
        try:
            self._handle_inner(pkt)
        finally:
            self._flush()

    def _handle_inner(self, pkt: bytes) -> None:
        dxl_id = pkt[4]
        crc = pkt[-2] | (pkt[-1] << 8)
        payload = dxt.unstuff(pkt[7:-2])
        if not payload:
            return
        inst, params = payload[0], payload[1:]
        if inst == dxt.INST_STATUS:
            return  # our own echo never arrives on a pty, but be safe
        now = time.monotonic()
        with self._lock:
            self._update(now)
            if dxt.crc16(pkt[:-2]) != crc:
                self.stats["crc_errors_in"] += 1
                s = self.servos.get(dxl_id)
                if s is not None and "silence" not in s.faults:
                    self._reply(s, dxt.ERR_CRC)
                return
            if inst == dxt.INST_PING:
                targets = sorted(self.servos) if dxl_id == dxt.BROADCAST_ID else [dxl_id]
                for sid in targets:
                    s = self._alive(sid, now)
                    if s is not None:
                        self._reply(s, 0, dxt.le(s.model.number, 2) + bytes((s.reg("firmware_version"),)))
            elif inst == dxt.INST_READ:
                s = self._alive(dxl_id, now)
                if s is None or len(params) != 4:
                    return
                addr, n = dxt.from_le(params[:2]), dxt.from_le(params[2:4])
                if addr + n > dxt.CONTROL_TABLE_SIZE:
                    self._reply(s, dxt.ERR_ACCESS)
                else:
                    self._reply(s, 0, bytes(s.table[addr:addr + n]))
            elif inst == dxt.INST_WRITE:
                s = self._alive(dxl_id, now)
                if s is None or len(params) < 3:
                    return
                err = self._write(s, dxt.from_le(params[:2]), params[2:], now)
                self._reply(s, err)
            elif inst == dxt.INST_SYNC_WRITE:
                addr, n = dxt.from_le(params[:2]), dxt.from_le(params[2:4])
                body = params[4:]
                for k in range(0, len(body) - n + 1, n + 1):
                    s = self._alive(body[k], now)
                    if s is not None:
                        self._write(s, addr, body[k + 1:k + 1 + n], now)
            elif inst == dxt.INST_SYNC_READ:
                addr, n = dxt.from_le(params[:2]), dxt.from_le(params[2:4])
                for sid in params[4:]:
                    s = self._alive(sid, now)
                    if s is not None:
                        self._reply(s, 0, bytes(s.table[addr:addr + n]))
            elif inst == dxt.INST_REBOOT:
                s = self._alive(dxl_id, now)
                if s is not None:
                    s.set_reg("hardware_error_status", 0)
                    s.set_reg("torque_enable", 0)
                    s.faults.pop("hardware_error", None)
                    self._reply(s, 0)
            else:
                s = self._alive(dxl_id, now)
                if s is not None:
                    self._reply(s, dxt.ERR_INSTRUCTION)

    def _alive(self, sid: int, now: float) -> FakeServo | None:
        s = self.servos.get(sid)
        if s is None or "silence" in s.faults or s.reg("baud_rate") != dxt.BAUD_INDEX[self.baud]:
            return None
        s.last_comm = now
        return s

    def _write(self, s: FakeServo, addr: int, data: bytes, now: float) -> int:
        if addr + len(data) > dxt.CONTROL_TABLE_SIZE:
            return dxt.ERR_ACCESS
        regs = [r for r in dxt.REG.values() if addr <= r.address < addr + len(data)]
        if not regs:
            return dxt.ERR_ACCESS
        for r in regs:
            if r.eeprom and s.torque:
                return dxt.ERR_ACCESS
            if r.name in ("model_number", "firmware_version", "hardware_error_status", "realtime_tick") or r.address >= 122:
                return dxt.ERR_ACCESS  # read-only
        values = {r.name: dxt.from_le(data[r.address - addr:r.address - addr + r.size], r.signed) for r in regs}
        if "goal_position" in values:
            if s.watchdog_tripped_at is not None:
                return dxt.ERR_ACCESS  # Bus Watchdog error: goal values are locked until 98 is cleared
            g = values["goal_position"]
            if not s.reg("min_position_limit") <= g <= s.reg("max_position_limit"):
                return dxt.ERR_DATA_LIMIT
        if "torque_enable" in values and values["torque_enable"] == 1 and s.reg("hardware_error_status"):
            return dxt.ERR_ACCESS
        if "bus_watchdog" in values:
            v = values["bus_watchdog"]
            if not 0 <= v <= 127:
                return dxt.ERR_DATA_RANGE
            if v == 0:
                s.watchdog_tripped_at = None
        s.table[addr:addr + len(data)] = data
        if "goal_position" in values:
            s.goal_log.append(GoalSample(now, values["goal_position"], s.position + s.reg("homing_offset")))
        return 0
