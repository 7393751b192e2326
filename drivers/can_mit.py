"""CAN motors in MIT mode (mini-cheetah / Damiao framing) through python-can.

Frames (8 data bytes, standard ids):

* enter motor mode ``FF FF FF FF FF FF FF FC``, exit ``... FD``, set zero ``... FE`` (to the motor id);
* command (to the motor id): position 16 bit, velocity 12, kp 12, kd 12, torque 12, packed
  ``p[15:8] p[7:0] v[11:4] v[3:0]|kp[11:8] kp[7:0] kd[11:4] kd[3:0]|t[11:8] t[7:0]``, each value mapped
  linearly from the model's range (``[-p_max, p_max]``, ``[0, kp_max]`` ...) to ``0 .. 2^bits - 1``;
* feedback (from the motor, on its master id): ``state<<4 | id&0xF``, position 16 bit, velocity 12,
  torque 12, MOS and rotor temperatures; state 0 = disabled, 1 = enabled, 8.. = faults.

The driver runs inside the RigController's thread at ``rig.rate_hz`` (bus load checked <= 70 %
when the rig file is loaded); one command frame per motor per cycle, each answered by one
feedback frame.  Bus errors (error frames, bus-off, send failures) raise :class:`DriverError`
with ``bus_lost``; malformed frames are counted and dropped.  The motors' own CAN timeout
(``safety.motor_watchdog_ms``) must be set in the motors (Damiao "TIMEOUT" register; ``rig
check`` reminds) so they disable themselves when the host stops talking.
"""

from __future__ import annotations

import logging
import time

import can
import numpy as np

from .base import Driver, DriverError, Feedback, Mode, MotorCommand
from .rig import MitModel, RigConfig

log = logging.getLogger("physhmr.drivers.can_mit")

ENTER_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFC,))
EXIT_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFD,))
SET_ZERO = bytes((0xFF,) * 7 + (0xFE,))
SPECIAL_FRAMES = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", SET_ZERO: "zero"}

STATE_DISABLED = 0x0
STATE_ENABLED = 0x1
STATE_TEXT = {0x0: "disabled", 0x1: "enabled", 0x8: "over-voltage", 0x9: "under-voltage", 0xA: "over-current",
              0xB: "MOS over-temperature", 0xC: "rotor over-temperature", 0xD: "communication lost (CAN timeout)",
              0xE: "overload"}
# SocketCAN error-frame classes (linux/can/error.h)
CAN_ERR_BUSOFF = 0x00000040
CAN_ERR_CRTL = 0x00000004


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    x = min(max(float(x), lo), hi)
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command(m: MitModel, p: float, v: float, kp: float, kd: float, t: float) -> bytes:
    """One MIT command frame's data (motor units: rad, rad/s, N·m/rad, N·m·s/rad, N·m)."""
    pu = float_to_uint(p, -m.p_max, m.p_max, 16)
    vu = float_to_uint(v, -m.v_max, m.v_max, 12)
    kpu = float_to_uint(kp, 0.0, m.kp_max, 12)
    kdu = float_to_uint(kd, 0.0, m.kd_max, 12)
    tu = float_to_uint(t, -m.t_max, m.t_max, 12)
    return bytes((pu >> 8, pu & 0xFF, vu >> 4, ((vu & 0xF) << 4) | (kpu >> 8), kpu & 0xFF,
                  kdu >> 4, ((kdu & 0xF) << 4) | (tu >> 8), tu & 0xFF))


def unpack_command(m: MitModel, d: bytes) -> tuple[float, float, float, float, float]:
    pu = (d[0] << 8) | d[1]
    vu = (d[2] << 4) | (d[3] >> 4)
    kpu = ((d[3] & 0xF) << 8) | d[4]
    kdu = (d[5] << 4) | (d[6] >> 4)
    tu = ((d[6] & 0xF) << 8) | d[7]
    return (uint_to_float(pu, -m.p_max, m.p_max, 16), uint_to_float(vu, -m.v_max, m.v_max, 12),
            uint_to_float(kpu, 0.0, m.kp_max, 12), uint_to_float(kdu, 0.0, m.kd_max, 12),
            uint_to_float(tu, -m.t_max, m.t_max, 12))


def pack_feedback(m: MitModel, motor_id: int, state: int, p: float, v: float, t: float,
                  t_mos: int = 30, t_rotor: int = 30) -> bytes:
    pu = float_to_uint(p, -m.p_max, m.p_max, 16)
    vu = float_to_uint(v, -m.v_max, m.v_max, 12)
    tu = float_to_uint(t, -m.t_max, m.t_max, 12)
    return bytes(((state & 0xF) << 4 | (motor_id & 0xF), pu >> 8, pu & 0xFF, vu >> 4,
                  ((vu & 0xF) << 4) | (tu >> 8), tu & 0xFF, t_mos & 0xFF, t_rotor & 0xFF))


