"""The runtime: the fixed-rate control loop, the robot's state machine and the step advance.

Every cycle (``loop.period_s``): one long packet with the goal of every driven servo, then the
reads of the read schedule (``controller.daemon.schedule``); the segments' angles, currents and
grips are updated from the replies, the odometer integrates the measured motion, and the gait
executor chooses the next goals. A cycle that ends after the next deadline is an overrun: the
loop skips ahead by whole periods rather than bursting to catch up. The watchdog is pinged only
from here, after a cycle that ended within WATCHDOG_MAX_LATENESS_S (or two periods, if longer)
of its deadline: it follows the loop's progress, so a loop that overruns but keeps cycling is
alive, and a stalled one (no cycle ends) stops the pings and systemd aborts and restarts it.

States: ``idle`` (torque on, holding the angles it has), ``walking`` (a gait), ``holding``
(stopped after finishing a step: the segments that grip keep gripping), ``estop`` (torque off on
every servo; it latches until ``arm``, across restarts too), ``immobile`` (fewer than three
working segments), ``relearning`` (walking is paused while a gait over the working segments is
learned).

The runtime keeps the loop, its clock, the state machine and the step advance; its collaborators
own the rest, each its own state:

- :class:`~controller.daemon.link.BusLink`: the bus lost (its port failed, or no servo answers
  at all), the reopening of the port in a worker thread, and the take-over once servos answer;
- :class:`~controller.daemon.schedule.ReadSchedule`: which servo is read each cycle, with which
  read plan and how many retries, and each outcome handed to health;
- :class:`~controller.daemon.relearn.RelearnSupervisor`: the known gaits, the relearning runs,
  online refinement of the gait walked, and the saving of refined tables;
- :class:`~controller.daemon.commands.CommandHandlers`: the socket commands and their argument
  checks, run between cycles (a command that switches torque writes it to the bus at once);
- :class:`~controller.daemon.faults.StepFaults`: the simulator's fault injector, if there is
  one, and the faults held for a gait step;
- :class:`~controller.daemon.latch.EstopLatch`: the estop latch, in memory and in the runtime
  directory's latch file, until ``arm``;
- :class:`~controller.daemon.torque.TorqueControl`: every torque write (on without a jump, never
  after an estop), and the servos a torque-on left off;
- :class:`~controller.daemon.profile_use.ProfileUse`: the profile the servos are driven by (its
  offsets, grip thresholds, curves and press bounds), or why there is none;
- :class:`~controller.daemon.report.Report`: status, telemetry and the periodic summary, built
  from a :class:`~controller.daemon.state.Snapshot` of the runtime.

Each takes its own settings from the config (:class:`~controller.daemon.config.Config`). Times
are seconds on the runtime's clock (:meth:`Runtime.now_s`: the event loop's, or in lockstep the
cycle count times the period); angles are segment degrees, tail first.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import structlog

from controller.bus.backends import FaultInjector
from controller.bus.bus import Bus
from controller.daemon.commands import COMMANDS, CommandHandlers
from controller.daemon.commissioning import Commissioning
from controller.daemon.config import Config, control_period_s, cycle_wire_time_s, health_read_fields
from controller.daemon.faults import StepFaults
from controller.daemon.latch import EstopLatch
from controller.daemon.learn import LearnJob, gait_name
from controller.daemon.linecheck import LineCheck
from controller.daemon.link import BusLink
from controller.daemon.paths import default_state_dir
from controller.daemon.profile_use import ProfileUse
from controller.daemon.relearn import RelearnSupervisor, relearned
from controller.daemon.report import STATS_WINDOW, LoopStats, Report
from controller.daemon.schedule import ReadSchedule
from controller.daemon.sdnotify import Notifier
from controller.daemon.state import LOGGER, REST_DEG, BoundedLog, Snapshot, State
from controller.daemon.torque import TorqueControl
from controller.robot.health import Failure, HealthMonitor
from controller.robot.odometry import Odometer
from controller.robot.profile import LineInfo, Profile
from controller.robot.segments import RobotConfig, ServoMap, make_segments
from controller.robot.stepper import Phase, StepExecutor, StepSettings, builtin_gaits
from wormcore import protocol as proto
from wormcore.errors import BusLostError, ConfigError
from wormcore.gaits import Gait
from wormcore.kinematics import contact_angle_deg
from wormcore.layout import MIN_WORKING_SEGMENTS
from wormcore.params import RobotParams

__all__ = ["COMMANDS", "LoopStats", "Runtime", "State", "model_params", "servo_map_of"]

log = structlog.get_logger(LOGGER)

#: The loop sleeps until this long before a deadline, then yields to the event loop until it:
#: asyncio's timers wake up to a millisecond late (epoll's resolution), which would be most of the
#: jitter budget. Other tasks (the socket API) run during the yielding.
SPIN_S = 0.0015
#: How far beyond the wall a gripping segment presses while the robot holds (segment degrees):
#: enough current to stay over the grip threshold, far from stall.
HOLD_PRESS_DEG = 8.0
#: The watchdog is pinged after a cycle that ended no later than this after its deadline (or two
#: periods, if that is longer): a loop that completes its cycles with a bounded lateness is alive
#: and pings, however many of them overran; a stalled one completes none and does not.
WATCHDOG_MAX_LATENESS_S = 0.5
#: How long the safe stop at an unexpected exit may take on the bus (s): the writes are a few
#: milliseconds, and a dead line must not keep a crashing daemon from exiting.
SAFE_STOP_TIMEOUT_S = 2.0


def model_params(config: Config) -> RobotParams:
    """The onboard kinematic model: the robot's geometry on the course the gaits are for."""
    return RobotParams(
        n_segments=config.robot.segments, geometry=config.robot.geometry, course=config.model.course
    )


