"""The Futaba codec against the hand-verified vectors of PROTOCOL.md, plus property tests.

The vectors are written out byte by byte as PROTOCOL.md gives them: the codec must produce and
accept exactly these, so a bug shared by encoder and decoder cannot hide here.
"""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from wormcore import protocol as p
from wormcore.errors import ChecksumError, PacketError, ProtocolError


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(text)


# (what PROTOCOL.md calls it, the bytes it gives, how we build it)
COMMAND_VECTORS = [
    (
        "servo 1 goal position 0.0 deg",
        "FA AF 01 00 1E 02 01 00 00 1C",
        lambda: p.write_register(1, "goal_position", 0.0),
    ),
    (
        "servo 1 goal position 90.0 deg",
        "FA AF 01 00 1E 02 01 84 03 9B",
        lambda: p.write_register(1, "goal_position", 90.0),
    ),
    (
        "servo 1 torque on",
        "FA AF 01 00 24 01 01 01 24",
        lambda: p.write_register(1, "torque_enable", p.TorqueMode.ON),
    ),
    (
        "servo 1 torque brake",
        "FA AF 01 00 24 01 01 02 27",
        lambda: p.write_register(1, "torque_enable", p.TorqueMode.BRAKE),
    ),
    (
        "servo 1 max torque 80 %",
        "FA AF 01 00 23 01 01 50 72",
        lambda: p.write_register(1, "max_torque", 80),
    ),
    (
        "long: servo1 10.0, servo2 10.0, servo5 50.0 deg",
        "FA AF 00 00 1E 03 03 01 64 00 02 64 00 05 F4 01 ED",
        lambda: p.goal_positions({1: 10.0, 2: 10.0, 5: 50.0}),
    ),
    (
        "servo 1: return the 42..59 block",
        "FA AF 01 09 00 00 01 09",
        lambda: p.read_block(1, p.ReplySelect.PRESENT),
    ),
    (
        "servo 1: return 2 bytes from address 0x2A",
        "FA AF 01 0F 2A 02 00 26",
        lambda: p.read_memory(1, 0x2A, 2),
    ),
    (
        "servo 1: write torque on AND return the 42..59 block",
        "FA AF 01 09 24 01 01 01 2D",
        lambda: p.write_register(1, "torque_enable", p.TorqueMode.ON, reply=p.ReplySelect.PRESENT),
    ),
    (
        "servo 1: write ROM area to flash",
        "FA AF 01 40 FF 00 00 BE",
        lambda: p.special(1, p.CommandFlag.WRITE_FLASH),
    ),
    ("servo 1: reboot", "FA AF 01 20 FF 00 00 DE", lambda: p.special(1, p.CommandFlag.REBOOT)),
    # Futaba's ACK request (the ping), sums by hand: 01^01^FF^00^00 = FF, 05^01^FF = FB,
    # 7F^01^FF = 81.
    ("servo 1: ACK request", "FA AF 01 01 FF 00 00 FF", lambda: p.ack_request(1)),
    ("servo 5: ACK request", "FA AF 05 01 FF 00 00 FB", lambda: p.ack_request(5)),
    ("servo 127: ACK request", "FA AF 7F 01 FF 00 00 81", lambda: p.ack_request(127)),
]

REPLY_VECTOR = "FD DF 01 00 2A 12 01 4E FB 00 00 00 00 06 00 2D 00 E4 02 00 00 00 00 00 00 40"


@pytest.mark.parametrize(
    ("meaning", "wire", "build"), COMMAND_VECTORS, ids=[v[0] for v in COMMAND_VECTORS]
)
def test_command_vectors_encode_exactly(meaning, wire, build):
    assert build() == hexbytes(wire), meaning


@pytest.mark.parametrize(
    ("meaning", "wire", "build"), COMMAND_VECTORS, ids=[v[0] for v in COMMAND_VECTORS]
)
def test_command_vectors_decode_and_reencode(meaning, wire, build):
    packet = p.decode_command(hexbytes(wire))
    assert packet.encode() == hexbytes(wire), meaning


