"""The RS485 servo bus: one transaction at a time on the half-duplex line, never a wrong value.

A transaction writes one request and, when the request asks for one, waits for exactly one reply.
The wait is computed, not guessed: the request's and the reply's bytes at the line's baud rate,
the servos' return delay, the bytes still queued ahead of the request, plus a configurable margin
for the adapter. Replies are found with the protocol's framer (which hunts for the header after
garbage) and must come from the servo that was asked, for the memory that was asked for, with a
valid checksum and plausible values; anything else is counted and the request is retried, up to a
bound. Nothing a servo or the line does raises out of :meth:`Bus.transact`: a failure is a counted,
logged event in the result. Only a lost port propagates, as :class:`BusLostError`, because the
caller has to react to that: any failure of the transport (pyserial's ``SerialException``, an
``OSError`` such as EIO from an unplugged USB adapter). The bus then closes the port (so that the
re-plugged adapter gets its device node back) and refuses every call with ``BusLostError`` until
:meth:`Bus.reopen` has opened the line again, in a worker thread.

A control cycle (:meth:`Bus.cycle`) is one long packet with every goal position followed by one
read per servo, per a :class:`ReadPlan`: the whole present block (Flags 0x09) or just the registers
the loop needs (Flags 0x0F, one contiguous span).

Commissioning stands on a few more: :meth:`Bus.ping` (Futaba's ACK request, no retry unless
asked: a missing servo costs one computed timeout), :meth:`Bus.read_rom` and
:meth:`Bus.read_registers` (decoded by register name), and :meth:`Bus.set_baud` (the host's end
of the line moved to another rate through the transport; every computed timeout follows).

The parts: a request is encoded once, with the answer it asks for (:mod:`controller.bus.requests`;
a read plan holds one per servo); the judging of the bytes that come back is a pure, sans-IO
:class:`~controller.bus.exchange.Exchange`, one per attempt; this module owns the line (the lock,
the line's clock and the computed deadlines, echo of long packets, retries, counters, warnings)
and drives the exchange with :meth:`Transport.read`. A transaction's :class:`ReadOutcome` says how
it ended, for the caller (health) to take as it is.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Final

import structlog

from controller.bus import requests
from controller.bus.exchange import (
    NEED_MORE,
    PLAUSIBLE_RANGES,
    Exchange,
    Failure,
    Limits,
    NeedMore,
    ReadOutcome,
    Reply,
)
from controller.bus.requests import Expect, Request
from controller.bus.transport import BaudSettable, Transport
from wormcore import protocol as proto
from wormcore.errors import BusLostError, ProtocolError, TransportError

__all__ = [
    "PLAUSIBLE_RANGES",
    "Bus",
    "BusConfig",
    "CycleResult",
    "LineCounters",
    "ReadOutcome",
    "ReadPlan",
    "Request",
    "Transaction",
]

log = structlog.get_logger(__name__)

#: Servo IDs of packets nobody answers: the long packet's and the broadcast.
_NOBODY: Final = frozenset((proto.LONG_PACKET_ID, proto.BROADCAST_ID))

#: Minimum interval between two warnings about the same servo and kind of failure.
_WARN_INTERVAL_S: Final = 5.0
#: The counters an exchange tallies besides rx_bytes (see :class:`Exchange`).
_TROUBLE: Final = (
    "echo_errors",
    "junk_bytes",
    "checksum_errors",
    "packet_errors",
    "short_reads",
    "timeouts",
)


@dataclass(frozen=True)
class BusConfig:
    """Line parameters (the ``bus`` section of the config)."""

    baud: int = 115200
    return_delay_s: float = 100e-6  # register 0x07 code 0; the RS601CR default is unconfirmed
    timeout_margin_s: float = 0.005  # adapter and scheduling latency on top of the wire time
    retries: int = 2  # extra attempts after a failed one; 0 disables retrying
    echo: bool = False  # the adapter hears its own transmission: drop it before the reply
    plausibility_check: bool = True

    def __post_init__(self) -> None:
        if self.baud <= 0:
            raise ValueError(f"bus baud must be positive, got {self.baud}")
        if self.return_delay_s < 0 or self.timeout_margin_s < 0:
            raise ValueError("bus return delay and timeout margin must be >= 0")
        if not 0 <= self.retries <= 10:
            raise ValueError(f"bus retries must be 0..10, got {self.retries}")

    @property
    def byte_time_s(self) -> float:
        return proto.byte_time_s(self.baud)

    def wire_time_s(self, request_bytes: int, reply_bytes: int) -> float:
        """Line time of one transaction: both packets and, if a reply comes, the return delay."""
        delay = self.return_delay_s if reply_bytes else 0.0
        return (request_bytes + reply_bytes) * self.byte_time_s + delay


@dataclass(slots=True)
class LineCounters:
    """What happened on the line (for the whole bus, or for one servo ID)."""

    tx_bytes: int = 0
    rx_bytes: int = 0
    requests: int = 0  # transactions asked for
    replies: int = 0  # transactions that got a good reply (or ACK)
    failures: int = 0  # transactions that failed after every retry
    retries: int = 0
    timeouts: int = 0  # attempts with no reply at all
    short_reads: int = 0  # attempts where the reply stopped part way
    checksum_errors: int = 0
    packet_errors: int = 0  # malformed, wrong servo, wrong range, NACK, implausible values
    junk_bytes: int = 0  # bytes discarded while hunting for a header
    echo_errors: int = 0  # echo enabled but the echoed bytes differ from what was sent

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class Transaction:
    """The outcome of one request: a reply, an ACK, nothing expected, or why it failed.

    ``values`` are the reply's registers, decoded (once, when the reply was judged); ``error``
    and ``message`` say why it failed ("timeout", "short_read", "checksum", "packet", "nack";
    :attr:`outcome` tells the kinds of "packet" apart).
    """

    servo_id: int
    outcome: ReadOutcome
    reply: proto.ReplyPacket | None = None
    attempts: int = 1
    message: str | None = None
    values: dict[str, float] | None = None

    @property
    def ok(self) -> bool:
        return self.outcome is ReadOutcome.OK

    @property
    def error(self) -> str | None:
        return self.outcome.error

    @property
    def status(self) -> proto.ReplyFlag:
        """The reply's status flags (NONE without a reply)."""
        return proto.ReplyFlag.NONE if self.reply is None else self.reply.status


