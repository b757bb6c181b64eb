"""Host starvation is not a servo fault: the read schedule and health on a scripted bus.

The bus here is a fake with its own clock (no asyncio timing, no simulator): each attempt of a
read takes its computed window on that clock, and the replier can be put to sleep ("starved")
until a time, can be dead, or can lose every reply of a cycle the loop started late. So each run
is deterministic (seeded), and a run of a few thousand cycles takes a second or two.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Any, cast

import pytest

from controller.bus.bus import Bus, BusConfig, ReadOutcome, Request, Transaction
from controller.daemon.config import Config, HealthConfig, LoopConfig, health_read_fields
from controller.daemon.schedule import (
    CONFIRM_WAIT_S,
    FAILED_PROBE_EVERY,
    HOST_LATE_MIN_S,
    ReadSchedule,
    host_late_threshold_s,
)
from controller.robot.health import HOST_LATE_SILENT_FACTOR, Failure, HealthMonitor
from controller.robot.segments import ServoMap, make_segments
from wormcore import protocol as proto

PERIOD_S = 0.0657  # the six-segment robot's period at 115200 baud
ANGLE_DEG = 40.0
DEAD_MISSED_CYCLES = HealthConfig().dead_missed_cycles


@dataclass
class ScriptedBus:
    """What the read schedule uses of a bus, on a clock of its own (seconds).

    An attempt gets its reply if it comes by the attempt's deadline (its window: request and
    reply bytes, return delay, margin), and takes the wire time then; one without a reply takes
    the whole window. The replier (a simulator starved beside a CPU hog) sleeps from
    ``asleep_from_s`` to ``asleep_until_s``: a request sent meanwhile is answered a wire time
    after it wakes. ``dead`` servos never answer; ``lose_all``
    makes every attempt of the servos from position ``lose_from`` on time out (the loop started
    the cycle late, and their replies are late too); ``deschedule_s`` is added to the clock
    inside the next attempt, which then times out (its request went out after its deadline had
    been computed).
    """

    servo_map: ServoMap
    config: BusConfig = field(default_factory=BusConfig)
    now_s: float = 0.0
    asleep_from_s: float = 0.0
    asleep_until_s: float = 0.0
    dead: set[int] = field(default_factory=set)
    lose_all: bool = False
    lose_from: int = 0  # with lose_all: only servos read from this position of the cycle on
    deschedule_s: float = 0.0
    calls: list[tuple[int, int | None]] = field(default_factory=list)  # (servo, retries)

    def clock(self) -> float:
        return self.now_s

    def __post_init__(self) -> None:
        self._position = {sid: i for i, sid in enumerate(self.servo_map.all_ids)}

    def wire_s(self, request: Request) -> float:
        return self.config.wire_time_s(len(request.packet), request.reply_bytes)

    def window_s(self, request: Request) -> float:
        return self.wire_s(request) + self.config.timeout_margin_s

    async def transact(self, request: Request, retries: int | None = None) -> Transaction:
        self.calls.append((request.servo_id, retries))
        sid = request.servo_id
        bound = self.config.retries if retries is None else retries
        position = self._position[sid]
        wire_s, window_s = self.wire_s(request), self.window_s(request)
        for attempt in range(1, bound + 2):
            if self.deschedule_s:
                self.now_s += self.deschedule_s + window_s
                self.deschedule_s = 0.0
                continue  # the request went out too late for its deadline
            lost = self.lose_all and position >= self.lose_from
            sent_s = self.now_s
            asleep = self.asleep_from_s <= sent_s < self.asleep_until_s
            reply_s = (self.asleep_until_s if asleep else sent_s) + wire_s
            deadline_s = sent_s + window_s
            if sid in self.dead or lost or reply_s > deadline_s:
                self.now_s = deadline_s
                continue
            self.now_s = reply_s
            values = {
                "present_position": self.servo_map.servo_goal_deg(sid, ANGLE_DEG),
                "present_current": 150.0,
            }
            packet = proto.ReplyPacket(sid, 0, 0, b"")
            return Transaction(sid, ReadOutcome.OK, packet, attempt, values=values)
        return Transaction(sid, ReadOutcome.TIMEOUT, None, bound + 1, "no reply")


class Robot:
    """Six segments read by the real read schedule from a :class:`ScriptedBus`, judged by the
    real health monitor, cycle by cycle as the runtime does (a silent cycle is discarded)."""

    def __init__(self) -> None:
        self.map = ServoMap.default(6)
        self.segments = make_segments(self.map, 250.0, 180.0, 1)
        self.health = HealthMonitor(self.map, HealthConfig(), 110.0)
        self.bus = ScriptedBus(self.map)
        config = Config()
        self.schedule = ReadSchedule(
            cast(Bus, self.bus),
            self.map,
            self.segments,
            self.health,
            LoopConfig(),
            health_read_fields(config),
            period_s=PERIOD_S,
            clock=self.bus.clock,
        )
        self.cycle = 0
        self.silent_cycles = 0

    async def step(self, late_s: float = 0.0) -> list[Failure]:
        """One cycle; ``late_s``: how late the loop started it."""
        self.bus.now_s = max(self.bus.now_s, self.cycle * PERIOD_S + late_s)
        found: list[Failure] = []
        if await self.schedule.read(self.cycle, late_s=late_s):
            goals = [ANGLE_DEG] * len(self.segments)
            found = self.health.end_cycle(self.segments, goals, [False] * 6, self.bus.now_s)
        else:
            self.health.discard_cycle()
            self.silent_cycles += 1
        self.cycle += 1
        return found


def test_the_threshold_is_a_quarter_period_and_at_least_five_ms() -> None:
    assert host_late_threshold_s(PERIOD_S) == pytest.approx(PERIOD_S / 4)
    assert host_late_threshold_s(0.010) == HOST_LATE_MIN_S
    assert host_late_threshold_s(None) == HOST_LATE_MIN_S
    assert Robot().schedule.host_late_s == pytest.approx(PERIOD_S / 4)


def test_the_confirming_read_waits_longer_than_a_normal_read() -> None:
    robot = Robot()
    request = robot.schedule.plan.request(1)
    retries = robot.schedule.confirm_retries(request)
    assert retries > robot.bus.config.retries
    assert (retries + 1) * robot.bus.window_s(request) >= CONFIRM_WAIT_S


# ------------------------------------------------------------------------------------- the host


async def test_misses_in_late_cycles_are_not_counted() -> None:
    """The loop started a cycle late, and every reply from some servo on in it was lost (all of
    them late): 3,000 cycles with bursts of such cycles give no verdict, and the misses are
    counted apart, not as suspicion."""
    robot = Robot()
    rng = random.Random(13)
    late_left = 0
    late = False
    for _ in range(3_000):
        # a burst of up to 8 late cycles, at least one cycle on time between two bursts
        if late_left == 0 and not late and rng.random() < 0.03:
            late_left = rng.randint(1, HOST_LATE_SILENT_FACTOR * DEAD_MISSED_CYCLES - 1)
        late = late_left > 0
        late_left = max(0, late_left - 1)
        robot.bus.lose_all = late
        robot.bus.lose_from = rng.randrange(1, 24)
        assert await robot.step(late_s=0.040 if late else rng.uniform(0.0, 0.002)) == []
    assert robot.health.failures == {}
    counted = robot.health.uncounted()
    assert cast(int, counted["host_late_misses"]) > 500
    assert counted["misses_disproved"] == 0  # nothing got near a verdict
    assert [robot.health.health(k) for k in range(6)] == [("ok", None)] * 6


async def test_the_same_misses_on_time_fail_the_servo() -> None:
    """The contrast: the same lost replies in cycles that started on time are the servo's."""
    robot = Robot()
    robot.bus.lose_all, robot.bus.lose_from = True, 5  # servo 6 on
    assert await robot.step() == [] and await robot.step() == []
    found = await robot.step()
    assert [(f.segment, f.servos, f.kind) for f in found] == [
        (k, (sid,), "no_reply") for k, sid in ((1, 6), (2, 9), (3, 13), (4, 17), (5, 21))
    ]


