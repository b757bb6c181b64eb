"""Driving a segment through a commissioning procedure, cycle by cycle, and putting it back.

The robot-level procedures (:mod:`.calibrate`, :mod:`.selftest`) move one segment at a time,
as the control loop would: each cycle writes the goals of the servos involved in one long
packet, reads the servos it needs (present position and current), then waits for the rest of
the period (:class:`Driver`). Their time is the count of cycles times ``period_s``, so a test on
the simulator's lockstep clock (every goal packet advances it by one period) gets the same
result however fast it runs; the wait is an injectable ``sleep``.

Torque is handled here, the one way every procedure uses:

* :func:`read_torque_state` reads each servo's max torque (0x23) and torque mode (0x24);
* :func:`limited_torque` (an async context manager) limits the servos' max torque for the
  procedure, verified by reading it back, and on the way out (an error included) puts the torque
  mode back to no more than it was (ON > BRAKE > OFF: a servo that was off is switched off, one
  that was on is left on) and the max torque back to what it was, verified again;
* :func:`torque_on` turns torque on through :func:`controller.robot.power.safe_torque_on`
  (positions read with torque off, goal = present written and read back first: no jump), and
  refuses with a :class:`CommissioningError` if any servo was left off;
* :func:`read_positions_torque_off` switches torque off and reads every position a few times
  (the links held by hand: the median, and a refusal if they moved meanwhile).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import statistics
from collections.abc import AsyncIterator, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final

import structlog

from controller.bus import requests
from controller.bus.bus import Bus, ReadPlan
from controller.robot.commission import CommissioningError, Progress, Sleep
from controller.robot.power import PowerError, safe_torque_on
from controller.robot.segments import ServoMap
from wormcore import protocol as proto
from wormcore.errors import WormdError

__all__ = [
    "READ_FIELDS",
    "CycleReading",
    "Driver",
    "TorqueState",
    "limited_torque",
    "read_positions_torque_off",
    "read_torque_state",
    "restore_torque",
    "set_max_torque",
    "torque_on",
]

log = structlog.get_logger(__name__)

#: What a procedure's cycle reads of each servo (one contiguous span, 0x2A..0x31).
READ_FIELDS: Final = ("present_position", "present_current")
#: Reads of one servo before a register read calls it silent (each with the bus's retries).
READ_ATTEMPTS: Final = 3
#: Cycles in a row a servo may miss in a procedure before it is stopped.
MAX_MISSED_CYCLES: Final = 3
#: How much the torque mode gives: a servo is never left at more than it started with.
_MODE_RANK: Final = {proto.TorqueMode.OFF: 0, proto.TorqueMode.BRAKE: 1, proto.TorqueMode.ON: 2}
_MODES: Final = {int(mode): mode for mode in proto.TorqueMode}
_MAX_TORQUE: Final = proto.REGISTER["max_torque"]
_TORQUE_ENABLE: Final = proto.REGISTER["torque_enable"]
_POSITION: Final = proto.REGISTER["present_position"]


def _ids(ids: Iterable[int]) -> str:
    """``servo 3`` or ``servos 3, 7``."""
    ordered = sorted(ids)
    return ("servo " if len(ordered) == 1 else "servos ") + ", ".join(map(str, ordered))


async def _read(bus: Bus, request: requests.Request) -> dict[str, float] | None:
    for _ in range(READ_ATTEMPTS):
        result = await bus.transact(request)
        if result.ok and result.values is not None:
            return result.values
    return None


# ---------------------------------------------------------------------------------------------
# Torque


@dataclass(frozen=True)
class TorqueState:
    """A servo's max torque (percent) and torque mode, as read before a procedure."""

    max_torque_pct: float
    mode: proto.TorqueMode


async def read_torque_state(bus: Bus, servo_ids: Sequence[int]) -> dict[int, TorqueState]:
    """Each servo's max torque and torque mode (one read of 0x23..0x24 each)."""
    states: dict[int, TorqueState] = {}
    silent: list[int] = []
    length = _TORQUE_ENABLE.end - _MAX_TORQUE.address
    for sid in servo_ids:
        values = await _read(bus, requests.read_memory(sid, _MAX_TORQUE.address, length))
        if values is None:
            silent.append(sid)
            continue
        # an unknown mode counts as on: what the servo does with it is not known
        mode = _MODES.get(int(values["torque_enable"]), proto.TorqueMode.ON)
        states[sid] = TorqueState(values["max_torque"], mode)
    if silent:
        raise CommissioningError(
            f"no answer from {_ids(silent)} (reading the torque registers): check the "
            "servos' power and wiring, and `wormctl scan`"
        )
    return states


