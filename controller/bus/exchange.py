"""The answer to one request, judged from the bytes the line hands over (sans-IO, as h11).

An :class:`Exchange` is made for one attempt of one request that asks for an answer (a reply
packet or an ACK). The caller writes the request, then feeds the exchange whatever the line
gives (:meth:`Exchange.feed`) and, when the line has stayed quiet until the deadline, tells it so
(:meth:`Exchange.end`). Each call returns an event:

- :data:`NEED_MORE`: nothing decided yet, keep reading;
- :class:`Reply`: the answer, from the servo asked, for the memory asked for, with a valid
  checksum and plausible values (the decoded values come with it), or the ACK;
- :class:`Failure`: why there is no good answer, as a :class:`ReadOutcome` and a message.

On the way it strips the adapter's echo of the request (when the adapter echoes), hunts for the
reply header after garbage (the codec's :class:`~wormcore.protocol.Framer`), and tallies what it
threw away; the bus adds the tallies to its counters. A bad packet is not yet a verdict: a good
reply may still follow it, until the servo has sent as many bytes as the reply takes.

Pure: no I/O, no asyncio, no clock (the caller owns the deadline).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

from controller.bus.requests import Expect, Request
from wormcore import protocol as proto
from wormcore.errors import ProtocolError

#: Values outside these ranges cannot come from a working servo: such a reply is treated as
#: corrupted (the XOR checksum misses some double-byte errors; this catches many of them).
PLAUSIBLE_RANGES: Final[Mapping[str, tuple[float, float]]] = {
    "present_position": (-180.0, 180.0),
    "present_current": (0.0, 10_000.0),
    "present_temperature": (-40.0, 150.0),
    "present_voltage": (0.0, 20.0),
    "present_speed": (-2000.0, 2000.0),
}


class ReadOutcome(enum.Enum):
    """How one transaction ended: a good answer, or the kind of failure.

    ``error`` is the kind as :attr:`Transaction.error <controller.bus.bus.Transaction.error>`
    has always named it (``"packet"`` covers MALFORMED, MISMATCH and IMPLAUSIBLE).
    """

    OK = "ok"
    TIMEOUT = "timeout"  # not one byte of an answer
    SHORT_READ = "short_read"  # the answer stopped part way
    CHECKSUM = "checksum"  # a reply whose checksum fails
    MALFORMED = "malformed"  # a packet of an impossible shape, or a byte that is no ACK
    MISMATCH = "mismatch"  # a valid reply, but from another servo or for other memory
    IMPLAUSIBLE = "implausible"  # a valid reply with values no working servo reports
    NACK = "nack"  # the servo said NACK

    @property
    def ok(self) -> bool:
        return self is ReadOutcome.OK

    @property
    def silent(self) -> bool:
        """True when nothing came back at all (health's "miss"; every other failure is the
        line's or the servo's corruption)."""
        return self is ReadOutcome.TIMEOUT

    @property
    def error(self) -> str | None:
        """The failure's kind as :class:`~controller.bus.bus.Transaction` reports it."""
        return _ERRORS[self]


_ERRORS: Final[Mapping[ReadOutcome, str | None]] = {
    ReadOutcome.OK: None,
    ReadOutcome.TIMEOUT: "timeout",
    ReadOutcome.SHORT_READ: "short_read",
    ReadOutcome.CHECKSUM: "checksum",
    ReadOutcome.MALFORMED: "packet",
    ReadOutcome.MISMATCH: "packet",
    ReadOutcome.IMPLAUSIBLE: "packet",
    ReadOutcome.NACK: "nack",
}


class NeedMore(enum.Enum):
    """The type of :data:`NEED_MORE`."""

    NEED_MORE = "need_more"


#: Nothing decided yet: feed the exchange more bytes (or :meth:`Exchange.end` at the deadline).
NEED_MORE: Final = NeedMore.NEED_MORE


@dataclass(frozen=True, slots=True)
class Reply:
    """A good answer: the reply packet and its decoded values, or (both None) an ACK."""

    packet: proto.ReplyPacket | None
    values: dict[str, float] | None


@dataclass(frozen=True, slots=True)
class Failure:
    """No good answer, and why."""

    outcome: ReadOutcome
    message: str


Event = Reply | Failure | NeedMore


class Limits:
    """The plausibility check: register name -> (low, high), checked in memory-map order."""

    __slots__ = ("_checks",)

    def __init__(self, ranges: Mapping[str, tuple[float, float]] = PLAUSIBLE_RANGES) -> None:
        self._checks = tuple(
            (reg.name, *ranges[reg.name]) for reg in proto.REGISTERS if reg.name in ranges
        )

    def problem(self, values: Mapping[str, float]) -> str | None:
        """Why ``values`` cannot come from a working servo (the first register out of range)."""
        for name, low, high in self._checks:
            value = values.get(name)
            if value is not None and not low <= value <= high:
                return f"implausible {name} {value}"
        return None


DEFAULT_LIMITS: Final = Limits()
_HEADER: Final = proto.REPLY_HEADER
_ACK: Final = proto.ACK_BYTE
_NACK: Final = proto.NACK_BYTE


