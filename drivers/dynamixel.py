"""Dynamixel X-series driver (Protocol 2.0) through ``dynamixel_sdk``.

connect: open the port at the rig's baud, ping every id (one error lists every missing id and
every model mismatch).  enable: torque off, position mode, gains, goal = present, torque on,
then arm the servos' own Bus Watchdog (address 98, 20 ms units) so a hung host stops the rig.
command: one GroupSyncWrite of goal positions.  read: one Sync Read of present current,
velocity and position (addresses 126..135); each status packet is matched to its servo by id,
so one silent servo makes only itself stale; a status with the alert bit triggers a read of
Hardware Error Status (70).  Timeouts use a monotonic clock and a blocking ``select`` instead
of the SDK's busy-wait.
"""

from __future__ import annotations

import logging
import select
import time

import dynamixel_sdk as sdk
import serial

from . import dynamixel_tables as dxt
from .base import Driver, DriverError, Feedback, Mode, MotorCommand
from .rig import RigConfig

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

    def readPort(self, length):  # noqa: N802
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
        self.stats = {"rx_timeouts": 0, "rx_corrupt": 0, "reads": 0, "writes": 0}
        self._write_goal: sdk.GroupSyncWrite | None = None
        self._write_torque: sdk.GroupSyncWrite | None = None
        self._sync_read_param = list(self.ids)
        self.models: dict[int, int] = {}

    # --- low level ---------------------------------------------------------------------------
    def _name(self, dxl_id: int) -> str:
        return self.joints[self.ids.index(dxl_id)].name if dxl_id in self.ids else f"id {dxl_id}"

    def _require_port(self) -> MonotonicPortHandler:
        if self.port is None or not self.port.is_open:
            raise DriverError(f"{self.rig.port}: Dynamixel bus is not connected", bus_lost=True)
        return self.port

    def write(self, dxl_id: int, reg_name: str, value: int) -> None:
        """Write one register with retries; raises DriverError naming register, id and tries."""
        port = self._require_port()
        r = REG[reg_name]
        fn = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx, 4: self.ph.write4ByteTxRx}[r.size]
        raw = value & ((1 << (8 * r.size)) - 1)
        last = ""
        for attempt in range(1, self.tries + 1):
            try:
                result, error = fn(port, dxl_id, r.address, raw)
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
        port = self._require_port()
        r = REG[reg_name]
        fn = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[r.size]
        last = ""
        for attempt in range(1, self.tries + 1):
            try:
                value, result, error = fn(port, dxl_id, r.address)
            except (OSError, serial.SerialException) as e:
                raise DriverError(f"{self.rig.port}: serial port failed while reading {reg_name}: {e}",
                                  (self._name(dxl_id),), bus_lost=True) from None
            if result == sdk.COMM_SUCCESS and (error & 0x7F) == 0:
                if r.signed and value >= 1 << (8 * r.size - 1):
                    value -= 1 << (8 * r.size)
                return int(value)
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
                    model_number, result, error = self.ph.ping(port, j.id)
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
                                  "fix the cause, then reboot the servo (power cycle or `physhmr rig check --reboot`)",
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
            pending.discard(sid)
            data = bytes(rx[9:9 + dxt.READ_BLOCK_LEN])
            i = ids.index(sid)
            j = self.joints[i]
            cur = dxt.from_le(data[0:2], True)
            vel = dxt.from_le(data[2:6], True)
            pos = dxt.from_le(data[6:10], True)
            self.fb.position[i] = j.from_motor(dxt.ticks_to_rad(pos))
            self.fb.velocity[i] = dxt.velocity_to_rad_s(vel) / (j.sign * j.gear)
            self.fb.effort[i] = cur * dxt.MODELS[j.model].current_unit_ma * 1e-3 * j.sign
            self.fb.stamp[i] = time.monotonic()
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


def cycle_budget(rig: RigConfig, baud: int | None = None, return_delay_us: float | None = None) -> float:
    """Seconds one write + read cycle needs on the wire (see ``RigConfig.dynamixel_cycle_s``)."""
    return rig.dynamixel_cycle_s(baud, return_delay_us)


__all__ = ["DynamixelDriver", "MonotonicPortHandler", "StuffingPacketHandler", "cycle_budget"]
