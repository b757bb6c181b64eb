"""Pure encode/decode of the Futaba command-type servo protocol (RS601CR and RS-series siblings).

No I/O and no event loop here (the sans-IO idea): the bus drives a serial port with these bytes,
and the simulator's servos answer through the very same code, so everything in this module is
tested against the hand-verified vectors of PROTOCOL.md, never against itself.

Packet shapes (all multi-byte values little-endian):

    command  FA AF | ID | Flags | Adr | Len | Cnt | Data[Len*Cnt] | Sum
    reply    FD DF | ID | Flags | Adr | Len | Cnt | Data[Len*Cnt] | Sum    (Cnt is always 1)

``Sum`` is the XOR of every byte from ID through the last data byte. A short packet addresses one
servo (Cnt 1 for a write, 0 for a read request or a special command, in which case it carries no
data); a long packet has ID 0 and Flags 0 and carries ``Cnt`` records of ``Len`` bytes, each a
servo ID followed by ``Len - 1`` data bytes. An ACK is the bare byte 0x07.
"""

from __future__ import annotations

import enum
import functools
import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Final

from wormcore.errors import ChecksumError, PacketError, ProtocolError

COMMAND_HEADER: Final = b"\xfa\xaf"
REPLY_HEADER: Final = b"\xfd\xdf"
#: Header, ID, Flags, Adr, Len, Cnt before the data and the checksum after it.
OVERHEAD_BYTES: Final = 8
LONG_PACKET_ID: Final = 0x00
BROADCAST_ID: Final = 0xFF
MIN_SERVO_ID: Final = 1
MAX_SERVO_ID: Final = 127
ACK_BYTE: Final = 0x07
#: Believed to be the NACK value; unconfirmed on the RS601CR (PROTOCOL.md, "Unconfirmed").
NACK_BYTE: Final = 0x08
MEMORY_SIZE: Final = 128
#: Bits per byte on the line (8N1: start + 8 data + stop).
BITS_PER_BYTE: Final = 10


class CommandFlag(enum.IntFlag):
    """High bits of a command packet's Flags byte."""

    NONE = 0x00
    FACTORY_RESET = 0x10  # never sent by the runtime: the servo's ID becomes 1
    REBOOT = 0x20
    WRITE_FLASH = 0x40


class ReplySelect(enum.IntEnum):
    """Low nibble of a command's Flags: what the servo sends back."""

    NONE = 0x0
    ACK = 0x1
    ROM = 0x3  # memory map 0..29
    RAM = 0x5  # memory map 30..59
    ROM_20_29 = 0x7
    PRESENT = 0x9  # memory map 42..59: every "present" value, the control-loop read
    RAM_30_41 = 0xB
    HIGH = 0xD  # memory map 60..127
    ADDRESS = 0xF  # Len bytes from Adr


#: (first address, byte count) of the block each fixed ReplySelect returns.
REPLY_BLOCKS: Final[Mapping[ReplySelect, tuple[int, int]]] = {
    ReplySelect.ROM: (0, 30),
    ReplySelect.RAM: (30, 30),
    ReplySelect.ROM_20_29: (20, 10),
    ReplySelect.PRESENT: (42, 18),
    ReplySelect.RAM_30_41: (30, 12),
    ReplySelect.HIGH: (60, 68),
}


class ReplyFlag(enum.IntFlag):
    """Status bits of a reply packet's Flags byte (a lagging indicator, never sole evidence)."""

    NONE = 0x00
    BAD_PACKET = 0x02
    FLASH_ERROR = 0x08  # seen in one RS405CB driver; unconfirmed
    TEMPERATURE_ALARM = 0x20
    TEMPERATURE_ERROR = 0x80  # torque has been switched off


class TorqueMode(enum.IntEnum):
    """Values of the torque-enable register (0x24)."""

    OFF = 0
    ON = 1
    BRAKE = 2  # weak, back-drivable hold


