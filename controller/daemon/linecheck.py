"""The line self-check at start: what the adapter and the servos really do, before the loop runs.

Before the runtime takes the servos over, :func:`check_line` asks the line, with its own raw
bytes (no servo moves: only Futaba's ACK request and reads are sent):

1. **Echo.** One ACK request to each expected servo, written raw, and every byte that comes back
   read until the line is quiet: an adapter that echoes returns the request's own bytes first.
   The check says which it is, whatever ``bus.echo`` says; when the two disagree, the bus is set
   to what the adapter does (and a warning names the config key to fix), so that an echo
   misconfiguration is no longer read as servos without power.
2. **Replies.** The servos that acknowledged. When none did, the other baud rates are tried (a
   few of the expected IDs at each): servos that answer at another rate are a wrong baud (the
   message names the rate and both ways to fix it); nothing at any rate, with the adapter
   echoing, is servos without power; nothing at all (not even an echo) is servos without power
   or the A/B wires swapped; bytes that are neither echo nor replies are a wrong baud or noise.
   An expected ID whose ACK came back garbled (bytes, but no ACK) is *garbled*, not silent: two
   servos answering to one ID collide on the line (``wormctl scan`` names colliding IDs), or
   noise.
3. **Timing.** With servos answering: ``TIMING_ROUNDS`` rounds of the control loop's own reads,
   each transaction timed; the measured cycle (the goal packet's wire time plus every read at
   the line's measured time, the low decile of the samples: a busy host makes some of them
   longer, the line none shorter) sets the period when ``loop.period_s`` is null: the larger of the
   wire-time figure and the measured one, times ``1 + loop.period_margin``. An explicit
   ``loop.period_s`` that leaves no headroom over the measured cycle is refused
   (:class:`LineCheckError`, a ``ConfigError``: exit status 2, with the minimum to set).

The result (:class:`LineCheck`) goes into ``status`` (``line``) and the log; its ``diagnosis`` is
the reason a silent line gives.
"""

from __future__ import annotations

import asyncio
import dataclasses
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import structlog

from controller.bus.bus import Bus, ReadPlan
from controller.daemon.config import Config, control_period_s, cycle_wire_time_s
from controller.daemon.state import LOGGER
from wormcore import protocol as proto
from wormcore.errors import ConfigError

log = structlog.get_logger(LOGGER)

#: Rounds of the loop's reads timed for the measured cycle.
TIMING_ROUNDS = 3
#: Expected servos asked at each other baud rate when none answers at the configured one.
OTHER_BAUD_PROBES = 4
#: How long the line must stay quiet after the last byte before a raw exchange is over (s): a
#: USB adapter delivers in chunks up to its latency timer apart (16 ms for an FTDI by default).
QUIET_S = 0.02
#: After the whole expected answer (the echo and the ACK, or the ACK), how long stray bytes are
#: waited for (s).
STRAY_S = 0.002


class LineCheckError(ConfigError):
    """The line as measured cannot run the config as given (a period without headroom)."""


@dataclass
class LineCheck:
    """What the line self-check found."""

    baud: int
    echo_configured: bool
    echo_found: bool | None  # None: nothing came back at all, so it cannot be told
    answered: list[int] = field(default_factory=list)
    silent: list[int] = field(default_factory=list)
    garbled: list[int] = field(default_factory=list)  # bytes came back, but no ACK
    other_baud: int | None = None  # the rate the servos answer at, when not the configured one
    junk_bytes: int = 0  # bytes back that were neither the echo nor a reply
    transaction_s: float | None = None  # one read transaction, measured (the low decile)
    cycle_s: float | None = None  # measured cycle: goal packet + every read
    wire_cycle_s: float = 0.0  # the same from the wire time alone
    period_s: float | None = None  # the period the loop runs at (set by apply)
    diagnosis: str | None = None  # why no servo answers, in words, or None

    @property
    def echo_mismatch(self) -> bool:
        return self.echo_found is not None and self.echo_found != self.echo_configured

    def as_dict(self) -> dict[str, Any]:
        def ms(value: float | None) -> float | None:
            return None if value is None else round(value * 1000.0, 3)

        return {
            "baud": self.baud,
            "echo_configured": self.echo_configured,
            "echo_found": self.echo_found,
            "answered": len(self.answered),
            "silent": sorted(self.silent),
            "garbled": sorted(self.garbled),
            "other_baud": self.other_baud,
            "junk_bytes": self.junk_bytes,
            "transaction_ms": ms(self.transaction_s),
            "cycle_ms": ms(self.cycle_s),
            "wire_cycle_ms": ms(self.wire_cycle_s),
            "period_s": None if self.period_s is None else round(self.period_s, 4),
            "diagnosis": self.diagnosis,
        }


