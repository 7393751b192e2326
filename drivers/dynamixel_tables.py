"""Dynamixel X-series (Protocol 2.0) register tables, units and packet framing.

Only the control-table entries this project uses (XM430 e-manual addresses, identical across
the X series we support).  Packet framing (CRC-16, byte stuffing) is written out here because
the fake servo and the golden-vector tests need it byte for byte; the real driver sends
through ``dynamixel_sdk`` and is checked against the same vectors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Register:
    name: str
    address: int
    size: int  # bytes
    eeprom: bool = False  # writable only while torque is off
    signed: bool = False


_REGS = (
    Register("model_number", 0, 2, True),
    Register("firmware_version", 6, 1, True),
    Register("id", 7, 1, True),
    Register("baud_rate", 8, 1, True),
    Register("return_delay_time", 9, 1, True),  # 2 µs units
    Register("drive_mode", 10, 1, True),
    Register("operating_mode", 11, 1, True),
    Register("homing_offset", 20, 4, True, signed=True),
    Register("velocity_limit", 44, 4, True),
    Register("max_position_limit", 48, 4, True),
    Register("min_position_limit", 52, 4, True),
    Register("torque_enable", 64, 1),
    Register("led", 65, 1),
    Register("status_return_level", 68, 1),
    Register("hardware_error_status", 70, 1),
    Register("position_d_gain", 80, 2),
    Register("position_i_gain", 82, 2),
    Register("position_p_gain", 84, 2),
    Register("bus_watchdog", 98, 1, signed=True),  # 20 ms units; -1 (0xFF) after a timeout
    Register("goal_position", 116, 4, signed=True),
    Register("realtime_tick", 120, 2),  # ms, wraps at 32768
    Register("moving", 122, 1),
    Register("moving_status", 123, 1),
    Register("present_pwm", 124, 2, signed=True),
    Register("present_current", 126, 2, signed=True),
    Register("present_velocity", 128, 4, signed=True),
    Register("present_position", 132, 4, signed=True),
    Register("present_input_voltage", 144, 2),
    Register("present_temperature", 146, 1),
)
REG: dict[str, Register] = {r.name: r for r in _REGS}
CONTROL_TABLE_SIZE = 147

# The block read every cycle (addresses 120..135): Realtime Tick (when the servo sampled the data,
# so a late status packet cannot pass for fresh), moving, moving status, PWM, current, velocity, position.
READ_BLOCK_START = REG["realtime_tick"].address
READ_BLOCK_LEN = 16
REALTIME_TICK_WRAP = 32768

TICKS_PER_REV = 4096
CENTER_TICK = 2048
VELOCITY_UNIT_RPM = 0.229
BUS_WATCHDOG_UNIT_MS = 20.0
RETURN_DELAY_UNIT_US = 2
GAIN_MAX = 16383
OP_MODE_POSITION = 3

# Baud Rate register (address 8) value for each rate.
BAUD_INDEX = {9600: 0, 57600: 1, 115200: 2, 1_000_000: 3, 2_000_000: 4, 3_000_000: 5, 4_000_000: 6, 4_500_000: 7}
BAUD_FROM_INDEX = {v: k for k, v in BAUD_INDEX.items()}
FACTORY_BAUD = 57600
FACTORY_RETURN_DELAY = 250  # register units (500 µs)

# Hardware Error Status (address 70) bits.
HW_ERROR_BITS = {0: "input voltage", 2: "overheating", 3: "motor encoder", 4: "electrical shock", 5: "overload"}


@dataclass(frozen=True)
class Model:
    name: str
    number: int
    max_velocity: float  # rad/s at the output, no load, 12 V
    current_unit_ma: float  # Present Current unit (mA)


MODELS: dict[str, Model] = {
    "XM430-W350": Model("XM430-W350", 1020, 46 * 2 * math.pi / 60, 2.69),
    "XM430-W210": Model("XM430-W210", 1030, 77 * 2 * math.pi / 60, 2.69),
    "XL430-W250": Model("XL430-W250", 1060, 57 * 2 * math.pi / 60, 1.0),
    "XM540-W270": Model("XM540-W270", 1120, 30 * 2 * math.pi / 60, 2.69),
}
MODEL_BY_NUMBER = {m.number: m for m in MODELS.values()}

# --- Protocol 2.0 --------------------------------------------------------------------------

HEADER = bytes((0xFF, 0xFF, 0xFD, 0x00))
BROADCAST_ID = 0xFE
INST_PING = 0x01
INST_READ = 0x02
INST_WRITE = 0x03
INST_REBOOT = 0x08
INST_STATUS = 0x55
INST_SYNC_READ = 0x82
INST_SYNC_WRITE = 0x83
# status packet error field
ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERR_ALERT = 0x80  # hardware error: read Hardware Error Status


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16 (polynomial 0x8005, initial 0, no reflection) as Protocol 2.0 uses."""
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD in instruction+parameters (byte stuffing)."""
    out = bytearray()
    for b in payload:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(payload: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(payload):
        b = payload[i]
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF and i + 1 < len(payload) \
                and payload[i + 1] == 0xFD:
            i += 1  # drop the stuffed byte
        i += 1
    return bytes(out)


def packet(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """A complete Protocol 2.0 packet (instruction or status) with stuffing and CRC."""
    body = stuff(bytes((instruction,)) + bytes(params))
    length = len(body) + 2
    head = HEADER + bytes((dxl_id, length & 0xFF, length >> 8))
    pkt = head + body
    crc = crc16(pkt)
    return pkt + bytes((crc & 0xFF, crc >> 8))


def status_packet(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    return packet(dxl_id, INST_STATUS, bytes((error,)) + bytes(params))


def le(value: int, size: int) -> bytes:
    return int(value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def from_le(data: bytes, signed: bool = False) -> int:
    return int.from_bytes(bytes(data), "little", signed=signed)


def sync_write_packet(address: int, size: int, values: dict[int, int]) -> bytes:
    params = bytearray(le(address, 2) + le(size, 2))
    for dxl_id, v in values.items():
        params += bytes((dxl_id,)) + le(v, size)
    return packet(BROADCAST_ID, INST_SYNC_WRITE, bytes(params))


def sync_read_packet(address: int, size: int, ids: list[int]) -> bytes:
    return packet(BROADCAST_ID, INST_SYNC_READ, le(address, 2) + le(size, 2) + bytes(ids))


# Unstuffed lengths used for timing budgets (stuffing adds at most a byte per FF FF FD).
def sync_write_len(n: int, size: int) -> int:
    return 14 + n * (1 + size)


def sync_read_len(n: int) -> int:
    return 14 + n


def status_len(n_params: int) -> int:
    return 11 + n_params


def rad_to_ticks(rad: float) -> int:
    return int(round(CENTER_TICK + rad * TICKS_PER_REV / (2 * math.pi)))


def ticks_to_rad(ticks: float) -> float:
    return (ticks - CENTER_TICK) * 2 * math.pi / TICKS_PER_REV


def velocity_to_rad_s(raw: int) -> float:
    return raw * VELOCITY_UNIT_RPM * 2 * math.pi / 60.0


def rad_s_to_velocity(v: float) -> int:
    return int(round(v * 60.0 / (2 * math.pi * VELOCITY_UNIT_RPM)))


def hw_error_text(bits: int) -> str:
    names = [n for b, n in HW_ERROR_BITS.items() if bits & (1 << b)]
    return ", ".join(names) if names else f"0x{bits:02X}"
