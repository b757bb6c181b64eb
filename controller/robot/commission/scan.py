"""Who is on the line: every servo ID pinged, at one baud rate or at all of Futaba's.

:func:`scan` pings each ID 1..127 with Futaba's ACK request (no retry: a missing ID costs one
computed timeout, a few milliseconds, so 127 IDs take well under a second at 115200 baud) and
probes every ID that answers: its ROM area (model number, firmware, ID, reverse, baud code,
return delay, angle limits, temperature limit), its max torque (RAM 0x23) and two reads of its
present values. Two servos sharing an ID both answer; their replies overlap on the wire and the
host sees corruption (a garbled ACK, failed checksums, torn packets): an ID with repeated corrupt
answers is reported as colliding, and an ID that answers at two baud rates as a duplicate too.
Against the IDs the configuration expects, the :class:`ScanReport` names the missing ones, the
unexpected ones and the servos that answer at a baud rate other than the line's.

The line is left at the baud rate it had when the scan began.
"""

from __future__ import annotations

import asyncio
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final

from controller.bus import requests
from controller.bus.bus import Bus, ReadOutcome, Request, Transaction
from controller.robot.commission import CommissioningError, Progress
from wormcore import protocol as proto
from wormcore.errors import TransportError

__all__ = [
    "ALL_BAUDS",
    "ALL_IDS",
    "ScanReport",
    "ServoFound",
    "format_ids",
    "probe",
    "scan",
]

#: Futaba's baud rates (the baud-rate register's codes 0x00..0x0A), slowest first.
ALL_BAUDS: Final = tuple(sorted(proto.BAUD_RATE_CODES.values()))
#: Every ID a servo may have.
ALL_IDS: Final = tuple(range(proto.MIN_SERVO_ID, proto.MAX_SERVO_ID + 1))
#: Reads of the present block per probed servo (besides the ROM and max-torque reads): two
#: servos on one ID differ there (position, current) even when their ROM areas are alike.
PRESENT_READS: Final = 2
#: Corrupt answers (of a probe's ping and reads) from which an ID is called colliding: one could
#: be line noise; two servos answering together garble every answer that differs.
COLLISION_CORRUPT_ANSWERS: Final = 2

_MAX_TORQUE: Final = proto.REGISTER["max_torque"]


@dataclass(frozen=True)
class _Asked:
    """One transaction of a probe, and whether it showed a sign of two servos answering."""

    result: Transaction
    troubled: bool


async def _ask(
    bus: Bus, request: Request, retries: int | None = None, *, warn: bool = True
) -> _Asked:
    """``request`` on the line; troubled if any attempt came back corrupt (a failed checksum,
    a malformed, mismatched or torn packet, a garbled ACK), bytes were left over from before it,
    or more bytes came than one answer takes (a second servo answering after the first)."""
    counters = bus.servo_counters(request.servo_id)
    corrupt = counters.checksum_errors + counters.packet_errors + counters.short_reads
    junk, rx = counters.junk_bytes, counters.rx_bytes
    result = await bus.transact(request, retries=retries, warn=warn)
    echo = len(request.packet) if bus.config.echo else 0
    troubled = (
        counters.checksum_errors + counters.packet_errors + counters.short_reads > corrupt
        or counters.junk_bytes > junk
        or counters.rx_bytes - rx > result.attempts * (request.reply_bytes + echo)
    )
    return _Asked(result, troubled)