async def _raw_ack(bus: Bus, servo_id: int) -> tuple[bytes, bytes]:
    """One ACK request written raw; (the request, every byte back until the line is quiet)."""
    packet = proto.ack_request(servo_id)
    ack = bytes((proto.ACK_BYTE,))
    transport = bus.transport
    transport.discard_input()
    await transport.write(packet)
    loop = asyncio.get_running_loop()
    config = bus.config
    # the request goes out, the echo (if any) and the ACK come back, then the line is quiet
    window_s = config.wire_time_s(len(packet), 1) * 2 + config.timeout_margin_s
    deadline = loop.time() + window_s + QUIET_S
    got = bytearray()
    while True:
        chunk = await transport.read(64, deadline)
        if not chunk:
            break
        got += chunk
        done = bytes(got) in (ack, packet + ack)  # all that can come: a short wait for strays
        deadline = loop.time() + (STRAY_S if done else QUIET_S)
    return packet, bytes(got)


@dataclass
class _Probe:
    answered: list[int]
    echo: bool | None  # None: nothing at all came back
    junk: int  # stray bytes
    garbled: list[int]  # bytes back (beyond any echo), but no ACK


async def _probe(bus: Bus, ids: Sequence[int]) -> _Probe:
    """ACK every servo of ``ids`` raw."""
    answered: list[int] = []
    garbled: list[int] = []
    echoes = 0
    exchanges_with_bytes = 0
    junk = 0
    for sid in ids:
        packet, got = await _raw_ack(bus, sid)
        if not got:
            continue
        exchanges_with_bytes += 1
        rest = got
        if got.startswith(packet):
            echoes += 1
            rest = got[len(packet) :]
        if rest[:1] == bytes((proto.ACK_BYTE,)):
            answered.append(sid)
            rest = rest[1:]
        elif rest:
            garbled.append(sid)
        junk += len(rest)
    echo: bool | None = None
    if exchanges_with_bytes:
        echo = echoes * 2 > exchanges_with_bytes  # most of the answered exchanges echoed
    return _Probe(answered, echo, junk, garbled)


async def _time_reads(bus: Bus, plan: ReadPlan, ids: Sequence[int]) -> float | None:
    """The time one read transaction of the loop's plan takes on this line: the low decile of
    TIMING_ROUNDS rounds of them. The line's own time (wire, return delay, the adapter's
    latency) is a floor under every sample; a busy host only adds to some of them, and must not
    make the line look slower than it is (the period's margin is for the host)."""
    times: list[float] = []
    for _ in range(TIMING_ROUNDS):
        for sid in ids:
            started = time.perf_counter()
            result = await bus.transact(plan.request(sid))
            if result.ok:
                times.append(time.perf_counter() - started)
    if len(times) < 10:
        return min(times) if times else None
    return statistics.quantiles(times, n=10)[0]


def _fix_hint(config: Config, found: int) -> str:
    return (
        f"the servos answer at {found} baud, not at bus.baud {config.bus.baud}: set bus.baud: "
        f"{found}, or move the servos with `wormctl commission` then `wormctl baud "
        f"{config.bus.baud}`"
    )


