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
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Final

import structlog

from controller.bus.transport import Transport
from wormcore import protocol as proto
from wormcore.errors import BusLostError, ProtocolError, TransportError

log = structlog.get_logger(__name__)

#: Values outside these ranges cannot come from a working servo: such a reply is treated as
#: corrupted (the XOR checksum misses some double-byte errors; this catches many of them).
PLAUSIBLE_RANGES: Final[Mapping[str, tuple[float, float]]] = {
    "present_position": (-180.0, 180.0),
    "present_current": (0.0, 10_000.0),
    "present_temperature": (-40.0, 150.0),
    "present_voltage": (0.0, 20.0),
    "present_speed": (-2000.0, 2000.0),
}
#: Minimum interval between two warnings about the same servo and kind of failure.
_WARN_INTERVAL_S: Final = 5.0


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


@dataclass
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


@dataclass(frozen=True)
class Transaction:
    """The outcome of one request: a reply, an ACK, nothing expected, or why it failed."""

    servo_id: int
    ok: bool
    reply: proto.ReplyPacket | None = None
    attempts: int = 1
    error: str | None = None  # "timeout", "short_read", "checksum", "packet", "nack"
    message: str | None = None


@dataclass(frozen=True)
class ReadPlan:
    """What a control cycle reads from each servo.

    ``fields=None`` reads the whole present block (Flags 0x09, a 26-byte reply). Otherwise the
    smallest contiguous span covering the named registers is read with Flags 0x0F; e.g.
    position and current only is 0x2A..0x31, a 16-byte reply.
    """

    servo_ids: tuple[int, ...]
    fields: tuple[str, ...] | None = None
    _requests: dict[int, bytes] = field(default_factory=dict, init=False, repr=False, compare=False)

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

    def _build(self, servo_id: int) -> bytes:
        if self.fields is None:
            return proto.read_block(servo_id, proto.ReplySelect.PRESENT)
        start, end = self.span
        return proto.read_memory(servo_id, start, end - start)

    @property
    def span(self) -> tuple[int, int]:
        """[start, end) of the memory each read covers."""
        if self.fields is None:
            start, size = proto.REPLY_BLOCKS[proto.ReplySelect.PRESENT]
            return start, start + size
        regs = [proto.REGISTER[name] for name in self.fields]
        return min(r.address for r in regs), max(r.end for r in regs)

    def request(self, servo_id: int) -> bytes:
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
        self._framer = proto.Framer("reply")
        self._line_free_at = 0.0  # loop time at which the bytes already written are out
        self._last_warning: dict[tuple[int, str], float] = {}
        self._suppressed: dict[tuple[int, str], int] = {}

    # ----------------------------------------------------------------------------- counters

    def servo_counters(self, servo_id: int) -> LineCounters:
        counters = self.per_servo.get(servo_id)
        if counters is None:
            counters = self.per_servo[servo_id] = LineCounters()
        return counters

    def _count(self, servo_id: int | None, name: str, amount: int = 1) -> None:
        setattr(self.counters, name, getattr(self.counters, name) + amount)
        if servo_id is not None and proto.MIN_SERVO_ID <= servo_id <= proto.MAX_SERVO_ID:
            sc = self.servo_counters(servo_id)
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

    @contextlib.contextmanager
    def _on_the_line(self) -> Iterator[None]:
        """Turn a failure of the transport into :class:`BusLostError` (and refuse while lost)."""
        if self.lost_error is not None:
            raise BusLostError(f"the bus on {self.transport.name} is lost: {self.lost_error}")
        try:
            yield
        except BusLostError:
            raise
        except (TransportError, OSError) as exc:  # pyserial's SerialException is an OSError
            self.lost_error = str(exc) or type(exc).__name__
            with contextlib.suppress(Exception):  # let go of the device node: a re-plugged
                self.transport.close()  # adapter gets it back
            raise BusLostError(
                f"the bus on {self.transport.name} is lost: {self.lost_error}"
            ) from exc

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
        with contextlib.suppress(Exception):
            self.transport.close()
        self.transport = transport
        self._framer.clear()
        self._line_free_at = 0.0
        self.lost_error = None

    # ----------------------------------------------------------------------------- transactions

    async def send(self, packet: bytes) -> None:
        """Send a packet that no servo answers (a long packet or a broadcast)."""
        decoded = proto.decode_command(packet)
        servo_id = decoded.servo_id if isinstance(decoded, proto.CommandPacket) else None
        if isinstance(decoded, proto.CommandPacket) and proto.expected_reply_bytes(decoded):
            raise ProtocolError("send() is for packets without a reply; use transact()")
        with self._on_the_line():
            async with self._lock:
                await self._write(packet, servo_id)
                if self.config.echo:
                    await self._consume_echo(packet, servo_id)

    async def _consume_echo(self, packet: bytes, servo_id: int | None) -> None:
        # An echoing adapter returns the packet while it goes out; take it off the line now so
        # that it cannot be mistaken for (or collide with) the next transaction's bytes.
        loop = asyncio.get_running_loop()
        deadline = self._line_free_at + self.config.timeout_margin_s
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
            await self.send(proto.goal_positions(angles_deg, goal_time_s))

    async def _write(self, packet: bytes, servo_id: int | None) -> None:
        loop = asyncio.get_running_loop()
        start = max(loop.time(), self._line_free_at)
        self._line_free_at = start + len(packet) * self.config.byte_time_s
        await self.transport.write(packet)
        self._count(servo_id, "tx_bytes", len(packet))

    async def transact(self, request: bytes, retries: int | None = None) -> Transaction:
        """Send ``request`` and wait for its reply (or ACK), retrying up to the configured bound
        (or ``retries``, for a read that must not take long, such as probing a dead servo).

        Never raises for anything a servo or the line did (see :class:`Transaction`), only
        :class:`BusLostError` when the port itself fails.
        """
        with self._on_the_line():
            return await self._transact(request, retries)

    async def _transact(self, request: bytes, retries: int | None) -> Transaction:
        bound = self.config.retries if retries is None else retries
        decoded = proto.decode_command(request)
        if not isinstance(decoded, proto.CommandPacket) or decoded.servo_id == proto.BROADCAST_ID:
            await self.send(request)
            return Transaction(servo_id=0, ok=True)
        servo_id = decoded.servo_id
        expected = proto.expected_reply_bytes(decoded)
        expected_range = proto.reply_range(decoded)
        self._count(servo_id, "requests")
        if expected == 0:
            async with self._lock:
                await self._write(request, servo_id)
            self._count(servo_id, "replies")
            return Transaction(servo_id, ok=True)
        error: str | None = None
        message = ""
        attempts = 0
        async with self._lock:
            while attempts <= bound:
                attempts += 1
                if attempts > 1:
                    self._count(servo_id, "retries")
                result, error, message = await self._attempt(
                    request, servo_id, expected, expected_range
                )
                if error is None:
                    self._count(servo_id, "replies")
                    return Transaction(servo_id, ok=True, reply=result, attempts=attempts)
        self._count(servo_id, "failures")
        error = error or "timeout"
        self._warn(servo_id, error, message)
        return Transaction(servo_id, ok=False, attempts=attempts, error=error, message=message)

    async def _attempt(
        self, request: bytes, servo_id: int, expected: int, expected_range: tuple[int, int] | None
    ) -> tuple[proto.ReplyPacket | None, str | None, str]:
        loop = asyncio.get_running_loop()
        # Give the loop a turn: a line that answers at once (the in-process simulator) would
        # otherwise never suspend a cycle of transactions, and starve every other task.
        await asyncio.sleep(0)
        stale = self.transport.discard_input()
        if stale:
            self._count(servo_id, "junk_bytes", stale)
        self._framer.clear()
        await self._write(request, servo_id)
        cfg = self.config
        window_s = cfg.return_delay_s + expected * cfg.byte_time_s + cfg.timeout_margin_s
        deadline = self._line_free_at + window_s  # from when the request has left the wire
        echo_left = len(request) if cfg.echo else 0
        received = 0
        failure: tuple[str, str] | None = None
        while True:
            chunk = await self.transport.read(4096, deadline)
            if not chunk:
                break
            self._count(servo_id, "rx_bytes", len(chunk))
            if echo_left:
                head = chunk[:echo_left]
                sent = request[len(request) - echo_left : len(request) - echo_left + len(head)]
                if head != sent:
                    self._count(servo_id, "echo_errors")
                echo_left -= len(head)
                chunk = chunk[len(head) :]
                if not chunk:
                    continue
            received += len(chunk)
            if expected == 1:
                return self._ack(chunk[0], servo_id)
            for item in self._framer.feed(chunk):
                if isinstance(item, proto.FrameError):
                    failure = self._frame_error(item, servo_id)
                    continue
                assert isinstance(item, proto.ReplyPacket)
                problem = self._check_reply(item, servo_id, expected_range)
                if problem is None:
                    self._line_free_at = loop.time()
                    return item, None, ""
                self._count(servo_id, "packet_errors")
                failure = ("packet", problem)
            if failure is not None and received >= expected:
                break  # the servo has finished talking and nothing good came: retry now
        self._line_free_at = max(self._line_free_at, loop.time())
        if failure is not None:
            return None, failure[0], failure[1]
        if received:
            self._count(servo_id, "short_reads")
            return None, "short_read", f"reply stopped after {received} of {expected} bytes"
        self._count(servo_id, "timeouts")
        return None, "timeout", f"no reply within {1000 * window_s:.1f} ms"

    def _ack(self, byte: int, servo_id: int) -> tuple[None, str | None, str]:
        if byte == proto.ACK_BYTE:
            return None, None, ""
        self._count(servo_id, "packet_errors")
        if byte == proto.NACK_BYTE:
            return None, "nack", "servo answered NACK"
        return None, "packet", f"expected ACK 07, got {byte:02X}"

    def _frame_error(self, item: proto.FrameError, servo_id: int) -> tuple[str, str] | None:
        if item.kind == "junk":
            self._count(servo_id, "junk_bytes", len(item.data))
            return None
        if item.kind == "checksum":
            self._count(servo_id, "checksum_errors")
            return "checksum", item.message
        self._count(servo_id, "packet_errors")
        return "packet", item.message

    def _check_reply(
        self, reply: proto.ReplyPacket, servo_id: int, expected_range: tuple[int, int] | None
    ) -> str | None:
        if reply.servo_id != servo_id:
            return f"reply from servo {reply.servo_id}, expected {servo_id}"
        if expected_range is not None and (reply.address, len(reply.data)) != expected_range:
            return (
                f"reply covers {reply.address}+{len(reply.data)}, "
                f"expected {expected_range[0]}+{expected_range[1]}"
            )
        if self.config.plausibility_check:
            for name, value in reply.fields().items():
                bounds = PLAUSIBLE_RANGES.get(name)
                if bounds is not None and not bounds[0] <= value <= bounds[1]:
                    return f"implausible {name} {value}"
        return None

    # ----------------------------------------------------------------------------- the cycle

    async def read(
        self, servo_id: int, plan: ReadPlan
    ) -> tuple[dict[str, float] | None, proto.ReplyFlag]:
        result = await self.transact(plan.request(servo_id))
        if result.reply is None:
            return None, proto.ReplyFlag.NONE
        return result.reply.fields(), result.reply.status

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
        await self.send(proto.long_write(reg.address, {i: reg.encode(value) for i in servo_ids}))

    def close(self) -> None:
        self.transport.close()


def _close_unused(opening: asyncio.Future[Transport]) -> None:
    """A port opened for a reopen nobody waits for any more: close it."""
    if not opening.cancelled() and opening.exception() is None:
        opening.result().close()