@dataclass(frozen=True)
class ServoFound:
    """One ID that answered, at one baud rate, and what its registers say.

    ``rom`` is the ROM area decoded by register name (empty if no ROM read succeeded);
    ``max_torque_pct`` the RAM register 0x23 (None if unread). ``corrupt_answers`` of
    ``answers_asked`` attempts came back corrupt; ``colliding`` is the verdict (two servos on
    this ID, or a line too noisy to tell).
    """

    servo_id: int
    baud: int
    rom: Mapping[str, float]
    max_torque_pct: float | None
    corrupt_answers: int
    answers_asked: int
    colliding: bool
    notes: tuple[str, ...] = ()

    @property
    def model_number(self) -> int | None:
        value = self.rom.get("model_number")
        return None if value is None else int(value)

    @property
    def firmware_version(self) -> int | None:
        value = self.rom.get("firmware_version")
        return None if value is None else int(value)

    @property
    def rom_baud(self) -> int | None:
        """The baud rate its ROM's code names (where it answers after its next reboot)."""
        code = self.rom.get("baud_rate_code")
        return None if code is None else proto.BAUD_RATE_CODES.get(int(code))

    @property
    def return_delay_us(self) -> float | None:
        code = self.rom.get("return_delay_code")
        return None if code is None else round(proto.return_delay_s(int(code)) * 1e6, 1)

    def as_dict(self) -> dict[str, object]:
        rom = self.rom
        code = rom.get("baud_rate_code")
        return {
            "servo_id": self.servo_id,
            "baud": self.baud,
            "model_number": self.model_number,
            "model": None if self.model_number is None else f"0x{self.model_number:04X}",
            "firmware_version": self.firmware_version,
            "rom_servo_id": _int(rom.get("servo_id")),
            "reverse": None if "reverse" not in rom else bool(rom["reverse"]),
            "baud_rate_code": None if code is None else int(code),
            "rom_baud": self.rom_baud,
            "return_delay_code": _int(rom.get("return_delay_code")),
            "return_delay_us": self.return_delay_us,
            "cw_angle_limit_deg": rom.get("cw_angle_limit"),
            "ccw_angle_limit_deg": rom.get("ccw_angle_limit"),
            "max_torque_pct": self.max_torque_pct,
            "temperature_limit_c": rom.get("temperature_limit"),
            "colliding": self.colliding,
            "corrupt_answers": self.corrupt_answers,
            "answers_asked": self.answers_asked,
            "notes": list(self.notes),
        }


def _int(value: float | None) -> int | None:
    return None if value is None else int(value)


