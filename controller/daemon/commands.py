"""The command handlers: the socket commands' arguments checked, refusals, replies.

Each command (``controller.tools.wormctl`` has their arguments) is checked here, argument by
argument, and refused here when the robot's state does not allow it; what it does to the robot
is a transition of the runtime's state machine, asked through :class:`Robot` (the narrow part of
the runtime the handlers see). While the bus is lost, the commands that need the servos are
refused (``BUS_COMMANDS``); an estop is kept and carried out as soon as the bus is back. An
estop latches (:class:`~controller.daemon.latch.EstopLatch`): until ``arm``, the commands that
could turn torque on (``LATCHED_REFUSED``) are refused with ``estopped``, but for the actions of
them that only make things safer (``LATCHED_ALLOWED``: ``learn cancel``).

``learn`` takes an ``action``: ``start`` (the default: a learning run over the working segments)
or ``cancel`` (the run under way, the ``learn`` command's or a relearning run after a failure:
its worker is killed and gone before the answer; a relearning run leaves the robot holding,
``holding`` with the reason "relearning cancelled by ..."). Nothing to cancel is ``refused``.

Every error is a :class:`~wormcore.wire.CommandError` with a :class:`~wormcore.wire.ErrorCode`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Awaitable, Callable, Mapping
from typing import Any, Protocol

import structlog

from controller.daemon.commissioning import (
    COMMISSIONING_COMMANDS,
    Commissioning,
)
from controller.daemon.config import GaitConfig, RelearnConfig
from controller.daemon.faults import StepFaults
from controller.daemon.latch import EstopLatch
from controller.daemon.learn import (
    DEFAULT_BUDGET_S,
    DEFAULT_STEPS,
    DEFAULT_TRIALS,
    LearnJob,
    gait_name,
)
from controller.daemon.link import BusLink
from controller.daemon.relearn import RelearnSupervisor
from controller.daemon.state import LOGGER, REST_DEG, State
from controller.robot.segments import ServoMap
from wormcore.errors import BusLostError, WormdError
from wormcore.gaits import Gait
from wormcore.layout import MIN_WORKING_SEGMENTS
from wormcore.wire import CommandError, ErrorCode

log = structlog.get_logger(LOGGER)

#: The socket commands, in the order the server lists them.
COMMANDS = (
    "status",
    "walk",
    "stop",
    "estop",
    "arm",
    "relax",
    "gaits",
    "learn",
    "fault",
    "health",
    *COMMISSIONING_COMMANDS,
)
#: Commands that need the servos: refused while the bus is lost (estop is remembered).
BUS_COMMANDS = ("walk", "relax", "estop", "health")
#: Commands that only read or arrange (a step fault waits for its step): they leave a held
#: lockstep clock standing. The commissioning commands are among them: their jobs' own goal
#: packets move the simulator's clock, and the loop's cycle count stays where it was (a run's
#: first walk lands on the same cycle however long commissioning took).
CLOCK_QUERIES = frozenset({"status", "gaits", "fault", "arm", *COMMISSIONING_COMMANDS})
#: Commands refused while the estop is latched (``estopped``, until ``arm``).
LATCHED_REFUSED = frozenset({"walk", "relax", "learn", "health", "calibrate", "selftest"})
#: (command, action) of LATCHED_REFUSED that are allowed while latched: they only make it safer.
LATCHED_ALLOWED = frozenset({("learn", "cancel")})
#: The actions of ``learn`` (``start`` when none is given).
LEARN_ACTIONS = ("start", "cancel")
#: Who cancels, as a cancelled run's message and a relearning run's reason say.
CANCELLED_BY = "the learn cancel command"

Args = dict[str, Any]


class Robot(Protocol):
    """The runtime's state and transitions, as the command handlers see them."""

    @property
    def state(self) -> State: ...
    @property
    def reason(self) -> str | None: ...
    @property
    def working(self) -> tuple[int, ...]: ...
    @property
    def gait_name(self) -> str | None: ...

    def now_s(self) -> float: ...
    def next_step(self) -> int:
        """The gait step the loop begins next (``status`` ``gait.step`` counts them)."""

    def status(self) -> dict[str, Any]: ...
    async def walk(self, name: str, gait: Gait, steps: int | None) -> None: ...
    async def walk_after_relearning(self, steps: int | None) -> None: ...
    def stop(self) -> bool:
        """Finish the step, then hold; False if the robot was not walking."""

    async def estop(self) -> None:
        """Latch the estop (at once), then torque off on every servo."""

    def estop_while_lost(self) -> None: ...
    def arm(self) -> bool:
        """Clear the estop latch (torque stays off); False if it was not latched."""

    async def relax(self) -> None: ...
    async def clear_failures(self, segment: int | None) -> list[int]: ...