async def check_line(bus: Bus, config: Config) -> LineCheck:
    """Check the line of ``bus`` against ``config`` (see the module docstring). The bus is left
    at the configured baud, with its echo set to what the adapter does."""
    ids = list(config.robot.all_servo_ids())
    configured = config.bus.baud
    check = LineCheck(baud=configured, echo_configured=config.bus.echo, echo_found=None)
    probe = await _probe(bus, ids)
    answered, echo = probe.answered, probe.echo
    check.answered, check.echo_found, check.junk_bytes = answered, echo, probe.junk
    check.garbled = probe.garbled
    check.silent = [sid for sid in ids if sid not in answered and sid not in probe.garbled]
    if check.echo_mismatch:
        assert echo is not None
        bus.config = dataclasses.replace(bus.config, echo=echo)
        log.warning(
            "adapter_echo_mismatch",
            configured=config.bus.echo,
            found=echo,
            done=f"the bus now {'discards' if echo else 'expects no'} echo",
            hint=f"set bus.echo: {'true' if echo else 'false'} in the config",
        )
    if not answered:
        check.diagnosis = await _diagnose_silence(bus, config, check)
        log.error("line_silent_at_start", diagnosis=check.diagnosis)
        return check
    if check.silent:
        log.warning("servos_silent_at_line_check", servos=check.silent)
    if check.garbled:
        log.warning(
            "servos_garbled_at_line_check",
            servos=check.garbled,
            hint="two servos on one ID collide, or noise: `wormctl commission`, `wormctl scan`",
        )
    lockstep = config.loop.clock == "lockstep"
    check.wire_cycle_s = cycle_wire_time_s(config)
    if not lockstep:
        plan = ReadPlan(tuple(ids), config.loop.read_fields)
        check.transaction_s = await _time_reads(bus, plan, answered)
        if check.transaction_s is not None:
            goals_s = bus.config.wire_time_s(plan.goal_packet_bytes(), 0)
            check.cycle_s = goals_s + len(ids) * check.transaction_s
    return check


async def _diagnose_silence(bus: Bus, config: Config, check: LineCheck) -> str:
    """No servo acknowledged at the configured rate: why, in words."""
    configured = config.bus.baud
    if bus.baud_settable:
        probes = sorted([*check.silent, *check.garbled])[:OTHER_BAUD_PROBES]
        try:
            for baud in proto.BAUD_RATE_CODES.values():
                if baud == configured:
                    continue
                await bus.set_baud(baud)
                if (await _probe(bus, probes)).answered:
                    check.other_baud = baud
                    return _fix_hint(config, baud)
        finally:
            if bus.config.baud != configured and not bus.lost:
                await bus.set_baud(configured)
    if check.garbled:
        others = ", the others not at all" if check.silent else ""
        return (
            f"servos {', '.join(map(str, check.garbled))} answer garbled{others}: two servos on "
            "one ID collide, or noise on the line (`wormctl commission`, then `wormctl scan` "
            "names colliding IDs)"
        )
    if check.echo_found:
        return (
            f"no servo answers at any baud rate ({len(check.silent)} asked) while the adapter "
            "echoes what it sends: the adapter works; do the servos have power?"
        )
    if check.junk_bytes:
        return (
            f"{check.junk_bytes} bytes came back that are no reply: noise on the line, a wrong "
            "baud rate, or the RS485 A/B wires swapped"
        )
    return (
        "nothing comes back, at any baud rate: do the servos have power? (and are the RS485 "
        "A/B wires the right way round?)"
    )


def apply(check: LineCheck, config: Config) -> Config:
    """The config the loop runs with after ``check``: the period from the measured cycle (when
    ``loop.period_s`` is null), the echo as found. Raises :class:`LineCheckError` when an
    explicit ``loop.period_s`` has no headroom over the measured cycle."""
    margin = 1.0 + config.loop.period_margin
    computed = control_period_s(config)
    bus_section = config.bus
    if check.echo_mismatch and check.echo_found is not None:
        bus_section = dataclasses.replace(bus_section, echo=check.echo_found)
    period = computed
    if check.cycle_s is not None:
        needed = check.cycle_s * margin
        if config.loop.period_s is not None:
            if config.loop.period_s < needed:
                raise LineCheckError(
                    f"config key loop.period_s: {config.loop.period_s:g} s leaves no headroom on "
                    f"this line: a cycle measured {check.cycle_s * 1000.0:.1f} ms "
                    f"({len(config.robot.all_servo_ids())} reads of "
                    f"{(check.transaction_s or 0.0) * 1000.0:.2f} ms and the goal packet), so "
                    f"the minimum is {needed:.4f} s (x (1 + loop.period_margin)); raise it, "
                    "set it to null (measured), or move the line to a faster baud rate"
                )
        else:
            period = max(computed, needed, config.loop.min_period_s)
    check.period_s = period
    loop_section = config.loop
    if config.loop.period_s is None and period != computed:
        loop_section = dataclasses.replace(config.loop, period_s=period)
    return dataclasses.replace(config, bus=bus_section, loop=loop_section)