class Unit(enum.Enum):
    """How a register's raw integer maps to a value in the robot's units."""

    RAW = "raw"
    ANGLE_DEG = "deg"  # signed, 0.1 deg
    TIME_S = "s"  # 10 ms
    SPEED_DEG_PER_S = "deg/s"  # signed
    CURRENT_MA = "mA"
    TEMPERATURE_C = "C"
    VOLTAGE_V = "V"  # 10 mV
    PERCENT = "%"


_SCALE: Final[Mapping[Unit, float]] = {
    Unit.RAW: 1.0,
    Unit.ANGLE_DEG: 0.1,
    Unit.TIME_S: 0.01,
    Unit.SPEED_DEG_PER_S: 1.0,
    Unit.CURRENT_MA: 1.0,
    Unit.TEMPERATURE_C: 1.0,
    Unit.VOLTAGE_V: 0.01,
    Unit.PERCENT: 1.0,
}


@dataclass(frozen=True)
class Register:
    """One item of the servo memory map."""

    name: str
    address: int
    size: int
    unit: Unit = Unit.RAW
    signed: bool = False
    writable: bool = True

    @property
    def end(self) -> int:
        return self.address + self.size

    def raw_range(self) -> tuple[int, int]:
        bits = 8 * self.size
        if self.signed:
            return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
        return 0, (1 << bits) - 1

    def to_raw(self, value: float) -> int:
        """The register's integer for ``value`` in the register's unit (rounded to nearest)."""
        if not math.isfinite(value):
            raise ProtocolError(f"{self.name}: {value} {self.unit.value} is not a finite number")
        raw = round(value / _SCALE[self.unit])
        low, high = self.raw_range()
        if not low <= raw <= high:
            raise ProtocolError(
                f"{self.name}: {value} {self.unit.value} does not fit the register "
                f"(raw {raw} outside {low}..{high})"
            )
        return raw

    def encode(self, value: float) -> bytes:
        return self.to_raw(value).to_bytes(self.size, "little", signed=self.signed)

    def decode(self, data: bytes) -> float:
        if len(data) != self.size:
            raise ProtocolError(f"{self.name}: needs {self.size} bytes, got {len(data)}")
        raw = int.from_bytes(data, "little", signed=self.signed)
        if self.unit is Unit.RAW:
            return raw
        return raw * _SCALE[self.unit]


def _reg(
    name: str,
    address: int,
    size: int,
    unit: Unit = Unit.RAW,
    *,
    signed: bool = False,
    writable: bool = True,
) -> Register:
    return Register(name, address, size, unit, signed, writable)


#: The memory map, the one place these addresses live. RS601CR-unconfirmed items are flagged in
#: PROTOCOL.md; a servo model whose map lacks present speed or voltage must be tolerated by users.
REGISTERS: Final[tuple[Register, ...]] = (
    # ROM area (0..29): kept across power cycles only after a flash write.
    _reg("model_number", 0x00, 2, writable=False),
    _reg("firmware_version", 0x02, 1, writable=False),
    _reg("servo_id", 0x04, 1),
    _reg("reverse", 0x05, 1),
    _reg("baud_rate_code", 0x06, 1),
    _reg("return_delay_code", 0x07, 1),
    _reg("cw_angle_limit", 0x08, 2, Unit.ANGLE_DEG, signed=True),
    _reg("ccw_angle_limit", 0x0A, 2, Unit.ANGLE_DEG, signed=True),
    _reg("temperature_limit", 0x0E, 2, Unit.TEMPERATURE_C, writable=False),
    _reg("cw_compliance_margin", 0x18, 1),
    _reg("ccw_compliance_margin", 0x19, 1),
    _reg("cw_compliance_slope", 0x1A, 1),
    _reg("ccw_compliance_slope", 0x1B, 1),
    _reg("punch", 0x1C, 2),
    # RAM area (30..59).
    _reg("goal_position", 0x1E, 2, Unit.ANGLE_DEG, signed=True),
    _reg("goal_time", 0x20, 2, Unit.TIME_S),
    _reg("max_torque", 0x23, 1, Unit.PERCENT),
    _reg("torque_enable", 0x24, 1),
    _reg("present_position", 0x2A, 2, Unit.ANGLE_DEG, signed=True, writable=False),
    _reg("present_time", 0x2C, 2, Unit.TIME_S, writable=False),
    _reg("present_speed", 0x2E, 2, Unit.SPEED_DEG_PER_S, signed=True, writable=False),
    _reg("present_current", 0x30, 2, Unit.CURRENT_MA, writable=False),
    _reg("present_temperature", 0x32, 2, Unit.TEMPERATURE_C, writable=False),
    _reg("present_voltage", 0x34, 2, Unit.VOLTAGE_V, writable=False),
)
REGISTER: Final[Mapping[str, Register]] = {r.name: r for r in REGISTERS}
#: First address of the RAM area; writes below it change the ROM image.
RAM_START: Final = 30

