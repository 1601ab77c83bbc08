"""Our DYNAMIXEL Protocol 2.0 codec against ROBOTIS's own dynamixel-sdk (4.1.0, unmodified):
the SDK's packet handler builds every instruction we build, byte for byte, and parses every
status packet we build (stuffing included), both ways round on random IDs, addresses and data.

The SDK talks to a port object; here that object only records what the SDK writes and hands it
the bytes we made (the SDK's own code does all the packing and parsing)."""

from __future__ import annotations

import dynamixel_sdk as sdk
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from vote_ctrl.drivers.dynamixel import protocol as p


class RecordingPort:
    """What the SDK calls on a port: it records the writes and reads out ``replies``."""

    def __init__(self, replies: bytes = b"") -> None:
        self.is_using = False
        self.written: list[bytes] = []
        self.pending = bytearray(replies)

    def clearPort(self) -> None:
        pass

    def writePort(self, packet: list[int]) -> int:
        self.written.append(bytes(packet))
        return len(packet)

    def readPort(self, length: int) -> list[int]:
        out = bytes(self.pending[:length])
        del self.pending[:length]
        return list(out)

    def setPacketTimeout(self, n: int) -> None:
        pass

    def setPacketTimeoutMillis(self, ms: float) -> None:
        pass

    def isPacketTimeout(self) -> bool:
        return not self.pending

    def getBaudRate(self) -> int:
        return 1_000_000


PH = sdk.PacketHandler(2.0)


def sdk_stuffed(written: bytes) -> bytes:
    """What the SDK meant to send: its ``txPacket`` computes the stuffed packet and then drops
    it (``addStuffing`` rebinds its argument when the packet grows, so the caller's list
    keeps the unstuffed bytes; :func:`test_sdk_sends_unstuffed_packets`). Its own
    ``addStuffing`` and ``updateCRC`` applied to what it wrote give the packet the protocol
    asks for."""
    packet = PH.addStuffing(list(written))
    n = (packet[5] | packet[6] << 8) + 7
    crc = PH.updateCRC(0, packet, n - 2)
    return bytes(packet[: n - 2]) + bytes([crc & 0xFF, crc >> 8])


def sdk_round_trips(data: bytes) -> bool:
    """The SDK recovers ``data`` from its own stuffed status packet. It does not always: its
    in-place unstuffing reads bytes it has already shifted, so data like
    ``FF FF FD FD FD FF FD FD`` loses a byte (:func:`test_sdk_unstuffing_loses_bytes`); those
    cases are no test of our packets."""
    packet = [*p.HEADER, 1, 0, 0, p.STATUS, 0, *data, 0, 0]
    n = len(data) + 4
    packet[5], packet[6] = n & 0xFF, n >> 8
    back = PH.removeStuffing(list(PH.addStuffing(packet)))
    return bytes(back[9 : 9 + len(data)]) == data and back[5] | back[6] << 8 == n


ids = st.integers(0, 252)
addresses = st.integers(0, 660)
# bytes rich in FF and FD, so that the FF FF FD stuffing case comes up often
payloads = st.lists(st.sampled_from([0x00, 0xFF, 0xFD, 0x01, 0x7F]) | st.integers(0, 255)).map(
    bytes
)


def test_reference_packets() -> None:
    """The published examples: ping, read, sync read, sync write, reboot."""
    assert p.ping(1).hex(" ").upper() == "FF FF FD 00 01 03 00 01 19 4E"
    assert p.read(1, 132, 4).hex().upper() == "FFFFFD000107000284000400" + "1D15"
    assert p.sync_read(132, 4, [1, 2]).hex().upper() == "FFFFFD00FE09008284000400" + "0102CEFA"
    goals = {1: p.u32(150), 2: p.u32(170)}
    assert p.sync_write(116, 4, goals).hex().upper() == (
        "FFFFFD00FE1100837400040001960000000" + "2AA0000008287"
    )
    assert p.reboot(1).hex(" ").upper() == "FF FF FD 00 01 03 00 08 2F 4E"
    assert p.status(1, 0, bytes([6, 4, 0x26])).hex(" ").upper().endswith("65 5D")


