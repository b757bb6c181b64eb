"""The read schedule: who is read each cycle, with which plan and how many retries.

Every cycle each servo is read once with the cycle's plan (``loop.read_fields``); every
``loop.full_read_every`` cycles one servo, round robin, is read whole instead (its temperature
and voltage too, ``health_read_fields``). A failed segment's servos are read only now and then,
one every ``FAILED_PROBE_EVERY`` cycles (each read of a dead servo waits out its timeouts and
retries, which would stretch every cycle), and a servo that did not answer last time is asked
without retries. Each reply updates its servo's reading, and each outcome
(:class:`~controller.bus.exchange.ReadOutcome`) goes to health. A cycle in which more than one
servo was asked and none answered is reported as silent and leaves the segments as they were
(the bus link counts such cycles). It reads; it does not write goals or judge health.

Temperatures: a press heats a servo, and its temperature must be seen rising. So in the cycles
between the round robin's, a servo that presses (its current above its segment's grip
threshold) is read whole instead: the one whose temperature was read longest ago, if that was
``full_read_every`` cycles ago or more. No cycle reads more than one servo whole, so the longest
cycle, which the period is made for, is as before. Worst case, with ``N`` servos and
``full_read_every`` = ``E``: every servo's temperature is read at least every ``E x N`` cycles
(the round robin: 240 cycles, 15.8 s for 24 servos at the 65.7 ms period of 115200 baud); one
that keeps pressing, with ``P`` servos pressing, at least every ``max(E, P x E / (E - 1))``
cycles (24 pressing: 27 cycles, 1.8 s at 65.7 ms; 6 pressing: 10 cycles, 0.66 s). A reply that
carries the overheat flag (0x80, a lagging indicator) is confirmed at once, in the same cycle,
by a read of that servo's torque and temperature (and, the first time, its temperature limit
register), for health to judge (:meth:`HealthMonitor.overheat_due`): that cycle is longer by one
or two short reads, at most once every ``OVERHEAT_RECONFIRM_CYCLES`` cycles while the flag
stays.

Host starvation is not a servo fault. A miss is observed as *host-late* (health counts it apart,
not against the servo) when the host did not keep up while the servo was read: the cycle started
``host_late_s`` or more after its deadline (``late_s``, from the loop), or the transaction took
``host_late_s`` longer than its attempts' computed windows allow (the daemon was descheduled
around its write, so the request may have gone out after its deadline had been computed). And
before a miss latches "no reply" (:meth:`HealthMonitor.verdict_due`, which counts the miss as
if it were no host's), the servo is asked once more with a long wait (at least
``CONFIRM_WAIT_S``): a servo that answers was not dead, a host that was starved (or a simulator
starved beside it) has caught up by then; only a servo that stays silent then is failed (the
miss then counts, host-late or not: silence through the long wait does not depend on the
host), in the same cycle as before, so a dead servo's detection takes no more cycles than
without the confirmation (one cycle is longer by the wait, once per failure).
Likewise a cycle in which no servo answered is confirmed by one long read before it is reported
silent (the bus link counts such cycles toward a lost bus): if that servo answers, the whole line
was late, and every miss of the cycle is host-late.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence

import structlog

from controller.bus import requests
from controller.bus.bus import Bus, ReadOutcome, ReadPlan, Request, Transaction
from controller.daemon.config import LoopConfig
from controller.daemon.state import LOGGER
from controller.robot.health import HealthMonitor
from controller.robot.segments import Segment, ServoMap
from wormcore import protocol as proto

log = structlog.get_logger(LOGGER)

#: A failed segment's servos: one of them is read every this many cycles.
FAILED_PROBE_EVERY = 25
#: A cycle that starts this fraction of the period after its deadline (or later) is host-late ...
HOST_LATE_FRACTION = 0.25
#: ... and never less than this (a short period; the loop's spin-wait is ~1.5 ms, a timer ~1 ms).
HOST_LATE_MIN_S = 0.005
#: The confirming read before a "no reply" verdict waits at least this long for an answer in all
#: (as retries of one read: a whole number of reply windows, more than a normal read's).
CONFIRM_WAIT_S = 0.030
#: The bus's bound on retries (:class:`~controller.bus.bus.BusConfig`).
_MAX_RETRIES = 10
#: The read that confirms an overheat flag: the torque (on or off) and the temperature, one
#: contiguous span (the position and the current come with it).
OVERHEAT_FIELDS = ("torque_enable", "present_position", "present_current", "present_temperature")
_TEMPERATURE_LIMIT = proto.REGISTER["temperature_limit"]


def host_late_threshold_s(period_s: float | None) -> float:
    """How late a cycle's start must be for its misses to be the host's: a quarter of the
    period, at least ``HOST_LATE_MIN_S`` (just the minimum without a period)."""
    if period_s is None or not math.isfinite(period_s) or period_s <= 0:
        return HOST_LATE_MIN_S
    return max(HOST_LATE_FRACTION * period_s, HOST_LATE_MIN_S)


class ReadSchedule:
    """The read plans, the round-robin cursor of the whole read, the servos' readings."""

    def __init__(
        self,
        bus: Bus,
        servo_map: ServoMap,
        segments: Sequence[Segment],
        health: HealthMonitor,
        loop: LoopConfig,
        health_fields: Sequence[str],
        *,
        period_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``health_fields``: what a whole read covers (``config.health_read_fields``);
        ``period_s``: the loop's period (``host_late_s`` is a quarter of it; without it,
        ``loop.period_s`` if set, else ``HOST_LATE_MIN_S``); ``clock`` times each transaction
        (seconds, monotonic)."""
        self._bus = bus
        self._clock = clock
        self.host_late_s = host_late_threshold_s(period_s if period_s else loop.period_s)
        self._servo_map = servo_map
        self._segments = segments
        self._health = health
        self._full_read_every = loop.full_read_every
        self.plan = ReadPlan(servo_map.all_ids, fields=loop.read_fields)
        self.full_plan = ReadPlan(servo_map.all_ids, fields=tuple(health_fields))
        self.overheat_plan = ReadPlan(servo_map.all_ids, fields=OVERHEAT_FIELDS)
        self._full_cursor = 0
        self._temperature_read_at: dict[int, int] = {}  # servo -> cycle of its last whole read
        self._reading_of = {s.servo_id: s for seg in segments for s in seg.servos}
        self._segment_of = {sid: k for k, group in enumerate(servo_map.ids) for sid in group}

    def _refresh(self) -> None:
        for segment in self._segments:
            segment.refresh(self._servo_map)

    async def read_whole(self) -> list[int]:
        """Every servo read whole, at once (a take-over); returns the servos that did not answer."""
        result = await self._bus.cycle(self.full_plan)
        for sid, values in result.readings.items():
            self._reading_of[sid].update(values, int(result.status.get(sid, 0)))
        self._refresh()
        return [sid for sid, values in result.readings.items() if values is None]

    def _attempt_s(self, request: Request) -> float:
        """The longest one attempt of ``request`` waits: its bytes, the return delay, the
        reply's bytes and the adapter's margin (the bus's computed deadline)."""
        config = self._bus.config
        return config.wire_time_s(len(request.packet), request.reply_bytes) + (
            config.timeout_margin_s
        )

    def overran_s(self, request: Request, result: Transaction, elapsed_s: float) -> float:
        """How much longer than its attempts' windows a transaction took (the goal packet ahead
        of it on the line allowed for): more than ``host_late_s`` is a descheduled host."""
        goals_s = self._bus.config.wire_time_s(self.plan.goal_packet_bytes(), 0)
        return elapsed_s - result.attempts * self._attempt_s(request) - goals_s

    def confirm_retries(self, request: Request) -> int:
        """Retries of the confirming read: enough attempts to wait ``CONFIRM_WAIT_S`` in all,
        and at least one more than a normal read makes."""
        attempts = math.ceil(CONFIRM_WAIT_S / self._attempt_s(request))
        return min(max(attempts - 1, self._bus.config.retries + 1), _MAX_RETRIES)

    async def read(self, cycle: int, *, late_s: float = 0.0) -> bool:
        """Cycle ``cycle``'s reads (the loop's count, from 0). False when the line said nothing
        (more than one servo asked, none answered): the segments are then left as they were.

        ``late_s``: how long after its deadline the cycle started (the loop's jitter); from
        ``host_late_s`` on, the cycle's misses are host-late (not counted against the servos).
        """
        ids = self._servo_map.all_ids
        late_cycle = late_s >= self.host_late_s
        clock = self._clock
        doomed: set[int] = set()  # segments a failed confirming read fails this cycle
        confirmed: set[int] = set()  # the servos whose misses a failed confirming read made count
        late_misses: list[int] = []  # the servos whose misses were the host's
        worst_overran_s = -math.inf
        health = self._health
        probe = -1  # a failed segment's servos are read only now and then
        failed_ids = [sid for k in health.failures for sid in self._servo_map.ids[k]]
        whole = -1  # the servo read whole this cycle (temperature, voltage), in place of its read
        every = self._full_read_every
        if every > 0 and cycle % every == 0:
            whole = ids[self._full_cursor % len(ids)]
            self._full_cursor += 1
        elif every > 0:
            whole = self._pressing_servo(cycle, failed_ids)
        if failed_ids and cycle % FAILED_PROBE_EVERY == 0:
            probe = failed_ids[(cycle // FAILED_PROBE_EVERY) % len(failed_ids)]
        asked = answered = 0
        observed: list[tuple[int, ReadOutcome, int, bool]] = []  # to health at the end
        requests: dict[int, Request] = {}
        for sid in ids:
            if sid != probe and sid in failed_ids:
                continue
            asked += 1
            plan = self.full_plan if sid == whole else self.plan
            # no retries for a servo that did not answer last time either: a dead servo's
            # timeouts would otherwise stretch each cycle before the verdict by ~20 ms a servo
            quick = sid == probe or self._reading_of[sid].missed > 0
            request = requests[sid] = plan.request(sid)
            started_s = clock()
            result = await self._bus.transact(request, 0 if quick else None)
            host_late = False
            if result.reply is None and result.outcome.silent:
                overran = self.overran_s(request, result, clock() - started_s)
                host_late = late_cycle or overran > self.host_late_s
                if host_late:
                    worst_overran_s = max(worst_overran_s, overran)
                k = self._segment_of[sid]
                if k not in doomed and health.verdict_due(sid):
                    result = await self._confirm(sid, request, result, cycle)
                    if result.reply is None and result.outcome.silent:
                        doomed.add(k)  # its verdict is certain: its other servos need no wait
                        confirmed.add(sid)
                        host_late = False  # silent through the long wait: the servo's
            if self._take(sid, result):
                answered += 1
                if sid == whole:
                    self._temperature_read_at[sid] = cycle
                if health.overheat_due(sid, int(result.status)):
                    await self._confirm_overheat(sid, cycle)
                observed.append((sid, ReadOutcome.OK, int(result.status), False))
            else:
                observed.append((sid, result.outcome, 0, host_late))
                if host_late:
                    late_misses.append(sid)
        if asked > 1 and answered == 0:  # before the line is called silent: a long read
            alive = await self._confirm_silence(cycle, requests, doomed)
            if alive is not None:  # it answered: the whole line was late, every miss the host's
                answered = 1
                observed = [
                    (i, o, f, o.silent and i not in confirmed)
                    for i, o, f, _ in observed
                    if i != alive
                ]
                late_misses = [i for i, _, _, late in observed if late]
                observed.append((alive, ReadOutcome.OK, int(self._reading_of[alive].flags), False))
        for sid, outcome, flags, host_late in observed:
            health.observe_read(sid, outcome, flags, host_late=host_late)
        if late_misses:  # one line a cycle, however many servos (a starved host is slow enough)
            log.info(
                "read_misses_host_late",
                cycle=cycle,
                servos=late_misses,
                late_ms=round(1000 * late_s, 1),
                overran_ms=None
                if not math.isfinite(worst_overran_s)
                else round(1000 * worst_overran_s, 1),
            )
        if asked > 1 and answered == 0:
            return False
        self._refresh()
        return True

    def _pressing_servo(self, cycle: int, failed_ids: Sequence[int]) -> int:
        """The servo to read whole this cycle besides the round robin: of those that press (the
        current above their segment's grip threshold) and whose temperature was read
        ``full_read_every`` cycles ago or more, the one read longest ago (-1: none)."""
        best, best_age = -1, self._full_read_every - 1
        for segment in self._segments:
            grip = segment.grip
            threshold = grip.threshold_ma + grip.excess_ma
            for reading in segment.servos:
                sid = reading.servo_id
                if sid in failed_ids or not reading.ok or not reading.current_ma > threshold:
                    continue
                age = cycle - self._temperature_read_at.get(sid, -(10**9))
                if age > best_age:
                    best, best_age = sid, age
        return best

    async def _confirm_overheat(self, sid: int, cycle: int) -> None:
        """A reply of ``sid`` carried the overheat flag: read its torque and temperature now
        (and its temperature limit, once) for health to judge."""
        limit = self._health.temperature_limit_c.get(sid)
        if limit is None:
            got = await self._bus.transact(
                requests.read_memory(sid, _TEMPERATURE_LIMIT.address, _TEMPERATURE_LIMIT.size), 1
            )
            if got.reply is not None:
                values = got.values if got.values is not None else got.reply.fields()
                limit = values.get("temperature_limit")
        result = await self._bus.transact(self.overheat_plan.request(sid))
        if result.reply is None:
            log.info("overheat_unconfirmed", servo=sid, cycle=cycle, error=result.error)
            return
        values = result.values if result.values is not None else result.reply.fields()
        self._reading_of[sid].update(values, int(result.reply.status))
        self._temperature_read_at[sid] = cycle
        temperature = values.get("present_temperature", math.nan)
        torque = values.get("torque_enable")
        self._health.observe_temperature(sid, temperature, torque, limit)
        log.info(
            "overheat_confirm",
            servo=sid,
            cycle=cycle,
            temperature_c=temperature,
            torque_enable=torque,
            limit_c=limit,
        )

    def _take(self, sid: int, result: Transaction) -> bool:
        """The reading of ``sid`` from ``result``; True if it answered."""
        reply = result.reply
        if reply is None:
            self._reading_of[sid].update(None)
            return False
        values = result.values if result.values is not None else reply.fields()
        self._reading_of[sid].update(values, int(reply.status))
        return True

    async def _confirm_silence(
        self, cycle: int, requests: dict[int, Request], doomed: set[int]
    ) -> int | None:
        """A cycle in which nobody answered: one long read of the first servo asked whose
        segment has not failed and is not failing this cycle; the servo if it answered (its
        reading taken)."""
        skip = doomed | set(self._health.failures)
        sid = next((i for i in requests if self._segment_of[i] not in skip), None)
        if sid is None:
            return None
        request = requests[sid]
        result = await self._bus.transact(request, self.confirm_retries(request))
        if not self._take(sid, result):
            return None
        log.info("read_silence_disproved", cycle=cycle, servo=sid, attempts=result.attempts)
        return sid

    async def _confirm(
        self, sid: int, request: Request, missed: Transaction, cycle: int
    ) -> Transaction:
        """The long read before a "no reply" verdict: its result if anything came back (an
        answer disproves the misses), else the miss it confirms."""
        retries = self.confirm_retries(request)
        started_s = self._clock()
        result = await self._bus.transact(request, retries)
        waited_ms = round(1000 * (self._clock() - started_s), 1)
        if result.reply is not None:
            self._health.observe_disproved(sid)
            log.info(
                "read_miss_disproved",
                servo=sid,
                cycle=cycle,
                missed_reads=self._reading_of[sid].missed + 1,
                attempts=result.attempts,
                waited_ms=waited_ms,
            )
            return result
        if not result.outcome.silent:
            return result  # something came back, if corrupted: not a miss (the line's fault)
        log.info("read_miss_confirmed", servo=sid, cycle=cycle, attempts=result.attempts)
        return missed

    async def a_servo_answers(self, order: Sequence[int]) -> bool:
        """One servo of each segment in ``order``, asked once until one answers: a port that
        opens is the bus again only if servos answer on it."""
        for k in order:
            request = self.full_plan.request(self._servo_map.ids[k][0])
            if (await self._bus.transact(request, 0)).ok:
                return True
        return False