@dataclass(frozen=True)
class ReadPlan:
    """What a control cycle reads from each servo.

    ``fields=None`` reads the whole present block (Flags 0x09, a 26-byte reply). Otherwise the
    smallest contiguous span covering the named registers is read with Flags 0x0F; e.g.
    position and current only is 0x2A..0x31, a 16-byte reply.
    """

    servo_ids: tuple[int, ...]
    fields: tuple[str, ...] | None = None
    _requests: dict[int, Request] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        if not self.servo_ids:
            raise ValueError("a read plan needs at least one servo")
        if len(set(self.servo_ids)) != len(self.servo_ids):
            raise ValueError(f"servo IDs repeat in the read plan: {self.servo_ids}")
        for name in self.fields or ():
            if name not in proto.REGISTER:
                raise ValueError(f"read plan names unknown register {name!r}")
        for servo_id in self.servo_ids:
            self._requests[servo_id] = self._build(servo_id)

    def _build(self, servo_id: int) -> Request:
        if self.fields is None:
            return requests.read_block(servo_id, proto.ReplySelect.PRESENT)
        start, end = self.span
        return requests.read_memory(servo_id, start, end - start)

    @property
    def span(self) -> tuple[int, int]:
        """[start, end) of the memory each read covers."""
        if self.fields is None:
            start, size = proto.REPLY_BLOCKS[proto.ReplySelect.PRESENT]
            return start, start + size
        regs = [proto.REGISTER[name] for name in self.fields]
        return min(r.address for r in regs), max(r.end for r in regs)

    def request(self, servo_id: int) -> Request:
        """The read of ``servo_id``, encoded when the plan was made (KeyError if not planned)."""
        return self._requests[servo_id]

    @property
    def reply_bytes(self) -> int:
        start, end = self.span
        return proto.OVERHEAD_BYTES + end - start

    @property
    def request_bytes(self) -> int:
        return len(next(iter(self._requests.values())))

    def goal_packet_bytes(self, with_time: bool = False) -> int:
        per_servo = 1 + 2 + (2 if with_time else 0)
        return proto.OVERHEAD_BYTES - 1 + per_servo * len(self.servo_ids) + 1

    def wire_time_s(self, config: BusConfig, with_goals: bool = True) -> float:
        """Line time of one control cycle: the goal write plus every read, back to back."""
        reads = len(self.servo_ids) * config.wire_time_s(self.request_bytes, self.reply_bytes)
        goals = config.wire_time_s(self.goal_packet_bytes(), 0) if with_goals else 0.0
        return reads + goals