@settings(max_examples=200, deadline=None)
@given(dxl_id=ids, address=addresses, data=payloads.filter(lambda b: 0 < len(b) <= 64))
def test_write_matches_the_sdk(dxl_id: int, address: int, data: bytes) -> None:
    port = RecordingPort()
    PH.writeTxOnly(port, dxl_id, address, len(data), list(data))
    assert [sdk_stuffed(w) for w in port.written] == [p.write(dxl_id, address, data)]
    (packet,) = p.parse(p.write(dxl_id, address, data), "instruction")
    assert (packet.dxl_id, packet.inst, packet.params) == (
        dxl_id,
        p.Inst.WRITE,
        p.u16(address) + data,
    )


@settings(max_examples=200, deadline=None)
@given(dxl_id=ids, address=addresses, data=payloads.filter(lambda b: 0 < len(b) <= 64))
def test_sdk_reads_our_status(dxl_id: int, address: int, data: bytes) -> None:
    """The SDK sends its Read; our status packet (stuffed where the data needs it) answers."""
    assume(sdk_round_trips(data))
    port = RecordingPort(p.status(dxl_id, 0, data))
    got, comm, error = PH.readTxRx(port, dxl_id, address, len(data))
    assert comm == sdk.COMM_SUCCESS and error == 0
    assert bytes(got) == data
    assert port.written == [p.read(dxl_id, address, len(data))]


@settings(max_examples=100, deadline=None)
@given(dxl_id=ids, model=st.integers(0, 0xFFFF), fw=st.integers(0, 255))
def test_ping_both_ways(dxl_id: int, model: int, fw: int) -> None:
    port = RecordingPort(p.status(dxl_id, 0, model.to_bytes(2, "little") + bytes([fw])))
    number, comm, error = PH.ping(port, dxl_id)
    assert (number, comm, error) == (model, sdk.COMM_SUCCESS, 0)
    assert port.written == [p.ping(dxl_id)]


@pytest.mark.parametrize("error", [0x01, 0x04, 0x07, 0x80, 0x87])
def test_status_errors_reach_the_sdk(error: int) -> None:
    port = RecordingPort(p.status(3, error))
    comm, err = PH.write1ByteTxRx(port, 3, 64, 1)
    assert (comm, err) == (sdk.COMM_SUCCESS, error)
    assert p.parse(p.status(3, error))[0].error == error


@settings(max_examples=100, deadline=None)
@given(
    servo_ids=st.lists(ids, min_size=1, max_size=12, unique=True),
    address=addresses,
    length=st.integers(1, 16),
    seed=st.integers(0, 2**32 - 1),
)
def test_sync_read_and_fast_sync_read(
    servo_ids: list[int], address: int, length: int, seed: int
) -> None:
    import random

    rng = random.Random(seed)
    values = {
        i: bytes(rng.choice([0xFF, 0xFD, rng.randrange(256)]) for _ in range(length))
        for i in servo_ids
    }
    assume(all(sdk_round_trips(v) for v in values.values()))
    # plain Sync Read: one status per servo, in request order
    replies = b"".join(p.status(i, 0, values[i]) for i in servo_ids)
    port = RecordingPort(replies)
    group = sdk.GroupSyncRead(port, PH, address, length)
    for i in servo_ids:
        group.addParam(i)
    assert group.txRxPacket() == sdk.COMM_SUCCESS
    assert port.written == [p.sync_read(address, length, servo_ids)]
    for i in servo_ids:
        assert bytes(group.data_dict[i]) == values[i]
    # Fast Sync Read: one reply from 0xFE, parsed by the SDK and by us
    fast = p.fast_sync_status([(i, 0, values[i]) for i in servo_ids])
    port = RecordingPort(fast)
    group = sdk.GroupSyncRead(port, PH, address, length)
    for i in servo_ids:
        group.addParam(i)
    assert group.fastSyncRead() == sdk.COMM_SUCCESS
    assert port.written == [p.sync_read(address, length, servo_ids, fast=True)]
    for i in servo_ids:
        assert bytes(group.data_dict[i]) == values[i]
    (packet,) = p.parse(fast)
    entries = p.parse_fast_sync(packet.params, packet.error, length)
    assert entries == [(i, 0, values[i]) for i in servo_ids]


