"""The runtime: the fixed-rate control loop, the robot's state machine and the socket commands.

Every cycle (``loop.period_s``): one long packet with the goal of every driven servo, then one
read per servo per the read plan (every ``full_read_every`` cycles one servo, round robin, is read
whole for its temperature and voltage); the segments' angles, currents and grips are updated from
the replies, the odometer integrates the measured motion, and the gait executor chooses the next
goals. A cycle that ends after the next deadline is an overrun: the loop skips ahead by whole
periods rather than bursting to catch up. The watchdog is pinged only from here, and only while
the loop keeps its deadlines, so a stalled loop stops the pings and systemd restarts the daemon.

States: ``idle`` (torque on, holding the angles it has), ``walking`` (a gait), ``holding``
(stopped after finishing a step: the segments that grip keep gripping), ``estop`` (torque off on
every servo), ``immobile`` (fewer than three working segments), ``relearning`` (reserved for the
fault-tolerance work: walking is paused while a new gait is learned).

A lost bus (:class:`~wormcore.errors.BusLostError`: the port itself failed, not a servo) is no
state of its own: the periods go on without bus traffic (the servos hold their last goals with
torque on), walking pauses to ``holding``, the port is reopened every ``bus.reconnect_interval_s``
in a worker thread, and once servos answer on it they are taken over as at start; ``status``
reports it under ``bus`` and in ``reason``. The watchdog is still pinged: the loop is healthy.
A line on which no servo answers at all for ``health.dead_missed_cycles`` cycles in a row (cut
past the adapter, or the servos' power off) is lost the same way: twenty-four servos going quiet
in the same cycle is the line, not twenty-four failures, and latching every segment failed would
leave the robot immobile until cleared by hand when the power comes back.

Commands (the socket API; see ``controller.tools.wormctl`` for their arguments) are served between
cycles; none of them waits on the bus except ``estop``, which sends torque off at once (it waits
only for the transaction on the line to finish, a few milliseconds).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import enum
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from controller.bus.backends import FaultInjector, InjectableFault
from controller.bus.bus import Bus, ReadPlan
from controller.daemon.config import (
    Config,
    HealthConfig,
    RefineConfig,
    RelearnConfig,
    control_period_s,
    cycle_wire_time_s,
    health_read_fields,
)
from controller.daemon.learn import (
    DEFAULT_BUDGET_S,
    DEFAULT_STEPS,
    DEFAULT_TRIALS,
    LearnJob,
    WarmStart,
    gait_name,
    load_stored_gaits,
    relearn_budget,
    run_learn_job,
)
from controller.daemon.paths import default_state_dir
from controller.daemon.refine import Refiner
from controller.daemon.sdnotify import Notifier
from controller.robot.health import CORRUPT, MISS, OK, Failure, HealthMonitor
from controller.robot.odometry import Odometer
from controller.robot.segments import ServoMap, make_segments
from controller.robot.stepper import Phase, StepExecutor, StepSettings, builtin_gaits
from wormcore import protocol as proto
from wormcore.errors import BusLostError, ConfigError, WormdError
from wormcore.gaits import Gait, regressive_wave, two_motion_gait
from wormcore.kinematics import contact_angle_deg
from wormcore.layout import MIN_WORKING_SEGMENTS
from wormcore.params import RobotParams
from wormcore.wire import CommandError

log = structlog.get_logger(__name__)

#: The angle the segments rest at (long and thin, clear of the walls).
REST_DEG = 0.0
#: How many cycle times the statistics keep (p50/p99 over the last this many cycles).
STATS_WINDOW = 2000
#: The loop sleeps until this long before a deadline, then yields to the event loop until it:
#: asyncio's timers wake up to a millisecond late (epoll's resolution), which would be most of the
#: jitter budget. Other tasks (the socket API) run during the yielding.
SPIN_S = 0.0015
#: How far beyond the wall a gripping segment presses while the robot holds (segment degrees):
#: enough current to stay over the grip threshold, far from stall.
HOLD_PRESS_DEG = 8.0
#: A failed segment's servos: one of them is read every this many cycles.
FAILED_PROBE_EVERY = 25
#: The watchdog is not pinged while the loop's last this many cycles all overran.
WATCHDOG_OVERRUN_STREAK = 3
#: Lockstep only: a relearning run takes this long on the shared clock, whatever its wall time
#: (the robot holds for it, then the clock stands until the worker is done, and its gait is
#: walked no sooner). The harness's cycles then do not depend on the machine's pace; the wall
#: time is reported apart (``learn_wall_s``).
LOCKSTEP_LEARN_S = 3.0


class State(enum.StrEnum):
    IDLE = "idle"
    WALKING = "walking"
    HOLDING = "holding"
    RELEARNING = "relearning"
    IMMOBILE = "immobile"
    ESTOP = "estop"


def relearned(job: LearnJob) -> tuple[str, dict[str, Any]]:
    """What a finished relearning run kept (``learned``: its own gait; ``reference``: a
    reference gait it found faster in the model) and its figures, for the resume record: the
    learner's own gait's model speed apart from the kept one's, so a weak learner shows."""
    result = job.result or {}
    candidates = result["candidates_mm_per_step"]
    source = result["source"]
    return ("learned" if source == "learned" else "reference"), {
        "reference": None if source == "learned" else source,
        "learned_mm_per_step": round(float(candidates["learned"]), 4),
        "kept_mm_per_step": round(float(result["mm_per_step"]), 4),
        "references_mm_per_step": {
            name: round(float(value), 4) for name, value in candidates.items() if name != "learned"
        },
        "learn_wall_s": round((job.ended_s or time.monotonic()) - job.started_s, 2),
        "warm_start": result.get("warm_start"),
    }


def _percentiles(values: collections.deque[float], *qs: float) -> list[float]:
    """The ``qs`` quantiles of ``values`` (nearest rank), sorting them once."""
    if not values:
        return [0.0] * len(qs)
    ordered = sorted(values)
    n = len(ordered)
    return [ordered[min(n - 1, max(0, math.ceil(q * n) - 1))] for q in qs]


@dataclass
class LoopStats:
    """Cycle durations, start jitter, overruns and CPU time of the control loop."""

    period_s: float
    cycles: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    step_timeouts: int = 0
    durations_s: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=STATS_WINDOW)
    )
    jitters_s: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=STATS_WINDOW)
    )
    cpu_s: float = 0.0
    overrun_streak: int = 0

    def cycle_p99_ms(self) -> float:
        return round(1000 * _percentiles(self.durations_s, 0.99)[0], 3)

    def as_dict(self) -> dict[str, Any]:
        cycle_p50, cycle_p99 = _percentiles(self.durations_s, 0.50, 0.99)
        jitter_p50, jitter_p99 = _percentiles(self.jitters_s, 0.50, 0.99)
        return {
            "period_s": round(self.period_s, 6),
            "cycles": self.cycles,
            "cycle_p50_ms": round(1000 * cycle_p50, 3),
            "cycle_p99_ms": round(1000 * cycle_p99, 3),
            "jitter_p50_ms": round(1000 * jitter_p50, 3),
            "jitter_p99_ms": round(1000 * jitter_p99, 3),
            "overruns": self.overruns,
            "skipped_periods": self.skipped_periods,
            "cpu_ms_per_cycle": round(1000 * self.cpu_s / self.cycles, 3) if self.cycles else 0.0,
            "step_timeouts": self.step_timeouts,
        }


@dataclass
class StepFault:
    """A simulated fault held until the daemon begins gait step ``at_step`` (``fault`` command),
    then where it took effect: the cycle that step began in and the simulator's time."""

    at_step: int
    fault: InjectableFault  # parsed by the runtime's FaultInjector
    state: str = (
        "pending"  # pending, forwarding (to a separate simulator), injected, failed, cleared
    )
    cycle: int | None = None
    sim_at_s: float | None = None
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "at_step": self.at_step,
            "fault": self.fault.to_dict(),
            "describe": self.fault.describe(),
            "state": self.state,
            "cycle": self.cycle,
            "sim_at_s": self.sim_at_s,
            "error": self.error,
        }