#: Baud-rate register codes (address 0x06).
BAUD_RATE_CODES: Final[Mapping[int, int]] = {
    0x00: 9600,
    0x01: 14400,
    0x02: 19200,
    0x03: 28800,
    0x04: 38400,
    0x05: 57600,
    0x06: 76800,
    0x07: 115200,
    0x08: 153600,
    0x09: 230400,
    0x0A: 460800,
}
#: The same table the other way round: baud rate -> register code.
BAUD_RATES: Final[Mapping[int, int]] = {baud: code for code, baud in BAUD_RATE_CODES.items()}
#: A flash write keeps the servo busy (deaf to every packet) for about this long (PROTOCOL.md).
FLASH_WRITE_S: Final = 1.0


def baud_rate_code(baud: int) -> int:
    """The baud-rate register's code (address 0x06) for ``baud``; ProtocolError if Futaba's
    servos have no such rate."""
    try:
        return BAUD_RATES[baud]
    except KeyError:
        rates = ", ".join(str(b) for b in sorted(BAUD_RATES))
        raise ProtocolError(f"{baud} baud is not a Futaba servo rate (one of {rates})") from None


def return_delay_s(code: int) -> float:
    """Delay between the end of a request and the start of the reply (register 0x07)."""
    if not 0 <= code <= 0xFF:
        raise ProtocolError(f"return delay code {code} is not a byte")
    return 100e-6 + code * 50e-6


def byte_time_s(baud: int) -> float:
    """Wire time of one 8N1 byte."""
    if baud <= 0:
        raise ProtocolError(f"baud rate must be positive, got {baud}")
    return BITS_PER_BYTE / baud


def checksum(body: bytes | bytearray | memoryview) -> int:
    """XOR of ``body`` (a packet from its ID byte through its last data byte)."""
    total = 0
    for byte in body:
        total ^= byte
    return total


# ---------------------------------------------------------------------------------------------
# Packets


@dataclass(frozen=True)
class CommandPacket:
    """A short (one servo) command packet, as sent by the host."""

    servo_id: int
    flags: int
    address: int
    length: int
    count: int
    data: bytes = b""

    @property
    def reply_select(self) -> int:
        """The low nibble of Flags (a ReplySelect value, or a reserved one)."""
        return self.flags & 0x0F

    @property
    def command_flags(self) -> CommandFlag:
        return CommandFlag(self.flags & 0x70)

    def encode(self) -> bytes:
        return _frame(
            COMMAND_HEADER,
            self.servo_id,
            self.flags,
            self.address,
            self.length,
            self.count,
            self.data,
        )


_SELECTS: Final = frozenset(int(s) for s in ReplySelect)


