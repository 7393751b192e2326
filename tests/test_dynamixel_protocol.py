"""Protocol 2.0 byte-exact: golden vectors (ROBOTIS e-manual examples), and the SDK's bytes on the
wire of the fake pty bus."""

import dynamixel_sdk as sdk
import pytest

from physhmr.drivers import dynamixel_tables as dxt
from physhmr.drivers.dynamixel import MonotonicPortHandler, StuffingPacketHandler
from physhmr.drivers.fake_dynamixel import FakeDynamixelBus

pytestmark = pytest.mark.realtime  # drives the fakes in real time (tests/conftest.py: a loaded host)


def hx(s: str) -> bytes:
    return bytes.fromhex(s)


# e-manual Protocol 2.0 examples (instruction packets) and a ping status of an XM430-W210 (model 1030, fw 0x26)
PING_1 = hx("FF FF FD 00 01 03 00 01 19 4E")
READ_POS_1 = hx("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15")
WRITE_GOAL_512_1 = hx("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")
SYNC_WRITE_150_170 = hx("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87")
SYNC_READ_POS_1_2 = hx("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA")
PING_STATUS_1030 = hx("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")


def test_crc16_check_value():
    # CRC-16/BUYPASS (poly 0x8005, init 0, no reflection) check value over "123456789"
    assert dxt.crc16(b"123456789") == 0xFEE8


def test_packet_builder_matches_golden_vectors():
    assert dxt.packet(1, dxt.INST_PING) == PING_1
    assert dxt.packet(1, dxt.INST_READ, dxt.le(132, 2) + dxt.le(4, 2)) == READ_POS_1
    assert dxt.packet(1, dxt.INST_WRITE, dxt.le(116, 2) + dxt.le(512, 4)) == WRITE_GOAL_512_1
    assert dxt.sync_write_packet(116, 4, {1: 150, 2: 170}) == SYNC_WRITE_150_170
    assert dxt.sync_read_packet(132, 4, [1, 2]) == SYNC_READ_POS_1_2
    assert dxt.status_packet(1, 0, dxt.le(1030, 2) + bytes([0x26])) == PING_STATUS_1030


def test_byte_stuffing():
    assert dxt.stuff(hx("03 FF FF FD 01")) == hx("03 FF FF FD FD 01")
    assert dxt.unstuff(hx("03 FF FF FD FD 01")) == hx("03 FF FF FD 01")
    # write 0x00FDFFFF (bytes FF FF FD 00) to Homing Offset (20) of id 1: length grows by one, CRC over stuffed bytes
    pkt = dxt.packet(1, dxt.INST_WRITE, dxt.le(20, 2) + dxt.le(0x00FDFFFF, 4))
    assert pkt[:7] == hx("FF FF FD 00 01 0A 00")
    assert pkt[7:-2] == hx("03 14 00 FF FF FD FD 00")
    assert dxt.crc16(pkt[:-2]) == pkt[-2] | (pkt[-1] << 8)


# The fake answers from a thread of this process; on a loaded, shared host (CI) a reply can take
# longer than the driver's 8 ms margin for a servo on the wire.  These tests check bytes and status
# codes, not timing, so their port waits up to a second (timeouts are tested in test_dynamixel_driver
# and test_hardware_e2e).
LOADED_HOST_MARGIN_MS = 1000.0


@pytest.fixture
def bus():
    fake = FakeDynamixelBus({1: "XM430-W350", 2: "XM430-W210"}, baud=1_000_000).start()
    port = MonotonicPortHandler(fake.port, margin_ms=LOADED_HOST_MARGIN_MS)
    assert port.openPort()
    yield fake, port, StuffingPacketHandler()
    port.closePort()
    fake.stop()


def _received(fake, n_before):
    return list(fake.raw_in)[n_before:]


def test_sdk_bytes_on_the_wire_match_golden(bus):
    fake, port, ph = bus
    n = len(fake.raw_in)
    model, res, err = ph.ping(port, 1)
    assert (res, err, model) == (sdk.COMM_SUCCESS, 0, 1020)
    value, res, err = ph.read4ByteTxRx(port, 1, 132)
    assert res == sdk.COMM_SUCCESS and value == 2048
    res, err = ph.write4ByteTxRx(port, 1, 116, 512)
    assert (res, err) == (sdk.COMM_SUCCESS, 0)
    w = sdk.GroupSyncWrite(port, ph, 116, 4)
    w.addParam(1, list(dxt.le(150, 4)))
    w.addParam(2, list(dxt.le(170, 4)))
    assert w.txPacket() == sdk.COMM_SUCCESS
    r = sdk.GroupSyncRead(port, ph, 132, 4)
    r.addParam(1)
    r.addParam(2)
    assert r.txRxPacket() == sdk.COMM_SUCCESS
    got = _received(fake, n)
    assert got[0] == PING_1
    assert got[1] == READ_POS_1
    assert got[2] == WRITE_GOAL_512_1
    assert got[3] == SYNC_WRITE_150_170
    assert got[4] == SYNC_READ_POS_1_2
    assert fake.servos[1].reg("goal_position") == 150 and fake.servos[2].reg("goal_position") == 170