class Exchange:
    """One attempt's answer to ``request`` (which must ask for a reply or an ACK).

    ``echo``: the adapter returns the request's own bytes first; they are checked and dropped.
    ``limits``: the plausibility check (None: none). ``window_s`` is only named in the timeout's
    message: how long the answer had.

    Tallies of what was seen, for the bus's counters: ``rx_bytes`` (everything fed, echo
    included), ``echo_errors``, ``junk_bytes``, ``checksum_errors``, ``packet_errors``,
    ``short_reads`` and ``timeouts``; ``troubled`` is True once any but ``rx_bytes`` is non-zero.
    """

    # Tallies (class defaults: most exchanges never touch them; an instance's own once set).
    rx_bytes = 0
    echo_errors = 0
    junk_bytes = 0
    checksum_errors = 0
    packet_errors = 0
    short_reads = 0
    timeouts = 0
    troubled = False

    def __init__(
        self,
        request: Request,
        *,
        echo: bool = False,
        limits: Limits | None = DEFAULT_LIMITS,
        window_s: float = 0.0,
    ) -> None:
        if request.expect is Expect.NOTHING:
            raise ValueError("an exchange is for a request that is answered; this one is not")
        self._request = request
        self._echo_left = len(request.packet) if echo else 0
        self._limits = limits
        self._window_s = window_s
        self._framer: proto.Framer | None = None
        self._failure: Failure | None = None
        self._verdict: Reply | Failure | None = None
        #: Bytes of the answer received so far (echo excluded).
        self.received = 0

    @property
    def expected(self) -> int:
        """Bytes the answer takes (1 for an ACK)."""
        return self._request.reply_bytes

    @property
    def verdict(self) -> Reply | Failure | None:
        """The event that ended the exchange, or None while it goes on."""
        return self._verdict

    def feed(self, data: bytes) -> Event:
        """Bytes that arrived (at least one)."""
        if self._verdict is not None:
            raise RuntimeError("this exchange has ended; a new attempt needs a new exchange")
        self.rx_bytes += len(data)
        if self._echo_left:
            data = self._strip_echo(data)
            if not data:
                return NEED_MORE
        self.received += len(data)
        request = self._request
        if request.expect is Expect.ACK:
            return self._end(self._ack_verdict(data[0]))
        framer = self._framer
        if framer is None:
            expected = request.reply_bytes
            # The usual case, the whole reply in one read: decoded without the framer (which
            # would find just this packet, and nothing else, in these bytes).
            if (
                len(data) == expected
                and data[:2] == _HEADER
                and data[6] == 1
                and data[5] == expected - proto.OVERHEAD_BYTES
            ):
                try:
                    reply = proto.decode_reply(data)
                except ProtocolError:
                    pass  # the framer says why, exactly as if it had been there all along
                else:
                    good = self._judge(reply)
                    if good is not None:
                        return self._end(good)
                    assert self._failure is not None
                    return self._end(self._failure)  # the servo has finished talking
            framer = self._framer = proto.Framer("reply")
        for item in framer.feed(data):
            if isinstance(item, proto.FrameError):
                self._frame_error(item)
                continue
            assert isinstance(item, proto.ReplyPacket)
            good = self._judge(item)
            if good is not None:
                return self._end(good)
        if self._failure is not None and self.received >= request.reply_bytes:
            return self._end(self._failure)  # nothing good came and the servo is done: retry
        return NEED_MORE

    def end(self) -> Failure:
        """The deadline has passed with no good answer: the verdict."""
        if self._verdict is not None:
            raise RuntimeError("this exchange has ended already")
        failure = self._failure
        if failure is None:
            self.troubled = True
            if self.received:
                self.short_reads += 1
                failure = Failure(
                    ReadOutcome.SHORT_READ,
                    f"reply stopped after {self.received} of {self.expected} bytes",
                )
            else:
                self.timeouts += 1
                failure = Failure(
                    ReadOutcome.TIMEOUT, f"no reply within {1000 * self._window_s:.1f} ms"
                )
        self._verdict = failure
        return failure

    # ------------------------------------------------------------------------------ inside

    def _end(self, event: Reply | Failure) -> Reply | Failure:
        self._verdict = event
        return event

    def _strip_echo(self, data: bytes) -> bytes:
        left = self._echo_left
        head = data[:left]
        packet = self._request.packet
        start = len(packet) - left
        if head != packet[start : start + len(head)]:
            self.echo_errors += 1
            self.troubled = True
        self._echo_left = left - len(head)
        return data[len(head) :]

    def _ack_verdict(self, byte: int) -> Reply | Failure:
        if byte == _ACK:
            return Reply(None, None)
        self.packet_errors += 1
        self.troubled = True
        if byte == _NACK:
            return Failure(ReadOutcome.NACK, "servo answered NACK")
        return Failure(ReadOutcome.MALFORMED, f"expected ACK 07, got {byte:02X}")

    def _frame_error(self, item: proto.FrameError) -> None:
        self.troubled = True
        if item.kind == "junk":
            self.junk_bytes += len(item.data)
        elif item.kind == "checksum":
            self.checksum_errors += 1
            self._failure = Failure(ReadOutcome.CHECKSUM, item.message)
        else:
            self.packet_errors += 1
            self._failure = Failure(ReadOutcome.MALFORMED, item.message)

    def _judge(self, reply: proto.ReplyPacket) -> Reply | None:
        """The reply as the answer, or None (the failure noted) if it is not the one asked for."""
        request = self._request
        expected_range = request.reply_range
        if reply.servo_id != request.servo_id:
            outcome = ReadOutcome.MISMATCH
            problem = f"reply from servo {reply.servo_id}, expected {request.servo_id}"
        elif expected_range is not None and (reply.address, len(reply.data)) != expected_range:
            outcome = ReadOutcome.MISMATCH
            problem = (
                f"reply covers {reply.address}+{len(reply.data)}, "
                f"expected {expected_range[0]}+{expected_range[1]}"
            )
        else:
            values = reply.fields()
            implausible = self._limits.problem(values) if self._limits is not None else None
            if implausible is None:
                return Reply(reply, values)
            outcome, problem = ReadOutcome.IMPLAUSIBLE, implausible
        self.packet_errors += 1
        self.troubled = True
        self._failure = Failure(outcome, problem)
        return None