@dataclass(frozen=True)
class LongPacket:
    """A long packet: the same address range written on many servos, no reply."""

    address: int
    length: int  # bytes per servo record INCLUDING the servo-ID byte
    records: tuple[tuple[int, bytes], ...]

    def encode(self) -> bytes:
        data = bytearray()
        for servo_id, payload in self.records:
            data.append(servo_id)
            data += payload
        return _frame(
            COMMAND_HEADER,
            LONG_PACKET_ID,
            0x00,
            self.address,
            self.length,
            len(self.records),
            bytes(data),
        )


@dataclass(frozen=True)
class ReplyPacket:
    """A reply packet from one servo: ``data`` is memory from ``address`` on."""

    servo_id: int
    flags: int
    address: int
    data: bytes

    @property
    def status(self) -> ReplyFlag:
        return ReplyFlag(self.flags & 0xAA)

    def encode(self) -> bytes:
        return _frame(
            REPLY_HEADER, self.servo_id, self.flags, self.address, len(self.data), 1, self.data
        )

    def fields(self) -> dict[str, float]:
        """Every register wholly contained in the reply, decoded to its unit."""
        return decode_registers(self.address, self.data)


def _check_byte(name: str, value: int) -> None:
    if not 0 <= value <= 0xFF:
        raise ProtocolError(f"{name} must be a byte (0..255), got {value}")


def _frame(
    header: bytes, servo_id: int, flags: int, address: int, length: int, count: int, data: bytes
) -> bytes:
    for name, value in (
        ("ID", servo_id),
        ("Flags", flags),
        ("Adr", address),
        ("Len", length),
        ("Cnt", count),
    ):
        _check_byte(name, value)
    if len(data) != length * count:
        raise ProtocolError(
            f"packet data is {len(data)} bytes but Len {length} x Cnt {count} = {length * count}"
        )
    body = bytes((servo_id, flags, address, length, count)) + data
    return header + body + bytes((checksum(body),))


def _check_servo_id(servo_id: int, *, broadcast_ok: bool = False) -> None:
    if broadcast_ok and servo_id == BROADCAST_ID:
        return
    if not MIN_SERVO_ID <= servo_id <= MAX_SERVO_ID:
        allowed = f"{MIN_SERVO_ID}..{MAX_SERVO_ID}" + (
            " or 255 (broadcast)" if broadcast_ok else ""
        )
        raise ProtocolError(f"servo ID {servo_id} is not valid: expected {allowed}")


# ---------------------------------------------------------------------------------------------
# Building requests


def write(servo_id: int, address: int, data: bytes, reply: ReplySelect = ReplySelect.NONE) -> bytes:
    """Write ``data`` at ``address`` on one servo (or broadcast), optionally asking for a reply."""
    _check_servo_id(servo_id, broadcast_ok=True)
    if servo_id == BROADCAST_ID and reply is not ReplySelect.NONE:
        raise ProtocolError("a broadcast write cannot ask for a reply: no servo answers one")
    if reply is ReplySelect.ADDRESS:
        raise ProtocolError("a write cannot use the address-specified read (Flags 0x0F)")
    if not data:
        raise ProtocolError("a write needs at least one data byte")
    _check_range(address, len(data))
    return CommandPacket(servo_id, int(reply), address, len(data), 1, bytes(data)).encode()


def write_register(
    servo_id: int, name: str, value: float, reply: ReplySelect = ReplySelect.NONE
) -> bytes:
    """Write one named register in its unit, e.g. ``write_register(1, "goal_position", 90.0)``."""
    reg = _register(name)
    if not reg.writable:
        raise ProtocolError(f"register {name} is read-only")
    return write(servo_id, reg.address, reg.encode(value), reply)


def read_block(servo_id: int, select: ReplySelect) -> bytes:
    """Ask one servo for a fixed block (Flags 0x3..0xD), e.g. PRESENT for addresses 42..59."""
    _check_servo_id(servo_id)
    if select not in REPLY_BLOCKS:
        raise ProtocolError(f"{select!r} is not a fixed memory block")
    return CommandPacket(servo_id, int(select), 0x00, 0, 1).encode()