def test_driver_handler_stuffs_and_fake_unstuffs(bus):
    fake, port, ph = bus
    n = len(fake.raw_in)
    res, err = ph.write4ByteTxRx(port, 1, 20, 0x00FDFFFF)
    assert (res, err) == (sdk.COMM_SUCCESS, 0)
    stuffed = dxt.packet(1, dxt.INST_WRITE, dxt.le(20, 2) + dxt.le(0x00FDFFFF, 4))
    assert _received(fake, n)[0] == stuffed
    assert fake.servos[1].reg("homing_offset") == 0x00FDFFFF
    # the stock SDK handler sends the same write unstuffed (why StuffingPacketHandler exists)
    n = len(fake.raw_in)
    sdk.PacketHandler(2.0).write4ByteTxRx(port, 1, 20, 0x00FDFFFF)
    assert _received(fake, n)[0] != stuffed and len(_received(fake, n)[0]) == len(stuffed) - 1


def test_fake_status_errors(bus):
    fake, port, ph = bus
    # EEPROM is write-protected while torque is on: access error (7)
    assert ph.write1ByteTxRx(port, 1, 64, 1) == (sdk.COMM_SUCCESS, 0)
    assert ph.write1ByteTxRx(port, 1, 11, 1) == (sdk.COMM_SUCCESS, dxt.ERR_ACCESS)
    # outside Min/Max Position Limit: data limit error (6)
    assert ph.write4ByteTxRx(port, 1, 116, 5000) == (sdk.COMM_SUCCESS, dxt.ERR_DATA_LIMIT)
    # a corrupted instruction CRC gets a CRC-error status (3)
    bad = bytearray(PING_1)
    bad[-1] ^= 0xFF
    port.clearPort()
    port.writePort(bytes(bad))
    port.setPacketTimeout(14)
    rx, res = ph.rxPacket(port, False)
    assert res == sdk.COMM_SUCCESS and rx[8] == dxt.ERR_CRC
    assert fake.stats["crc_errors_in"] == 1
    # injected reply corruption: the SDK sees a corrupt packet
    fake.inject(2, "crc")
    _, res, _ = ph.ping(port, 2)
    assert res == sdk.COMM_RX_CORRUPT
    fake.clear(2)
    # hardware error: alert bit in every status, torque refused
    fake.inject(2, "hardware_error", bits=0x04)
    _, res, err = ph.read1ByteTxRx(port, 2, 70)
    assert res == sdk.COMM_SUCCESS and err & dxt.ERR_ALERT
    assert ph.read1ByteTxRx(port, 2, 70)[0] == 0x04
    assert ph.write1ByteTxRx(port, 2, 64, 1)[1] & 0x7F == dxt.ERR_ACCESS
    # reboot clears it
    assert ph.reboot(port, 2)[0] == sdk.COMM_SUCCESS
    assert ph.read1ByteTxRx(port, 2, 70)[:2] == (0, sdk.COMM_SUCCESS)


def test_fake_transfer_time_follows_baud():
    import time
    for baud, lo_ms in ((57600, 2 * 14 * 10 / 57600 * 1e3), (1_000_000, 0.0)):
        fake = FakeDynamixelBus({1: "XM430-W350"}, baud=baud).start()
        port = MonotonicPortHandler(fake.port, margin_ms=LOADED_HOST_MARGIN_MS)  # lower bounds only
        port.openPort()
        port.baudrate = baud
        port.tx_time_per_byte = 10_000.0 / baud
        ph = sdk.PacketHandler(2.0)
        t = time.monotonic()
        for _ in range(5):
            assert ph.read4ByteTxRx(port, 1, 132)[1] == sdk.COMM_SUCCESS
        per = (time.monotonic() - t) / 5 * 1e3
        port.closePort()
        fake.stop()
        # request 14 B + reply 15 B at 57600 baud = 5.0 ms on the wire
        assert per >= lo_ms
        if baud == 57600:
            assert per >= 29 * 10 / 57600 * 1e3
