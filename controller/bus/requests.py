"""Bus requests: a packet encoded once, with what its answer must be.

A :class:`Request` is built once (a read plan builds one per servo when it is made) and then
sent as often as needed: the bus never decodes its own packets to learn whom they address or
what reply they ask for. The constructors here wrap the codec's builders in
:mod:`wormcore.protocol` (which validate and encode) and note, from their own arguments, the
servo addressed, the bytes the answer takes and the memory it carries. :func:`from_packet` is for
bytes built elsewhere: it decodes them, once.

Pure: no I/O, no asyncio.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final, NoReturn

from wormcore import protocol as proto
from wormcore.errors import ProtocolError


class Expect(enum.Enum):
    """What the line carries back for a request."""

    NOTHING = "nothing"  # a long packet, a broadcast, or Flags low nibble 0
    ACK = "ack"  # the bare byte 0x07 (or NACK)
    REPLY = "reply"  # a reply packet with memory from one servo


@dataclass(frozen=True, slots=True)
class Request:
    """One encoded host packet and the answer it asks for.

    ``servo_id`` is the servo addressed: 0 for a long packet, 255 for a broadcast.
    ``reply_bytes`` is 0, 1 (an ACK) or the whole reply packet's size; ``reply_range`` the
    (address, length) of the memory a reply carries (None unless ``expect`` is REPLY).
    """

    packet: bytes
    servo_id: int
    expect: Expect
    reply_bytes: int = 0
    reply_range: tuple[int, int] | None = None

    @property
    def single(self) -> bool:
        """True for a short packet to one servo (not a long packet, not a broadcast)."""
        return proto.MIN_SERVO_ID <= self.servo_id <= proto.MAX_SERVO_ID

    def __len__(self) -> int:
        return len(self.packet)


def _short(packet: bytes, servo_id: int, flags: int, address: int, length: int) -> Request:
    """The request of a short packet whose fields are known (no decoding)."""
    command = proto.CommandPacket(servo_id, flags, address, length, 0)
    expected = proto.expected_reply_bytes(command)
    if expected == 0:
        return Request(packet, servo_id, Expect.NOTHING)
    if expected == 1:
        return Request(packet, servo_id, Expect.ACK, 1)
    return Request(packet, servo_id, Expect.REPLY, expected, proto.reply_range(command))


def from_packet(packet: bytes) -> Request:
    """The request of an already encoded packet (decoded here, once; ProtocolError if invalid)."""
    decoded = proto.decode_command(packet)
    if isinstance(decoded, proto.LongPacket):
        return Request(bytes(packet), proto.LONG_PACKET_ID, Expect.NOTHING)
    return _short(bytes(packet), decoded.servo_id, decoded.flags, decoded.address, decoded.length)


def read_block(servo_id: int, select: proto.ReplySelect) -> Request:
    """Ask one servo for a fixed block, e.g. PRESENT (42..59), the control-loop read."""
    return _short(proto.read_block(servo_id, select), servo_id, int(select), 0x00, 0)


def read_memory(servo_id: int, address: int, length: int) -> Request:
    """Ask one servo for ``length`` bytes from ``address`` (Flags 0x0F)."""
    packet = proto.read_memory(servo_id, address, length)
    return _short(packet, servo_id, int(proto.ReplySelect.ADDRESS), address, length)


def write(
    servo_id: int,
    address: int,
    data: bytes,
    reply: proto.ReplySelect = proto.ReplySelect.NONE,
) -> Request:
    """Write ``data`` at ``address`` on one servo (or broadcast), optionally asking for a reply."""
    packet = proto.write(servo_id, address, data, reply)
    return _short(packet, servo_id, int(reply), address, len(data))


def write_register(
    servo_id: int, name: str, value: float, reply: proto.ReplySelect = proto.ReplySelect.NONE
) -> Request:
    """Write one named register in its unit (see :func:`wormcore.protocol.write_register`)."""
    packet = proto.write_register(servo_id, name, value, reply)
    reg = proto.REGISTER[name]
    return _short(packet, servo_id, int(reply), reg.address, reg.size)


def ack_request(servo_id: int) -> Request:
    """Futaba's ACK request, the ping: answered by the bare byte 0x07 (NACK 0x08: a refusal)."""
    return _short(proto.ack_request(servo_id), servo_id, int(proto.ReplySelect.ACK), 0xFF, 0)


def special(servo_id: int, flag: proto.CommandFlag) -> Request:
    """Flash write or reboot (no reply)."""
    return _short(proto.special(servo_id, flag), servo_id, int(flag), 0xFF, 0)


def long_write(address: int, records: Mapping[int, bytes] | Sequence[tuple[int, bytes]]) -> Request:
    """One long packet writing the same address range on many servos (no reply)."""
    return Request(proto.long_write(address, records), proto.LONG_PACKET_ID, Expect.NOTHING)


_GOAL: Final = proto.REGISTER["goal_position"]
_GOAL_TIME: Final = proto.REGISTER["goal_time"]


def goal_positions(angles_deg: Mapping[int, float], goal_time_s: float | None = None) -> Request:
    """The control loop's write: every goal position (and goal time) in one long packet.

    The same bytes as :func:`wormcore.protocol.goal_positions` (the tests hold them to it),
    packed in one go: this packet goes out every cycle.
    """
    count = len(angles_deg)
    if not 0 < count <= proto.MAX_SERVO_ID or not all(
        proto.MIN_SERVO_ID <= i <= proto.MAX_SERVO_ID for i in angles_deg
    ):
        _refuse_goals(angles_deg, goal_time_s)
    to_raw = _GOAL.to_raw
    if goal_time_s is None:
        fields: list[int] = []
        for servo_id, angle in angles_deg.items():
            fields += (servo_id, to_raw(angle))
        body = struct.pack(f"<5B{'Bh' * count}", 0, 0, _GOAL.address, 3, count, *fields)
    else:
        ticks = _GOAL_TIME.to_raw(goal_time_s)
        fields = []
        for servo_id, angle in angles_deg.items():
            fields += (servo_id, to_raw(angle), ticks)
        body = struct.pack(f"<5B{'BhH' * count}", 0, 0, _GOAL.address, 5, count, *fields)
    total = 0
    for byte in body:
        total ^= byte
    return Request(proto.COMMAND_HEADER + body + bytes((total,)), 0, Expect.NOTHING)


def _refuse_goals(angles_deg: Mapping[int, float], goal_time_s: float | None) -> NoReturn:
    """Goals the codec refuses: raise its ProtocolError (it says why, in its order of checks)."""
    packet = proto.goal_positions(angles_deg, goal_time_s)
    raise ProtocolError(f"goal packet {packet.hex(' ')} should have been refused")