#: The longest a ``learn`` run may be given (its worker stops at the budget).
MAX_BUDGET_S = 3600.0
#: The most trials and steps per trial a ``learn`` run may ask for.
MAX_TRIALS = 200_000
MAX_LEARN_STEPS = 1000
#: The most gait steps one ``walk`` may ask for (``stop`` ends any walk before).
MAX_WALK_STEPS = 1_000_000


def check_args(args: Mapping[str, Any], allowed: Mapping[str, tuple[type, ...]]) -> None:
    """Every argument known and of its type (None passes; a bool is no int unless allowed),
    and every number finite (JSON's Infinity and NaN parse as floats)."""
    for key, value in args.items():
        if key not in allowed:
            known = ", ".join(allowed) or "none"
            raise CommandError(ErrorCode.BAD_ARGS, f"unknown argument {key!r} (arguments: {known})")
        types = allowed[key]
        if value is not None and (
            not isinstance(value, types) or (isinstance(value, bool) and bool not in types)
        ):
            names = " or ".join(t.__name__ for t in types)
            raise CommandError(
                ErrorCode.BAD_ARGS, f"argument {key!r} must be {names}, got {value!r}"
            )
        if isinstance(value, float) and not math.isfinite(value):
            raise CommandError(
                ErrorCode.BAD_ARGS, f"argument {key!r} must be a finite number, got {value!r}"
            )


def check_at_most(name: str, value: float, limit: float) -> None:
    """A bound a user can exceed by asking: a bad_args refusal that names the limit."""
    if value > limit:

        def shown(x: float) -> str:
            return str(x) if isinstance(x, int) else f"{x:g}"

        raise CommandError(
            ErrorCode.BAD_ARGS, f"{name} may be at most {shown(limit)}, got {shown(value)}"
        )