@dataclass(frozen=True)
class RuntimeSettings:
    """What the runtime needs from the config, in one flat record: build it with ``from_config``
    (the config's dataclasses hold every default; this record holds none of its own)."""

    params: RobotParams  # the onboard model: geometry, servo spec, the nominal course
    servo_map: ServoMap
    period_s: float  # the control period (``controller.daemon.config.control_period_s``)
    wire_time_s: float  # line time of the longest cycle
    read_fields: tuple[str, ...]
    health_fields: tuple[str, ...]  # the round-robin read, temperature and voltage too
    full_read_every: int
    summary_interval_s: float
    grip_threshold_ma: float
    release_current_ma: float
    confirm_cycles: int
    search_rate_deg_per_s: float
    default_gait: str
    step_timeout_s: float
    tolerance_deg: float
    on_shutdown: str
    failed_segment_mode: str  # torque_off or brake
    telemetry_hz: float
    lockstep: bool  # time is cycles x period, shared with a lockstep simulator
    state_dir: Path
    health: HealthConfig
    relearn: RelearnConfig
    refine: RefineConfig
    reconnect_interval_s: float  # while the bus is lost, the port is reopened this often
    lost_exit_s: float  # > 0: lost this long, the loop ends with BusLostError (exit status 1)

    @staticmethod
    def model_params(config: Config) -> RobotParams:
        """The onboard kinematic model: the robot's geometry on the course the gaits are for."""
        return RobotParams(
            n_segments=config.robot.segments,
            geometry=config.robot.geometry,
            course=config.model.course,
        )

    @staticmethod
    def world_params(config: Config) -> RobotParams:
        """The simulated world (``sim`` section): the same robot on the simulator's course."""
        return RobotParams(
            n_segments=config.robot.segments,
            geometry=config.robot.geometry,
            course=config.sim.course,
        )

    @classmethod
    def from_config(cls, config: Config) -> RuntimeSettings:
        robot = config.robot
        servo_map = ServoMap.build(
            robot.ids_by_segment(),
            robot.signs,
            {sid: robot.sign_of(sid) for sid in robot.all_servo_ids()},
            {sid: robot.offset_of(sid) for sid in robot.all_servo_ids()},
        )
        return cls(
            params=cls.model_params(config),
            servo_map=servo_map,
            period_s=control_period_s(config),
            wire_time_s=cycle_wire_time_s(config),
            read_fields=tuple(config.loop.read_fields),
            health_fields=health_read_fields(config),
            full_read_every=config.loop.full_read_every,
            summary_interval_s=config.loop.summary_interval_s,
            grip_threshold_ma=config.grip.current_threshold_ma,
            release_current_ma=config.grip.release_current_ma,
            confirm_cycles=config.grip.confirm_cycles,
            search_rate_deg_per_s=config.grip.search_rate_deg_per_s,
            default_gait=config.gait.default,
            step_timeout_s=config.gait.step_timeout_s,
            tolerance_deg=config.gait.arrive_tolerance_deg,
            on_shutdown=config.safety.on_shutdown,
            failed_segment_mode=config.safety.failed_segment,
            health=config.health,
            relearn=config.relearn,
            refine=config.refine,
            telemetry_hz=config.socket.telemetry_hz,
            lockstep=config.loop.clock == "lockstep",
            state_dir=Path(config.state_dir) if config.state_dir else default_state_dir(),
            reconnect_interval_s=config.bus.reconnect_interval_s,
            lost_exit_s=config.bus.lost_exit_s,
        )