async def set_max_torque(bus: Bus, servo_ids: Sequence[int], max_torque_pct: float) -> None:
    """Write the max-torque register of ``servo_ids`` (one long packet) and read it back."""
    pct = round(max_torque_pct)
    if not 0 <= pct <= 100:
        raise ValueError(f"max torque must be 0..100 %, got {max_torque_pct}")
    await bus.write_register(servo_ids, "max_torque", pct)
    await _verify_max_torque(bus, {sid: float(pct) for sid in servo_ids})


async def _verify_max_torque(bus: Bus, wanted: Mapping[int, float]) -> None:
    wrong: list[str] = []
    for sid, pct in wanted.items():
        values = await _read(bus, requests.read_memory(sid, _MAX_TORQUE.address, _MAX_TORQUE.size))
        if values is None:
            wrong.append(f"servo {sid} does not answer")
        elif round(values["max_torque"]) != round(pct):
            wrong.append(f"servo {sid} reads {values['max_torque']:.0f} % (written {pct:.0f} %)")
    if wrong:
        raise CommissioningError(
            "the max-torque register did not take: " + "; ".join(wrong) + " (check the servos "
            "with `wormctl servo ID get max_torque`)"
        )


async def restore_torque(bus: Bus, saved: Mapping[int, TorqueState]) -> None:
    """Put the servos' torque mode back to no more than it was, then their max torque back to
    what it was (verified). A servo that was off is switched off without asking it (a silent
    servo too); one that was in BRAKE and is ON now goes back to BRAKE (off if it does not
    answer); one that was ON is left as it is. CommissioningError, once everything that could
    be written was, if a max torque did not read back."""
    off = [sid for sid, state in saved.items() if state.mode is proto.TorqueMode.OFF]
    if off:
        await bus.write_register(off, "torque_enable", int(proto.TorqueMode.OFF))
    length = _TORQUE_ENABLE.end - _MAX_TORQUE.address
    for sid, state in saved.items():
        if state.mode is not proto.TorqueMode.BRAKE:
            continue
        values = await _read(bus, requests.read_memory(sid, _MAX_TORQUE.address, length))
        if values is None:
            await bus.write_register([sid], "torque_enable", int(proto.TorqueMode.OFF))
        elif _MODE_RANK[_MODES.get(int(values["torque_enable"]), proto.TorqueMode.ON)] > 1:
            await bus.write_register([sid], "torque_enable", int(proto.TorqueMode.BRAKE))
    by_pct: dict[int, list[int]] = {}
    for sid, state in saved.items():
        by_pct.setdefault(round(state.max_torque_pct), []).append(sid)
    for pct, ids in by_pct.items():
        await bus.write_register(ids, "max_torque", pct)
    await _verify_max_torque(bus, {sid: s.max_torque_pct for sid, s in saved.items()})


@contextlib.asynccontextmanager
async def limited_torque(
    bus: Bus, servo_ids: Sequence[int], max_torque_pct: float
) -> AsyncIterator[dict[int, TorqueState]]:
    """Within: ``servo_ids`` at ``max_torque_pct`` (never above what they had). On the way out,
    an error included, their torque mode and max torque go back (see :func:`restore_torque`).
    Yields what they had."""
    saved = await read_torque_state(bus, servo_ids)
    try:
        limit = min([max_torque_pct, *(s.max_torque_pct for s in saved.values())])
        await set_max_torque(bus, servo_ids, limit)
        yield saved
    except BaseException:
        try:
            await restore_torque(bus, saved)
        except (WormdError, OSError) as exc:  # the first error is the one to report
            log.error("torque_not_restored", servos=list(servo_ids), error=str(exc))
        raise
    else:
        await restore_torque(bus, saved)


async def torque_on(bus: Bus, servo_ids: Sequence[int]) -> dict[int, float]:
    """Torque on without a jump (:func:`~controller.robot.power.safe_torque_on`); the servos'
    positions as read. CommissioningError if any servo could not be turned on."""
    try:
        report = await safe_torque_on(bus, servo_ids)
    except PowerError as exc:
        raise CommissioningError(f"{exc}: check the servos' power and `wormctl scan`") from exc
    left = report.left_off
    if left:
        reasons = [report.refused[sid] for sid in left if sid in report.refused]
        silent = [sid for sid in left if sid in report.silent]
        if silent:
            reasons.append(f"no answer from {_ids(silent)}")
        raise CommissioningError(
            f"torque could not go on safely on {_ids(left)}: " + "; ".join(reasons)
        )
    return dict(report.positions_deg)