@dataclass(frozen=True)
class ScanReport:
    """What a scan found, against the IDs the configuration expects.

    ``line_baud`` is the line's rate when the scan began (and after it); ``bauds`` the rates
    tried; ``servos`` one entry per ID that answered at a rate (an ID found at two rates has
    two); ``pings`` the ACK requests sent; ``duration_s`` the scan's wall time.
    """

    line_baud: int
    bauds: tuple[int, ...]
    expected_ids: tuple[int, ...]
    servos: tuple[ServoFound, ...]
    pings: int
    duration_s: float
    ids_scanned: tuple[int, ...] = field(default=ALL_IDS)

    @property
    def found_ids(self) -> tuple[int, ...]:
        return tuple(sorted({s.servo_id for s in self.servos}))

    @property
    def missing(self) -> tuple[int, ...]:
        """Expected IDs (among those scanned) that answered at no rate tried."""
        found = set(self.found_ids)
        scanned = set(self.ids_scanned)
        return tuple(i for i in sorted(self.expected_ids) if i in scanned and i not in found)

    @property
    def unexpected(self) -> tuple[int, ...]:
        """IDs that answered and the configuration does not name."""
        expected = set(self.expected_ids)
        return tuple(i for i in self.found_ids if i not in expected)

    @property
    def colliding(self) -> tuple[int, ...]:
        """IDs whose answers came back corrupt again and again (two servos answering)."""
        return tuple(sorted({s.servo_id for s in self.servos if s.colliding}))

    @property
    def duplicates(self) -> tuple[int, ...]:
        """IDs held by more than one servo: colliding at one rate, or answering at two."""
        rates: dict[int, set[int]] = {}
        for s in self.servos:
            rates.setdefault(s.servo_id, set()).add(s.baud)
        several = {i for i, r in rates.items() if len(r) > 1}
        return tuple(sorted(several | set(self.colliding)))

    @property
    def elsewhere(self) -> dict[int, tuple[int, ...]]:
        """Servos that answer only at rates other than the line's: ID -> those rates."""
        rates: dict[int, set[int]] = {}
        for s in self.servos:
            rates.setdefault(s.servo_id, set()).add(s.baud)
        return {i: tuple(sorted(r)) for i, r in sorted(rates.items()) if self.line_baud not in r}

    @property
    def where(self) -> dict[int, tuple[int, ...]]:
        """Every ID found -> the rates it answered at."""
        rates: dict[int, set[int]] = {}
        for s in self.servos:
            rates.setdefault(s.servo_id, set()).add(s.baud)
        return {i: tuple(sorted(r)) for i, r in sorted(rates.items())}

    @property
    def found_all(self) -> bool:
        """Every expected servo answers, once, at the line's rate, and nothing else does."""
        return not (self.missing or self.unexpected or self.duplicates or self.elsewhere)

    def at(self, baud: int) -> tuple[ServoFound, ...]:
        return tuple(s for s in self.servos if s.baud == baud)

    def servo(self, servo_id: int, baud: int | None = None) -> ServoFound:
        """The entry of ``servo_id`` (at ``baud``, or the first found); KeyError if none."""
        for s in self.servos:
            if s.servo_id == servo_id and (baud is None or s.baud == baud):
                return s
        raise KeyError(f"servo {servo_id} was not found" + (f" at {baud} baud" if baud else ""))

    def as_dict(self) -> dict[str, object]:
        return {
            "line_baud": self.line_baud,
            "bauds": list(self.bauds),
            "expected_ids": sorted(self.expected_ids),
            "found_ids": list(self.found_ids),
            "missing": list(self.missing),
            "unexpected": list(self.unexpected),
            "colliding": list(self.colliding),
            "duplicates": list(self.duplicates),
            "elsewhere": {str(i): list(r) for i, r in self.elsewhere.items()},
            "found_all": self.found_all,
            "pings": self.pings,
            "duration_s": round(self.duration_s, 3),
            "servos": [s.as_dict() for s in self.servos],
        }

    def text(self) -> str:
        """The table a person reads, then what is wrong and what to do."""
        rates = ", ".join(str(b) for b in self.bauds)
        lines = [
            f"scan of IDs {format_ids(self.ids_scanned)} at {rates} baud: "
            f"{len(self.found_ids)} servo(s) answered, {self.pings} pings in "
            f"{self.duration_s:.2f} s (line at {self.line_baud} baud)"
        ]
        if self.servos:
            lines.append(
                f"{'ID':>3}  {'baud':>6}  {'model':>6}  {'fw':>4}  {'rev':>3}  {'rom baud':>8}  "
                f"{'delay':>7}  {'cw lim':>7}  {'ccw lim':>7}  {'torque':>6}  {'t lim':>5}  note"
            )
        for s in self.servos:
            rom = s.rom
            note = "COLLIDING" if s.colliding else ""
            if s.servo_id not in self.expected_ids:
                note = (note + " unexpected").strip()
            if s.notes:
                note = (note + " " + "; ".join(s.notes)).strip()
            lines.append(
                f"{s.servo_id:>3}  {s.baud:>6}  "
                f"{_hex(s.model_number, 4):>6}  {_hex(s.firmware_version, 2):>4}  "
                f"{_flag(rom.get('reverse')):>3}  {_num(s.rom_baud):>8}  "
                f"{_num(s.return_delay_us, ' us'):>7}  {_num(rom.get('cw_angle_limit')):>7}  "
                f"{_num(rom.get('ccw_angle_limit')):>7}  {_num(s.max_torque_pct, ' %'):>6}  "
                f"{_num(rom.get('temperature_limit'), ' C'):>5}  {note}"
            )
        lines += self._verdict()
        return "\n".join(lines)

    def _verdict(self) -> list[str]:
        out: list[str] = []
        if self.missing:
            out.append(
                f"missing: {format_ids(self.missing)} (configured, no answer at "
                f"{', '.join(map(str, self.bauds))} baud): check the power, the wiring and the "
                "IDs" + ("" if len(self.bauds) > 1 else "; try `wormctl scan --all-bauds`")
            )
        if self.unexpected:
            out.append(
                f"unexpected: {format_ids(self.unexpected)} (answering, not in the config): "
                "`wormctl servo ID set-id NEW` gives a servo its configured ID"
            )
        if self.colliding:
            out.append(
                f"colliding: {format_ids(self.colliding)} (corrupt answers again and again: two "
                "servos share the ID, or the line is noisy): connect one servo at a time and "
                "give each its own ID with `wormctl servo ID set-id NEW`"
            )
        several = [i for i in self.duplicates if i not in self.colliding]
        if several:
            out.append(
                f"at two baud rates: {format_ids(several)} (two servos with one ID, on different "
                "rates): give one of them another ID"
            )
        if self.elsewhere:
            groups: dict[tuple[int, ...], list[int]] = {}
            for i, r in self.elsewhere.items():
                groups.setdefault(r, []).append(i)
            where = "; ".join(
                f"{format_ids(ids)} at {'/'.join(map(str, r))}" for r, ids in groups.items()
            )
            out.append(
                f"not at the line's {self.line_baud} baud: {where}: "
                f"`wormctl baud {self.line_baud}` moves them back (or set bus.baud)"
            )
        if not out:
            if self.expected_ids:
                out.append(
                    f"all {len(self.expected_ids)} configured servos answer at "
                    f"{self.line_baud} baud; none unexpected, no collisions"
                )
            else:
                out.append("no servo is configured: nothing to compare with")
        return out