async def test_a_transaction_that_overran_its_deadline_is_the_hosts() -> None:
    """Servo 1 missed a reply, so it is read once, without retries; the daemon is descheduled
    for 30 ms inside that read, whose request then goes out after its deadline: a miss, but the
    host's (the cycle itself started on time)."""
    robot = Robot()
    await robot.step()
    robot.bus.dead = {1}
    await robot.step()
    robot.bus.dead = set()
    robot.bus.deschedule_s = 0.030
    assert await robot.step() == []
    assert robot.health.uncounted() == {
        "host_late_misses": 1,
        "misses_disproved": 0,
        "servos": {1: [1, 0]},
    }
    robot.bus.dead = {1}  # the run of misses goes on from the one before the host's
    assert await robot.step() == []
    assert [f.reason for f in await robot.step()] == [
        "servo 1: no reply for 3 cycles"  # the host's miss apart
    ]


def _confirmations(robot: Robot, since: int) -> list[int]:
    """The servos given a confirming read (more retries than a normal read) since call ``since``."""
    normal = robot.bus.config.retries
    return [sid for sid, r in robot.bus.calls[since:] if r is not None and r > normal]


async def test_a_late_miss_neither_counts_nor_breaks_the_run_of_misses() -> None:
    """... unless it would complete a verdict: then the long read decides, and its silence
    counts (a dead servo is failed as soon as on a host that keeps up)."""
    robot = Robot()
    await robot.step()
    robot.bus.dead = {6}
    assert await robot.step() == []  # a miss on time
    calls = len(robot.bus.calls)
    assert await robot.step(late_s=0.040) == []  # the host's: not counted, no confirming read
    assert _confirmations(robot, calls) == []
    assert robot.health.uncounted()["host_late_misses"] == 1
    assert await robot.step() == []  # the second on time
    calls = len(robot.bus.calls)
    (failure,) = await robot.step(late_s=0.040)  # would be the third: confirmed, so it counts
    assert _confirmations(robot, calls) == [6]
    assert failure.reason == "servo 6: no reply for 3 cycles"  # the host-late one apart
    assert robot.health.uncounted()["host_late_misses"] == 1