async def read_positions_torque_off(
    bus: Bus,
    servo_ids: Sequence[int],
    *,
    samples: int = 5,
    max_spread_deg: float = 1.0,
) -> dict[int, float]:
    """Switch torque off on ``servo_ids`` and read each position ``samples`` times: the median
    (register degrees). CommissioningError if a servo does not answer, or if its readings spread
    more than ``max_spread_deg`` (the links moved while they were read)."""
    if samples < 1:
        raise ValueError(f"samples must be at least 1, got {samples}")
    await bus.write_register(servo_ids, "torque_enable", int(proto.TorqueMode.OFF))
    readings: dict[int, list[float]] = {sid: [] for sid in servo_ids}
    request = {
        sid: requests.read_memory(sid, _POSITION.address, _POSITION.size) for sid in servo_ids
    }
    silent: list[int] = []
    for _ in range(samples):
        for sid in servo_ids:
            if sid in silent:
                continue
            values = await _read(bus, request[sid])
            if values is None:
                silent.append(sid)
            else:
                readings[sid].append(values["present_position"])
    if silent:
        raise CommissioningError(
            f"no answer from {_ids(silent)} (reading the positions): check the servos' power "
            "and wiring, and `wormctl scan`"
        )
    moved = {
        sid: max(values) - min(values)
        for sid, values in readings.items()
        if max(values) - min(values) > max_spread_deg
    }
    if moved:
        detail = ", ".join(f"servo {sid} by {spread:.1f} deg" for sid, spread in moved.items())
        raise CommissioningError(
            f"the links moved while their positions were read ({detail}): hold them still and "
            "straight, and run the calibration again"
        )
    return {sid: statistics.median(values) for sid, values in readings.items()}


# ---------------------------------------------------------------------------------------------
# Cycles


@dataclass
class CycleReading:
    """The latest reading of the servos a driver reads (a servo that missed this cycle keeps
    its last values; ``fresh`` says which answered)."""

    positions_deg: dict[int, float] = field(default_factory=dict)
    currents_ma: dict[int, float] = field(default_factory=dict)
    fresh: set[int] = field(default_factory=set)