def read_memory(servo_id: int, address: int, length: int) -> bytes:
    """Ask one servo for ``length`` bytes from ``address`` (Flags 0x0F, Cnt 0)."""
    _check_servo_id(servo_id)
    if length < 1:
        raise ProtocolError(f"read length must be at least 1, got {length}")
    _check_range(address, length)
    return CommandPacket(servo_id, int(ReplySelect.ADDRESS), address, length, 0).encode()


def read_registers(servo_id: int, first: str, last: str | None = None) -> bytes:
    """Address-specified read spanning named registers ``first`` .. ``last`` inclusive."""
    start = _register(first).address
    end = _register(last or first).end
    if end <= start:
        raise ProtocolError(f"register {last} comes before {first}")
    return read_memory(servo_id, start, end - start)


def ack_request(servo_id: int) -> bytes:
    """Futaba's ACK request, the ping: Flags 0x01, Adr 0xFF, Len 0, Cnt 0; a servo that hears
    it answers the bare byte 0x07 (NACK 0x08: it refused). One servo only: nobody answers a
    broadcast."""
    _check_servo_id(servo_id)
    return CommandPacket(servo_id, int(ReplySelect.ACK), 0xFF, 0, 0).encode()


def special(servo_id: int, flag: CommandFlag) -> bytes:
    """Flash write or reboot (Adr 0xFF, Len 0, Cnt 0). Factory reset is refused on purpose."""
    _check_servo_id(servo_id, broadcast_ok=True)
    if flag not in (CommandFlag.WRITE_FLASH, CommandFlag.REBOOT):
        raise ProtocolError(f"{flag!r} is not sent by wormd (only WRITE_FLASH and REBOOT)")
    return CommandPacket(servo_id, int(flag), 0xFF, 0, 0).encode()


def long_write(address: int, records: Mapping[int, bytes] | Sequence[tuple[int, bytes]]) -> bytes:
    """One long packet writing the same address range on many servos (no reply)."""
    items = list(records.items()) if isinstance(records, Mapping) else list(records)
    if not items:
        raise ProtocolError("a long packet needs at least one servo")
    size = len(items[0][1])
    if size < 1:
        raise ProtocolError("a long packet needs at least one data byte per servo")
    seen: set[int] = set()
    for servo_id, payload in items:
        _check_servo_id(servo_id)
        if servo_id in seen:
            raise ProtocolError(f"servo ID {servo_id} appears twice in one long packet")
        seen.add(servo_id)
        if len(payload) != size:
            raise ProtocolError(
                f"long packet records must all be {size} bytes; servo {servo_id} has {len(payload)}"
            )
    if len(items) > MAX_SERVO_ID:
        raise ProtocolError(f"a long packet holds at most {MAX_SERVO_ID} servos")
    _check_range(address, size)
    return LongPacket(address, size + 1, tuple((i, bytes(p)) for i, p in items)).encode()


def goal_positions(angles_deg: Mapping[int, float], goal_time_s: float | None = None) -> bytes:
    """The control loop's write: goal position (and optionally goal time) of many servos."""
    pos = REGISTER["goal_position"]
    if goal_time_s is None:
        return long_write(pos.address, {i: pos.encode(a) for i, a in angles_deg.items()})
    t = REGISTER["goal_time"].encode(goal_time_s)
    return long_write(pos.address, {i: pos.encode(a) + t for i, a in angles_deg.items()})


def reply(servo_id: int, address: int, data: bytes, flags: int = 0) -> bytes:
    """A servo's reply packet (used by the simulator)."""
    _check_servo_id(servo_id)
    _check_range(address, len(data))
    return ReplyPacket(servo_id, flags, address, bytes(data)).encode()


