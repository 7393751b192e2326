"""Dynamixel X-series driver (Protocol 2.0) through ``dynamixel_sdk``.

connect: open the port at the rig's baud, ping every id (one error lists every missing id and
every model mismatch).  enable: torque off, position mode, gains, goal = present, torque on,
then arm the servos' own Bus Watchdog (address 98, 20 ms units) so a hung host stops the rig.
command: one GroupSyncWrite of goal positions.  read: one Sync Read of addresses 120..135
(Realtime Tick, PWM, present current, velocity, position); each status packet is matched to
its servo by id, so one silent servo makes only itself stale, and is time-stamped from its
Realtime Tick, so a late reply is never mistaken for a fresh one; a status with the alert bit
triggers a read of Hardware Error Status (70).  Timeouts use a monotonic clock and a blocking ``select`` instead
of the SDK's busy-wait.
"""

from __future__ import annotations

import contextlib
import logging
import select
import time

import dynamixel_sdk as sdk
import serial

from . import dynamixel_tables as dxt
from .base import Driver, DriverError, Feedback, Mode, MotorCommand
from .rig import RigConfig

try:
    import termios
    _TERMIOS_ERRORS: tuple = (termios.error,)
except ImportError:  # not POSIX
    _TERMIOS_ERRORS = ()

log = logging.getLogger("physhmr.drivers.dynamixel")
REG = dxt.REG


class MonotonicPortHandler(sdk.PortHandler):
    """``PortHandler`` with monotonic timeouts and a blocking wait instead of a spin loop."""

    def __init__(self, port_name: str, latency_ms: float = 1.0, margin_ms: float = 8.0):
        super().__init__(port_name)
        self.latency_ms = latency_ms
        self.margin_ms = margin_ms

    def getCurrentTime(self):  # noqa: N802 (SDK naming)
        return time.monotonic() * 1e3

    def setPacketTimeout(self, packet_length):  # noqa: N802
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + 2.0 * self.latency_ms + self.margin_ms

    def _check_open(self):
        if self.ser is None or not self.ser.is_open:
            raise OSError(f"{self.port_name}: serial port is closed")

    def _guard(self, fn, *a):
        """Run a pyserial call; a port closed under us (adapter unplugged) becomes OSError."""
        self._check_open()
        try:
            return fn(*a)
        except (TypeError, ValueError, AttributeError) + _TERMIOS_ERRORS as e:
            # closed mid-call (a stale descriptor: termios.error EBADF is not an OSError)
            raise OSError(f"{self.port_name}: serial port is closed ({e})") from None

    def clearPort(self):  # noqa: N802
        self._guard(super().clearPort)

    def writePort(self, packet):  # noqa: N802
        return self._guard(super().writePort, packet)

    def readPort(self, length):  # noqa: N802
        return self._guard(self._read, length)

    def _read(self, length):
        if self.ser.in_waiting == 0:
            remaining = self.packet_timeout - self.getTimeSinceStart()
            if remaining > 0:
                select.select([self.ser.fileno()], [], [], min(remaining, 50.0) / 1e3)
        return self.ser.read(length)


class StuffingPacketHandler(sdk.Protocol2PacketHandler):
    """Protocol 2.0 handler whose byte stuffing reaches the wire.

    ``Protocol2PacketHandler.addStuffing`` builds a longer list when stuffing is needed but
    rebinds it locally, and ``txPacket`` ignores the return value, so the stock SDK sends a
    payload containing ``FF FF FD`` unstuffed (a servo would take it for a new header).  Here
    the stuffed bytes replace the packet in place; ``tests/test_dynamixel_protocol.py`` checks
    the bytes on the wire.
    """

    def addStuffing(self, packet):  # noqa: N802 (SDK naming)
        stuffed = super().addStuffing(list(packet))
        packet[:] = stuffed
        return packet


def _result_text(ph, result: int, error: int = 0) -> str:
    if result != sdk.COMM_SUCCESS:
        return ph.getTxRxResult(result)
    return ph.getRxPacketError(error)


