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

Commands (the socket API; see ``controller.wormctl`` for their arguments) are served between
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

import structlog

from controller import protocol as proto
from controller.bus import Bus, ReadPlan
from controller.config import (
    Config,
    HealthConfig,
    RelearnConfig,
    control_period_s,
    cycle_wire_time_s,
    health_read_fields,
)
from controller.errors import ConfigError
from controller.gait import Phase, StepExecutor, StepSettings, builtin_gaits
from controller.health import CORRUPT, MISS, OK, Failure, HealthMonitor
from controller.learn import (
    DEFAULT_BUDGET_S,
    DEFAULT_STEPS,
    DEFAULT_TRIALS,
    LearnJob,
    gait_name,
    load_stored_gaits,
    relearn_budget,
    run_learn_job,
)
from controller.odometry import Odometer
from controller.paths import default_state_dir
from controller.sdnotify import Notifier
from controller.segments import ServoMap, make_segments
from controller.server import CommandError
from sim.gaits import Gait
from sim.kinematics import contact_angle_deg
from sim.params import RobotParams

log = structlog.get_logger(__name__)

#: Fewer working segments than this cannot crawl by peristalsis.
MIN_WORKING_SEGMENTS = 3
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


class State(enum.StrEnum):
    IDLE = "idle"
    WALKING = "walking"
    HOLDING = "holding"
    RELEARNING = "relearning"
    IMMOBILE = "immobile"
    ESTOP = "estop"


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