def test_decoded_vectors_mean_what_protocol_md_says():
    goal = p.decode_command(hexbytes("FA AF 01 00 1E 02 01 84 03 9B"))
    assert isinstance(goal, p.CommandPacket)
    assert (goal.servo_id, goal.address, goal.count) == (1, 0x1E, 1)
    assert p.REGISTER["goal_position"].decode(goal.data) == pytest.approx(90.0)

    long_packet = p.decode_command(hexbytes("FA AF 00 00 1E 03 03 01 64 00 02 64 00 05 F4 01 ED"))
    assert isinstance(long_packet, p.LongPacket)
    assert long_packet.length == 3
    decoded = {sid: p.REGISTER["goal_position"].decode(d) for sid, d in long_packet.records}
    assert decoded == pytest.approx({1: 10.0, 2: 10.0, 5: 50.0})

    read = p.decode_command(hexbytes("FA AF 01 0F 2A 02 00 26"))
    assert isinstance(read, p.CommandPacket)
    assert p.reply_range(read) == (0x2A, 2)
    assert p.expected_reply_bytes(read) == 10

    block = p.decode_command(hexbytes("FA AF 01 09 00 00 01 09"))
    assert isinstance(block, p.CommandPacket)
    assert p.reply_range(block) == (42, 18)
    assert p.expected_reply_bytes(block) == 26

    flash = p.decode_command(hexbytes("FA AF 01 40 FF 00 00 BE"))
    assert isinstance(flash, p.CommandPacket)
    assert flash.command_flags == p.CommandFlag.WRITE_FLASH
    assert p.expected_reply_bytes(flash) == 0

    ping = p.decode_command(hexbytes("FA AF 01 01 FF 00 00 FF"))
    assert isinstance(ping, p.CommandPacket)
    assert (ping.servo_id, ping.reply_select, ping.address, ping.length, ping.count) == (
        1,
        p.ReplySelect.ACK,
        0xFF,
        0,
        0,
    )
    assert ping.command_flags == p.CommandFlag.NONE
    assert p.expected_reply_bytes(ping) == 1  # the bare ACK byte 07
    assert p.reply_range(ping) is None


def test_reply_vector_decodes_to_the_documented_values():
    packet = p.decode_reply(hexbytes(REPLY_VECTOR))
    assert (packet.servo_id, packet.flags, packet.address, len(packet.data)) == (1, 0, 0x2A, 18)
    state = p.decode_present(packet)
    assert state.position_deg == pytest.approx(-120.2)
    assert state.time_s == 0
    assert state.speed_deg_per_s == 0
    assert state.current_ma == 6
    assert state.temperature_c == 45
    assert state.voltage_v == pytest.approx(7.40)


def test_reply_vector_encodes_exactly():
    data = hexbytes(REPLY_VECTOR)[7:-1]
    assert p.reply(1, 0x2A, data) == hexbytes(REPLY_VECTOR)


def test_reply_status_flags():
    packet = p.ReplyPacket(3, 0x80 | 0x20 | 0x02, 0x2A, bytes(18))
    assert p.ReplyFlag.TEMPERATURE_ERROR in packet.status
    assert p.ReplyFlag.TEMPERATURE_ALARM in packet.status
    assert p.ReplyFlag.BAD_PACKET in packet.status
    assert p.ReplyFlag.FLASH_ERROR not in packet.status


def test_memory_map_units():
    assert p.REGISTER["goal_time"].encode(1.5) == (150).to_bytes(2, "little")
    assert p.REGISTER["present_voltage"].decode((960).to_bytes(2, "little")) == pytest.approx(9.6)
    assert p.REGISTER["goal_position"].encode(-0.1) == hexbytes("FF FF")
    assert p.return_delay_s(0) == pytest.approx(100e-6)
    assert p.return_delay_s(4) == pytest.approx(300e-6)
    assert p.BAUD_RATE_CODES[0x07] == 115200
    assert p.baud_rate_code(115200) == 0x07
    assert p.baud_rate_code(460800) == 0x0A
    assert p.baud_rate_code(9600) == 0x00
    assert p.byte_time_s(115200) == pytest.approx(86.8e-6, rel=1e-3)