@dataclass(frozen=True)
class CycleResult:
    """One control cycle's readings: register values per servo, or None where the read failed."""

    readings: dict[int, dict[str, float] | None]
    status: dict[int, proto.ReplyFlag]
    failed: tuple[int, ...]
    duration_s: float


class Bus:
    """Owns the half-duplex line: at most one transaction is ever in flight."""

    def __init__(
        self,
        transport: Transport,
        config: BusConfig | None = None,
        *,
        reopen: Callable[[], Transport] | None = None,
    ) -> None:
        """``reopen`` opens the line again after a loss (it may block: it runs in a thread)."""
        self.transport = transport
        self._reopen = reopen
        #: Why the line is down (None while it is up): every call raises BusLostError until
        #: :meth:`reopen` succeeds.
        self.lost_error: str | None = None
        self.config = config or BusConfig()
        if transport.baud != self.config.baud:
            log.warning("baud_mismatch", transport=transport.baud, config=self.config.baud)
        self.counters = LineCounters()
        self.per_servo: dict[int, LineCounters] = {}
        self._lock = asyncio.Lock()
        self._line_free_at = 0.0  # loop time at which the bytes already written are out
        self._baud_moved = False  # set_baud has moved the line: a reopened port follows it
        self._last_warning: dict[tuple[int, str], float] = {}
        self._suppressed: dict[tuple[int, str], int] = {}

    @property
    def config(self) -> BusConfig:
        return self._config

    @config.setter
    def config(self, config: BusConfig) -> None:
        self._config = config
        self._byte_time_s = config.byte_time_s
        self._limits = Limits(PLAUSIBLE_RANGES) if config.plausibility_check else None

    # ----------------------------------------------------------------------------- counters

    def servo_counters(self, servo_id: int) -> LineCounters:
        counters = self.per_servo.get(servo_id)
        if counters is None:
            counters = self.per_servo[servo_id] = LineCounters()
        return counters

    def _counters_of(self, servo_id: int) -> LineCounters | None:
        """The servo's own counters (None for a long packet's or a broadcast's ID)."""
        if proto.MIN_SERVO_ID <= servo_id <= proto.MAX_SERVO_ID:
            return self.servo_counters(servo_id)
        return None

    def _count(self, servo_id: int | None, name: str, amount: int = 1) -> None:
        setattr(self.counters, name, getattr(self.counters, name) + amount)
        if servo_id is not None and proto.MIN_SERVO_ID <= servo_id <= proto.MAX_SERVO_ID:
            sc = self.servo_counters(servo_id)
            setattr(sc, name, getattr(sc, name) + amount)

    def _tally(self, sc: LineCounters, exchange: Exchange) -> None:
        """Add what one attempt's exchange saw to the bus's and the servo's counters."""
        c = self.counters
        c.rx_bytes += exchange.rx_bytes
        sc.rx_bytes += exchange.rx_bytes
        if exchange.troubled:
            for name in _TROUBLE:
                amount = getattr(exchange, name)
                if amount:
                    setattr(c, name, getattr(c, name) + amount)
                    setattr(sc, name, getattr(sc, name) + amount)

    def _warn(self, servo_id: int, kind: str, message: str) -> None:
        key = (servo_id, kind)
        now = time.monotonic()
        last = self._last_warning.get(key)
        if last is not None and now - last < _WARN_INTERVAL_S:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        self._last_warning[key] = now
        suppressed = self._suppressed.pop(key, 0)
        log.warning(
            "servo_transaction_failed",
            servo=servo_id,
            kind=kind,
            detail=message,
            similar_suppressed=suppressed,
        )

    # ----------------------------------------------------------------------------- the line

    @property
    def lost(self) -> bool:
        """True from a failure of the transport until :meth:`reopen` has succeeded."""
        return self.lost_error is not None

    def _refuse_if_lost(self) -> None:
        if self.lost_error is not None:
            raise BusLostError(f"the bus on {self.transport.name} is lost: {self.lost_error}")

    def _lose(self, exc: Exception) -> BusLostError:
        """The port failed: close it (a re-plugged adapter gets its device node back) and say
        so; every call refuses until :meth:`reopen`."""
        self.lost_error = str(exc) or type(exc).__name__
        with contextlib.suppress(Exception):
            self.transport.close()
        return BusLostError(f"the bus on {self.transport.name} is lost: {self.lost_error}")

    @contextlib.contextmanager
    def _on_the_line(self) -> Iterator[None]:
        """Turn a failure of the transport into :class:`BusLostError` (and refuse while lost)."""
        self._refuse_if_lost()
        try:
            yield
        except BusLostError:
            raise
        except (TransportError, OSError) as exc:  # pyserial's SerialException is an OSError
            raise self._lose(exc) from exc

    async def reopen(self) -> None:
        """Open the line again (in a worker thread: opening a tty may take a while) and use it.

        Raises :class:`BusLostError` if it cannot be opened (the bus stays lost).
        """
        if self._reopen is None:
            raise BusLostError(f"the bus on {self.transport.name} has no way to reopen its port")
        loop = asyncio.get_running_loop()
        opening = loop.run_in_executor(None, self._reopen)
        try:
            transport = await asyncio.shield(opening)
        except asyncio.CancelledError:
            opening.add_done_callback(_close_unused)  # the thread cannot be stopped part way
            raise
        except (TransportError, OSError) as exc:
            raise BusLostError(f"cannot reopen {self.transport.name}: {exc}") from exc
        if self._baud_moved and transport.baud != self._config.baud:
            # the line was moved by set_baud; the opener knows only the configured rate
            try:
                if not isinstance(transport, BaudSettable):
                    raise TransportError("its transport cannot change its baud rate")
                transport.set_baud(self._config.baud)
            except (TransportError, OSError) as exc:
                with contextlib.suppress(Exception):
                    transport.close()
                raise BusLostError(
                    f"cannot reopen {self.transport.name} at {self._config.baud} baud: {exc}"
                ) from exc
        with contextlib.suppress(Exception):
            self.transport.close()
        self.transport = transport
        self._line_free_at = 0.0
        self.lost_error = None

    # ----------------------------------------------------------------------------- transactions

    async def send(self, packet: bytes | Request) -> None:
        """Send a packet that no servo answers (a long packet or a broadcast)."""
        request = packet if isinstance(packet, Request) else requests.from_packet(packet)
        if request.expect is not Expect.NOTHING:
            raise ProtocolError("send() is for packets without a reply; use transact()")
        with self._on_the_line():
            async with self._lock:
                await self._write(request.packet, self._counters_of(request.servo_id))
                if self._config.echo:
                    await self._consume_echo(request.packet, request.servo_id)

    async def _consume_echo(self, packet: bytes, servo_id: int) -> None:
        # An echoing adapter returns the packet while it goes out; take it off the line now so
        # that it cannot be mistaken for (or collide with) the next transaction's bytes.
        loop = asyncio.get_running_loop()
        deadline = self._line_free_at + self._config.timeout_margin_s
        got = bytearray()
        while len(got) < len(packet):
            chunk = await self.transport.read(len(packet) - len(got), deadline)
            if not chunk:
                break
            got += chunk
        self._count(servo_id, "rx_bytes", len(got))
        if bytes(got) != packet:
            self._count(servo_id, "echo_errors")
        self._line_free_at = max(self._line_free_at, loop.time())

    async def write_goals(
        self, angles_deg: Mapping[int, float], goal_time_s: float | None = None
    ) -> None:
        """Every goal position in one long packet."""
        if angles_deg:
            await self.send(requests.goal_positions(angles_deg, goal_time_s))

    async def _write(self, packet: bytes, sc: LineCounters | None) -> None:
        """Write ``packet`` (counted for the bus and, if given, one servo's counters ``sc``)."""
        start = asyncio.get_running_loop().time()
        start = max(start, self._line_free_at)
        self._line_free_at = start + len(packet) * self._byte_time_s
        await self.transport.write(packet)
        self.counters.tx_bytes += len(packet)
        if sc is not None:
            sc.tx_bytes += len(packet)

    async def transact(
        self, request: bytes | Request, retries: int | None = None, *, warn: bool = True
    ) -> Transaction:
        """Send ``request`` and wait for its reply (or ACK), retrying up to the configured bound
        (or ``retries``, for a read that must not take long, such as probing a dead servo).

        ``request`` is best a :class:`Request` (a read plan's, or one from
        :mod:`controller.bus.requests`): bytes are decoded first to learn what they ask for.
        Never raises for anything a servo or the line did (see :class:`Transaction`), only
        :class:`BusLostError` when the port itself fails. ``warn=False``: a failure is counted
        but not logged (a ping of an ID nobody may hold: silence is its answer).
        """
        self._refuse_if_lost()
        try:
            return await self._transact(request, retries, warn)
        except BusLostError:
            raise
        except (TransportError, OSError) as exc:  # pyserial's SerialException is an OSError
            raise self._lose(exc) from exc

    async def _transact(
        self, request: bytes | Request, retries: int | None, warn: bool = True
    ) -> Transaction:
        if not isinstance(request, Request):
            request = requests.from_packet(request)
        servo_id = request.servo_id
        if servo_id in _NOBODY:  # a long packet or a broadcast: nobody answers
            await self.send(request)
            return Transaction(0, ReadOutcome.OK)
        bound = self._config.retries if retries is None else retries
        counters = self.counters
        # (a servo ID out of range, which no builder makes, is counted for the bus alone)
        sc = self.servo_counters(servo_id) if request.single else LineCounters()
        counters.requests += 1
        sc.requests += 1
        if request.expect is Expect.NOTHING:
            async with self._lock:
                await self._write(request.packet, sc)
            counters.replies += 1
            sc.replies += 1
            return Transaction(servo_id, ReadOutcome.OK)
        attempts = 0
        event: Reply | Failure = Failure(ReadOutcome.TIMEOUT, "")  # what no attempt at all says
        async with self._lock:
            while attempts <= bound:
                attempts += 1
                event = await self._attempt(request, sc)
                if isinstance(event, Reply):
                    counters.replies += 1
                    sc.replies += 1
                    return Transaction(
                        servo_id, ReadOutcome.OK, event.packet, attempts, values=event.values
                    )
                if attempts <= bound:
                    counters.retries += 1
                    sc.retries += 1
        assert isinstance(event, Failure)
        counters.failures += 1
        sc.failures += 1
        error = event.outcome.error or "timeout"
        if warn:
            self._warn(servo_id, error, event.message)
        return Transaction(servo_id, event.outcome, None, attempts, event.message)

    async def _attempt(self, request: Request, sc: LineCounters) -> Reply | Failure:
        """Write ``request`` once and drive its :class:`Exchange` with what the line returns."""
        loop = asyncio.get_running_loop()
        # Give the loop a turn before every transaction: a line that answers at once (the
        # in-process simulator) would otherwise never suspend a cycle of transactions, and
        # starve every other task; the turn's poll also lets other threads have the GIL (the
        # in-process simulator's physics: yielding only every millisecond starved it, and
        # bench/loop.py's 50 Hz run then saw segments "not move").
        await asyncio.sleep(0)
        transport = self.transport
        stale = transport.discard_input()
        if stale:
            self.counters.junk_bytes += stale
            sc.junk_bytes += stale
        await self._write(request.packet, sc)
        cfg = self._config
        window_s = cfg.return_delay_s + request.reply_bytes * self._byte_time_s
        window_s += cfg.timeout_margin_s
        deadline = self._line_free_at + window_s  # from when the request has left the wire
        exchange = Exchange(request, echo=cfg.echo, limits=self._limits, window_s=window_s)
        try:
            while True:
                chunk = await transport.read(4096, deadline)
                event = exchange.feed(chunk) if chunk else exchange.end()
                if event is not NEED_MORE:
                    break
        finally:
            self._tally(sc, exchange)
        if chunk and request.expect is Expect.ACK:
            pass  # an ACK's verdict leaves the line's clock alone (as it always has)
        elif isinstance(event, Reply):
            self._line_free_at = loop.time()
        else:
            self._line_free_at = max(self._line_free_at, loop.time())
        assert not isinstance(event, NeedMore)
        return event

    @property
    def baud_settable(self) -> bool:
        """True when the transport can change its baud rate while open (:meth:`set_baud`)."""
        return isinstance(self.transport, BaudSettable)

    async def set_baud(self, baud: int) -> None:
        """Move the host's end of the line to ``baud``: once the bytes already written have left
        at the old rate (their wire time, and the timeout margin for the adapter's latency: a
        packet still in a USB adapter's buffer would go out garbled at the new rate), the port
        is reconfigured (through the transport) and every computed timeout follows the new rate
        (:attr:`config` ``.baud``). The servos are not told: that
        is a write of their baud-rate register, a flash and a reboot (commissioning's
        ``change_baud``). A port reopened after a loss is set to this rate too.

        ValueError for a rate that is not positive; :class:`TransportError` (the bus stays up)
        when the transport cannot change its rate at all; :class:`BusLostError` when the port
        fails doing it.
        """
        config = replace(self._config, baud=baud)
        transport = self.transport
        if not isinstance(transport, BaudSettable):
            raise TransportError(f"the transport of {transport.name} cannot change its baud rate")
        with self._on_the_line():
            async with self._lock:
                loop = asyncio.get_running_loop()
                wait_s = self._line_free_at + self._config.timeout_margin_s - loop.time()
                if self._line_free_at and wait_s > 0.0:
                    await asyncio.sleep(wait_s)
                transport.set_baud(baud)
                transport.discard_input()
                self.config = config
                self._baud_moved = True
                self._line_free_at = 0.0
        log.info("bus_baud_changed", port=transport.name, baud=baud)

    # ----------------------------------------------------------------------------- servos

    async def ping(self, servo_id: int, retries: int = 0) -> bool:
        """True if ``servo_id`` answers Futaba's ACK request with 0x07 within the computed
        timeout (a NACK, a garbled byte or silence: False). No retry unless asked: a missing
        servo costs one timeout (a scan of 127 IDs relies on it). Counted, never logged."""
        result = await self.transact(requests.ack_request(servo_id), retries=retries, warn=False)
        return result.ok

    async def read_rom(self, servo_id: int, retries: int | None = None) -> dict[str, float] | None:
        """The ROM area (addresses 0..29, Flags 0x03) of ``servo_id`` decoded by register name
        (model number, firmware, ID, reverse, baud code, return delay, angle limits, temperature
        limit, compliance, punch), or None if no good reply came."""
        result = await self.transact(
            requests.read_block(servo_id, proto.ReplySelect.ROM), retries=retries
        )
        return result.values if result.ok else None

    async def read_registers(
        self, servo_id: int, first: str, last: str | None = None, retries: int | None = None
    ) -> dict[str, float] | None:
        """Registers ``first`` .. ``last`` (inclusive; one address-specified read of the span)
        decoded by name, or None if no good reply came."""
        for name in (first, last or first):
            if name not in proto.REGISTER:
                known = ", ".join(proto.REGISTER)
                raise ProtocolError(f"unknown register {name!r}; known: {known}")
        start = proto.REGISTER[first].address
        end = proto.REGISTER[last or first].end
        if end <= start:
            raise ProtocolError(f"register {last} comes before {first}")
        result = await self.transact(
            requests.read_memory(servo_id, start, end - start), retries=retries
        )
        return result.values if result.ok else None

    # ----------------------------------------------------------------------------- the cycle

    async def read(
        self, servo_id: int, plan: ReadPlan
    ) -> tuple[dict[str, float] | None, proto.ReplyFlag]:
        """One read of ``servo_id`` per ``plan``: its values (None if it failed) and status."""
        result = await self.transact(plan.request(servo_id))
        if result.reply is None:
            return None, proto.ReplyFlag.NONE
        return result.values, result.reply.status

    async def cycle(
        self,
        plan: ReadPlan,
        goals_deg: Mapping[int, float] | None = None,
        goal_time_s: float | None = None,
    ) -> CycleResult:
        """One control cycle: write every goal in one long packet, then read each servo."""
        loop = asyncio.get_running_loop()
        started = loop.time()
        if goals_deg:
            await self.write_goals(goals_deg, goal_time_s)
        readings: dict[int, dict[str, float] | None] = {}
        status: dict[int, proto.ReplyFlag] = {}
        failed: list[int] = []
        for servo_id in plan.servo_ids:
            values, flags = await self.read(servo_id, plan)
            readings[servo_id] = values
            status[servo_id] = flags
            if values is None:
                failed.append(servo_id)
        return CycleResult(readings, status, tuple(failed), loop.time() - started)

    async def write_register(self, servo_ids: Sequence[int], name: str, value: float) -> None:
        """Write one register on several servos in one long packet (no reply)."""
        reg = proto.REGISTER[name]
        records = {i: reg.encode(value) for i in servo_ids}
        await self.send(requests.long_write(reg.address, records))

    def close(self) -> None:
        self.transport.close()


def _close_unused(opening: asyncio.Future[Transport]) -> None:
    """A port opened for a reopen nobody waits for any more: close it."""
    if not opening.cancelled() and opening.exception() is None:
        opening.result().close()