def _hex(value: int | None, digits: int) -> str:
    return "-" if value is None else f"0x{value:0{digits}X}"


def _flag(value: float | None) -> str:
    return "-" if value is None else ("yes" if value else "no")


def _num(value: float | None, unit: str = "") -> str:
    if value is None:
        return "-"
    if float(value).is_integer():
        return f"{int(value)}{unit}"
    return f"{value:.1f}{unit}"


def format_ids(ids: Iterable[int]) -> str:
    """``1-24, 30`` for a sorted run of IDs."""
    ordered = sorted(set(ids))
    if not ordered:
        return "none"
    parts: list[str] = []
    start = prev = ordered[0]
    for i in ordered[1:]:
        if i == prev + 1:
            prev = i
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        start = prev = i
    parts.append(str(start) if start == prev else f"{start}-{prev}")
    return ", ".join(parts)


async def probe(bus: Bus, servo_id: int, *, ping: _Asked | None = None) -> ServoFound:
    """Read what a servo that answered says of itself, at the line's present rate: its ROM area,
    its max torque and its present values (these only to see two servos on one ID: they differ
    there even when their ROM areas are alike). ``ping`` is the ping that found it (a new one is
    sent if None)."""
    if ping is None:
        ping = await _ask(bus, requests.ack_request(servo_id), retries=0, warn=False)
    asked = [ping]
    notes: list[str] = []
    if ping.result.outcome is ReadOutcome.NACK:
        notes.append("answered the ping with NACK")
    rom_read = await _ask(bus, requests.read_block(servo_id, proto.ReplySelect.ROM))
    asked.append(rom_read)
    rom: dict[str, float] = {}
    if rom_read.result.ok and rom_read.result.values is not None:
        rom = dict(rom_read.result.values)
        if int(rom.get("servo_id", servo_id)) != servo_id:
            notes.append(f"its ROM says ID {int(rom['servo_id'])}")
    else:
        notes.append(f"ROM read failed ({rom_read.result.error}: {rom_read.result.message})")
    torque_read = await _ask(
        bus, requests.read_memory(servo_id, _MAX_TORQUE.address, _MAX_TORQUE.size)
    )
    asked.append(torque_read)
    values = torque_read.result.values if torque_read.result.ok else None
    max_torque = None if values is None else values.get(_MAX_TORQUE.name)
    present = requests.read_block(servo_id, proto.ReplySelect.PRESENT)
    for _ in range(PRESENT_READS):
        asked.append(await _ask(bus, present, retries=0))
    # the transaction after the probe's last one would see its leftovers: ask once more
    asked.append(await _ask(bus, requests.ack_request(servo_id), retries=0))
    corrupt = sum(a.troubled for a in asked)
    colliding = corrupt >= COLLISION_CORRUPT_ANSWERS
    if corrupt and not colliding:
        notes.append(f"{corrupt} troubled answer of {len(asked)} (line noise?)")
    return ServoFound(
        servo_id=servo_id,
        baud=bus.config.baud,
        rom=rom,
        max_torque_pct=max_torque,
        corrupt_answers=corrupt,
        answers_asked=len(asked),
        colliding=colliding,
        notes=tuple(notes),
    )