async def test_a_late_miss_that_would_complete_a_verdict_is_disproved_by_a_late_answer() -> None:
    robot = Robot()
    await robot.step()
    robot.bus.dead = {6}
    assert await robot.step() == [] and await robot.step() == []  # two misses on time
    robot.bus.dead = set()
    _starve(robot, 6, 0.025, late_s=0.040)  # its answer comes too late for the quick read
    assert await robot.step(late_s=0.040) == []
    assert robot.health.uncounted()["misses_disproved"] == 1
    assert robot.health.failures == {}


async def test_a_dead_servo_on_a_host_late_every_cycle_is_still_found() -> None:
    """... after ``HOST_LATE_SILENT_FACTOR`` x ``dead_missed_cycles`` cycles, confirmed too."""
    robot = Robot()
    await robot.step()
    robot.bus.dead = {9}
    bound = HOST_LATE_SILENT_FACTOR * DEAD_MISSED_CYCLES
    found: list[Failure] = []
    cycles = 0
    calls = 0
    while not found and cycles < 10 * bound:
        calls = len(robot.bus.calls)
        found = await robot.step(late_s=0.040)
        cycles += 1
    assert cycles == bound
    assert _confirmations(robot, calls) == [9]
    late = bound - 1  # the last one confirmed: it counts
    assert (
        found[0].reason
        == f"servo 9: no reply for {bound} cycles ({late} of them with the host late)"
    )


# -------------------------------------------------------------------------- a starved simulator