def _check_range(address: int, length: int) -> None:
    if not 0 <= address < MEMORY_SIZE or address + length > MEMORY_SIZE:
        raise ProtocolError(
            f"memory range {address}..{address + length - 1} is outside the map "
            f"(0..{MEMORY_SIZE - 1})"
        )


def _register(name: str) -> Register:
    try:
        return REGISTER[name]
    except KeyError:
        raise ProtocolError(f"unknown register {name!r}; known: {', '.join(REGISTER)}") from None


# ---------------------------------------------------------------------------------------------
# Decoding


def expected_reply_bytes(request: CommandPacket) -> int:
    """Bytes a servo sends back for ``request``: 0, 1 (ACK) or a whole reply packet."""
    if request.servo_id in (LONG_PACKET_ID, BROADCAST_ID):
        return 0
    select = request.flags & 0x0F
    if select == ReplySelect.NONE:
        return 0
    if select == ReplySelect.ACK:
        return 1
    if select == ReplySelect.ADDRESS:
        return OVERHEAD_BYTES + request.length
    block = REPLY_BLOCKS.get(ReplySelect(select)) if select in _SELECTS else None
    if block is None:
        return 0
    return OVERHEAD_BYTES + block[1]


def reply_range(request: CommandPacket) -> tuple[int, int] | None:
    """(address, length) of the memory the reply to ``request`` carries, or None."""
    select = request.flags & 0x0F
    if select == ReplySelect.ADDRESS:
        return request.address, request.length
    if select in _SELECTS and ReplySelect(select) in REPLY_BLOCKS:
        return REPLY_BLOCKS[ReplySelect(select)]
    return None


def _split(packet: bytes, header: bytes) -> tuple[int, int, int, int, int, bytes]:
    if len(packet) < OVERHEAD_BYTES:
        raise PacketError(
            f"packet too short: {len(packet)} bytes, at least {OVERHEAD_BYTES} needed"
        )
    if packet[:2] != header:
        raise PacketError(f"bad header {packet[:2].hex(' ')}, expected {header.hex(' ')}")
    servo_id, flags, address, length, count = packet[2:7]
    size = OVERHEAD_BYTES + length * count
    if len(packet) != size:
        raise PacketError(
            f"packet is {len(packet)} bytes but its Len {length} x Cnt {count} say {size}"
        )
    body = packet[2:-1]
    expected = checksum(body)
    if packet[-1] != expected:
        raise ChecksumError(f"checksum {packet[-1]:02X} does not match {expected:02X}")
    return servo_id, flags, address, length, count, bytes(packet[7:-1])


def decode_command(packet: bytes) -> CommandPacket | LongPacket:
    """Decode exactly one host packet (short or long); raises ProtocolError on anything else."""
    servo_id, flags, address, length, count, data = _split(packet, COMMAND_HEADER)
    if servo_id == LONG_PACKET_ID:
        if flags != 0:
            raise PacketError(f"long packet with Flags {flags:02X}, expected 00")
        if length < 1 or count < 1:
            raise PacketError(f"long packet with Len {length} and Cnt {count}")
        records = tuple(
            (data[i * length], data[i * length + 1 : (i + 1) * length]) for i in range(count)
        )
        return LongPacket(address, length, records)
    if count > 1:
        raise PacketError(f"short packet with Cnt {count}, expected 0 or 1")
    return CommandPacket(servo_id, flags, address, length, count, data)


def decode_reply(packet: bytes) -> ReplyPacket:
    """Decode exactly one servo reply packet; raises ProtocolError on anything else."""
    servo_id, flags, address, _length, count, data = _split(packet, REPLY_HEADER)
    if count != 1:
        raise PacketError(f"reply with Cnt {count}, expected 1")
    if not MIN_SERVO_ID <= servo_id <= MAX_SERVO_ID:
        raise PacketError(f"reply from invalid servo ID {servo_id}")
    if address + len(data) > MEMORY_SIZE:
        raise PacketError(f"reply range {address}+{len(data)} is outside the memory map")
    return ReplyPacket(servo_id, flags, address, data)