class Runtime:
    """Owns the robot through the bus; ``handle`` serves the socket commands."""

    def __init__(
        self,
        settings: RuntimeSettings,
        bus: Bus,
        *,
        notifier: Notifier | None = None,
        publish: Callable[[dict[str, Any]], None] | None = None,
        injector: FaultInjector | None = None,
        gaits: Mapping[str, Gait] | None = None,
    ) -> None:
        self.settings = settings
        self.bus = bus
        self.notifier = notifier
        self.publish = publish
        self.injector = injector  # a simulator's faults (the fault command), if there is one
        self.servo_map = settings.servo_map
        n = self.servo_map.n_segments
        self.n_segments = n
        self.segments = make_segments(
            self.servo_map,
            settings.grip_threshold_ma,
            settings.release_current_ma,
            settings.confirm_cycles,
        )
        self._reading_of = {s.servo_id: s for seg in self.segments for s in seg.servos}
        self.plan = ReadPlan(self.servo_map.all_ids, fields=settings.read_fields)
        self.full_plan = ReadPlan(self.servo_map.all_ids, fields=settings.health_fields)
        self.wire_time_s = settings.wire_time_s
        self.period_s = settings.period_s
        self.stats = LoopStats(self.period_s)
        geometry = settings.params.geometry
        nominal = float(contact_angle_deg(settings.params.course.wall_width_mm, geometry))
        self.executor = StepExecutor(
            StepSettings(
                nominal_contact_deg=nominal if math.isfinite(nominal) else geometry.max_angle_deg,
                max_angle_deg=geometry.max_angle_deg,
                min_angle_deg=geometry.min_angle_deg,
                tolerance_deg=settings.tolerance_deg,
                search_rate_deg_per_s=settings.search_rate_deg_per_s,
                step_timeout_s=settings.step_timeout_s,
            ),
            n,
            active=tuple(range(n)),
        )
        self.odometer = Odometer(settings.params)
        self.gaits: dict[str, Gait] = dict(gaits or builtin_gaits(n))
        stored, self._refined_gaits, self.state_errors = load_stored_gaits(
            settings.state_dir, settings.params
        )
        self.gaits.update(stored)
        if settings.default_gait not in self.gaits:
            raise ConfigError(
                f"config key gait.default: unknown gait {settings.default_gait!r} "
                f"(gaits: {', '.join(sorted(self.gaits))})"
            )
        self.refiner: Refiner | None = None
        self.refine_error: str | None = None
        self.refinements: list[dict[str, Any]] = []
        self._refine_task: asyncio.Task[None] | None = None
        self._save_task: asyncio.Task[None] | None = None
        self._step_mark: tuple[float, float] | None = None  # (time, odometry) at a step's start
        self.learn_job: LearnJob | None = None
        self._learn_task: asyncio.Task[LearnJob] | None = None
        # lockstep: the cycle from which a relearning run's gait is walked, and what does it
        self._lockstep_due: int | None = None
        self._lockstep_resume: Callable[[], None] | None = None
        self.health = HealthMonitor(
            self.servo_map,
            settings.health,
            geometry.max_angle_deg,
            settings.params.servo,
        )
        self.failure_log: list[dict[str, Any]] = []
        self._pending_failures: list[Failure] = []
        self._resume_walking = False
        self.resumes: list[dict[str, Any]] = []
        self.step_end_cycles: collections.deque[int] = collections.deque(maxlen=STATS_WINDOW)
        self.state = State.IDLE
        self.reason: str | None = None
        self.working: tuple[int, ...] = tuple(range(n))
        self.gait: Gait | None = None
        self.gait_name: str | None = None
        self.step_index = 0
        self.steps_done = 0
        self.steps_left: int | None = None
        self._stop_after_step = False
        self._walk_steps_started = 0
        self.torque_on = False
        self.goal_angles: list[float] | None = None  # None: nothing commanded yet
        self._relaxing = False
        self._stopping = asyncio.Event()
        self._full_cursor = 0
        self._started_s = 0.0
        self._walk_started: tuple[float, float] | None = None  # (time, odometry) of walk start
        self._last_telemetry_s = -math.inf
        self._last_summary_s = 0.0
        self._summary_cycles = 0
        self._last_ping_s = -math.inf
        self._virtual_s = 0.0
        # lockstep: after the first cycle the shared clock stands until a command that moves the
        # robot (so a run's first walk lands on the same cycle however fast the machine is)
        self._clock_released = asyncio.Event()
        self.ready = asyncio.Event()
        # the bus lost (its port failed): hold, retry, report (see _while_bus_lost)
        self.bus_lost_since_s: float | None = None  # runtime clock (now_s); None: the bus is up
        self._silent_cycles = 0  # cycles in a row in which no servo answered
        self.bus_lost_error: str | None = None  # what the port said when it was lost
        self.bus_losses = 0
        self.bus_reconnects = 0  # successful ones: the port reopened and the servos taken over
        self.bus_reconnect_attempts = 0  # during the current loss
        self._reconnect_error: str | None = None  # why the last attempt failed
        self._next_reconnect_s = 0.0
        self._reopening: asyncio.Task[None] | None = None
        self._estop_pending = False  # an estop while lost: torque off once the bus is back
        self.step_faults: list[StepFault] = []  # faults at a gait step, pending and past
        self._step_faults_due: list[StepFault] = []  # to forward before the next goal packet

    # ------------------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Torque on, read every servo whole, and hold the angles the robot has."""
        await self._take_over(proto.TorqueMode.ON)
        self._started_s = self.now_s()

    async def _take_over(self, torque: proto.TorqueMode) -> None:
        """What start does, and a reconnection again: ``torque`` on the working segments' servos
        (the failed ones' stay passive), read every servo whole, goals = the angles read."""
        ids = self.servo_map.all_ids
        driven = [sid for k in self.working for sid in self.servo_map.ids[k]]
        passive = [sid for sid in ids if sid not in driven]
        if driven:
            await self.bus.write_register(driven, "torque_enable", int(torque))
        if passive:
            await self.bus.write_register(passive, "torque_enable", int(self._failed_mode()))
        self.torque_on = torque is proto.TorqueMode.ON
        result = await self.bus.cycle(self.full_plan)
        for sid, values in result.readings.items():
            self._reading_of[sid].update(values, int(result.status.get(sid, 0)))
        for segment in self.segments:
            segment.refresh(self.servo_map)
        missing = [sid for sid, values in result.readings.items() if values is None]
        if len(missing) == len(ids):
            log.error("no_servo_answers", servos=len(ids))
        elif missing:
            log.warning("servos_silent_at_start", servos=missing)
        self.goal_angles = [
            REST_DEG if math.isnan(seg.angle_deg) else seg.angle_deg for seg in self.segments
        ]

    def _failed_mode(self) -> proto.TorqueMode:
        """What a failed segment's servos are left in (``safety.failed_segment``)."""
        if self.settings.failed_segment_mode == "brake":
            return proto.TorqueMode.BRAKE
        return proto.TorqueMode.OFF

    def request_shutdown(self) -> None:
        self._stopping.set()
        self._clock_released.set()  # a held lockstep clock must not keep the loop from ending

    #: Commands that only read or arrange (a step fault waits for its step): they leave a held
    #: lockstep clock standing.
    CLOCK_QUERIES = frozenset({"status", "gaits", "fault"})

    async def _hold_clock(self) -> None:
        """Lockstep, before the first command that moves the robot: wait, cycling nothing (the
        simulator's clock moves only with goal packets), pinging a systemd watchdog meanwhile."""
        while not self._clock_released.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._clock_released.wait(), timeout=1.0)
            notifier = self.notifier
            if notifier is not None and notifier.watchdog_interval_s is not None:
                notifier.watchdog()

    async def run(self) -> None:
        """The control loop, until ``request_shutdown``."""
        loop = asyncio.get_running_loop()
        period = self.period_s
        next_s = loop.time()
        self._last_summary_s = next_s
        lockstep = self.settings.lockstep
        while not self._stopping.is_set():
            if lockstep:
                # no waiting for the wall clock: time is the cycle count (a relearning run
                # holds the robot for LOCKSTEP_LEARN_S of it, see _lockstep_learning)
                await asyncio.sleep(0)
                if self._stopping.is_set():
                    break
                next_s = loop.time()
            else:
                delay = next_s - loop.time() - SPIN_S
                if delay > 0:
                    await asyncio.sleep(delay)  # at most one period: shutdown waits no longer
                while loop.time() < next_s:  # noqa: ASYNC110 - the last stretch: coarse timers
                    await asyncio.sleep(0)
                if self._stopping.is_set():
                    break
            started = loop.time()
            cpu0 = time.thread_time()
            if lockstep:
                self._virtual_s += period
            await self._period(self.now_s())
            ended = loop.time()
            stats = self.stats
            stats.cycles += 1
            stats.cpu_s += time.thread_time() - cpu0
            stats.durations_s.append(ended - started)
            stats.jitters_s.append(max(0.0, started - next_s))
            next_s += period
            if ended > next_s:
                skipped = math.floor((ended - next_s) / period) + 1
                stats.overruns += 1
                stats.skipped_periods += skipped
                stats.overrun_streak += 1
                next_s += skipped * period
            else:
                stats.overrun_streak = 0
            self._after_cycle(ended)
            if not self.ready.is_set():
                self.ready.set()
            if lockstep and not self._clock_released.is_set():
                await self._hold_clock()
                next_s = loop.time()
            refining = self._refine_task
            if lockstep:
                await self._lockstep_learning()
            if lockstep and refining is not None and not refining.done():
                # the shared clock waits for the tables (a few ms): refinement then starts at
                # the same step however fast the machine reads a file
                await asyncio.wait({refining})
                next_s = loop.time()

    async def _lockstep_learning(self) -> None:
        """Lockstep: a relearning run whose shared-clock time is up is waited for, the clock
        standing, and its gait is walked from this cycle (see ``LOCKSTEP_LEARN_S``)."""
        due = self._lockstep_due
        if due is None or self.health.cycle < due:
            return
        task = self._learn_task
        if self.state is State.RELEARNING and task is not None and not task.done():
            await asyncio.wait({task})  # its done callbacks (``then``) run before this wakes
        self._lockstep_due = None
        resume, self._lockstep_resume = self._lockstep_resume, None
        if resume is not None:
            resume()

    def _since_start_s(self, t_s: float) -> float:
        """A time of ``now_s``'s clock as ``status`` and telemetry give times: seconds since the
        daemon started (ms resolution)."""
        return round(t_s - self._started_s, 3)

    def now_s(self) -> float:
        """The runtime's time: the event loop's clock, or in lockstep the cycles times the period
        (the clock the simulator shares)."""
        if self.settings.lockstep:
            return self._virtual_s
        return asyncio.get_running_loop().time()

    def _after_cycle(self, now_s: float) -> None:
        notifier = self.notifier
        if notifier is not None and notifier.watchdog_interval_s is not None:
            healthy = self.stats.overrun_streak < WATCHDOG_OVERRUN_STREAK
            if healthy and now_s - self._last_ping_s >= notifier.watchdog_interval_s:
                notifier.watchdog()
                self._last_ping_s = now_s
        hz = self.settings.telemetry_hz
        if self.publish is not None and hz > 0 and now_s - self._last_telemetry_s >= 1.0 / hz:
            self._last_telemetry_s = now_s
            self.publish(self.telemetry())
        self._summary_cycles += 1
        if now_s - self._last_summary_s >= self.settings.summary_interval_s:
            loop_stats = self.stats.as_dict()
            log.info(
                "loop",
                state=self.state.value,
                cycles=self._summary_cycles,
                step=self.steps_done,
                odometry_mm=round(self.odometer.distance_mm, 1),
                cycle_p99_ms=loop_stats["cycle_p99_ms"],
                overruns=loop_stats["overruns"],
                timeouts=self.bus.counters.timeouts,
                bus_lost_s=None
                if self.bus_lost_since_s is None
                else round(self.now_s() - self.bus_lost_since_s, 1),
            )
            if notifier is not None:
                text = (
                    f"{self.state.value}, {self.odometer.distance_mm:.0f} mm, "
                    f"cycle p99 {loop_stats['cycle_p99_ms']:.1f} ms"
                )
                if self.bus_lost_since_s is not None:
                    text = f"{self._bus_lost_text(self.now_s())}; {text}"
                notifier.status(text)
            self._last_summary_s = now_s
            self._summary_cycles = 0

    async def _cycle(self, now_s: float) -> None:
        goals = None
        if self.torque_on and self.goal_angles is not None:
            goals = self.servo_map.goals_deg(self.goal_angles, self.working)
        if goals:
            await self.bus.write_goals(goals)
        ids = self.servo_map.all_ids
        whole = -1  # the servo read whole this cycle (temperature, voltage), in place of its read
        every = self.settings.full_read_every
        if every > 0 and self.stats.cycles % every == 0:
            whole = ids[self._full_cursor % len(ids)]
            self._full_cursor += 1
        health = self.health
        probe = -1  # a failed segment's servos are read only now and then (each read of a dead
        # servo waits out its timeouts and retries, which would stretch every cycle)
        failed_ids = [sid for k in health.failures for sid in self.servo_map.ids[k]]
        if failed_ids and self.stats.cycles % FAILED_PROBE_EVERY == 0:
            probe = failed_ids[(self.stats.cycles // FAILED_PROBE_EVERY) % len(failed_ids)]
        asked = answered = 0
        for sid in ids:
            if sid != probe and sid in failed_ids:
                continue
            asked += 1
            plan = self.full_plan if sid == whole else self.plan
            # no retries for a servo that did not answer last time either: a dead servo's
            # timeouts would otherwise stretch each cycle before the verdict by ~20 ms a servo
            quick = sid == probe or self._reading_of[sid].missed > 0
            result = await self.bus.transact(plan.request(sid), 0 if quick else None)
            reply = result.reply
            if reply is not None:
                answered += 1
                self._reading_of[sid].update(reply.fields(), int(reply.status))
                health.observe_read(sid, OK, int(reply.status))
            else:
                self._reading_of[sid].update(None)
                health.observe_read(sid, MISS if result.error == "timeout" else CORRUPT)
        if asked > 1 and answered == 0:
            self._line_silent()  # raises BusLostError once it has lasted
            return  # a cycle that says nothing of the servos: they hold their goals
        self._silent_cycles = 0
        for segment in self.segments:
            segment.refresh(self.servo_map)
        angles = [seg.angle_deg for seg in self.segments]
        grips = [seg.gripping for seg in self.segments]
        self.odometer.update(angles, [seg.current_ma for seg in self.segments], grips)
        phases = self.executor.phases
        stepping = self.state is State.WALKING and len(phases) == self.n_segments
        pressing = [stepping and phase == Phase.GRIPPED.value for phase in phases] or [
            False
        ] * self.n_segments
        commanded = self.goal_angles if self.torque_on else None
        # a failure's at_s, like every time in status: seconds since the daemon started
        self._pending_failures += health.end_cycle(
            self.segments, commanded, pressing, self._since_start_s(now_s)
        )
        self._advance(now_s, angles, grips)
        if self._step_faults_due:  # a step began that faults wait for: they go in before its goals
            await self._forward_step_faults()
        if self._pending_failures:
            failures, self._pending_failures = self._pending_failures, []
            await self._react(failures)

    def _advance(self, now_s: float, angles: list[float], grips: list[bool]) -> None:
        """The state machine's per-cycle work: steps of the gait, or relaxing."""
        executor = self.executor
        if self.state is State.WALKING and self.gait is not None:
            if executor.done:
                if executor.timed_out:
                    self.stats.step_timeouts += 1
                    log.warning("step_timeout", step=self.steps_done, phases=executor.phases)
                    executor.timed_out = False
                finished = self._walk_steps_started > 0
                if finished:
                    self._pending_failures += self.health.end_step(
                        self.segments,
                        executor.grip_targets,
                        [phase == Phase.GRIPPED.value for phase in executor.phases],
                        self.odometer.contact_deg,
                    )
                    self.steps_done += 1
                    self.step_end_cycles.append(self.health.cycle)
                    if self.steps_left is not None:
                        self.steps_left -= 1
                    self._step_measured(now_s)
                if self._stop_after_step or (self.steps_left is not None and self.steps_left <= 0):
                    self._enter_holding()
                    return
                refiner = self.refiner
                if refiner is not None and refiner.gait is self.gait:
                    targets = refiner.next_step()
                else:
                    targets = self.gait.steps[self.step_index % len(self.gait.steps)]
                self.step_index = (self.step_index + 1) % len(self.gait.steps)
                self._step_mark = (now_s, self.odometer.distance_mm)
                executor.start(targets, now_s, angles, grips)
                self._walk_steps_started += 1
                if self.step_faults:
                    self._step_began()
            self.goal_angles = executor.update(now_s, angles, grips)
        elif self._relaxing:
            executor.update(now_s, angles, grips)
            if executor.done:
                self._relaxing = False
                log.info("relaxed")

    async def _react(self, failures: list[Failure]) -> None:
        """A segment failed: make it passive, then relearn over the rest, or stop (ranked)."""
        mode = (
            proto.TorqueMode.BRAKE
            if self.settings.failed_segment_mode == "brake"
            else proto.TorqueMode.OFF
        )
        for failure in failures:
            record = failure.as_dict() | {"state": self.state.value}
            self.failure_log.append(record)
            log.error("segment_failed", **record)
            await self.bus.write_register(
                self.servo_map.ids[failure.segment], "torque_enable", int(mode)
            )
        self.working = tuple(k for k in range(self.n_segments) if not self.health.failed(k))
        self.executor.active = self.working
        if len(self.working) < MIN_WORKING_SEGMENTS:
            self.state = State.IMMOBILE
            failed = ", ".join(
                f"{k} ({self.health.failures[k].kind})" for k in sorted(self.health.failures)
            )
            self.reason = (
                f"only {len(self.working)} segments work ({', '.join(map(str, self.working))}); "
                f"peristalsis needs {MIN_WORKING_SEGMENTS}. Failed: {failed}"
            )
            self._cancel_learning()
            self._stop_refining()
            log.error("immobile", reason=self.reason)
            if self.notifier is not None:
                self.notifier.status(f"immobile: {self.reason}")
            return
        if self.state in (State.WALKING, State.HOLDING, State.RELEARNING):
            if self.state is not State.RELEARNING:
                self._resume_walking = self.state is State.WALKING
            self._stop_after_step = False
            await self._relearn()

    async def _relearn(self) -> None:
        """Walk on over the working segments: a stored gait at once, else learn one."""
        name = gait_name(self.working)
        warm = self._warm_start()
        self._stop_refining()
        self._cancel_learning()
        if name in self.gaits:
            self._resume(name, "refined" if name in self._refined_gaits else "stored")
            return
        if not self.settings.relearn.enabled:
            self.state = State.HOLDING
            self.reason = "a segment failed and relearning is off (relearn.enabled)"
            return
        self.state = State.RELEARNING
        self._light_hold()
        self.reason = f"learning a gait over segments {', '.join(map(str, self.working))}"
        trials, steps = relearn_budget(len(self.working), warm is not None)
        trials = self.settings.relearn.trials or trials
        steps = self.settings.relearn.steps or steps
        working = self.working

        def finished(job: LearnJob) -> None:
            if self.state is not State.RELEARNING or self.working != working:
                return  # stopped, or another failure started another run
            if job.gait is not None and job.result is not None:
                self._resume(job.gait.name, *relearned(job))
            else:
                self.state = State.HOLDING
                self.reason = job.message

        def then(job: LearnJob) -> None:
            due = self._lockstep_due
            if self.settings.lockstep and due is not None and self.health.cycle < due:
                self._lockstep_resume = lambda: finished(job)  # at the cycle due
            else:
                finished(job)

        # lockstep: the run takes LOCKSTEP_LEARN_S of the shared clock, whatever its wall time
        self._lockstep_due = self.health.cycle + math.ceil(LOCKSTEP_LEARN_S / self.period_s)
        self._lockstep_resume = None
        self._start_learning(
            LearnJob(working, trials, steps, self.settings.relearn.budget_s, warm), True, then
        )
        log.warning(
            "relearning",
            working=list(working),
            trials=trials,
            steps=steps,
            warm_start=None if warm is None else warm.gait_name,
        )

    def _warm_start(self) -> WarmStart | None:
        """What a relearning run starts from: the gait walked before this failure, and its
        policy file when it was learned (None: relearn.warm_start is off, or no gait yet)."""
        if not self.settings.relearn.warm_start or self.gait is None or self.gait_name is None:
            return None
        mask = self.gait_name.removeprefix("refined-").removeprefix("learned-")
        policy = None
        if mask != self.gait_name and mask.isdigit():  # a learned (or refined) gait: its tables
            path = self.settings.state_dir / f"learned-{mask}.npz"
            policy = str(path) if path.is_file() else None  # a stat, not worth a thread
        return WarmStart(self.gait_name, self.gait.steps, policy)

    def _start_learning(
        self, job: LearnJob, keep_best: bool, then: Callable[[LearnJob], None] | None = None
    ) -> None:
        """Run ``job`` in its worker; its gait joins the known ones, then ``then(job)``."""
        self.learn_job = job

        def finished(task: asyncio.Task[LearnJob]) -> None:
            if task.cancelled():
                return
            if job.gait is not None:
                self.gaits[job.gait.name] = job.gait
            if then is not None:
                then(job)

        self._learn_task = asyncio.create_task(
            run_learn_job(job, self.settings.params, self.settings.state_dir, keep_best=keep_best),
            name="learn",
        )
        self._learn_task.add_done_callback(finished)

    def _cancel_learning(self) -> None:
        if self._learn_task is not None and not self._learn_task.done():
            self._learn_task.cancel()
            if self.learn_job is not None:
                self.learn_job.state = "cancelled"

    def _resume(self, name: str, kept: str, learned: dict[str, Any] | None = None) -> None:
        """Walk (or hold) on ``name``: ``kept`` says what it is (``learned``: the relearning
        run's own gait; ``reference``: a reference gait that run found faster; ``stored``: a
        gait learned before, from the state directory; ``refined``: one that online
        refinement wrote there); ``learned``: the relearning run's figures."""
        self.gait = self.gaits[name]
        self.gait_name = name
        self.step_index = 0
        self.executor.done = True
        self._walk_steps_started = 0
        self.reason = None
        self.state = State.WALKING if self._resume_walking else State.HOLDING
        if self.state is State.WALKING:
            self._walk_started = (self.now_s(), self.odometer.distance_mm)
        record = {
            "gait": name,
            "kept": kept,
            "working_segments": list(self.working),
            "at_s": self._since_start_s(self.now_s()),
            "cycle": self.health.cycle,
        } | (learned or {})
        self.resumes.append(record)
        log.warning("resumed", **record)
        self._start_refining()

    # ------------------------------------------------------------------------- refinement

    def _start_refining(self) -> None:
        """Keep learning the resumed gait from measured steps (``controller.daemon.refine``). The
        tables are read from the gait's file in a thread; the gait is walked meanwhile."""
        self._stop_refining()
        gait, working = self.gait, self.working
        if not self.settings.refine.enabled or gait is None:
            return
        path = self.settings.state_dir / f"{gait_name(working)}.npz"

        async def attach() -> None:
            try:
                refiner = await asyncio.to_thread(self._make_refiner, path, gait, working)
            except Exception as exc:  # no tables for this gait: it is walked as it is
                self.refine_error = f"{path.name}: {exc}"
                log.info("refine_unavailable", gait=gait.name, error=self.refine_error)
                return
            if self.gait is gait and self.working == working:
                self.refiner = refiner
                self.refine_error = None
                log.info("refining", gait=gait.name, working=list(working))

        self._refine_task = asyncio.create_task(attach(), name="refine-load")

    def _make_refiner(self, path: Path, gait: Gait, working: tuple[int, ...]) -> Refiner:
        from learning.store import load  # noqa: PLC0415 - numpy-heavy, loaded when needed

        stored = load(path)
        tables = stored.factored_tables()
        if stored.working != working:
            raise ValueError(f"learned for segments {list(stored.working)}")
        refiner = Refiner(
            self.settings.params,
            working,
            gait,
            tables,
            self.settings.refine,
            seed=len(self.resumes),
            references=(two_motion_gait(len(working)), regressive_wave(len(working))),
        )
        refiner.config = stored.config
        return refiner

    def _stop_refining(self) -> None:
        if self._refine_task is not None and not self._refine_task.done():
            self._refine_task.cancel()
        self._refine_task = None
        self.refiner = None

    def _step_measured(self, now_s: float) -> None:
        """A step ended: the refiner learns from what the odometer measured over it."""
        refiner, mark = self.refiner, self._step_mark
        if refiner is None or mark is None or refiner.gait is not self.gait:
            return
        switch = refiner.measured(self.odometer.distance_mm - mark[1], now_s - mark[0])
        if switch is None:
            return
        self.gait = refiner.gait
        self.gait_name = refiner.gait.name
        self.gaits[refiner.gait.name] = refiner.gait
        self.step_index = 0
        record = switch | {"at_s": self._since_start_s(now_s), "cycle": self.health.cycle}
        self.refinements.append(record)
        log.warning("gait_refined", **{k: v for k, v in record.items() if k != "steps_deg"})
        if self.settings.refine.save:
            self._save_task = asyncio.create_task(self._save_refined(refiner), name="refine-save")

    async def _save_refined(self, refiner: Refiner) -> None:
        """Save the refined tables, walking the gait switched to, as the working set's gait."""
        from learning.runs import TrainConfig, TrainResult  # noqa: PLC0415
        from learning.store import save_result  # noqa: PLC0415

        arrays = refiner.arrays()
        cycle = list(refiner.cycle)
        path = self.settings.state_dir / f"{gait_name(refiner.mdp.working)}.npz"
        result = TrainResult(
            config=refiner.config or TrainConfig(algorithm="actor-critic-factored"),
            arrays=arrays,
            trial_rewards=np.zeros(0),
            greedy_cycle=cycle,
            greedy_path=cycle,
            wall_s=0.0,
            table_bytes=int(sum(a.nbytes for a in arrays.values())),
            extra={"refined": refiner.switches[-1]},
        )
        try:
            await asyncio.to_thread(save_result, path, refiner.mdp, result)
            log.info("refined_gait_saved", file=str(path))
        except OSError as exc:
            log.error("refined_gait_not_saved", file=str(path), error=str(exc))

    def _light_hold(self) -> None:
        """Hold with a light grip while waiting: a press at stall current for minutes would
        overheat the servos (the simulator's thermal model cuts them out in about four)."""
        if self.goal_angles is None:
            return
        for k in self.working:
            segment = self.segments[k]
            if segment.gripping and not math.isnan(segment.angle_deg):
                self.goal_angles[k] = min(self.goal_angles[k], segment.angle_deg + HOLD_PRESS_DEG)

    def _enter_holding(self) -> None:
        self._light_hold()
        self.state = State.HOLDING
        self._stop_after_step = False
        self.steps_left = None
        log.info("holding", steps=self.steps_done, odometry_mm=round(self.odometer.distance_mm, 1))

    async def shutdown(self) -> None:
        """The safe stop at SIGTERM: hold by gripping (torque stays on) or relax, per config."""
        self._stop_refining()
        if self._save_task is not None and not self._save_task.done():
            with contextlib.suppress(Exception):  # a refined gait being saved is finished
                await asyncio.wait_for(self._save_task, 10.0)
        if self._learn_task is not None and not self._learn_task.done():
            self._learn_task.cancel()  # the worker is killed; nothing half-written is kept
            with contextlib.suppress(asyncio.CancelledError):
                await self._learn_task
        await self._stop_reopening()
        if self.bus_lost_since_s is not None:
            log.warning("shutdown_while_bus_lost", hint="the servos keep their last goals")
        elif self.settings.on_shutdown == "relax" or self.state is State.ESTOP:
            try:
                await self._torque_off()
            except BusLostError as exc:
                log.error("shutdown_without_bus", error=str(exc))
        # "hold": the servos keep their last goals with torque on; the robot stays gripping.
        log.info("shutdown", mode=self.settings.on_shutdown, state=self.state.value)

    async def _torque_off(self) -> None:
        await self.bus.write_register(
            self.servo_map.all_ids, "torque_enable", int(proto.TorqueMode.OFF)
        )
        self.torque_on = False

    async def _torque_on(self) -> None:
        # hold where the servos are now, so that torque on does not jump
        self.goal_angles = [
            REST_DEG if math.isnan(seg.angle_deg) else seg.angle_deg for seg in self.segments
        ]
        await self.bus.write_goals(self.servo_map.goals_deg(self.goal_angles, self.working))
        await self.bus.write_register(
            self.servo_map.all_ids, "torque_enable", int(proto.TorqueMode.ON)
        )
        self.torque_on = True

    # ------------------------------------------------------------------------- the bus lost

    #: Commands that need the servos: refused while the bus is lost (estop is remembered).
    BUS_COMMANDS = ("walk", "relax", "estop", "health")

    @property
    def bus_lost(self) -> bool:
        """True from a failure of the bus's port until the servos are taken over again."""
        return self.bus_lost_since_s is not None

    async def _period(self, now_s: float) -> None:
        """One period's work: a control cycle while the bus is up; while it is lost, the
        reconnection (nothing is sent: the servos hold their last goals with torque on)."""
        if self.bus_lost_since_s is not None:
            await self._while_bus_lost(now_s)
            return
        try:
            await self._cycle(now_s)
        except BusLostError as exc:
            self._lose_bus(exc, now_s)

    def _line_silent(self) -> None:
        """A cycle in which no servo answered: not judged (nobody's misses count); after
        ``health.dead_missed_cycles`` of them in a row, the bus is lost."""
        self.health.discard_cycle()
        self._silent_cycles += 1
        cycles = self.settings.health.dead_missed_cycles
        if self._silent_cycles >= cycles:
            self._silent_cycles = 0
            raise BusLostError(
                f"no servo has answered for {cycles} cycles: the line is cut past the adapter, "
                "or the servos have no power"
            )

    def _lose_bus(self, exc: BusLostError, now_s: float) -> None:
        """The port failed: hold (walking pauses), report once, reopen it every interval."""
        self.health.discard_cycle()  # the reads the loss cut short say nothing of the servos
        self.bus_lost_since_s = now_s
        self.bus_lost_error = self.bus.lost_error or str(exc)
        self.bus_losses += 1
        self.bus_reconnect_attempts = 0
        self._reconnect_error = None
        self._next_reconnect_s = now_s + self.settings.reconnect_interval_s
        state = self.state
        self._pause_for_bus()
        log.error(
            "bus_lost",
            port=self.bus.transport.name,
            error=self.bus_lost_error,
            state=state.value,
            reconnect_interval_s=self.settings.reconnect_interval_s,
            lost_exit_s=self.settings.lost_exit_s,
        )
        if self.notifier is not None:
            self.notifier.status(f"{self._bus_lost_text(now_s)}; {self.state.value}")

    def _pause_for_bus(self) -> None:
        """Walking waits for the bus: the robot holds (the user walks again once it is back)."""
        if self.state is State.WALKING:  # also a gait that relearning resumed meanwhile
            self._enter_holding()
        self._relaxing = False
        self._stop_after_step = False

    async def _while_bus_lost(self, now_s: float) -> None:
        """A period without the bus: reopen the port every interval, in a worker thread so that
        the loop keeps its period; once it opens, take the servos over as at start."""
        self._pause_for_bus()
        since = self.bus_lost_since_s
        assert since is not None
        reopening = self._reopening
        if reopening is not None and reopening.done():
            self._reopening = None
            error = None if reopening.cancelled() else reopening.exception()
            if error is None and not reopening.cancelled():
                if await self._take_over_again(now_s, since):
                    return
            elif isinstance(error, BusLostError):
                self._reconnect_error = str(error)
                log.debug(
                    "bus_reopen_failed", error=str(error), attempt=self.bus_reconnect_attempts
                )
            elif error is not None:
                raise error  # not the port: a bug, which must not pass for a lost bus
        lost_for_s = now_s - since
        exit_s = self.settings.lost_exit_s
        if exit_s > 0 and lost_for_s >= exit_s:
            await self._stop_reopening()
            log.error("bus_lost_giving_up", lost_s=round(lost_for_s, 3), lost_exit_s=exit_s)
            raise BusLostError(
                f"the bus on {self.bus.transport.name} has been lost for {lost_for_s:.1f} s "
                f"(bus.lost_exit_s is {exit_s:g} s): {self.bus_lost_error}; "
                f"{self.bus_reconnect_attempts} attempts to reconnect failed, the last: "
                f"{self._reconnect_error}. Check the adapter, its cable and the servo power; "
                "systemd restarts wormd"
            )
        if self._reopening is None and now_s >= self._next_reconnect_s:
            self.bus_reconnect_attempts += 1
            self._next_reconnect_s = now_s + self.settings.reconnect_interval_s
            if self.bus.lost:
                self._reopening = asyncio.create_task(self.bus.reopen(), name="bus-reopen")
            else:  # the port is open, but no servo answered on it last time: ask again
                await self._take_over_again(now_s, since)

    async def _stop_reopening(self) -> None:
        """Cancel a reopening in flight (a port it opens after all is closed, see Bus.reopen)."""
        reopening, self._reopening = self._reopening, None
        if reopening is not None and not reopening.done():
            reopening.cancel()
            with contextlib.suppress(asyncio.CancelledError, BusLostError):
                await reopening

    async def _take_over_again(self, now_s: float, since_s: float) -> bool:
        """The port is open again: if servos answer on it, torque (on, unless an estop came
        meanwhile), read every servo whole, goals = the angles read. False if no servo answers
        or the port failed again at once: the bus is still lost."""
        estop = self._estop_pending or not self.torque_on
        previous = self.goal_angles
        try:
            if not await self._a_servo_answers():
                self._reconnect_error = (
                    f"{self.bus.transport.name} is open again but no servo answers on it (servo "
                    "power off? another device on that port?)"
                )
                log.debug("bus_reopened_but_silent", attempt=self.bus_reconnect_attempts)
                return False
            await self._take_over(proto.TorqueMode.OFF if estop else proto.TorqueMode.ON)
        except BusLostError as exc:
            self._reconnect_error = str(exc)
            log.warning("bus_take_over_failed", error=str(exc), attempt=self.bus_reconnect_attempts)
            return False
        self._estop_pending = False
        self.health.bus_restored()
        self._keep_pressing(previous)
        # a failure judged in the cycle the loss cut short, before it was reacted to
        self._pending_failures += [
            f for k, f in sorted(self.health.failures.items()) if k in self.working
        ]
        self.bus_lost_since_s = None
        self.bus_lost_error = None
        self.bus_reconnects += 1
        lost_for_s = now_s - since_s
        log.warning(
            "bus_restored",
            port=self.bus.transport.name,
            lost_s=round(lost_for_s, 3),
            attempts=self.bus_reconnect_attempts,
            reconnects=self.bus_reconnects,
            state=self.state.value,
            torque="off" if estop else "on",
        )
        if self.notifier is not None:
            self.notifier.status(f"bus restored after {lost_for_s:.1f} s; {self.state.value}")
        return True

    async def _a_servo_answers(self) -> bool:
        """One servo of each segment, working ones first, asked once until one answers: a port
        that opens is the bus again only if servos answer on it (before any torque is sent to
        it; silent servos would otherwise all be judged dead in a few cycles)."""
        order = [*self.working, *(k for k in range(self.n_segments) if k not in self.working)]
        for k in order:
            request = self.full_plan.request(self.servo_map.ids[k][0])
            if (await self.bus.transact(request, 0)).ok:
                return True
        return False

    def _keep_pressing(self, previous: list[float] | None) -> None:
        """After a take-over the goals are the angles read; a segment still gripping keeps a
        light press (up to HOLD_PRESS_DEG beyond its angle, never beyond its goal before the
        loss): a goal at the angle read would take the press off the wall, and the grip."""
        if previous is None or self.goal_angles is None or not self.torque_on:
            return
        for k in self.working:
            segment = self.segments[k]
            if segment.gripping and not math.isnan(segment.angle_deg):
                press = min(previous[k], segment.angle_deg + HOLD_PRESS_DEG)
                self.goal_angles[k] = max(self.goal_angles[k], press)

    def _bus_lost_text(self, now_s: float) -> str:
        since = self.bus_lost_since_s
        lost_for_s = 0.0 if since is None else now_s - since
        error = self.bus_lost_error or self.bus.lost_error  # or the loop has yet to see it
        return (
            f"bus lost for {lost_for_s:.0f} s ({error}): the servos hold their "
            f"last goals; reopening {self.bus.transport.name} every "
            f"{self.settings.reconnect_interval_s:g} s"
        )

    def _bus_refusal(self, cmd: str) -> CommandError:
        """The refusal of a command that needs the servos while the bus is lost; an estop is
        kept, and carried out (torque off) as soon as the bus is back."""
        lost = self._bus_lost_text(self.now_s())
        if cmd == "estop":
            self._estop_pending = True
            if self.state is not State.IMMOBILE:
                self.state = State.ESTOP
            self.executor.done = True
            log.warning("estop_while_bus_lost", servos=len(self.servo_map.all_ids))
            return CommandError(
                "refused",
                f"{lost}. Torque off cannot reach the servos now; it is sent the moment the bus "
                "is back (state estop). Cut the servo power if the robot must go limp at once",
            )
        return CommandError("refused", f"{lost}. {cmd} waits until the bus is back")

    # ------------------------------------------------------------------------- commands

    COMMANDS = ("status", "walk", "stop", "estop", "relax", "gaits", "learn", "fault", "health")

    async def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        handler = getattr(self, f"_cmd_{cmd}", None)
        if handler is None:
            raise CommandError("unknown_command", f"unknown command {cmd!r}")
        if self.bus_lost_since_s is not None and cmd in self.BUS_COMMANDS:
            raise self._bus_refusal(cmd)
        if cmd not in self.CLOCK_QUERIES:
            self._clock_released.set()
        try:
            result: Any = await handler(args)
        except BusLostError as exc:  # the port failed under the command; the loop reacts next
            raise self._bus_refusal(cmd) from exc
        return result

    @staticmethod
    def _check_args(args: Mapping[str, Any], allowed: Mapping[str, tuple[type, ...]]) -> None:
        for key, value in args.items():
            if key not in allowed:
                known = ", ".join(allowed) or "none"
                raise CommandError("bad_args", f"unknown argument {key!r} (arguments: {known})")
            types = allowed[key]
            if value is not None and (
                not isinstance(value, types) or (isinstance(value, bool) and bool not in types)
            ):
                names = " or ".join(t.__name__ for t in types)
                raise CommandError("bad_args", f"argument {key!r} must be {names}, got {value!r}")

    async def _cmd_status(self, args: dict[str, Any]) -> dict[str, Any]:
        self._check_args(args, {})
        return self.status()

    async def _cmd_gaits(self, args: dict[str, Any]) -> dict[str, Any]:
        self._check_args(args, {})
        return {
            "default": self.settings.default_gait,
            "gaits": [
                {"name": name, "steps": [list(step) for step in gait.steps]}
                for name, gait in self.gaits.items()
            ],
        }

    async def _cmd_walk(self, args: dict[str, Any]) -> dict[str, Any]:
        self._check_args(args, {"gait": (str,), "steps": (int,)})
        if self.state is State.IMMOBILE:
            raise CommandError("refused", f"the robot is immobile: {self.reason}")
        if self.state is State.RELEARNING:
            raise CommandError("refused", "a new gait is being learned; walk when it is done")
        steps = args.get("steps")
        if steps is not None and steps < 1:
            raise CommandError("bad_args", f"steps must be at least 1, got {steps}")
        if (
            args.get("gait") is None
            and len(self.working) < self.n_segments
            and gait_name(self.working) not in self.gaits
            and self.settings.relearn.enabled
        ):
            # segments failed while standing: a gait for the ones that work comes first
            if not self.torque_on:
                await self._torque_on()
            self._resume_walking = True
            self.steps_left = args.get("steps")
            await self._relearn()
            return {"state": self.state.value, "gait": None, "steps": args.get("steps")}
        default = gait_name(self.working) if len(self.working) < self.n_segments else None
        name = (
            args.get("gait")
            or (default if default in self.gaits else None)
            or self.gait_name
            or self.settings.default_gait
        )
        gait = self.gaits.get(name)
        if gait is None:
            known = ", ".join(sorted(self.gaits))
            raise CommandError("bad_args", f"unknown gait {name!r} (gaits: {known})")
        if not self.torque_on:
            await self._torque_on()
        if self.state is not State.WALKING or name != self.gait_name:
            self.gait = gait
            if name != self.gait_name:
                self.step_index = 0
            self.gait_name = name
            self.executor.done = True
            self._walk_steps_started = 0
            self._walk_started = (self.now_s(), self.odometer.distance_mm)
        self._relaxing = False
        self._stop_after_step = False
        self.steps_left = steps
        self.state = State.WALKING
        log.info("walk", gait=name, steps=steps)
        return {"state": self.state.value, "gait": name, "steps": steps}

    async def _cmd_stop(self, args: dict[str, Any]) -> dict[str, Any]:
        self._check_args(args, {})
        if self.state is State.WALKING:
            self._stop_after_step = True
            return {"state": "stopping", "detail": "finishing the step, then holding"}
        return {"state": self.state.value}

    async def _cmd_estop(self, args: dict[str, Any]) -> dict[str, Any]:
        self._check_args(args, {})
        await self._torque_off()
        if self.state is not State.IMMOBILE:
            self.state = State.ESTOP
        self._relaxing = False
        self._stop_after_step = False
        self.executor.done = True
        log.warning("estop", servos=len(self.servo_map.all_ids))
        return {"state": self.state.value, "torque": "off"}

    async def _cmd_relax(self, args: dict[str, Any]) -> dict[str, Any]:
        self._check_args(args, {})
        if not self.torque_on:
            await self._torque_on()
        angles = [seg.angle_deg for seg in self.segments]
        grips = [False] * self.n_segments
        now = self.now_s()
        self.executor.start([REST_DEG] * self.n_segments, now, angles, grips)
        self.goal_angles = [REST_DEG] * self.n_segments
        self._relaxing = True
        if self.state is not State.IMMOBILE:
            self.state = State.IDLE
        self._stop_after_step = False
        return {"state": self.state.value, "detail": f"moving every segment to {REST_DEG} deg"}

    async def _cmd_health(self, args: dict[str, Any]) -> dict[str, Any]:
        """``{"action": "clear", ["segment": k]}``: unlatch failures (after a repair)."""
        self._check_args(args, {"action": (str,), "segment": (int,)})
        if args.get("action") != "clear":
            raise CommandError("bad_args", f"action must be 'clear', got {args.get('action')!r}")
        segment = args.get("segment")
        if segment is not None and not 0 <= segment < self.n_segments:
            raise CommandError(
                "bad_args", f"segment must be 0..{self.n_segments - 1}, got {segment}"
            )
        cleared = self.health.clear(segment)
        if cleared:
            await self.bus.write_register(
                [sid for k in cleared for sid in self.servo_map.ids[k]],
                "torque_enable",
                int(proto.TorqueMode.ON if self.torque_on else proto.TorqueMode.OFF),
            )
            self.working = tuple(k for k in range(self.n_segments) if not self.health.failed(k))
            self.executor.active = self.working
            if self.state is State.IMMOBILE and len(self.working) >= MIN_WORKING_SEGMENTS:
                self.state = State.HOLDING
                self.reason = None
            log.warning("failures_cleared", segments=cleared)
        return {"cleared": cleared, "working_segments": list(self.working)}

    async def _cmd_learn(self, args: dict[str, Any]) -> dict[str, Any]:
        """Learn a gait over the working segments in a worker process (see
        controller.daemon.learn)."""
        self._check_args(args, {"budget_s": (int, float), "trials": (int,), "steps": (int,)})
        if self.learn_job is not None and self.learn_job.state == "running":
            raise CommandError("refused", "a gait is being learned already; see status")
        if len(self.working) < MIN_WORKING_SEGMENTS:
            raise CommandError(
                "refused",
                f"{len(self.working)} working segments cannot crawl: peristalsis needs "
                f"{MIN_WORKING_SEGMENTS}",
            )
        budget = float(args.get("budget_s", DEFAULT_BUDGET_S))
        trials = args.get("trials", DEFAULT_TRIALS)
        steps = args.get("steps", DEFAULT_STEPS)
        if not budget > 0 or trials < 1 or steps < 1:
            raise CommandError("bad_args", "budget_s must be positive, trials and steps at least 1")
        job = LearnJob(self.working, trials, steps, budget)
        self._start_learning(job, keep_best=False)
        log.info("learn", working=list(self.working), trials=trials, budget_s=budget)
        return job.as_dict()

    async def _cmd_fault(self, args: dict[str, Any]) -> dict[str, Any]:
        """Inject or clear a simulated fault (the simulator only; see ``sim.faults``).

        Through the runtime's fault injector: the in-process simulator's (``bus.port:
        sim://...``), or the control socket of a separate one (``sim.control_socket``: ``wormsim
        --pty --control PATH``). With ``at_step`` the fault waits until the loop begins that gait
        step (``status`` ``gait.step`` counts them; 0 is the first step walked): see
        :meth:`_step_began`. With ``duration_s`` the simulator clears it that long after it took
        effect, on its own clock.
        """
        injector = self.injector
        if injector is None:
            raise CommandError(
                "not_sim",
                "fault injection works only on the simulated robot (bus.port sim://, or "
                "sim.control_socket for a wormsim --pty --control)",
            )
        allowed: dict[str, tuple[type, ...]] = {
            "action": (str,),
            "servo": (int,),
            "segment": (int,),
            "kind": (str,),
            "duration_s": (int, float),
            "at_step": (int,),
        }
        allowed |= dict.fromkeys(injector.parameters, (int, float))
        self._check_args(args, allowed)
        action = args.get("action")
        servo, segment = args.get("servo"), args.get("segment")
        if action == "clear":
            try:
                count = await injector.clear(servo, segment)
            except ValueError as exc:
                raise CommandError("bad_args", str(exc)) from None
            except WormdError as exc:
                raise CommandError("sim_unreachable", str(exc)) from None
            count += self._drop_step_faults(servo, segment)
            log.info("faults_cleared", servo=servo, segment=segment, count=count)
            return {"cleared": count}
        if action != "inject":
            raise CommandError("bad_args", f"action must be 'inject' or 'clear', got {action!r}")
        duration = args.get("duration_s")
        try:
            fault = injector.parse(args, self.n_segments, self.servo_map.all_ids)
        except ValueError as exc:
            raise CommandError("bad_args", str(exc)) from None
        at_step = args.get("at_step")
        if at_step is not None:
            if at_step < 0:
                raise CommandError("bad_args", f"at_step must be >= 0, got {at_step}")
            # the step the loop begins next: steps_done, unless that one is under way
            under_way = self.state is State.WALKING and self._walk_steps_started > 0
            next_step = self.steps_done + (1 if under_way else 0)
            if at_step < next_step:
                raise CommandError(
                    "bad_args",
                    f"at_step {at_step} has begun already (the next step is {next_step})",
                )
            self.step_faults.append(StepFault(at_step, fault))
            log.warning("fault_pending", fault=fault.describe(), at_step=at_step)
            return {"pending": fault.describe(), "at_step": at_step, "duration_s": duration}
        try:
            await injector.inject(fault)
        except ValueError as exc:
            raise CommandError("bad_args", str(exc)) from None
        except WormdError as exc:
            raise CommandError("sim_unreachable", str(exc)) from None
        log.warning("fault_injected", fault=fault.describe(), duration_s=duration)
        return {"injected": fault.describe(), "duration_s": duration}

    def _step_began(self) -> None:
        """Gait step ``steps_done`` begins (in ``_advance``): the faults waiting for it take
        effect now. They go to the injector before this cycle ends (``_forward_step_faults``),
        so before the step's first goal packet, which in lockstep is also before the
        simulator's clock moves on; to a separate simulator they are "forwarding" until it
        acknowledges them."""
        assert self.injector is not None  # step faults are made by the fault command only
        for pending in self.step_faults:
            if pending.state != "pending" or pending.at_step > self.steps_done:
                continue
            pending.cycle = self.health.cycle
            if self.injector.forwards:
                pending.state = "forwarding"
            self._step_faults_due.append(pending)

    async def _forward_step_faults(self) -> None:
        """Inject the faults of the step that began, waiting for each (a separate simulator's
        acknowledgement); one that cannot be injected is reported (status, log), never fatal."""
        injector = self.injector
        assert injector is not None
        due, self._step_faults_due = self._step_faults_due, []
        for pending in due:
            if pending.state == "cleared":  # cleared while an earlier one was on its way
                continue
            try:
                at_s = await injector.inject(pending.fault)
            except (ValueError, WormdError) as exc:
                pending.state, pending.error = "failed", str(exc)
                if injector.forwards:
                    log.error("step_fault_not_forwarded", **pending.as_dict())
                else:
                    log.warning("step_fault", step=pending.at_step, **pending.as_dict())
                continue
            pending.state = "injected"
            pending.sim_at_s = float(at_s) if at_s is not None else None
            log.warning("step_fault", step=pending.at_step, **pending.as_dict())

    def _drop_step_faults(self, servo: int | None, segment: int | None) -> int:
        """Drop the waiting step faults that a clear of ``servo`` or ``segment`` (or of
        everything, with neither) covers, as the simulator's clear does; returns how many."""
        ids = self.servo_map.ids
        home = next((k for k, members in enumerate(ids) if servo in members), None)
        members = ids[segment] if segment is not None and 0 <= segment < len(ids) else ()
        count = 0
        for pending in self.step_faults:
            if pending.state not in ("pending", "forwarding"):
                continue
            fault = pending.fault
            if servo is not None:
                hit = fault.servo == servo or (home is not None and fault.segment == home)
            elif segment is not None:
                hit = fault.segment == segment or fault.servo in members
            else:
                hit = True
            if hit:
                pending.state = "cleared"
                count += 1
        return count

    # ------------------------------------------------------------------------- reports

    def speed_mm_per_s(self) -> float | None:
        if self._walk_started is None or self.state is not State.WALKING:
            return None
        started_s, started_mm = self._walk_started
        elapsed = self.now_s() - started_s
        return (self.odometer.distance_mm - started_mm) / elapsed if elapsed > 0 else None

    def status(self) -> dict[str, Any]:
        segments = []
        for seg in self.segments:
            segments.append(
                {
                    "index": seg.index,
                    "health": self.health.health(seg.index)[0],
                    "reason": self.health.health(seg.index)[1],
                    "gripping": seg.gripping,
                    "angle_deg": None if math.isnan(seg.angle_deg) else round(seg.angle_deg, 2),
                    "current_ma": None if math.isnan(seg.current_ma) else round(seg.current_ma, 0),
                    "servos": [s.as_dict() for s in seg.servos],
                }
            )
        counters = self.bus.counters.as_dict() | self._bus_link()
        true_mm = self.injector.true_position_mm() if self.injector is not None else None
        sim = {"true_position_mm": round(true_mm, 2)} if true_mm is not None else None
        return {
            "state": self.state.value,
            "reason": self._reason_with_bus(),
            "segments": segments,
            "working_segments": list(self.working),
            "gait": None
            if self.gait_name is None
            else {
                "name": self.gait_name,
                "step": self.steps_done,
                "phase": self.step_index,
                "segment_phases": self.executor.phases,
            },
            "torque": "on" if self.torque_on else "off",
            "learning": None if self.learn_job is None else self.learn_job.as_dict(),
            "failures": self.failure_log,
            "step_end_cycles": list(self.step_end_cycles),
            "resumes": self.resumes,
            "refinement": None if self.refiner is None else self.refiner.as_dict(),
            "refinements": self.refinements,
            "refine_unavailable": self.refine_error,
            "step_faults": [f.as_dict() for f in self.step_faults],
            "gait_files_ignored": self.state_errors,
            "odometry_mm": round(self.odometer.distance_mm, 2),
            "speed_mm_per_s": self.speed_mm_per_s(),
            "sim": sim,
            "loop": self.stats.as_dict() | {"wire_time_ms": round(1000 * self.wire_time_s, 3)},
            "bus": counters,
        }

    def _bus_link(self) -> dict[str, Any]:
        """The line's state for ``status``: lost or not, since when (seconds since start, the
        clock of telemetry's ``t_s``), why, and the reconnections."""
        since = self.bus_lost_since_s
        lost = since is not None
        return {
            "port": self.bus.transport.name,
            "lost": lost,
            "lost_since_s": None if since is None else self._since_start_s(since),
            "lost_for_s": None if since is None else round(self.now_s() - since, 3),
            "lost_error": self.bus_lost_error,
            "reconnect_attempts": self.bus_reconnect_attempts if lost else 0,
            "reconnect_error": self._reconnect_error if lost else None,
            "reconnect_interval_s": self.settings.reconnect_interval_s,
            "losses": self.bus_losses,
            "reconnects": self.bus_reconnects,
        }

    def _reason_with_bus(self) -> str | None:
        """The state's reason, led by the lost bus while it is lost."""
        if self.bus_lost_since_s is None:
            return self.reason
        lost = self._bus_lost_text(self.now_s())
        return f"{lost}; {self.reason}" if self.reason else lost

    def telemetry(self) -> dict[str, Any]:
        event: dict[str, Any] = {
            "event": "telemetry",
            "t_s": self._since_start_s(self.now_s()),
            "state": self.state.value,
            "step": self.steps_done,
            "gait": self.gait_name,
            "odometry_mm": round(self.odometer.distance_mm, 2),
            "speed_mm_per_s": self.speed_mm_per_s(),
            "angles_deg": [
                None if math.isnan(s.angle_deg) else round(s.angle_deg, 1) for s in self.segments
            ],
            "gripping": [s.gripping for s in self.segments],
            "cycle_p99_ms": self.stats.cycle_p99_ms(),
            "overruns": self.stats.overruns,
            "bus_lost": self.bus_lost,
        }
        true_mm = self.injector.true_position_mm() if self.injector is not None else None
        if true_mm is not None:
            event["true_position_mm"] = round(true_mm, 2)
        return event