def _starve(robot: Robot, servo: int, nap_s: float, late_s: float = 0.0) -> None:
    """The replier sleeps ``nap_s`` from when ``servo`` is asked in the next cycle (started
    ``late_s`` late; a simulator starved beside a CPU hog; the schedule reads in ID order, the
    servos before it answer)."""
    robot.bus.now_s = max(robot.bus.now_s, robot.cycle * PERIOD_S + late_s)
    before = robot.map.all_ids.index(servo)
    request = robot.schedule.plan.request(servo)
    robot.bus.asleep_from_s = robot.bus.now_s + before * robot.bus.wire_s(request)
    robot.bus.asleep_until_s = robot.bus.asleep_from_s + nap_s


async def _starved_run(robot: Robot, cycles: int, seed: int) -> list[Failure]:
    """``cycles`` on-time cycles in which the replier now and then naps 22-30 ms, often in three
    cycles in a row as it comes to the same servo (a hog's time slices): longer than a read with
    its retries (three windows, ~21.5 ms), shorter than the confirming read (~36 ms)."""
    rng = random.Random(seed)
    found: list[Failure] = []
    burst: tuple[int, int] | None = None  # (servo, cycles left)
    for _ in range(cycles):
        if burst is None and rng.random() < 0.02:
            burst = (rng.choice(robot.map.all_ids), rng.randint(1, 4))
        if burst is not None:
            servo, left = burst
            _starve(robot, servo, rng.uniform(0.022, 0.030))
            burst = (servo, left - 1) if left > 1 else None
        found += await robot.step(late_s=rng.uniform(0.0, 0.002))
    return found


async def test_a_starved_simulator_gives_no_verdict() -> None:
    robot = Robot()
    assert await _starved_run(robot, 3_000, seed=8) == []
    counted = robot.health.uncounted()
    assert cast(int, counted["misses_disproved"]) > 10  # the confirming reads answered
    assert counted["host_late_misses"] == 0  # every cycle was on time: the confirmation did it