@dataclass(frozen=True)
class RuntimeSettings:
    """What the runtime needs from the config, in one flat record: build it with ``from_config``
    (the config's dataclasses hold every default; this record holds none of its own)."""

    params: RobotParams  # the onboard model: geometry, servo spec, the nominal course
    servo_map: ServoMap
    period_s: float  # the control period (``controller.config.control_period_s``)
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
            telemetry_hz=config.socket.telemetry_hz,
            lockstep=config.loop.clock == "lockstep",
            state_dir=Path(config.state_dir) if config.state_dir else default_state_dir(),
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
        sim_robot: Any = None,
        gaits: Mapping[str, Gait] | None = None,
    ) -> None:
        self.settings = settings
        self.bus = bus
        self.notifier = notifier
        self.publish = publish
        self.sim_robot = sim_robot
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
        stored, self.state_errors = load_stored_gaits(settings.state_dir, settings.params)
        self.gaits.update(stored)
        if settings.default_gait not in self.gaits:
            raise ConfigError(
                f"config key gait.default: unknown gait {settings.default_gait!r} "
                f"(gaits: {', '.join(sorted(self.gaits))})"
            )
        self.learn_job: LearnJob | None = None
        self._learn_task: asyncio.Task[LearnJob] | None = None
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
        self.ready = asyncio.Event()

    # ------------------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Torque on, read every servo whole, and hold the angles the robot has."""
        ids = self.servo_map.all_ids
        await self.bus.write_register(ids, "torque_enable", int(proto.TorqueMode.ON))
        self.torque_on = True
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
        self._started_s = self.now_s()

    def request_shutdown(self) -> None:
        self._stopping.set()

    async def run(self) -> None:
        """The control loop, until ``request_shutdown``."""
        loop = asyncio.get_running_loop()
        period = self.period_s
        next_s = loop.time()
        self._last_summary_s = next_s
        lockstep = self.settings.lockstep
        while not self._stopping.is_set():
            if lockstep:
                # no waiting for the wall clock: time is the cycle count (while a gait is being
                # learned the robot holds, and the shared clock runs on at the machine's pace)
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
            await self._cycle(self.now_s())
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
            )
            if notifier is not None:
                notifier.status(
                    f"{self.state.value}, {self.odometer.distance_mm:.0f} mm, "
                    f"cycle p99 {loop_stats['cycle_p99_ms']:.1f} ms"
                )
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
        for sid in ids:
            if sid != probe and sid in failed_ids:
                continue
            plan = self.full_plan if sid == whole else self.plan
            # no retries for a servo that did not answer last time either: a dead servo's
            # timeouts would otherwise stretch each cycle before the verdict by ~20 ms a servo
            quick = sid == probe or self._reading_of[sid].missed > 0
            result = await self.bus.transact(plan.request(sid), 0 if quick else None)
            reply = result.reply
            if reply is not None:
                self._reading_of[sid].update(reply.fields(), int(reply.status))
                health.observe_read(sid, OK, int(reply.status))
            else:
                self._reading_of[sid].update(None)
                health.observe_read(sid, MISS if result.error == "timeout" else CORRUPT)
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
        self._pending_failures += health.end_cycle(self.segments, commanded, pressing, now_s)
        self._advance(now_s, angles, grips)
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
                if self._stop_after_step or (self.steps_left is not None and self.steps_left <= 0):
                    self._enter_holding()
                    return
                targets = self.gait.steps[self.step_index % len(self.gait.steps)]
                self.step_index = (self.step_index + 1) % len(self.gait.steps)
                executor.start(targets, now_s, angles, grips)
                self._walk_steps_started += 1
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
        self._cancel_learning()
        if name in self.gaits:
            self._resume(name, "stored")
            return
        if not self.settings.relearn.enabled:
            self.state = State.HOLDING
            self.reason = "a segment failed and relearning is off (relearn.enabled)"
            return
        self.state = State.RELEARNING
        self._light_hold()
        self.reason = f"learning a gait over segments {', '.join(map(str, self.working))}"
        trials, steps = relearn_budget(len(self.working))
        trials = self.settings.relearn.trials or trials
        steps = self.settings.relearn.steps or steps
        working = self.working

        def finished(job: LearnJob) -> None:
            if self.state is not State.RELEARNING or self.working != working:
                return  # stopped, or another failure started another run
            if job.gait is not None:
                self._resume(job.gait.name, "learned")
            else:
                self.state = State.HOLDING
                self.reason = job.message

        self._start_learning(
            LearnJob(working, trials, steps, self.settings.relearn.budget_s), True, finished
        )
        log.warning("relearning", working=list(working), trials=trials, steps=steps)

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

    def _resume(self, name: str, source: str) -> None:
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
            "source": source,
            "working_segments": list(self.working),
            "at_s": round(self.now_s(), 3),
            "cycle": self.health.cycle,
        }
        self.resumes.append(record)
        log.warning("resumed", **record)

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
        if self._learn_task is not None and not self._learn_task.done():
            self._learn_task.cancel()  # the worker is killed; nothing half-written is kept
            with contextlib.suppress(asyncio.CancelledError):
                await self._learn_task
        if self.settings.on_shutdown == "relax" or self.state is State.ESTOP:
            await self._torque_off()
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

    # ------------------------------------------------------------------------- commands

    COMMANDS = ("status", "walk", "stop", "estop", "relax", "gaits", "learn", "fault", "health")

    async def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        handler = getattr(self, f"_cmd_{cmd}", None)
        if handler is None:
            raise CommandError("unknown_command", f"unknown command {cmd!r}")
        result: Any = await handler(args)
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
        """Learn a gait over the working segments in a worker process (see controller.learn)."""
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
        """Inject or clear a simulated fault (the simulator only; see ``sim.faults``)."""
        if self.sim_robot is None:
            raise CommandError(
                "not_sim", "fault injection works only on the simulated robot (bus.port sim://)"
            )
        from sim.faults import PARAMETER_OF, Fault, FaultKind  # noqa: PLC0415 - sim only

        parameters = sorted({name for name in PARAMETER_OF.values() if name is not None})
        allowed: dict[str, tuple[type, ...]] = {
            "action": (str,),
            "servo": (int,),
            "segment": (int,),
            "kind": (str,),
            "duration_s": (int, float),
        }
        allowed |= dict.fromkeys(parameters, (int, float))
        self._check_args(args, allowed)
        action = args.get("action")
        servo, segment = args.get("servo"), args.get("segment")
        if action == "clear":
            try:
                count = self.sim_robot.clear(servo_id=servo, segment=segment)
            except ValueError as exc:
                raise CommandError("bad_args", str(exc)) from None
            log.info("faults_cleared", servo=servo, segment=segment, count=count)
            return {"cleared": count}
        if action != "inject":
            raise CommandError("bad_args", f"action must be 'inject' or 'clear', got {action!r}")
        try:
            kind = FaultKind(str(args.get("kind")))
        except ValueError:
            known = ", ".join(k.value for k in FaultKind)
            raise CommandError(
                "bad_args", f"unknown fault kind {args.get('kind')!r} (kinds: {known})"
            ) from None
        wanted = PARAMETER_OF[kind]
        given = [name for name in parameters if name in args]
        if [name for name in given if name != wanted]:
            raise CommandError(
                "bad_args",
                f"a {kind.value} fault takes {wanted or 'no parameter'}, got {', '.join(given)}",
            )
        try:
            fault = Fault(
                kind=kind,
                servo=servo,
                segment=segment,
                value=None if wanted is None else args.get(wanted),
            )
            self.sim_robot.inject(fault)
        except ValueError as exc:
            raise CommandError("bad_args", str(exc)) from None
        duration = args.get("duration_s")
        if duration is not None:
            if not duration > 0:
                raise CommandError("bad_args", f"duration_s must be > 0, got {duration}")
            robot = self.sim_robot
            asyncio.get_running_loop().call_later(
                float(duration),
                lambda: robot.clear(servo_id=fault.servo, segment=fault.segment),
            )
        log.warning("fault_injected", fault=fault.describe(), duration_s=duration)
        return {"injected": fault.describe(), "duration_s": duration}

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
        counters = self.bus.counters.as_dict()
        sim = None
        if self.sim_robot is not None:
            sim = {"true_position_mm": round(self.sim_robot.true_position_mm, 2)}
        return {
            "state": self.state.value,
            "reason": self.reason,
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
            "gait_files_ignored": self.state_errors,
            "odometry_mm": round(self.odometer.distance_mm, 2),
            "speed_mm_per_s": self.speed_mm_per_s(),
            "sim": sim,
            "loop": self.stats.as_dict() | {"wire_time_ms": round(1000 * self.wire_time_s, 3)},
            "bus": counters,
        }

    def telemetry(self) -> dict[str, Any]:
        event: dict[str, Any] = {
            "event": "telemetry",
            "t_s": round(self.now_s() - self._started_s, 3),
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
        }
        if self.sim_robot is not None:
            event["true_position_mm"] = round(self.sim_robot.true_position_mm, 2)
        return event