class Driver:
    """Runs a procedure cycle by cycle at ``period_s``: goals out, readings in, wait.

    ``servo_map`` turns segment angles into the servos' goals (its signs and offsets, clamped to
    its limits). ``now_s`` is the procedure's time: cycles times the period.
    """

    def __init__(
        self,
        bus: Bus,
        servo_map: ServoMap,
        *,
        period_s: float,
        sleep: Sleep = asyncio.sleep,
        progress: Progress | None = None,
    ) -> None:
        if not (period_s > 0.0 and math.isfinite(period_s)):
            raise ValueError(f"period_s must be finite and > 0, got {period_s}")
        self.bus = bus
        self.servo_map = servo_map
        self.period_s = float(period_s)
        self._sleep = sleep
        self._progress = progress
        self.cycles = 0
        self.reading = CycleReading()
        self._missed: dict[int, int] = {}
        self._plans: dict[tuple[int, ...], ReadPlan] = {}
        #: Durations of the read transactions so far (loop seconds), for the line's figure.
        self.transaction_s: list[float] = []

    @property
    def now_s(self) -> float:
        """The procedure's time: cycles run times the period."""
        return self.cycles * self.period_s

    def progress(self, fraction: float, message: str) -> None:
        if self._progress is not None:
            self._progress(min(max(fraction, 0.0), 1.0), message)

    def _plan(self, servo_ids: Sequence[int]) -> ReadPlan:
        key = tuple(servo_ids)
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plans[key] = ReadPlan(key, fields=READ_FIELDS)
        return plan

    async def cycle(self, angles_deg: Mapping[int, float]) -> CycleReading:
        """One cycle: each segment of ``angles_deg`` (index -> angle) driven to its angle (one
        long packet), its servos read, then the rest of the period waited."""
        goals: dict[int, float] = {}
        read: list[int] = []
        n = self.servo_map.n_segments
        for k, angle in angles_deg.items():
            if not math.isfinite(angle):
                raise ValueError(f"segment {k}: goal angle {angle} is not finite")
            goals.update(self.servo_map.goals_deg(_only(k, angle, n), (k,)))
            read.extend(self.servo_map.ids[k])
        return await self.cycle_servos(goals, read)

    async def cycle_servos(
        self, goals_deg: Mapping[int, float], read_ids: Sequence[int]
    ) -> CycleReading:
        """One cycle at the servos' level: ``goals_deg`` (servo ID -> register degrees) in one
        long packet, ``read_ids`` read, the rest of the period waited. A servo with no reading
        yet is read again next cycle (CommissioningError after MAX_MISSED_CYCLES)."""
        for sid, goal in goals_deg.items():
            if not math.isfinite(goal):
                raise ValueError(f"servo {sid}: goal {goal} is not finite")
        loop = asyncio.get_running_loop()
        for _ in range(MAX_MISSED_CYCLES + 1):
            started = loop.time()
            await self.bus.write_goals(goals_deg)
            await self._read(read_ids)
            spent = loop.time() - started
            await self._sleep(max(self.period_s - spent, 0.0))
            if all(sid in self.reading.positions_deg for sid in read_ids):
                break
        return self.reading

    async def _read(self, read_ids: Sequence[int]) -> None:
        loop = asyncio.get_running_loop()
        plan = self._plan(read_ids)
        reading = self.reading
        reading.fresh = set()
        overheated: list[int] = []
        for sid in read_ids:
            t0 = loop.time()
            values, flags = await self.bus.read(sid, plan)
            self.transaction_s.append(loop.time() - t0)
            if values is None:
                self._missed[sid] = self._missed.get(sid, 0) + 1
                continue
            self._missed[sid] = 0
            reading.fresh.add(sid)
            reading.positions_deg[sid] = values["present_position"]
            reading.currents_ma[sid] = values["present_current"]
            if flags & proto.ReplyFlag.TEMPERATURE_ERROR:
                overheated.append(sid)
        self.cycles += 1
        if overheated:
            raise CommissioningError(
                f"{_ids(overheated)} overheated (the 0x80 flag: torque off): let it cool "
                "down and run it again"
            )
        silent = [sid for sid in read_ids if self._missed.get(sid, 0) >= MAX_MISSED_CYCLES]
        if silent:
            raise CommissioningError(
                f"no answer from {_ids(silent)} for {MAX_MISSED_CYCLES} cycles in a row: check the "
                "power and wiring, and `wormctl scan`"
            )

    async def hold(self, angles_deg: Mapping[int, float], duration_s: float) -> list[CycleReading]:
        """Hold the angles for ``duration_s`` (at least one cycle); a copy of every reading."""
        out: list[CycleReading] = []
        for _ in range(max(1, round(duration_s / self.period_s))):
            out.append(_copy(await self.cycle(angles_deg)))
        return out

    async def ramp(
        self, segment: int, from_deg: float, to_deg: float, rate_deg_per_s: float | None
    ) -> list[CycleReading]:
        """Drive one segment from ``from_deg`` to ``to_deg`` at ``rate_deg_per_s`` (None: at
        once, the servos' own speed), ending with the goal at ``to_deg``; every reading."""
        out: list[CycleReading] = []
        if rate_deg_per_s is None:
            out.append(_copy(await self.cycle({segment: to_deg})))
            return out
        step = rate_deg_per_s * self.period_s
        n = max(1, math.ceil(abs(to_deg - from_deg) / step))
        for i in range(1, n + 1):
            goal = from_deg + (to_deg - from_deg) * i / n
            out.append(_copy(await self.cycle({segment: goal})))
        return out

    # ------------------------------------------------------------------------- what it read

    def implied_deg(self, servo_id: int, reading: CycleReading | None = None) -> float:
        """The segment angle servo ``servo_id``'s latest position implies."""
        r = reading if reading is not None else self.reading
        return self.servo_map.servo_angle_deg(servo_id, r.positions_deg[servo_id])

    def angle_deg(self, segment: int, reading: CycleReading | None = None) -> float:
        """The segment's angle: the mean of what its servos imply."""
        ids = self.servo_map.ids[segment]
        return sum(self.implied_deg(sid, reading) for sid in ids) / len(ids)

    def mean_current_ma(self, segment: int, reading: CycleReading | None = None) -> float:
        """The mean current of the segment's servos (what a grip sensor compares)."""
        r = reading if reading is not None else self.reading
        ids = self.servo_map.ids[segment]
        return sum(r.currents_ma[sid] for sid in ids) / len(ids)

    def median_transaction_s(self) -> float | None:
        return statistics.median(self.transaction_s) if self.transaction_s else None


def _only(segment: int, angle_deg: float, n_segments: int) -> list[float]:
    angles = [math.nan] * n_segments
    angles[segment] = angle_deg
    return angles


def _copy(reading: CycleReading) -> CycleReading:
    return CycleReading(dict(reading.positions_deg), dict(reading.currents_ma), set(reading.fresh))