async def test_without_the_confirming_read_the_starved_simulator_fails_a_servo(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The scenario above is a real test: the same run, its confirming reads taken away (the
    code before), latches a healthy servo failed."""

    async def no_confirmation(
        self: ReadSchedule, sid: int, request: Request, missed: Transaction, cycle: int
    ) -> Transaction:
        return missed

    monkeypatch.setattr(ReadSchedule, "_confirm", no_confirmation)
    robot = Robot()
    found = await _starved_run(robot, 3_000, seed=8)
    assert found and {f.kind for f in found} == {"no_reply"}


# ---------------------------------------------------------------------------- a dead servo still


@pytest.mark.parametrize("dead", [{10}, {9, 10, 11, 12}], ids=["servo", "segment"])
async def test_a_dead_servo_fails_in_as_many_cycles_as_before(dead: set[int]) -> None:
    """Dead from cycle 5: the verdict at the end of its third missed cycle (``dead_missed_cycles``,
    as without the confirmation), after one confirming read in that cycle, one for a whole
    segment."""
    robot = Robot()
    for _ in range(5):
        assert await robot.step() == []
    robot.bus.dead = dead
    found: list[Failure] = []
    cycles = 0
    calls_before = 0
    while not found and cycles < 10 * DEAD_MISSED_CYCLES:
        calls_before = len(robot.bus.calls)
        found = await robot.step()
        cycles += 1
    assert cycles == DEAD_MISSED_CYCLES
    (failure,) = found
    first = min(dead)
    assert (failure.segment, failure.servos, failure.kind) == (2, (first,), "no_reply")
    assert failure.reason == f"servo {first}: no reply for {DEAD_MISSED_CYCLES} cycles"
    assert _confirmations(robot, calls_before) == [first]  # one for the segment
    assert robot.health.uncounted()["misses_disproved"] == 0


async def test_a_servo_that_answers_the_confirming_read_keeps_its_segment() -> None:
    robot = Robot()
    await robot.step()
    robot.bus.dead = {6}
    assert await robot.step() == [] and await robot.step() == []
    robot.bus.dead = set()
    # the cycle of the verdict: it wakes too late for the quick read, in time for the long one
    _starve(robot, 6, 0.025)
    found: list[Any] = await robot.step()
    assert found == []
    assert robot.health.uncounted() == {
        "host_late_misses": 0,
        "misses_disproved": 1,
        "servos": {6: [0, 1]},
    }
    # the run of misses is over: three more misses are needed for a verdict
    robot.bus.dead = {6}
    assert await robot.step() == [] and await robot.step() == []
    assert [f.servos for f in await robot.step()] == [(6,)]


# ------------------------------------------------------------------------------ a silent line


async def test_a_cycle_nobody_answered_in_time_but_the_line_answers_late_is_the_hosts() -> None:
    """The simulator starved for the whole of a cycle (half a second: seen beside six hogs):
    every read missed, but the long read before the line is called silent gets its answer, so
    the cycle is no silent one (three of them lose the bus) and its misses are the host's."""
    robot = Robot()
    await robot.step()
    _starve(robot, 1, 24 * 3 * robot.bus.window_s(robot.schedule.plan.request(1)))
    assert await robot.step() == []
    assert robot.silent_cycles == 0
    counted = robot.health.uncounted()
    assert counted["host_late_misses"] == 23  # all but the servo whose long read answered
    assert [robot.health.health(k) for k in range(6)] == [("ok", None)] * 6


async def test_a_line_that_stays_silent_is_still_silent_each_cycle() -> None:
    """Nobody answers, not even a long read: each cycle is reported silent, as before (the link
    loses the bus after as many of them), each after one long read."""
    robot = Robot()
    await robot.step()
    robot.bus.dead = set(robot.map.all_ids)
    for cycles in range(1, 4):
        calls = len(robot.bus.calls)
        assert await robot.step() == []
        assert robot.silent_cycles == cycles
        assert _confirmations(robot, calls) == [1]
    assert robot.health.uncounted()["host_late_misses"] == 0


async def test_a_miss_a_long_read_confirmed_counts_even_in_a_cycle_the_line_was_late() -> None:
    """Servo 6 is dead and due for its verdict when the simulator starves through a whole
    cycle: its long read stays silent (confirmed), then the long read before the line is called
    silent gets servo 1's answer. Every other miss of the cycle is the host's; servo 6's is not."""
    robot = Robot()
    await robot.step()
    robot.bus.dead = {6}
    assert await robot.step() == [] and await robot.step() == []
    window_s = robot.bus.window_s(robot.schedule.plan.request(1))
    reads = 23 * (robot.bus.config.retries + 1) + 1  # everyone's reads, servo 6's quick one
    confirm = robot.schedule.confirm_retries(robot.schedule.plan.request(6)) + 1
    _starve(robot, 1, (reads + confirm + 1) * window_s)  # over before servo 1's long read ends
    (failure,) = await robot.step()
    assert failure.servos == (6,) and failure.reason == "servo 6: no reply for 3 cycles"
    assert robot.silent_cycles == 0
    assert robot.health.uncounted()["host_late_misses"] == 22  # not servo 1's, not servo 6's


async def test_the_long_read_of_a_silent_cycle_asks_a_working_segment() -> None:
    """Segment 0 has failed; in a cycle in which its servo 1 is probed (first) and the simulator
    starves through every read, the long read goes to servo 5, which answers, not to servo 1."""
    robot = Robot()
    await robot.step()
    robot.bus.dead = {1, 2, 3, 4}
    found: list[Failure] = []
    for _ in range(DEAD_MISSED_CYCLES):
        found += await robot.step()
    assert [f.segment for f in found] == [0]
    while robot.cycle % FAILED_PROBE_EVERY or robot.cycle // FAILED_PROBE_EVERY % 4:
        assert await robot.step() == []  # until servo 1 is the one probed
    window_s = robot.bus.window_s(robot.schedule.plan.request(1))
    reads = 1 + 20 * (robot.bus.config.retries + 1)  # the probe's, then servos 5 to 24
    _starve(robot, 1, (reads + 1) * window_s)
    calls = len(robot.bus.calls)
    assert await robot.step() == []
    assert robot.bus.calls[calls][0] == 1  # servo 1 probed
    assert _confirmations(robot, calls) == [5]
    assert robot.silent_cycles == 0