class DynamixelDriver(Driver):
    def __init__(self, rig: RigConfig, *, tries: int = 3):
        super().__init__(rig)
        if rig.bus != "dynamixel":
            raise ValueError(f"{rig.path}: DynamixelDriver needs bus = 'dynamixel', got {rig.bus!r}")
        self.cfg = rig.dynamixel
        self.tries = tries
        self.ids = [j.id for j in self.joints]
        self.port: MonotonicPortHandler | None = None
        self.ph = StuffingPacketHandler()
        self.fb = Feedback.empty(self.n)
        self.stats = {"rx_timeouts": 0, "rx_corrupt": 0, "late_replies": 0, "reads": 0, "writes": 0}
        self._tick_last: list[tuple[int, float] | None] = [None] * self.n
        self._tick_seen = [0.0] * self.n
        self._tick_offset = [0.0] * self.n
        self._write_goal: sdk.GroupSyncWrite | None = None
        self._write_torque: sdk.GroupSyncWrite | None = None
        self._sync_read_param = list(self.ids)
        self.models: dict[int, int] = {}

    # --- low level ---------------------------------------------------------------------------
    @contextlib.contextmanager
    def _config_timeouts(self, port):
        """Setup traffic (ping, register reads/writes) is not time-critical: wait longer for it."""
        saved = port.margin_ms
        port.margin_ms = max(saved, 40.0)
        try:
            yield
        finally:
            port.margin_ms = saved

    def _name(self, dxl_id: int) -> str:
        return self.joints[self.ids.index(dxl_id)].name if dxl_id in self.ids else f"id {dxl_id}"

    def _require_port(self) -> MonotonicPortHandler:
        if self.port is None or not self.port.is_open:
            raise DriverError(f"{self.rig.port}: Dynamixel bus is not connected", bus_lost=True)
        return self.port

    def _transact(self, dxl_id: int, inst: int, params: list[int], n_data: int) -> tuple[int, int, list[int]]:
        """Send one instruction and wait for *its* status: the right id and exactly ``n_data`` bytes.

        A status left over from an earlier request (late under load, or a sync-read reply) is
        skipped instead of being read as this answer.  Returns (result, error, data).
        """
        port = self._require_port()
        pkt = [0] * (10 + len(params))
        pkt[4] = dxl_id
        pkt[5] = (len(params) + 3) & 0xFF
        pkt[6] = (len(params) + 3) >> 8
        pkt[7] = inst
        pkt[8:8 + len(params)] = params
        with self._config_timeouts(port):
            result = self.ph.txPacket(port, pkt)
            if result != sdk.COMM_SUCCESS:
                port.is_using = False
                return result, 0, []
            port.setPacketTimeout(11 + n_data)
            while True:
                rx, result = self.ph.rxPacket(port, False)
                if result != sdk.COMM_SUCCESS:
                    return result, 0, []
                if rx[4] == dxl_id and (rx[5] | (rx[6] << 8)) == 4 + n_data:
                    return result, rx[8], list(rx[9:9 + n_data])
                self.stats["late_replies"] += 1

    def write(self, dxl_id: int, reg_name: str, value: int) -> None:
        """Write one register with retries; raises DriverError naming register, id and tries."""
        r = REG[reg_name]
        data = list(dxt.le(value, r.size))
        last = ""
        for attempt in range(1, self.tries + 1):
            try:
                result, error, _ = self._transact(dxl_id, dxt.INST_WRITE, list(dxt.le(r.address, 2)) + data, 0)
            except (OSError, serial.SerialException) as e:
                raise DriverError(f"{self.rig.port}: serial port failed while writing {reg_name}: {e}",
                                  (self._name(dxl_id),), bus_lost=True) from None
            if result == sdk.COMM_SUCCESS and (error & 0x7F) == 0:
                self.stats["writes"] += 1
                return
            last = _result_text(self.ph, result, error & 0x7F)
        raise DriverError(f"write {reg_name} (addr {r.address}) = {value} to id {dxl_id} ('{self._name(dxl_id)}') "
                          f"failed after {self.tries} tries: {last}", (self._name(dxl_id),))

    def read_reg(self, dxl_id: int, reg_name: str) -> int:
        """Read one register with retries; raises DriverError naming register, id and tries."""
        r = REG[reg_name]
        last = ""
        for attempt in range(1, self.tries + 1):
            try:
                result, error, data = self._transact(dxl_id, dxt.INST_READ,
                                                     list(dxt.le(r.address, 2) + dxt.le(r.size, 2)), r.size)
            except (OSError, serial.SerialException) as e:
                raise DriverError(f"{self.rig.port}: serial port failed while reading {reg_name}: {e}",
                                  (self._name(dxl_id),), bus_lost=True) from None
            if result == sdk.COMM_SUCCESS and (error & 0x7F) == 0:
                return dxt.from_le(bytes(data), r.signed)
            last = _result_text(self.ph, result, error & 0x7F)
        raise DriverError(f"read {reg_name} (addr {r.address}) from id {dxl_id} ('{self._name(dxl_id)}') "
                          f"failed after {self.tries} tries: {last}", (self._name(dxl_id),))

    # --- Driver interface --------------------------------------------------------------------
    def connect(self) -> None:
        port = MonotonicPortHandler(self.rig.port, self.cfg.latency_timer_ms, self.cfg.read_timeout_ms)
        try:
            ok = port.setBaudRate(self.rig.baud)
        except (OSError, serial.SerialException) as e:
            raise DriverError(f"{self.rig.port}: cannot open the Dynamixel port: {e}", bus_lost=True) from None
        if not ok:
            raise DriverError(f"{self.rig.port}: baud {self.rig.baud} not supported by the port handler", bus_lost=True)
        self.port = port
        missing, wrong = [], []
        for j in self.joints:
            model_number, result, error = 0, sdk.COMM_RX_TIMEOUT, 0
            for _ in range(self.tries):
                try:
                    result, error, data = self._transact(j.id, dxt.INST_PING, [], 3)
                    model_number = dxt.from_le(bytes(data[:2])) if result == sdk.COMM_SUCCESS else 0
                except (OSError, serial.SerialException) as e:
                    raise DriverError(f"{self.rig.port}: serial port failed during ping: {e}", bus_lost=True) from None
                if result == sdk.COMM_SUCCESS:
                    break
            if result != sdk.COMM_SUCCESS:
                missing.append(f"id {j.id} ('{j.name}')")
                continue
            self.models[j.id] = model_number
            want = dxt.MODELS[j.model].number
            if model_number != want:
                got = dxt.MODEL_BY_NUMBER.get(model_number)
                wrong.append(f"id {j.id} ('{j.name}') is model {model_number}"
                             f"{' (' + got.name + ')' if got else ''}, rig file says {j.model} ({want})")
        if missing or wrong:
            parts = []
            if missing:
                parts.append(f"no answer after {self.tries} pings at {self.rig.baud} baud from {', '.join(missing)}")
            if wrong:
                parts.append("; ".join(wrong))
            raise DriverError(f"{self.rig.port}: " + "; ".join(parts),
                              tuple(m.split("'")[1] for m in missing + wrong))
        self._write_goal = sdk.GroupSyncWrite(port, self.ph, REG["goal_position"].address, 4)
        self._write_torque = sdk.GroupSyncWrite(port, self.ph, REG["torque_enable"].address, 1)

    def settings(self) -> dict[int, dict[str, int]]:
        """Registers ``rig check`` inspects, per id."""
        out = {}
        for j in self.joints:
            out[j.id] = {k: self.read_reg(j.id, k) for k in
                         ("baud_rate", "return_delay_time", "operating_mode", "torque_enable", "hardware_error_status",
                          "bus_watchdog", "homing_offset")}
        return out

    def enable(self) -> None:
        wd_units = int(self.rig.safety.motor_watchdog_ms / dxt.BUS_WATCHDOG_UNIT_MS)
        for j in self.joints:
            self.write(j.id, "torque_enable", 0)
            self.write(j.id, "bus_watchdog", 0)  # clears a previous watchdog error
            hw = self.read_reg(j.id, "hardware_error_status")
            if hw:
                raise DriverError(f"id {j.id} ('{j.name}') reports hardware error ({dxt.hw_error_text(hw)}): "
                                  "fix the cause, then reboot the servo (power cycle, or `physhmr rig check RIG --reboot`)",
                                  (j.name,))
            if self.read_reg(j.id, "operating_mode") != dxt.OP_MODE_POSITION:
                self.write(j.id, "operating_mode", dxt.OP_MODE_POSITION)
            lo, hi = sorted((dxt.rad_to_ticks(j.to_motor(j.lower)), dxt.rad_to_ticks(j.to_motor(j.upper))))
            if self.read_reg(j.id, "min_position_limit") != lo:
                self.write(j.id, "min_position_limit", lo)
            if self.read_reg(j.id, "max_position_limit") != hi:
                self.write(j.id, "max_position_limit", hi)
            self.write(j.id, "position_p_gain", int(j.kp))
            self.write(j.id, "position_d_gain", int(j.kd))
            present = self.read_reg(j.id, "present_position")
            self.write(j.id, "goal_position", min(max(present, lo), hi))
        for j in self.joints:
            self.write(j.id, "torque_enable", 1)
        for j in self.joints:
            self.write(j.id, "bus_watchdog", wd_units)
        log.info("%s: %d servos in position mode, torque on, bus watchdog %d ms", self.rig.name, self.n,
                 wd_units * dxt.BUS_WATCHDOG_UNIT_MS)

    def command(self, cmd: MotorCommand) -> None:
        port = self._require_port()
        if cmd.mode is not Mode.POSITION:
            self.disable(cmd.mode)
            return
        w = self._write_goal
        w.clearParam()
        for i, j in enumerate(self.joints):
            ticks = min(max(dxt.rad_to_ticks(j.to_motor(float(cmd.position[i]))), 0), dxt.TICKS_PER_REV - 1)
            w.addParam(j.id, list(dxt.le(ticks, 4)))
        try:
            result = w.txPacket()
        except (OSError, serial.SerialException) as e:
            raise DriverError(f"{self.rig.port}: serial port failed during sync write: {e}", bus_lost=True) from None
        port.is_using = False
        if result != sdk.COMM_SUCCESS:
            raise DriverError(f"sync write goal_position failed: {self.ph.getTxRxResult(result)}", bus_lost=True)

    def read(self) -> Feedback:
        port = self._require_port()
        ids = self._sync_read_param
        try:
            result = self.ph.syncReadTx(port, dxt.READ_BLOCK_START, dxt.READ_BLOCK_LEN, ids, len(ids), False)
        except (OSError, serial.SerialException) as e:
            raise DriverError(f"{self.rig.port}: serial port failed during sync read: {e}", bus_lost=True) from None
        if result != sdk.COMM_SUCCESS:
            port.is_using = False
            raise DriverError(f"sync read request failed: {self.ph.getTxRxResult(result)}", bus_lost=True)
        pending = set(ids)
        alerts = []
        per_packet = dxt.status_len(dxt.READ_BLOCK_LEN)
        while pending:
            port.setPacketTimeout(per_packet)
            port.packet_timeout += self.cfg.return_delay_us * 1e-3
            try:
                rx, res = self.ph.rxPacket(port, False)
            except (OSError, serial.SerialException) as e:
                raise DriverError(f"{self.rig.port}: serial port failed during sync read: {e}", bus_lost=True) from None
            if res == sdk.COMM_RX_TIMEOUT:
                self.stats["rx_timeouts"] += 1
                break
            if res != sdk.COMM_SUCCESS:
                self.stats["rx_corrupt"] += 1
                continue
            sid, err = rx[4], rx[8]
            if sid not in pending or len(rx) < 9 + dxt.READ_BLOCK_LEN + 2:
                continue
            data = bytes(rx[9:9 + dxt.READ_BLOCK_LEN])
            i = ids.index(sid)
            sampled = self._sample_time(i, dxt.from_le(data[0:2]), time.monotonic())
            if sampled is None:
                self.stats["late_replies"] += 1
                continue  # a late status from an earlier request: not this cycle's answer
            pending.discard(sid)
            j = self.joints[i]
            cur = dxt.from_le(data[6:8], True)
            vel = dxt.from_le(data[8:12], True)
            pos = dxt.from_le(data[12:16], True)
            self.fb.position[i] = j.from_motor(dxt.ticks_to_rad(pos))
            self.fb.velocity[i] = dxt.velocity_to_rad_s(vel) / (j.sign * j.gear)
            self.fb.effort[i] = cur * dxt.MODELS[j.model].current_unit_ma * 1e-3 * j.sign
            self.fb.stamp[i] = sampled
            if err & dxt.ERR_ALERT:
                alerts.append(i)
            elif self.fb.error[i]:
                self.fb.error[i] = 0
                self.fb.error_text[i] = ""
        port.is_using = False
        self.stats["reads"] += 1
        for i in alerts:
            j = self.joints[i]
            try:
                bits = self.read_reg(j.id, "hardware_error_status")
            except DriverError:
                bits = -1
            self.fb.error[i] = bits if bits > 0 else 0x80
            self.fb.error_text[i] = (f"hardware error: {dxt.hw_error_text(bits)}" if bits > 0
                                     else "hardware alert (status unreadable)")
        return self.fb

    def _sample_time(self, i: int, tick: int, now: float) -> float | None:
        """Host monotonic time at which servo i sampled a status, from its Realtime Tick (ms, 15 bit).

        The servo clock's offset to the host is the smallest (arrival - tick) seen, allowed to
        creep 1 ms/s for clock drift; a reply whose tick is not newer than the last accepted one
        is a late answer to an earlier request and is rejected (None).
        """
        now_ms = now * 1e3
        last = self._tick_last[i]
        if last is None or now - self._tick_seen[i] > 10.0:
            unwrapped = float(tick)
            self._tick_offset[i] = now_ms - unwrapped
        else:
            d = (tick - last[0]) % dxt.REALTIME_TICK_WRAP
            if d == 0 or d > dxt.REALTIME_TICK_WRAP // 2:
                return None
            unwrapped = last[1] + d
            self._tick_offset[i] = min(self._tick_offset[i] + 1e-3 * (now_ms - self._tick_seen[i] * 1e3),
                                       now_ms - unwrapped)
        self._tick_last[i] = (tick, unwrapped)
        self._tick_seen[i] = now
        return (unwrapped + self._tick_offset[i]) / 1e3

    def disable(self, mode: Mode) -> None:
        if self.port is None or not self.port.is_open or self._write_torque is None:
            return
        w = self._write_torque
        w.clearParam()
        for j in self.joints:
            w.addParam(j.id, [0])
        try:
            w.txPacket()
        except (OSError, serial.SerialException) as e:
            log.error("%s: torque off failed, serial port error: %s", self.rig.port, e)
        finally:
            self.port.is_using = False

    def close(self) -> None:
        if self.port is None:
            return
        try:
            if self.port.is_open:
                self.disable(Mode.TORQUE_OFF)
                for j in self.joints:
                    try:
                        self.write(j.id, "bus_watchdog", 0)
                    except DriverError:
                        pass
                self.port.closePort()
        except (OSError, serial.SerialException) as e:
            log.error("%s: error while closing: %s", self.rig.port, e)
        self.port = None

    def reboot(self, dxl_id: int) -> None:
        port = self._require_port()
        result, error = self.ph.reboot(port, dxl_id)
        if result != sdk.COMM_SUCCESS:
            raise DriverError(f"reboot id {dxl_id} failed: {_result_text(self.ph, result, error)}", (self._name(dxl_id),))


__all__ = ["DynamixelDriver", "MonotonicPortHandler", "StuffingPacketHandler"]