class CommandHandlers:
    """Serves the socket commands on the runtime (``handle``)."""

    def __init__(
        self,
        robot: Robot,
        *,
        commissioning: Commissioning,
        link: BusLink,
        relearn: RelearnSupervisor,
        faults: StepFaults,
        latch: EstopLatch,
        gait: GaitConfig,
        relearn_settings: RelearnConfig,
        servo_map: ServoMap,
        release_clock: Callable[[], None],
    ) -> None:
        """``servo_map``: which servos make each segment; ``release_clock()``: a command that
        moves the robot lets a held lockstep clock run."""
        self._robot = robot
        self._commissioning = commissioning
        self._link = link
        self._relearn = relearn
        self._faults = faults
        self._latch = latch
        self._gait = gait
        self._relearn_settings = relearn_settings
        self._servo_map = servo_map
        self._n = servo_map.n_segments
        self._release_clock = release_clock
        self._handlers: dict[str, Callable[[Args], Awaitable[dict[str, Any]]]] = {
            "status": self.status,
            "walk": self.walk,
            "stop": self.stop,
            "estop": self.estop,
            "arm": self.arm,
            "relax": self.relax,
            "gaits": self.gaits,
            "learn": self.learn,
            "fault": self.fault,
            "health": self.health,
        }
        for name in COMMISSIONING_COMMANDS:
            self._handlers[name] = functools.partial(commissioning.handle, name)

    async def handle(self, cmd: str, args: Args) -> Any:
        handler = self._handlers.get(cmd)
        if handler is None:
            raise CommandError(ErrorCode.UNKNOWN_COMMAND, f"unknown command {cmd!r}")
        if (
            cmd in LATCHED_REFUSED
            and self._latch.latched
            and (cmd, args.get("action")) not in LATCHED_ALLOWED
        ):
            log.warning("refused_estopped", cmd=cmd)
            raise self._latch.refusal(cmd)
        if self._link.lost and cmd in BUS_COMMANDS:
            raise self._bus_refusal(cmd)
        if cmd not in CLOCK_QUERIES:
            self._release_clock()
        try:
            return await handler(args)
        except BusLostError as exc:  # the port failed under the command; the loop reacts next
            raise self._bus_refusal(cmd) from exc

    def _refuse_commissioning(self, cmd: str) -> None:
        if self._robot.state is State.COMMISSIONING:
            raise CommandError(
                ErrorCode.REFUSED,
                f"{cmd} is refused while commissioning: `wormctl commission --done` first",
            )

    def _bus_refusal(self, cmd: str) -> CommandError:
        """The refusal of a command that needs the servos while the bus is lost; an estop is
        kept, and carried out (torque off) as soon as the bus is back."""
        error = self._link.refusal(cmd, self._robot.now_s())
        if cmd == "estop":
            self._link.keep_estop()
            self._robot.estop_while_lost()
        return error

    # ------------------------------------------------------------------------- the commands

    async def status(self, args: Args) -> dict[str, Any]:
        check_args(args, {})
        return self._robot.status()

    async def gaits(self, args: Args) -> dict[str, Any]:
        check_args(args, {})
        return {
            "default": self._gait.default,
            "gaits": [
                {"name": name, "steps": [list(step) for step in gait.steps]}
                for name, gait in self._relearn.gaits.items()
            ],
        }

    async def walk(self, args: Args) -> dict[str, Any]:
        check_args(args, {"gait": (str,), "steps": (int,)})
        robot, gaits = self._robot, self._relearn.gaits
        self._refuse_commissioning("walk")
        if robot.state is State.IMMOBILE:
            raise CommandError(ErrorCode.REFUSED, f"the robot is immobile: {robot.reason}")
        if robot.state is State.RELEARNING:
            raise CommandError(
                ErrorCode.REFUSED, "a new gait is being learned; walk when it is done"
            )
        steps = args.get("steps")
        if steps is not None and steps < 1:
            raise CommandError(ErrorCode.BAD_ARGS, f"steps must be at least 1, got {steps}")
        if steps is not None:
            check_at_most("steps", steps, MAX_WALK_STEPS)
        working = robot.working
        if (
            args.get("gait") is None
            and len(working) < self._n
            and gait_name(working) not in gaits
            and self._relearn_settings.enabled
        ):
            # segments failed while standing: a gait for the ones that work comes first
            await robot.walk_after_relearning(args.get("steps"))
            return {"state": robot.state.value, "gait": None, "steps": args.get("steps")}
        default = gait_name(working) if len(working) < self._n else None
        name = (
            args.get("gait")
            or (default if default in gaits else None)
            or robot.gait_name
            or self._gait.default
        )
        gait = gaits.get(name)
        if gait is None:
            known = ", ".join(sorted(gaits))
            raise CommandError(ErrorCode.BAD_ARGS, f"unknown gait {name!r} (gaits: {known})")
        await robot.walk(name, gait, steps)
        log.info("walk", gait=name, steps=steps)
        return {"state": robot.state.value, "gait": name, "steps": steps}

    async def stop(self, args: Args) -> dict[str, Any]:
        check_args(args, {})
        if self._robot.stop():
            return {"state": "stopping", "detail": "finishing the step, then holding"}
        return {"state": self._robot.state.value}

    async def estop(self, args: Args) -> dict[str, Any]:
        check_args(args, {})
        await self._robot.estop()
        return {
            "state": self._robot.state.value,
            "torque": "off",
            "latched": True,
            "detail": "torque off on every servo; latched until `wormctl arm`",
        }

    async def arm(self, args: Args) -> dict[str, Any]:
        """Clear the estop latch; the torque stays off until walk or relax."""
        check_args(args, {})
        was = self._robot.arm()
        detail = (
            "re-armed: the estop latch is cleared; torque stays off until walk or relax"
            if was
            else "not estopped: nothing to re-arm"
        )
        return {"state": self._robot.state.value, "was_latched": was, "detail": detail}

    async def relax(self, args: Args) -> dict[str, Any]:
        check_args(args, {})
        self._refuse_commissioning("relax")
        await self._robot.relax()
        return {
            "state": self._robot.state.value,
            "detail": f"moving every segment to {REST_DEG} deg",
        }

    async def health(self, args: Args) -> dict[str, Any]:
        """``{"action": "clear", ["segment": k]}``: unlatch failures (after a repair)."""
        check_args(args, {"action": (str,), "segment": (int,)})
        if args.get("action") != "clear":
            raise CommandError(
                ErrorCode.BAD_ARGS, f"action must be 'clear', got {args.get('action')!r}"
            )
        segment = args.get("segment")
        if segment is not None and not 0 <= segment < self._n:
            raise CommandError(
                ErrorCode.BAD_ARGS, f"segment must be 0..{self._n - 1}, got {segment}"
            )
        cleared = await self._robot.clear_failures(segment)
        return {"cleared": cleared, "working_segments": list(self._robot.working)}

    async def learn(self, args: Args) -> dict[str, Any]:
        """Learn a gait over the working segments in a worker (``controller.daemon.learn``);
        ``{"action": "cancel"}``: cancel the run under way (:meth:`learn_cancel`)."""
        check_args(
            args,
            {"action": (str,), "budget_s": (int, float), "trials": (int,), "steps": (int,)},
        )
        action = args.get("action")
        action = "start" if action is None else action
        if action not in LEARN_ACTIONS:
            raise CommandError(
                ErrorCode.BAD_ARGS,
                f"action must be 'start' (the default) or 'cancel', got {args.get('action')!r}",
            )
        if action == "start":
            self._refuse_commissioning("learn")
        if action == "cancel":
            return await self.learn_cancel(args)
        if self._relearn.learning:
            raise CommandError(
                ErrorCode.REFUSED,
                "a gait is being learned already; see status (learn cancel stops it)",
            )
        working = self._robot.working
        if len(working) < MIN_WORKING_SEGMENTS:
            raise CommandError(
                ErrorCode.REFUSED,
                f"{len(working)} working segments cannot crawl: peristalsis needs "
                f"{MIN_WORKING_SEGMENTS}",
            )
        budget = float(args.get("budget_s", DEFAULT_BUDGET_S))
        trials = args.get("trials", DEFAULT_TRIALS)
        steps = args.get("steps", DEFAULT_STEPS)
        if not budget > 0 or trials < 1 or steps < 1:
            raise CommandError(
                ErrorCode.BAD_ARGS, "budget_s must be positive, trials and steps at least 1"
            )
        check_at_most("budget_s", budget, MAX_BUDGET_S)
        check_at_most("trials", trials, MAX_TRIALS)
        check_at_most("steps", steps, MAX_LEARN_STEPS)
        job = LearnJob(working, trials, steps, budget)
        self._relearn.learn(job)
        log.info("learn", working=list(working), trials=trials, budget_s=budget)
        return job.as_dict()

    async def learn_cancel(self, args: Args) -> dict[str, Any]:
        """Cancel the learning run under way: the ``learn`` command's (the robot carries on as
        it was) or a relearning run after a failure (the robot holds: ``holding``, the reason
        says it was cancelled; ``walk`` learns again). The worker is gone before the answer and
        nothing is kept. Allowed while the estop is latched; ``refused`` when no run is under
        way (or it ended before it could be stopped)."""
        given = sorted(key for key, value in args.items() if key != "action" and value is not None)
        if given:
            raise CommandError(
                ErrorCode.BAD_ARGS, f"learn cancel takes no other arguments, got {', '.join(given)}"
            )
        last = self._relearn.learn_job
        job = await self._relearn.cancel(CANCELLED_BY)
        if job is None:
            ended = "" if last is None else f" (the last one is {last.state}; see status)"
            raise CommandError(
                ErrorCode.REFUSED, f"no learning run to cancel: none is running{ended}"
            )
        if job.state != "cancelled":
            raise CommandError(
                ErrorCode.REFUSED,
                f"no learning run to cancel: it ended ({job.state}) before it could be stopped; "
                "see status",
            )
        robot = self._robot
        elapsed = (job.ended_s or job.started_s) - job.started_s
        detail = (
            f"cancelled the {'relearning' if job.relearning else 'learning'} run over segments "
            f"{' '.join(map(str, job.working))} after {elapsed:.1f} s ({job.trials_done} of "
            f"{job.trials} trials); its worker is stopped, nothing was kept; state "
            f"{robot.state.value}"
        )
        if job.relearning and robot.state is State.HOLDING:
            detail += " (walk learns a gait again)"
        return {
            "cancelled": "relearning" if job.relearning else "learn",  # which run
            "state": robot.state.value,
            "reason": robot.reason,
            "learning": job.as_dict(),
            "detail": detail,
        }

    async def fault(self, args: Args) -> dict[str, Any]:
        """Inject or clear a simulated fault (the simulator only; see ``sim.faults``).

        Through the runtime's fault injector: the in-process simulator's (``bus.port:
        sim://...``), or the control socket of a separate one (``sim.control_socket``: ``wormsim
        --pty --control PATH``). With ``at_step`` the fault waits until the loop begins that gait
        step (``status`` ``gait.step`` counts them; 0 is the first step walked): see
        :meth:`StepFaults.began <controller.daemon.faults.StepFaults.began>`. With
        ``duration_s`` the simulator clears it that long after it took effect, on its own clock.
        """
        injector = self._faults.injector
        if injector is None:
            raise CommandError(
                ErrorCode.NOT_SIM,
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
        check_args(args, allowed)
        action = args.get("action")
        servo, segment = args.get("servo"), args.get("segment")
        if action == "clear":
            try:
                count = await injector.clear(servo, segment)
            except ValueError as exc:
                raise CommandError(ErrorCode.BAD_ARGS, str(exc)) from None
            except WormdError as exc:
                raise CommandError(ErrorCode.SIM_UNREACHABLE, str(exc)) from None
            count += self._faults.drop(servo, segment, self._servo_map.ids)
            log.info("faults_cleared", servo=servo, segment=segment, count=count)
            return {"cleared": count}
        if action != "inject":
            raise CommandError(
                ErrorCode.BAD_ARGS, f"action must be 'inject' or 'clear', got {action!r}"
            )
        duration = args.get("duration_s")
        try:
            fault = injector.parse(args, self._n, self._servo_map.all_ids)
        except ValueError as exc:
            raise CommandError(ErrorCode.BAD_ARGS, str(exc)) from None
        at_step = args.get("at_step")
        if at_step is not None:
            if at_step < 0:
                raise CommandError(ErrorCode.BAD_ARGS, f"at_step must be >= 0, got {at_step}")
            next_step = self._robot.next_step()
            if at_step < next_step:
                raise CommandError(
                    ErrorCode.BAD_ARGS,
                    f"at_step {at_step} has begun already (the next step is {next_step})",
                )
            self._faults.hold(at_step, fault)
            log.warning("fault_pending", fault=fault.describe(), at_step=at_step)
            return {"pending": fault.describe(), "at_step": at_step, "duration_s": duration}
        try:
            await injector.inject(fault)
        except ValueError as exc:
            raise CommandError(ErrorCode.BAD_ARGS, str(exc)) from None
        except WormdError as exc:
            raise CommandError(ErrorCode.SIM_UNREACHABLE, str(exc)) from None
        log.warning("fault_injected", fault=fault.describe(), duration_s=duration)
        return {"injected": fault.describe(), "duration_s": duration}