def unpack_feedback(m: MitModel, d: bytes) -> tuple[int, int, float, float, float, int, int]:
    """-> (id nibble, state, position, velocity, torque, MOS temp, rotor temp)."""
    if len(d) != 8:
        raise ValueError(f"MIT feedback needs 8 data bytes, got {len(d)}")
    pu = (d[1] << 8) | d[2]
    vu = (d[3] << 4) | (d[4] >> 4)
    tu = ((d[4] & 0xF) << 8) | d[5]
    return (d[0] & 0xF, d[0] >> 4, uint_to_float(pu, -m.p_max, m.p_max, 16),
            uint_to_float(vu, -m.v_max, m.v_max, 12), uint_to_float(tu, -m.t_max, m.t_max, 12), d[6], d[7])


def open_bus(rig: RigConfig) -> can.BusABC:
    kw = {"interface": rig.interface, "channel": rig.port}
    if rig.interface not in ("virtual", "socketcan"):
        kw["bitrate"] = rig.baud
    return can.Bus(**kw)


class CanMitDriver(Driver):
    def __init__(self, rig: RigConfig, *, reply_timeout_s: float | None = None):
        super().__init__(rig)
        if rig.bus != "can_mit":
            raise ValueError(f"{rig.path}: CanMitDriver needs bus = 'can_mit', got {rig.bus!r}")
        self.models = [rig.mit_models[j.model] for j in self.joints]
        self.by_master = {j.master_id: i for i, j in enumerate(self.joints)}
        self.bus: can.BusABC | None = None
        self.fb = Feedback.empty(self.n)
        self.state = np.zeros(self.n, dtype=np.int64)
        # replies should arrive well inside one cycle
        self.reply_timeout_s = reply_timeout_s if reply_timeout_s is not None else 0.6 / rig.rate_hz
        self.stats = {"sent": 0, "received": 0, "bad_frames": 0, "error_frames": 0}
        self._replied: set[int] = set()

    def _send(self, arb_id: int, data: bytes) -> None:
        if self.bus is None:
            raise DriverError(f"{self.rig.port}: CAN bus is not open", bus_lost=True)
        try:
            self.bus.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False), timeout=0.01)
        except can.CanError as e:
            raise DriverError(f"{self.rig.port}: CAN send to id 0x{arb_id:X} failed: {e}", bus_lost=True) from None
        self.stats["sent"] += 1

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.stats["error_frames"] += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                raise DriverError(f"{self.rig.port}: CAN controller is bus-off", bus_lost=True)
            log.warning("%s: CAN error frame 0x%X", self.rig.port, msg.arbitration_id)
            return
        i = self.by_master.get(msg.arbitration_id)
        if i is None or msg.is_extended_id or msg.is_remote_frame or len(msg.data) != 8 \
                or (msg.data[0] & 0xF) != (self.joints[i].id & 0xF):
            self.stats["bad_frames"] += 1
            return
        j, m = self.joints[i], self.models[i]
        _, state, p, v, t, t_mos, t_rotor = unpack_feedback(m, bytes(msg.data))
        self.fb.position[i] = j.from_motor(p)
        self.fb.velocity[i] = v / (j.sign * j.gear)
        self.fb.effort[i] = t * j.sign * j.gear
        self.fb.stamp[i] = time.monotonic()
        self.state[i] = state
        if state in (STATE_DISABLED, STATE_ENABLED):
            self.fb.error[i] = 0
            self.fb.error_text[i] = ""
        else:
            self.fb.error[i] = state
            self.fb.error_text[i] = STATE_TEXT.get(state, f"state 0x{state:X}")
        self._replied.add(i)
        self.stats["received"] += 1

    def _collect(self, deadline: float, want: set[int]) -> None:
        """Receive until every motor in ``want`` replied or the monotonic deadline passes."""
        if self.bus is None:
            raise DriverError(f"{self.rig.port}: CAN bus is not open", bus_lost=True)
        while not want <= self._replied:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            try:
                msg = self.bus.recv(timeout=remaining)
            except can.CanError as e:
                raise DriverError(f"{self.rig.port}: CAN receive failed: {e}", bus_lost=True) from None
            if msg is None:
                return
            self._handle(msg)
        # drain whatever else is already queued without waiting
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as e:
                raise DriverError(f"{self.rig.port}: CAN receive failed: {e}", bus_lost=True) from None
            if msg is None:
                return
            self._handle(msg)

    def _drain(self) -> None:
        """Drop frames still queued from earlier traffic (answers to commands sent before now)."""
        if self.bus is None:
            return
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as e:
                raise DriverError(f"{self.rig.port}: CAN receive failed: {e}", bus_lost=True) from None
            if msg is None:
                return

    def _broadcast(self, data: bytes, wait_s: float) -> set[int]:
        self._drain()
        self._replied = set()
        for j in self.joints:
            self._send(j.id, data)
        self._collect(time.monotonic() + wait_s, set(range(self.n)))
        return set(self._replied)

    # --- Driver interface ---------------------------------------------------------------------
    def connect(self) -> None:
        try:
            self.bus = open_bus(self.rig)
        except (can.CanError, OSError, ValueError) as e:
            raise DriverError(f"{self.rig.port}: cannot open CAN interface {self.rig.interface!r}: {e}",
                              bus_lost=True) from None
        replied = self._broadcast(EXIT_MOTOR_MODE, 0.1)  # a disabled motor answers with its state
        missing = [f"id 0x{j.id:X} ('{j.name}', feedback id 0x{j.master_id:X})" for i, j in enumerate(self.joints)
                   if i not in replied]
        if missing:
            raise DriverError(f"{self.rig.port}: no feedback within 100 ms from {', '.join(missing)}",
                              tuple(j.name for i, j in enumerate(self.joints) if i not in replied))

    def enable(self) -> None:
        # exit motor mode first: refreshes every motor's state and clears a CAN-timeout state (0xD)
        self._broadcast(EXIT_MOTOR_MODE, 0.1)
        faulted = [f"'{self.joints[i].name}': {self.fb.error_text[i]}" for i in range(self.n) if self.fb.error[i]]
        if faulted:
            raise DriverError("motors report faults: " + "; ".join(faulted),
                              tuple(self.joints[i].name for i in range(self.n) if self.fb.error[i]))
        replied = self._broadcast(ENTER_MOTOR_MODE, 0.1)
        deadline = time.monotonic() + 0.1
        while (self.state != STATE_ENABLED).any() and time.monotonic() < deadline:
            self._collect(deadline, set(range(self.n)) | {-1})  # late answers: the newest state wins
        missing = [j.name for i, j in enumerate(self.joints) if i not in replied or self.state[i] != STATE_ENABLED]
        if missing:
            self.disable(Mode.DAMPING)
            raise DriverError(f"{self.rig.port}: motors did not enter motor mode: {missing}", tuple(missing))
        # enter-motor-mode keeps the motors passive until the first command; hold where they are
        hold = MotorCommand(Mode.DAMPING, self.fb.position.copy(), np.zeros(self.n), np.zeros(self.n),
                            np.full(self.n, self.rig.safety.damping_kd), np.zeros(self.n))
        self.command(hold)
        self.read()
        log.info("%s: %d motors in MIT motor mode", self.rig.name, self.n)

    def command(self, cmd: MotorCommand) -> None:
        self._replied = set()
        if cmd.mode is Mode.TORQUE_OFF:
            for j in self.joints:
                self._send(j.id, EXIT_MOTOR_MODE)
            return
        damping = cmd.mode is Mode.DAMPING
        for i, j in enumerate(self.joints):
            m = self.models[i]
            g = j.sign * j.gear
            p = j.to_motor(float(cmd.position[i]))
            v = 0.0 if damping else float(cmd.velocity[i]) * g
            kp = 0.0 if damping else float(cmd.kp[i])
            kd = float(cmd.kd[i])
            t = 0.0 if damping else float(cmd.torque[i]) / g
            self._send(j.id, pack_command(m, p, v, kp, kd, t))

    def read(self) -> Feedback:
        self._collect(time.monotonic() + self.reply_timeout_s, set(range(self.n)))
        return self.fb

    def disable(self, mode: Mode) -> None:
        if self.bus is None:
            return
        try:
            if mode is Mode.DAMPING:
                kd = np.full(self.n, self.rig.safety.damping_kd)
                z = np.zeros(self.n)
                self.command(MotorCommand(Mode.DAMPING, self.fb.position.copy(), z, z, kd, z))
            else:
                self.command(MotorCommand.zeros(self.n, Mode.TORQUE_OFF))
        except DriverError as e:
            log.error("%s: could not send the safe state (%s); the motors' CAN timeout will disable them",
                      self.rig.port, e)

    def set_zero(self) -> set[int]:
        """Make the current position each motor's zero (motors must be disabled)."""
        self._broadcast(EXIT_MOTOR_MODE, 0.05)
        return self._broadcast(SET_ZERO, 0.1)

    def close(self) -> None:
        if self.bus is None:
            return
        try:
            self.disable(Mode.DAMPING)
            for j in self.joints:
                try:
                    self._send(j.id, EXIT_MOTOR_MODE)
                except DriverError:
                    break
        finally:
            try:
                self.bus.shutdown()
            except can.CanError:
                pass
            self.bus = None


__all__ = ["CanMitDriver", "pack_command", "unpack_command", "pack_feedback", "unpack_feedback",
           "float_to_uint", "uint_to_float", "ENTER_MOTOR_MODE", "EXIT_MOTOR_MODE", "SET_ZERO", "STATE_TEXT"]