def test_memory_map_has_no_overlapping_registers():
    used: dict[int, str] = {}
    for reg in p.REGISTERS:
        for addr in range(reg.address, reg.end):
            assert addr not in used, f"{reg.name} overlaps {used[addr]} at {addr:#x}"
            used[addr] = reg.name
    assert max(used) < p.MEMORY_SIZE


def test_decode_registers_only_whole_fields():
    data = p.REGISTER["present_position"].encode(12.3) + b"\x00"
    fields = p.decode_registers(0x2A, data)
    assert fields == {"present_position": pytest.approx(12.3)}


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: p.write_register(0, "goal_position", 0.0), "servo ID 0"),
        (lambda: p.write_register(128, "goal_position", 0.0), "servo ID 128"),
        (lambda: p.write_register(1, "goal_position", 4000.0), "does not fit"),
        (lambda: p.write_register(1, "present_position", 1.0), "read-only"),
        (lambda: p.write_register(1, "no_such_thing", 1.0), "unknown register"),
        (lambda: p.write(p.BROADCAST_ID, 0x24, b"\x01", p.ReplySelect.ACK), "broadcast"),
        (lambda: p.read_memory(1, 0x7F, 2), "outside the map"),
        (lambda: p.long_write(0x1E, {1: b"\x00\x00", 2: b"\x00"}), "must all be 2 bytes"),
        (lambda: p.long_write(0x1E, {}), "at least one servo"),
        (lambda: p.special(1, p.CommandFlag.FACTORY_RESET), "not sent by wormd"),
        (lambda: p.ack_request(0), "servo ID 0"),
        (lambda: p.ack_request(p.BROADCAST_ID), "servo ID 255"),
        (lambda: p.ack_request(128), "servo ID 128"),
        (lambda: p.baud_rate_code(115201), "not a Futaba servo rate"),
    ],
)
def test_bad_requests_are_refused_with_a_clear_message(call, message):
    with pytest.raises(ProtocolError, match=message):
        call()


def test_broadcast_write_is_allowed_without_reply():
    assert p.write(p.BROADCAST_ID, 0x24, b"\x00")[:3] == hexbytes("FA AF FF")


def test_wrong_checksum_is_a_checksum_error():
    bad = bytearray(hexbytes(REPLY_VECTOR))
    bad[-1] ^= 0x01
    with pytest.raises(ChecksumError):
        p.decode_reply(bytes(bad))


def test_truncated_packet_is_a_packet_error():
    with pytest.raises(PacketError, match="Len"):
        p.decode_reply(hexbytes(REPLY_VECTOR)[:-2])
    with pytest.raises(PacketError, match="too short"):
        p.decode_command(hexbytes("FA AF 01"))


def test_framer_finds_packets_split_at_every_byte():
    wire = hexbytes(REPLY_VECTOR)
    framer = p.Framer("reply")
    found = []
    for i in range(len(wire)):
        found += framer.feed(wire[i : i + 1])
    assert found == [p.decode_reply(wire)]
    assert framer.pending == 0


def test_framer_reports_junk_and_bad_checksums():
    good = hexbytes(REPLY_VECTOR)
    bad = bytearray(good)
    bad[10] ^= 0x40
    framer = p.Framer("reply")
    out = framer.feed(b"\x00\x11\x22" + bytes(bad) + good)
    kinds = [o.kind for o in out if isinstance(o, p.FrameError)]
    assert "junk" in kinds
    assert "checksum" in kinds
    assert [o for o in out if isinstance(o, p.ReplyPacket)] == [p.decode_reply(good)]


# --------------------------------------------------------------------------------- properties

servo_ids = st.integers(p.MIN_SERVO_ID, p.MAX_SERVO_ID)
addresses = st.integers(0, p.MEMORY_SIZE - 1)


@st.composite
def reply_packets(draw: st.DrawFn) -> p.ReplyPacket:
    address = draw(addresses)
    data = draw(st.binary(min_size=0, max_size=p.MEMORY_SIZE - address))
    return p.ReplyPacket(draw(servo_ids), draw(st.integers(0, 255)), address, data)