def decode_registers(address: int, data: bytes) -> dict[str, float]:
    """Every register wholly inside memory ``address .. address+len(data)-1``, in its unit.

    The same values as each register's :meth:`Register.decode`, unpacked in one go (every
    control-loop read decodes its reply).
    """
    layout, scales = _register_layout(address, address + len(data))
    return {
        name: raw if scale is None else raw * scale
        for (name, scale), raw in zip(scales, layout.unpack_from(data), strict=True)
    }


_STRUCT_CODES: Final[Mapping[tuple[int, bool], str]] = {
    (1, False): "B",
    (1, True): "b",
    (2, False): "H",
    (2, True): "h",
    (4, False): "I",
    (4, True): "i",
}


@functools.lru_cache(maxsize=256)
def _register_layout(
    start: int, end: int
) -> tuple[struct.Struct, tuple[tuple[str, float | None], ...]]:
    """The registers within [start, end) as one little-endian struct (gaps skipped) and, per
    register, its name and scale (None: a raw integer)."""
    codes = ["<"]
    at = start
    scales: list[tuple[str, float | None]] = []
    for reg in _registers_within(start, end):
        if reg.address < at:
            raise AssertionError(f"register {reg.name} overlaps the one before it")
        codes.append("x" * (reg.address - at) + _STRUCT_CODES[reg.size, reg.signed])
        at = reg.end
        scales.append((reg.name, None if reg.unit is Unit.RAW else _SCALE[reg.unit]))
    return struct.Struct("".join(codes)), tuple(scales)


@functools.lru_cache(maxsize=256)
def _registers_within(start: int, end: int) -> tuple[Register, ...]:
    return tuple(r for r in REGISTERS if r.address >= start and r.end <= end)


@dataclass(frozen=True)
class PresentState:
    """The present values a control cycle reads from one servo (block 42..59)."""

    position_deg: float
    time_s: float
    speed_deg_per_s: float
    current_ma: float
    temperature_c: float
    voltage_v: float


def decode_present(reply_packet: ReplyPacket) -> PresentState:
    """The present values carried by a reply (a 42..59 block or any read that spans them)."""
    fields = reply_packet.fields()
    names = (
        "present_position",
        "present_time",
        "present_speed",
        "present_current",
        "present_temperature",
        "present_voltage",
    )
    missing = [n for n in names if n not in fields]
    if missing:
        raise PacketError(
            f"reply from servo {reply_packet.servo_id} at {reply_packet.address}+"
            f"{len(reply_packet.data)} lacks {', '.join(missing)}"
        )
    return PresentState(*(fields[n] for n in names))


# ---------------------------------------------------------------------------------------------
# Incremental framing: find packets in a byte stream, resynchronising on the header after junk.


@dataclass(frozen=True)
class FrameError:
    """Something the framer threw away, with why (the bus and the servos count these)."""

    kind: str  # "junk", "checksum" or "packet"
    data: bytes
    message: str