def servo_map_of(robot: RobotConfig) -> ServoMap:
    """The servos of each segment and their calibration, from the ``robot`` section."""
    ids = robot.all_servo_ids()
    return ServoMap.build(
        robot.ids_by_segment(),
        robot.signs,
        {sid: robot.sign_of(sid) for sid in ids},
        {sid: robot.offset_of(sid) for sid in ids},
        (robot.geometry.min_angle_deg, robot.geometry.max_angle_deg),
    )


async def _yield(_s: float) -> None:
    """A commissioning procedure's wait in lockstep: the goal packets are the clock."""
    await asyncio.sleep(0)


class Runtime:
    """Owns the robot through the bus; ``handle`` serves the socket commands."""

    COMMANDS = COMMANDS

    def __init__(
        self,
        config: Config,
        bus: Bus,
        *,
        notifier: Notifier | None = None,
        publish: Callable[[dict[str, Any]], None] | None = None,
        injector: FaultInjector | None = None,
        gaits: Mapping[str, Gait] | None = None,
        latch: EstopLatch | None = None,
        line_check: LineCheck | None = None,
    ) -> None:
        """``latch``: the estop latch (``wormd`` gives it its file in the runtime directory;
        None: one in memory only); ``line_check``: what the line self-check at start found
        (``status`` shows it; its diagnosis is a silent line's reason)."""
        self.config = config
        self.bus = bus
        self.notifier = notifier
        params = model_params(config)
        #: the config's servos, signs and limits (the commissioning procedures' starting point)
        self.config_map = servo_map_of(config.robot)
        #: the servos as the loop drives them: the profile's calibration, once there is one
        self.servo_map = servo_map = servo_map_of(config.robot)
        self.n_segments = n = servo_map.n_segments
        grip = config.grip
        self.segments = make_segments(
            servo_map,
            grip.current_threshold_ma,
            grip.release_current_ma,
            grip.confirm_cycles,
        )
        self.period_s = control_period_s(config)
        self.lockstep = config.loop.clock == "lockstep"
        self.stats = LoopStats(self.period_s)
        geometry = params.geometry
        nominal = float(contact_angle_deg(params.course.wall_width_mm, geometry))
        self.executor = StepExecutor(
            StepSettings(
                nominal_contact_deg=nominal if math.isfinite(nominal) else geometry.max_angle_deg,
                max_angle_deg=geometry.max_angle_deg,
                min_angle_deg=geometry.min_angle_deg,
                tolerance_deg=config.gait.arrive_tolerance_deg,
                search_rate_deg_per_s=grip.search_rate_deg_per_s,
                step_timeout_s=config.gait.step_timeout_s,
            ),
            n,
            active=tuple(range(n)),
        )
        self.odometer = Odometer(params)
        self.health = HealthMonitor(servo_map, config.health, geometry.max_angle_deg)
        state_dir = Path(config.state_dir) if config.state_dir else default_state_dir()
        self.relearn = RelearnSupervisor(
            params,
            config.relearn,
            config.refine,
            state_dir,
            gaits or builtin_gaits(n),
            lockstep=self.lockstep,
            period_s=self.period_s,
            cycle=lambda: self.health.cycle,
        )
        if config.gait.default not in self.relearn.gaits:
            raise ConfigError(
                f"config key gait.default: unknown gait {config.gait.default!r} "
                f"(gaits: {', '.join(sorted(self.relearn.gaits))})"
            )
        self.schedule = ReadSchedule(
            bus,
            servo_map,
            self.segments,
            self.health,
            config.loop,
            health_read_fields(config),
            period_s=self.period_s,
        )
        self.link = BusLink(bus, config.bus, config.health.dead_missed_cycles, self, notifier)
        self.line_check = line_check
        if line_check is not None:
            self.link.diagnosis = line_check.diagnosis
        self.faults = StepFaults(injector)
        self.latch = latch if latch is not None else EstopLatch(None)
        failed_mode = (
            proto.TorqueMode.BRAKE
            if config.safety.failed_segment == "brake"
            else proto.TorqueMode.OFF
        )
        self.torque = TorqueControl(bus, servo_map, self.latch, failed_mode)
        self.report = Report(
            segments=self.segments,
            health=self.health,
            stats=self.stats,
            bus=bus,
            link=self.link,
            relearn=self.relearn,
            faults=self.faults,
            latch=self.latch,
            wire_time_s=cycle_wire_time_s(config),
            telemetry_hz=config.socket.telemetry_hz,
            summary_interval_s=config.loop.summary_interval_s,
            notifier=notifier,
            publish=publish,
        )
        self.commissioning = Commissioning(
            self,
            bus,
            self.config_map,
            state_dir=state_dir,
            latch=self.latch,
            period_s=self.period_s,
            line=self._line_info,
            grip_fraction=config.grip.current_fraction_of_stall,
            config_baud=config.bus.baud,
            sleep=_yield if self.lockstep else asyncio.sleep,
        )
        self.profiles = ProfileUse(
            config,
            self.commissioning.profile_file,
            config_map=self.config_map,
            servo_map=servo_map,
            segments=self.segments,
            health=self.health,
            executor=self.executor,
            stall_current_ma=params.servo.stall_current_ma,
        )
        self.profiles.load()
        self.commands = CommandHandlers(
            self,
            commissioning=self.commissioning,
            link=self.link,
            relearn=self.relearn,
            faults=self.faults,
            latch=self.latch,
            gait=config.gait,
            relearn_settings=config.relearn,
            servo_map=servo_map,
            release_clock=self._release_clock,
        )
        # the state machine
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
        self._walk_started: tuple[float, float] | None = None  # (time, odometry) of walk start
        self._resume_walking = False
        self._relaxing = False
        self.goal_angles: list[float] | None = None  # None: nothing commanded yet
        self._pending_failures: list[Failure] = []
        self._refusing_goals = False
        self._late_s = 0.0  # how late the cycle under way started (s)
        self.failure_log: BoundedLog[dict[str, Any]] = BoundedLog()
        self.step_end_cycles: collections.deque[int] = collections.deque(maxlen=STATS_WINDOW)
        # the loop and its clock
        self._stopping = asyncio.Event()
        self.ready = asyncio.Event()
        self._started_s = 0.0
        self._last_ping_s = -math.inf
        self._virtual_s = 0.0
        # lockstep: after the first cycle the shared clock stands until a command that moves the
        # robot (so a run's first walk lands on the same cycle however fast the machine is)
        self._clock_released = asyncio.Event()

    # ------------------------------------------------------------------------- the profile

    def _line_info(self) -> LineInfo:
        check = self.line_check
        return LineInfo(
            port=self.config.bus.port,
            baud=self.bus.config.baud,
            echo=self.bus.config.echo,
            transaction_s=None if check is None else check.transaction_s,
        )

    @property
    def torque_on(self) -> bool:
        """Torque on the working servos, as the loop drives them."""
        return self.torque.on

    @property
    def profile(self) -> Profile | None:
        """The profile in use (None: none usable; see ``profiles.problem``)."""
        return self.profiles.profile

    # ------------------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Torque on, read every servo whole, and hold the angles the robot has; with the
        estop latched (the latch file found), torque off instead, and state ``estop``."""
        latched = self.latch.latched
        if latched:
            self._estopped()
        await self._take_over(proto.TorqueMode.OFF if latched else proto.TorqueMode.ON)
        self._started_s = self.now_s()
        if self.latch.latched:
            log.warning(
                "estop_latched_at_start",
                since=self.latch.as_dict()["since"],
                reason=self.latch.reason,
                file=str(self.latch.path),
                done="servos taken over with torque off",
                hint="wormctl arm to re-arm",
            )
            if self.notifier is not None:
                self.notifier.status(self.latch.status_text())

    async def _take_over(self, torque: proto.TorqueMode) -> None:
        """What start does, and a reconnection again: ``torque`` on the working segments' servos
        (the failed ones' stay passive), read every servo whole, goals = the angles read
        (:meth:`TorqueControl.take_over <controller.daemon.torque.TorqueControl.take_over>`:
        the angle limits written first, with a zero-calibrated profile, and no jump)."""
        ids = self.servo_map.all_ids

        async def read_and_hold() -> None:
            missing = await self.schedule.read_whole()
            if len(missing) == len(ids):
                log.error("no_servo_answers", servos=len(ids))
            elif missing:
                log.warning("servos_silent_at_start", servos=missing)
            self.goal_angles = self._angles_held()

        await self.torque.take_over(
            self.working,
            torque,
            write_limits=self.profiles.zero_calibrated,
            then=read_and_hold,
        )

    def _angles_held(self) -> list[float]:
        return [REST_DEG if math.isnan(seg.angle_deg) else seg.angle_deg for seg in self.segments]

    def request_shutdown(self) -> None:
        self._stopping.set()
        self._clock_released.set()  # a held lockstep clock must not keep the loop from ending

    def _release_clock(self) -> None:
        self._clock_released.set()

    async def shutdown(self) -> None:
        """The safe stop at SIGTERM, per ``safety.on_shutdown``: ``hold``: the light hold (every
        working segment stops where it stands; one that grips keeps a light press, at most
        HOLD_PRESS_DEG beyond its angle, far from stall), sent before the daemon exits, torque
        on; ``relax``: torque off. Estopped (or latched): torque off whatever it says."""
        await self.relearn.shutdown()
        await self.link.stop_reopening()
        on_shutdown = self.config.safety.on_shutdown
        done = "nothing sent"
        try:
            if self.link.lost:
                log.warning("shutdown_while_bus_lost", hint="the servos keep their last goals")
            elif on_shutdown == "relax" or self.state is State.ESTOP or self.latch.latched:
                await self.torque.off()
                done = "torque off on every servo"
            elif self.torque_on and self.goal_angles is not None:
                self._stand_still()
                goals = self._goals(self.goal_angles)
                if goals:
                    await self.bus.write_goals(goals)
                done = "light hold sent, torque on"
        except BusLostError as exc:
            log.error("shutdown_without_bus", error=str(exc))
        log.info("shutdown", mode=on_shutdown, state=self.state.value, done=done)

    def _stand_still(self) -> None:
        """Goals for a robot left alone (the learning run is stopped already): the light hold
        for the gripping segments, every other working segment where it stands. Walking stops."""
        if self.state in (State.WALKING, State.RELEARNING):
            self.state = State.HOLDING
        self._relaxing = False
        self.executor.done = True
        self._light_hold()
        if self.goal_angles is None:
            return
        for k in self.working:
            segment = self.segments[k]
            if not segment.gripping and not math.isnan(segment.angle_deg):
                self.goal_angles[k] = segment.angle_deg

    async def emergency_stop(self, why: str) -> bool:
        """After an unexpected failure of the loop: torque off on every servo, best effort and
        within SAFE_STOP_TIMEOUT_S, without waiting for a torque-on under way. True if sent."""
        if self.link.lost:
            log.error(
                "emergency_stop_without_bus", why=why, hint="the servos keep their last goals"
            )
            return False
        try:
            await asyncio.wait_for(self.torque.off(), SAFE_STOP_TIMEOUT_S)
        except Exception as exc:  # best effort: the daemon is exiting anyway
            log.error("emergency_stop_failed", why=why, error=f"{type(exc).__name__}: {exc}")
            return False
        log.warning("emergency_stop", why=why, done="torque off on every servo")
        return True

    async def _torque_on(self, cmd: str) -> None:
        """Torque on every servo, holding the angles they have, for the command ``cmd``;
        refused (``estopped``) if the estop is latched, before, during or after the writes.
        Each servo's goal is set to its present position and read back before its torque goes
        on."""

        async def read_and_hold() -> None:
            await self.schedule.read_whole()
            self.goal_angles = self._angles_held()  # hold where the servos are: no jump

        await self.torque.turn_on(cmd, read_and_hold)

    # ------------------------------------------------------------------------- the loop

    def now_s(self) -> float:
        """The runtime's time: the event loop's clock, or in lockstep the cycles times the period
        (the clock the simulator shares)."""
        if self.lockstep:
            return self._virtual_s
        return asyncio.get_running_loop().time()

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
        self.report.start(next_s)
        lockstep = self.lockstep
        while not self._stopping.is_set():
            if lockstep:
                # no waiting for the wall clock: time is the cycle count (a relearning run
                # holds the robot for LOCKSTEP_LEARN_S of it, see RelearnSupervisor)
                if self.state is State.COMMISSIONING:
                    # the jobs' goal packets are the clock: no cycle, no time of the loop's own
                    await asyncio.sleep(period)
                    notifier = self.notifier
                    if notifier is not None and notifier.watchdog_interval_s is not None:
                        notifier.watchdog()
                    continue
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
            # how late this cycle starts: misses in a cycle the host started late are the host's
            self._late_s = 0.0 if lockstep else max(0.0, started - next_s)
            await self._period(self.now_s())
            ended = loop.time()
            stats = self.stats
            stats.cycles += 1
            stats.cpu_s += time.thread_time() - cpu0
            stats.durations_s.append(ended - started)
            stats.jitters_s.append(max(0.0, started - next_s))
            deadline_s = next_s = next_s + period
            if ended > next_s:
                skipped = math.floor((ended - next_s) / period) + 1
                stats.overruns += 1
                stats.skipped_periods += skipped
                stats.overrun_streak += 1
                stats.overran.append(True)
                next_s += skipped * period
            else:
                stats.overrun_streak = 0
                stats.overran.append(False)
            self._after_cycle(ended, ended - deadline_s)
            if not self.ready.is_set():
                self.ready.set()
            if lockstep and not self._clock_released.is_set():
                await self._hold_clock()
                next_s = loop.time()
            if lockstep:
                await self.relearn.lockstep_wait(self.state is State.RELEARNING)
            # after the wait: a relearning run it ends starts the reading of its tables
            refining = self.relearn.refine_task
            if lockstep and refining is not None and not refining.done():
                # the shared clock waits for the tables (a few ms): refinement then starts at
                # the same step however fast the machine reads a file
                await asyncio.wait({refining})
                next_s = loop.time()

    def _after_cycle(self, now_s: float, late_s: float) -> None:
        """After a cycle that ended at ``now_s``, ``late_s`` after its deadline (<= 0: on time)."""
        notifier = self.notifier
        if notifier is not None and notifier.watchdog_interval_s is not None:
            progressing = late_s <= max(WATCHDOG_MAX_LATENESS_S, 2 * self.period_s)
            if progressing and now_s - self._last_ping_s >= notifier.watchdog_interval_s:
                notifier.watchdog()
                self._last_ping_s = now_s
        self.report.after_cycle(now_s, self.snapshot)

    async def _period(self, now_s: float) -> None:
        """One period's work: a control cycle while the bus is up; while it is lost, the
        reconnection (nothing is sent: the servos hold their last goals with torque on).
        While commissioning nothing at all: the line belongs to its jobs."""
        if self.state is State.COMMISSIONING:
            return
        if self.link.lost:
            await self.link.poll(now_s)
            return
        try:
            await self._cycle(now_s)
        except BusLostError as exc:
            self.health.discard_cycle()  # the reads the loss cut short say nothing of the servos
            self.link.lose(exc, now_s)

    async def _cycle(self, now_s: float) -> None:
        if self.state is State.COMMISSIONING:
            return  # the line belongs to the commissioning job: the loop sends nothing
        if self.torque_on and self.goal_angles is not None:
            goals = self._goals(self.goal_angles)
            if goals:
                await self.bus.write_goals(goals)
        sent = self.goal_angles if self.torque_on else None
        low, high = self.servo_map.limits_deg
        for k, segment in enumerate(self.segments):  # a grip: a press held short of the goal sent
            goal = sent[k] if sent is not None and k in self.working else math.nan
            segment.grip.aim(min(max(goal, low), high) if math.isfinite(goal) else math.nan)
        if not await self.schedule.read(self.stats.cycles, late_s=self._late_s):
            self.health.discard_cycle()  # a silent line: nobody's misses count
            self.link.line_silent()  # raises BusLostError once it has lasted
            return  # a cycle that says nothing of the servos: they hold their goals
        self.link.line_answered()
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
        self._pending_failures += self.health.end_cycle(
            self.segments,
            commanded,
            pressing,
            round(now_s - self._started_s, 3),
            self.executor.grip_targets if stepping else None,
        )
        currents = [
            [s.current_ma if s.ok else math.nan for s in seg.servos] for seg in self.segments
        ]
        self._advance(now_s, angles, grips, currents)
        for event in self.executor.take_press_events():  # one per spell
            log.warning("press_at_stall", **event.as_dict(self._started_s))
        if self.faults.due:  # a step began that faults wait for: they go in before its goals
            await self.faults.forward()
        if self._pending_failures:
            failures, self._pending_failures = self._pending_failures, []
            await self._react(failures)

    def _goals(self, angles_deg: list[float]) -> dict[int, float]:
        """The working segments' servo goals for ``angles_deg``, clamped to the geometry's
        limits; a segment whose goal is not finite (a bug upstream) is held where its servos
        were last sent, and the first cycle of each such spell logs it."""
        unusable = self.servo_map.unusable(angles_deg, self.working)
        if unusable:
            self.stats.refused_goals += 1
            if not self._refusing_goals:
                log.error(
                    "goal_not_finite",
                    segments=unusable,
                    goals=[str(angles_deg[k]) for k in unusable],
                    done="those segments keep their last goal",
                )
        self._refusing_goals = bool(unusable)
        return self.servo_map.goals_deg(angles_deg, self.working)

    # ------------------------------------------------------------------------- step advance

    def _advance(
        self,
        now_s: float,
        angles: list[float],
        grips: list[bool],
        currents: list[list[float]],
    ) -> None:
        """The state machine's per-cycle work: steps of the gait, or relaxing; otherwise the
        held presses bounded by their currents."""
        executor = self.executor
        if self.state is State.WALKING and self.gait is not None:
            if executor.done:
                if executor.timed_out:
                    self.stats.step_timeouts += 1
                    log.warning("step_timeout", step=self.steps_done, phases=executor.phases)
                    executor.timed_out = False
                if self._walk_steps_started > 0:
                    self._step_ended(now_s)
                if self._stop_after_step or (self.steps_left is not None and self.steps_left <= 0):
                    self._enter_holding()
                    return
                targets = self.relearn.next_targets(self.gait)
                if targets is None:
                    targets = self.gait.steps[self.step_index % len(self.gait.steps)]
                self.step_index = (self.step_index + 1) % len(self.gait.steps)
                self.relearn.step_started(now_s, self.odometer.distance_mm)
                executor.start(targets, now_s, angles, grips)
                self._walk_steps_started += 1
                if self.faults.held:
                    self.faults.began(self.steps_done, self.health.cycle)
            self.goal_angles = executor.update(now_s, angles, grips, currents)
        elif self._relaxing:
            executor.update(now_s, angles, grips, currents)
            if executor.done:
                self._relaxing = False
                log.info("relaxed")
        elif self.torque_on and self.goal_angles is not None:
            self.goal_angles = executor.hold(now_s, angles, grips, currents, self.goal_angles)

    def _step_ended(self, now_s: float) -> None:
        """A step of the gait ended: health judges it, the refiner learns from it."""
        executor = self.executor
        self._pending_failures += self.health.end_step(
            self.segments,
            executor.grip_targets,
            [phase == Phase.GRIPPED.value for phase in executor.phases],
        )
        self.steps_done += 1
        self.step_end_cycles.append(self.health.cycle)
        if self.steps_left is not None:
            self.steps_left -= 1
        switched = self.relearn.step_measured(
            now_s,
            self.odometer.distance_mm,
            self.gait,
            self.health.cycle,
            round(now_s - self._started_s, 3),
        )
        if switched is not None:
            self.gait, self.gait_name, self.step_index = switched, switched.name, 0

    # ------------------------------------------------------------------------- the state machine

    async def _react(self, failures: list[Failure]) -> None:
        """A segment failed: make it passive, then relearn over the rest, or stop (ranked)."""
        mode = self.torque.failed_mode
        for failure in failures:
            record = failure.as_dict() | {"state": self.state.value}
            self.failure_log.append(record)
            log.error("segment_failed", **record)
            await self.bus.write_register(
                self.servo_map.ids[failure.segment], "torque_enable", int(mode)
            )
        self._set_working()
        if len(self.working) < MIN_WORKING_SEGMENTS:
            self.state = State.IMMOBILE
            failed = ", ".join(
                f"{k} ({self.health.failures[k].kind})" for k in sorted(self.health.failures)
            )
            self.reason = (
                f"only {len(self.working)} segments work ({', '.join(map(str, self.working))}); "
                f"peristalsis needs {MIN_WORKING_SEGMENTS}. Failed: {failed}"
            )
            self.relearn.cancel_learning()
            self.relearn.stop_refining()
            log.error("immobile", reason=self.reason)
            if self.notifier is not None:
                self.notifier.status(f"immobile: {self.reason}")
            return
        if self.state in (State.WALKING, State.HOLDING, State.RELEARNING):
            if self.state is not State.RELEARNING:
                self._resume_walking = self.state is State.WALKING
            self._stop_after_step = False
            await self._relearn()

    def _set_working(self) -> None:
        self.working = tuple(k for k in range(self.n_segments) if not self.health.failed(k))
        self.executor.active = self.working

    async def _relearn(self) -> None:
        """Walk on over the working segments: a stored gait at once, else learn one."""
        relearn = self.relearn
        name = gait_name(self.working)
        warm = relearn.warm_start(self.gait_name, self.gait)
        relearn.stop_refining()
        relearn.cancel_learning()
        if name in relearn.gaits:
            self._resume(name, relearn.stored_kind(name))
            return
        if not self.config.relearn.enabled:
            self.state = State.HOLDING
            self.reason = "a segment failed and relearning is off (relearn.enabled)"
            return
        self.state = State.RELEARNING
        self._light_hold()
        self.reason = f"learning a gait over segments {', '.join(map(str, self.working))}"
        working = self.working

        def finished(job: LearnJob) -> None:
            if self.state is not State.RELEARNING or self.working != working:
                return  # stopped, or another failure started another run
            if job.gait is not None and job.result is not None:
                self._resume(job.gait.name, *relearned(job))
            else:
                self.state = State.HOLDING
                self.reason = job.message

        relearn.relearn(working, warm, finished)

    def _resume(self, name: str, kept: str, learned: dict[str, Any] | None = None) -> None:
        """Walk (or hold) on ``name``: ``kept`` says what it is (``learned``: the relearning
        run's own gait; ``reference``: a reference gait that run found faster; ``stored``: a
        gait learned before, from the state directory; ``refined``: one that online
        refinement wrote there); ``learned``: the relearning run's figures."""
        self.gait = self.relearn.gaits[name]
        self.gait_name = name
        self.step_index = 0
        self.executor.done = True
        self._walk_steps_started = 0
        self.reason = None
        self.state = State.WALKING if self._resume_walking else State.HOLDING
        now_s = self.now_s()
        if self.state is State.WALKING:
            self._walk_started = (now_s, self.odometer.distance_mm)
        record = {
            "gait": name,
            "kept": kept,
            "working_segments": list(self.working),
            "at_s": round(now_s - self._started_s, 3),
            "cycle": self.health.cycle,
        } | (learned or {})
        self.relearn.resumed(record)
        self.relearn.start_refining(self.gait, self.working, self._is_current)

    def _is_current(self, gait: Gait, working: tuple[int, ...]) -> bool:
        return self.gait is gait and self.working == working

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

    # ------------------------------------------------------------------------- the bus link's host

    @property
    def bus_lost(self) -> bool:
        """True from a failure of the bus's port until the servos are taken over again."""
        return self.link.lost

    def pause_for_bus(self) -> None:
        """Walking waits for the bus: the robot holds (the user walks again once it is back)."""
        if self.state is State.WALKING:  # also a gait that relearning resumed meanwhile
            self._enter_holding()
        self._relaxing = False
        self._stop_after_step = False

    async def resume_bus(self, estop: bool) -> str | None:
        """The port is open again: if servos answer on it, torque (on, unless an estop came
        meanwhile), read every servo whole, goals = the angles read; the torque sent, or None
        when no servo answers."""
        estop = estop or not self.torque_on or self.latch.latched
        previous = self.goal_angles
        order = [*self.working, *(k for k in range(self.n_segments) if k not in self.working)]
        if not await self.schedule.a_servo_answers(order):
            return None
        await self._take_over(proto.TorqueMode.OFF if estop else proto.TorqueMode.ON)
        self.health.bus_restored()
        self._keep_pressing(previous)
        # a failure judged in the cycle the loss cut short, before it was reacted to
        self._pending_failures += [
            f for k, f in sorted(self.health.failures.items()) if k in self.working
        ]
        return "off" if estop else "on"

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

    # ------------------------------------------------------------------------- the commands' robot

    async def handle(self, cmd: str, args: dict[str, Any]) -> Any:
        return await self.commands.handle(cmd, args)

    def next_step(self) -> int:
        """The gait step the loop begins next: steps_done, unless that one is under way."""
        under_way = self.state is State.WALKING and self._walk_steps_started > 0
        return self.steps_done + (1 if under_way else 0)

    async def walk(self, name: str, gait: Gait, steps: int | None) -> None:
        self.latch.check("walk")
        self.profiles.refuse("walk")
        if not self.torque_on:
            await self._torque_on("walk")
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

    async def walk_after_relearning(self, steps: int | None) -> None:
        """Segments failed while standing: learn a gait for the ones that work, then walk."""
        self.latch.check("walk")
        self.profiles.refuse("walk")
        if not self.torque_on:
            await self._torque_on("walk")
        self._resume_walking = True
        self.steps_left = steps
        await self._relearn()

    def stop(self) -> bool:
        if self.state is State.WALKING:
            self._stop_after_step = True
            return True
        return False

    def _estopped(self) -> None:
        if self.state is not State.IMMOBILE:
            self.state = State.ESTOP
        self.executor.done = True

    async def estop(self) -> None:
        """Latch first (at once, before any await: a torque-on under way sees it), then
        torque off on every servo, whatever else holds the bus."""
        self.latch.set("estop command")
        self._estopped()
        self._relaxing = False
        self._stop_after_step = False
        await self.torque.off()
        if await self.commissioning.cancel():
            log.warning("commissioning_job_cancelled", by="estop")
        log.warning(
            "estop",
            servos=len(self.servo_map.all_ids),
            done="torque off on every servo; latched until wormctl arm",
            latch_file=str(self.latch.path) if self.latch.persisted else None,
        )

    async def enter_commissioning(self) -> None:
        """The line goes to the commissioning jobs: walking stops at once (the segments stay
        where they are, torque as it is), and the loop sends nothing until commissioning ends."""
        if self.goal_angles is not None and self.torque_on:
            self._stand_still()
        self.executor.done = True
        self._relaxing = False
        self._stop_after_step = False
        self.state = State.COMMISSIONING
        self.reason = None

    async def leave_commissioning(self) -> None:
        """Commissioning is done: drive the servos by the profile as it is now, forget the
        verdicts judged through the calibration as it was (a failed servo shows again within
        cycles, by its evidence), take every servo over again (safe torque-on) and stand idle
        (``immobile`` if fewer than three segments work)."""
        self.profiles.load()
        cleared = self.health.clear()
        if cleared:
            log.warning("failures_cleared", segments=cleared, why="commissioning done")
        self._set_working()
        if not self.link.lost:  # else the bus link takes the servos over once they answer
            await self._take_over(proto.TorqueMode.ON)  # still commissioning: the loop is idle
        few = len(self.working) < MIN_WORKING_SEGMENTS
        self.state = State.IMMOBILE if few else State.IDLE

    def estop_while_lost(self) -> None:
        self.latch.set("estop command while the bus was lost")
        self._estopped()
        self._relaxing = False
        self._stop_after_step = False
        log.warning(
            "estop_while_bus_lost",
            servos=len(self.servo_map.all_ids),
            done="latched; torque off once the bus is back",
        )

    def arm(self) -> bool:
        """Clear the estop latch: ``estop`` becomes ``idle``, torque still off (walk or relax
        turn it on). False if it was not latched."""
        was = self.latch.clear()
        if self.state is State.ESTOP:
            self.state = State.IDLE
            self.reason = None
        log.warning(
            "arm",
            was_latched=was,
            state=self.state.value,
            done="estop latch cleared, torque stays off" if was else "nothing: not estopped",
        )
        return was

    async def relax(self) -> None:
        self.latch.check("relax")
        if not self.torque_on:
            await self._torque_on("relax")
        angles = [seg.angle_deg for seg in self.segments]
        self.executor.start(
            [REST_DEG] * self.n_segments, self.now_s(), angles, [False] * self.n_segments
        )
        self.goal_angles = [REST_DEG] * self.n_segments
        self._relaxing = True
        if self.state is not State.IMMOBILE:
            self.state = State.IDLE
        self._stop_after_step = False

    async def clear_failures(self, segment: int | None) -> list[int]:
        """Unlatch the failures of ``segment`` (None: all), their servos' torque as the rest's."""
        self.latch.check("health")
        cleared = self.health.clear(segment)
        if cleared:
            await self.torque.restore([sid for k in cleared for sid in self.servo_map.ids[k]])
            self._set_working()
            if self.state is State.IMMOBILE and len(self.working) >= MIN_WORKING_SEGMENTS:
                self.state = State.HOLDING
                self.reason = None
            log.warning("failures_cleared", segments=cleared)
        return cleared

    # ------------------------------------------------------------------------- reports

    def speed_mm_per_s(self) -> float | None:
        if self._walk_started is None or self.state is not State.WALKING:
            return None
        started_s, started_mm = self._walk_started
        elapsed = self.now_s() - started_s
        return (self.odometer.distance_mm - started_mm) / elapsed if elapsed > 0 else None

    def snapshot(self) -> Snapshot:
        return Snapshot(
            now_s=self.now_s(),
            started_s=self._started_s,
            state=self.state,
            reason=self.reason,
            working=self.working,
            gait_name=self.gait_name,
            steps_done=self.steps_done,
            step_index=self.step_index,
            segment_phases=self.executor.phases,
            torque_on=self.torque_on,
            odometry_mm=self.odometer.distance_mm,
            speed_mm_per_s=self.speed_mm_per_s(),
            failures=self.failure_log,
            step_end_cycles=self.step_end_cycles,
        )

    def status(self) -> dict[str, Any]:
        status = self.report.status(self.snapshot())
        status["commissioning"] = self.commissioning.as_dict()
        status["line"] = None if self.line_check is None else self.line_check.as_dict()
        status["presses"] = self.executor.press_status(self._started_s)
        status["torque_left_off"] = self.torque.status()
        status["profile"] = self.profiles.status()
        return status

    def telemetry(self) -> dict[str, Any]:
        return self.report.telemetry(self.snapshot())
