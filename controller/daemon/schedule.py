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
"""

from __future__ import annotations

from collections.abc import Sequence

from controller.bus.bus import Bus, ReadOutcome, ReadPlan
from controller.daemon.config import LoopConfig
from controller.robot.health import HealthMonitor
from controller.robot.segments import Segment, ServoMap

#: A failed segment's servos: one of them is read every this many cycles.
FAILED_PROBE_EVERY = 25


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
    ) -> None:
        """``health_fields``: what a whole read covers (``config.health_read_fields``)."""
        self._bus = bus
        self._servo_map = servo_map
        self._segments = segments
        self._health = health
        self._full_read_every = loop.full_read_every
        self.plan = ReadPlan(servo_map.all_ids, fields=loop.read_fields)
        self.full_plan = ReadPlan(servo_map.all_ids, fields=tuple(health_fields))
        self._full_cursor = 0
        self._reading_of = {s.servo_id: s for seg in segments for s in seg.servos}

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

    async def read(self, cycle: int) -> bool:
        """Cycle ``cycle``'s reads (the loop's count, from 0). False when the line said nothing
        (more than one servo asked, none answered): the segments are then left as they were."""
        ids = self._servo_map.all_ids
        whole = -1  # the servo read whole this cycle (temperature, voltage), in place of its read
        every = self._full_read_every
        if every > 0 and cycle % every == 0:
            whole = ids[self._full_cursor % len(ids)]
            self._full_cursor += 1
        health = self._health
        probe = -1  # a failed segment's servos are read only now and then
        failed_ids = [sid for k in health.failures for sid in self._servo_map.ids[k]]
        if failed_ids and cycle % FAILED_PROBE_EVERY == 0:
            probe = failed_ids[(cycle // FAILED_PROBE_EVERY) % len(failed_ids)]
        asked = answered = 0
        for sid in ids:
            if sid != probe and sid in failed_ids:
                continue
            asked += 1
            plan = self.full_plan if sid == whole else self.plan
            # no retries for a servo that did not answer last time either: a dead servo's
            # timeouts would otherwise stretch each cycle before the verdict by ~20 ms a servo
            quick = sid == probe or self._reading_of[sid].missed > 0
            result = await self._bus.transact(plan.request(sid), 0 if quick else None)
            reply = result.reply
            if reply is not None:
                answered += 1
                values = result.values if result.values is not None else reply.fields()
                self._reading_of[sid].update(values, int(reply.status))
                health.observe_read(sid, ReadOutcome.OK, int(reply.status))
            else:
                self._reading_of[sid].update(None)
                health.observe_read(sid, result.outcome)
        if asked > 1 and answered == 0:
            return False
        self._refresh()
        return True

    async def a_servo_answers(self, order: Sequence[int]) -> bool:
        """One servo of each segment in ``order``, asked once until one answers: a port that
        opens is the bus again only if servos answer on it."""
        for k in order:
            request = self.full_plan.request(self._servo_map.ids[k][0])
            if (await self._bus.transact(request, 0)).ok:
                return True
        return False