class Framer:
    """Split a byte stream into packets of one direction, hunting for the header after garbage.

    ``feed`` takes whatever arrived and returns, in order, every complete packet decoded from the
    stream so far and every :class:`FrameError` for bytes it discarded. A checksum failure drops
    only the first header byte and hunts again, so a valid packet hidden behind a corrupt one (or
    inside its claimed length) is still found. Incomplete packets wait for more bytes.
    """

    def __init__(self, direction: str, max_data_bytes: int = MEMORY_SIZE * MAX_SERVO_ID) -> None:
        if direction not in ("command", "reply"):
            raise ValueError(f"direction must be 'command' or 'reply', got {direction!r}")
        self._header = COMMAND_HEADER if direction == "command" else REPLY_HEADER
        self._reply = direction == "reply"
        self._max_data = MEMORY_SIZE if self._reply else max_data_bytes
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a packet."""
        return len(self._buf)

    def clear(self) -> bytes:
        """Drop (and return) whatever is buffered."""
        dropped = bytes(self._buf)
        self._buf.clear()
        return dropped

    def feed(
        self, data: bytes | bytearray | memoryview
    ) -> list[CommandPacket | LongPacket | ReplyPacket | FrameError]:
        self._buf += data
        out: list[CommandPacket | LongPacket | ReplyPacket | FrameError] = []
        buf = self._buf
        while True:
            start = buf.find(self._header)
            if start < 0:
                # Keep a trailing first header byte: the second may be on its way.
                keep = 1 if buf[-1:] == self._header[:1] else 0
                if len(buf) > keep:
                    junk = bytes(buf[: len(buf) - keep])
                    out.append(FrameError("junk", junk, f"{len(junk)} bytes before any header"))
                    del buf[: len(buf) - keep]
                break
            if start > 0:
                junk = bytes(buf[:start])
                out.append(FrameError("junk", junk, f"{start} bytes before the header"))
                del buf[:start]
            if len(buf) < 7:
                break
            length, count = buf[5], buf[6]
            problem = self._shape_problem(buf[2], length, count)
            if problem:
                out.append(FrameError("packet", bytes(buf[:2]), problem))
                del buf[:1]
                continue
            size = OVERHEAD_BYTES + length * count
            if len(buf) < size:
                # A header inside junk may claim more bytes than will ever come. If a complete,
                # valid packet already starts at a later header, the first one was junk.
                later = self._valid_packet_after(0)
                if later < 0:
                    break
                junk = bytes(buf[:later])
                out.append(FrameError("junk", junk, f"{later} bytes of an incomplete packet"))
                del buf[:later]
                continue
            packet = bytes(buf[:size])
            try:
                decoded: CommandPacket | LongPacket | ReplyPacket = (
                    decode_reply(packet) if self._reply else decode_command(packet)
                )
            except ChecksumError as exc:
                out.append(FrameError("checksum", packet, str(exc)))
                del buf[:1]
                continue
            except ProtocolError as exc:
                out.append(FrameError("packet", packet, str(exc)))
                del buf[:1]
                continue
            out.append(decoded)
            del buf[:size]
        return out

    def _valid_packet_after(self, start: int) -> int:
        """Offset of the first header after ``start`` that begins a complete, valid packet."""
        buf = self._buf
        at = buf.find(self._header, start + 1)
        while at >= 0:
            if len(buf) - at >= 7 and not self._shape_problem(
                buf[at + 2], buf[at + 5], buf[at + 6]
            ):
                size = OVERHEAD_BYTES + buf[at + 5] * buf[at + 6]
                if len(buf) - at >= size:
                    try:
                        if self._reply:
                            decode_reply(bytes(buf[at : at + size]))
                        else:
                            decode_command(bytes(buf[at : at + size]))
                    except ProtocolError:
                        pass
                    else:
                        return at
            at = buf.find(self._header, at + 1)
        return -1

    def _shape_problem(self, servo_id: int, length: int, count: int) -> str:
        if self._reply:
            if count != 1:
                return f"reply header with Cnt {count}, expected 1"
            if length > MEMORY_SIZE:
                return f"reply header with Len {length} beyond the memory map"
            return ""
        if servo_id == LONG_PACKET_ID:
            if length * count > self._max_data:
                return f"long packet claiming {length} x {count} bytes"
            return ""
        if count > 1:
            return f"short packet header with Cnt {count}"
        return ""


def packets_in(
    stream: Iterable[bytes], direction: str
) -> list[CommandPacket | LongPacket | ReplyPacket]:
    """Convenience for tests and tools: every valid packet in a sequence of chunks."""
    framer = Framer(direction)
    found: list[CommandPacket | LongPacket | ReplyPacket] = []
    for chunk in stream:
        found += [p for p in framer.feed(chunk) if not isinstance(p, FrameError)]
    return found