@settings(max_examples=100, deadline=None)
@given(
    data=st.dictionaries(ids, st.binary(min_size=4, max_size=4), min_size=1, max_size=12),
    address=addresses,
)
def test_sync_write_matches_the_sdk(data: dict[int, bytes], address: int) -> None:
    port = RecordingPort()
    group = sdk.GroupSyncWrite(port, PH, address, 4)
    for i, value in data.items():
        assert group.addParam(i, list(value))
    assert group.txPacket() == sdk.COMM_SUCCESS
    assert [sdk_stuffed(w) for w in port.written] == [p.sync_write(address, 4, data)]


def test_sdk_sends_unstuffed_packets() -> None:
    """A Write of ``FF FF FD``: the protocol stuffs it (``FF FF FD FD``, LEN 9); the SDK
    sends it unstuffed (LEN 8). A servo takes both here (no ``FF FF FD FD`` to misread)."""
    port = RecordingPort()
    PH.writeTxOnly(port, 1, 0, 3, [0xFF, 0xFF, 0xFD])
    ours = p.write(1, 0, b"\xff\xff\xfd")
    assert ours[5] == 9 and port.written[0][5] == 8
    assert sdk_stuffed(port.written[0]) == ours
    assert p.parse(port.written[0], "instruction")[0].params == b"\0\0\xff\xff\xfd"


def test_sdk_unstuffing_loses_bytes() -> None:
    """Where the SDK and the protocol part: ``FF FF FD FD FD FF FD FD`` stuffed is
    ``FF FF FD FD FD FD FF FD FD`` (one FD after the one FF FF FD); the SDK's own stuffing
    agrees with ours, its unstuffing drops a second FD, ours restores the data."""
    data = bytes.fromhex("FD4AFFFFFDFDFDFFFDFD")
    ours = p.status(1, 0, data)
    assert ours[9:-2].hex().upper() == "FD4AFFFFFDFDFDFDFFFDFD"
    assert p.parse(ours)[0].params == data
    assert not sdk_round_trips(data)


def test_reader_skips_noise_and_bad_crc() -> None:
    good = [p.status(1, 0, b"\x01\x02"), p.status(2, 0x80, b"\xff\xff\xfd\x00")]
    bad = bytearray(p.status(3, 0, b"\x09"))
    bad[-1] ^= 0xFF
    stream = b"\x00\xff\x13" + good[0] + bytes(bad) + b"\xff\xff\xfd" + good[1]
    reader = p.PacketReader("status")
    got = []
    for k in range(0, len(stream), 5):  # arrives in pieces
        got += reader.feed(stream[k : k + 5])
    assert [(g.dxl_id, g.error, g.params) for g in got] == [
        (1, 0, b"\x01\x02"),
        (2, 0x80, b"\xff\xff\xfd\x00"),
    ]
    assert reader.bad_crc == 1 and reader.junk_bytes > 0


@settings(max_examples=300, deadline=None)
@given(stream=st.binary(max_size=300))
def test_reader_never_crashes_on_hostile_bytes(stream: bytes) -> None:
    reader = p.PacketReader("status")
    for k in range(0, len(stream), 7):
        for packet in reader.feed(stream[k : k + 7]):
            assert packet.is_status
    instr = p.PacketReader("instruction")
    for packet in instr.feed(stream + p.ping(4)):
        assert not packet.is_status