@st.composite
def command_packets(draw: st.DrawFn) -> p.CommandPacket | p.LongPacket:
    if draw(st.booleans()):
        size = draw(st.integers(1, 8))
        ids = draw(st.lists(servo_ids, min_size=1, max_size=24, unique=True))
        records = tuple((i, draw(st.binary(min_size=size, max_size=size))) for i in ids)
        return p.LongPacket(draw(st.integers(0, p.MEMORY_SIZE - size)), size + 1, records)
    count = draw(st.integers(0, 1))
    length = draw(st.integers(0, 40))
    data = draw(st.binary(min_size=length * count, max_size=length * count))
    return p.CommandPacket(
        draw(servo_ids), draw(st.integers(0, 255)), draw(addresses), length, count, data
    )


@given(reply_packets())
def test_reply_round_trip(packet):
    assert p.decode_reply(packet.encode()) == packet


@given(command_packets())
def test_command_round_trip(packet):
    assert p.decode_command(packet.encode()) == packet


@given(st.sampled_from([r for r in p.REGISTERS if r.unit is not p.Unit.RAW]), st.data())
def test_register_value_round_trip(reg, data):
    low, high = reg.raw_range()
    raw = data.draw(st.integers(low, high))
    encoded = raw.to_bytes(reg.size, "little", signed=reg.signed)
    assert reg.encode(reg.decode(encoded)) == encoded


@given(st.binary(max_size=300))
@settings(max_examples=300)
def test_random_bytes_raise_only_protocol_errors(blob):
    for decode in (p.decode_reply, p.decode_command):
        with contextlib.suppress(ProtocolError):
            decode(blob)
    for direction in ("reply", "command"):
        p.Framer(direction).feed(blob)


@given(st.binary(max_size=200), reply_packets(), st.integers(1, 40))
@settings(max_examples=300)
def test_valid_packet_found_after_arbitrary_junk(junk, packet, chunk):
    wire = packet.encode()
    framer = p.Framer("reply")
    stream = junk + wire
    found: list[object] = []
    for i in range(0, len(stream), chunk):
        found += framer.feed(stream[i : i + chunk])
    replies = [f for f in found if isinstance(f, p.ReplyPacket)]
    assert replies[-1] == packet


@st.composite
def headerless_replies(draw: st.DrawFn) -> p.ReplyPacket:
    """Replies with no 0xFD byte after their header, so no second header can hide inside."""
    packet = draw(reply_packets())
    assume(0xFD not in packet.encode()[2:])
    return packet


@given(headerless_replies(), st.integers(1, 255), st.data())
@settings(max_examples=500)
def test_wrong_checksum_never_accepted(packet, flip, data):
    wire = bytearray(packet.encode())
    # Every byte from ID to Sum except Len: a corrupted Len changes where the packet ends, and
    # then the byte taken as the checksum matches by chance 1 time in 256, which no XOR-checked
    # protocol can rule out; the bus guards that case by checking the reply's range.
    position = data.draw(st.sampled_from([i for i in range(2, len(wire)) if i != 5]))
    wire[position] ^= flip
    assume(wire[position] != 0xFD)
    with pytest.raises(ProtocolError):
        p.decode_reply(bytes(wire))
    framer = p.Framer("reply")
    found = framer.feed(bytes(wire)) + framer.feed(bytes(40))
    assert [f for f in found if isinstance(f, p.ReplyPacket)] == []


def test_fake_header_in_junk_does_not_hide_the_next_packet():
    # A header in junk claiming more bytes than follow must not make the framer wait forever
    # for a packet that never comes while a real one sits behind it (found by hypothesis).
    real = p.ReplyPacket(1, 3, 1, b"")
    framer = p.Framer("reply")
    found = []
    for byte in b"\xfd\xdf" + real.encode():
        found += framer.feed(bytes([byte]))
    assert [f for f in found if isinstance(f, p.ReplyPacket)] == [real]


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_a_value_that_is_not_finite_is_refused_as_a_protocol_error(value):
    with pytest.raises(ProtocolError, match="is not a finite number"):
        p.REGISTER["goal_position"].to_raw(value)
    with pytest.raises(ProtocolError, match=r"goal_position: .* is not a finite number"):
        p.goal_positions({1: 10.0, 2: value})