async def scan(
    bus: Bus,
    expected_ids: Collection[int],
    *,
    bauds: Sequence[int] | None = None,
    progress: Progress | None = None,
    ids: Sequence[int] = ALL_IDS,
) -> ScanReport:
    """Ping every ID of ``ids`` (1..127) at each rate of ``bauds`` (None: the line's own rate;
    :data:`ALL_BAUDS` for all of Futaba's) and probe each that answers; ``progress(fraction,
    message)`` is called after every ping. The line's own rate is tried first and restored at
    the end.

    Raises :class:`CommissioningError` for a rate Futaba's servos do not have, or a port that
    cannot change its rate; a lost port propagates as :class:`~wormcore.errors.BusLostError`.
    """
    line_baud = bus.config.baud
    order = _baud_order(line_baud, bauds)
    if any(b != line_baud for b in order) and not bus.baud_settable:
        raise CommissioningError(
            f"the port {bus.transport.name} cannot change its baud rate, so only "
            f"{line_baud} baud can be scanned (drop --all-bauds / --baud)"
        )
    for servo_id in ids:
        if not proto.MIN_SERVO_ID <= servo_id <= proto.MAX_SERVO_ID:
            raise CommissioningError(f"servo ID {servo_id} is outside 1..127")
    loop = asyncio.get_running_loop()
    started = loop.time()
    found: list[ServoFound] = []
    pings = 0
    total = len(order) * len(ids)
    try:
        for baud in order:
            if bus.config.baud != baud:
                await _move_host(bus, baud)
            for servo_id in ids:
                ping = await _ask(bus, requests.ack_request(servo_id), retries=0, warn=False)
                pings += 1
                if not ping.result.outcome.silent:
                    # A NACK or a garbled byte is an answer too: something holds this ID.
                    found.append(await probe(bus, servo_id, ping=ping))
                if progress is not None:
                    progress(pings / total, f"{baud} baud: ID {servo_id}")
    finally:
        if bus.config.baud != line_baud and not bus.lost:
            await _move_host(bus, line_baud)
    return ScanReport(
        line_baud=line_baud,
        bauds=tuple(order),
        expected_ids=tuple(sorted(set(expected_ids))),
        servos=tuple(found),
        pings=pings,
        duration_s=loop.time() - started,
        ids_scanned=tuple(ids),
    )


def _baud_order(line_baud: int, bauds: Sequence[int] | None) -> list[int]:
    if bauds is None:
        return [line_baud]
    if not bauds:
        raise CommissioningError("no baud rate to scan")
    unknown = [b for b in bauds if b not in proto.BAUD_RATES]
    if unknown:
        rates = ", ".join(map(str, ALL_BAUDS))
        raise CommissioningError(
            f"{', '.join(map(str, unknown))} baud: not a Futaba servo rate (one of {rates})"
        )
    rest = sorted(set(bauds) - {line_baud})
    return ([line_baud] if line_baud in bauds else []) + rest


async def _move_host(bus: Bus, baud: int) -> None:
    try:
        await bus.set_baud(baud)
    except TransportError as exc:
        if bus.lost:
            raise
        raise CommissioningError(f"cannot move the port to {baud} baud: {exc}") from exc
