"""The ``commissioning`` state and its commands: bringing the robot's servos up through the daemon.

The daemon owns the bus, so commissioning goes through it, also while no servo answers (a
wrong baud rate, servos without power: the line is silent but the port is open; only a port
that failed refuses): ``commission`` (``action`` ``enter``) stops the control loop's traffic
(no gait runs, no goals are written, no servo is read by the loop, a lost line is not polled)
and hands the line to one commissioning job at a time; ``commission`` (``action`` ``done``)
takes the servos over again (safe torque-on; on a line still silent, the bus link does once
they answer) with the profile just written, and the daemon is ``idle``.

The jobs (``controller.robot.commission``):

- ``scan``: who answers, at which baud rate, with which ROM settings;
- ``servo``: one servo's register read or written (``get``, ``set``, with ``flash``), or its ID
  changed (``set-id``);
- ``baud``: the whole line moved to another baud rate;
- ``calibrate`` (``what`` ``zero`` or ``press``): the offsets and signs, then the press currents
  and the wall, into the profile; ``calibrate zero`` with ``stage`` ``limp`` only turns torque
  off (``wormctl`` sends it first and then asks the person to hold the links straight);
- ``selftest``: every segment contracted, expanded to the wall, gripping and let go;
- ``profile``: the profile and its age (in any state: it only reads a file).

A job runs as a task of its own: its progress (``fraction``, ``message``) shows in ``status``
(``commissioning.job``) while the command waits for it, and an ``estop`` cancels it (the estop's
torque-off comes first, then the job is gone before the estop's answer). Each returns its
report's ``as_dict()`` with ``text``: the table a person reads (``wormctl`` prints it).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from collections.abc import Awaitable, Callable, Coroutine, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import structlog

from controller.bus.bus import Bus
from controller.daemon.latch import EstopLatch
from controller.daemon.state import LOGGER, State
from controller.robot.commission import CommissioningError, Sleep
from controller.robot.commission.baud import change_baud
from controller.robot.commission.calibrate import calibrate_press, calibrate_zero
from controller.robot.commission.registers import get_register, set_id, set_register
from controller.robot.commission.scan import ALL_BAUDS, scan
from controller.robot.commission.selftest import selftest
from controller.robot.profile import (
    LineInfo,
    Profile,
    ProfileError,
    load_profile,
    profile_age_s,
    profile_path,
    save_profile,
)
from controller.robot.segments import DEFAULT_GRIP_FRACTION, ServoMap
from wormcore import protocol as proto
from wormcore.wire import CommandError, ErrorCode

log = structlog.get_logger(LOGGER)

#: The commissioning commands (the ``commission`` command itself enters and leaves the state).
COMMISSIONING_COMMANDS = (
    "commission",
    "scan",
    "servo",
    "baud",
    "calibrate",
    "selftest",
    "profile",
)
#: The commands that need the ``commissioning`` state.
NEEDS_COMMISSIONING = frozenset({"scan", "servo", "baud", "calibrate", "selftest"})
#: The actions of ``commission`` and ``servo``; the calibrations.
COMMISSION_ACTIONS = ("enter", "done")
SERVO_ACTIONS = ("get", "set", "set-id")
CALIBRATIONS = ("zero", "press")
#: The stages of ``calibrate zero``: ``limp`` (torque off, so that a person can hold the links
#: straight) and ``measure`` (the default: torque off if it is not, the positions read, the signs
#: checked).
ZERO_STAGES = ("limp", "measure")
#: After the zero positions are read, the time a person has to let go of the links before the
#: sign check moves them (s).
LET_GO_S = 2.0

Args = dict[str, Any]


class CommissionHost(Protocol):
    """The runtime as commissioning sees it."""

    @property
    def state(self) -> State: ...

    async def enter_commissioning(self) -> None:
        """Stop the loop's traffic (walking refused by the caller already)."""

    async def leave_commissioning(self) -> None:
        """Take the servos over again with the profile as it is now; ``idle``."""


@dataclass
class Job:
    """The commissioning job under way."""

    name: str
    started_s: float
    fraction: float = 0.0
    message: str = "starting"

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "fraction": round(self.fraction, 3),
            "message": self.message,
            "elapsed_s": round(time.monotonic() - self.started_s, 1),
        }


def _check_args(args: Mapping[str, Any], allowed: Mapping[str, tuple[type, ...]]) -> None:
    for key, value in args.items():
        types = allowed.get(key)
        if types is None:
            known = ", ".join(allowed) or "none"
            raise CommandError(ErrorCode.BAD_ARGS, f"unknown argument {key!r} (arguments: {known})")
        if isinstance(value, bool) and bool not in types:
            raise CommandError(ErrorCode.BAD_ARGS, f"{key} must not be a boolean")
        if not isinstance(value, types):
            names = " or ".join(t.__name__ for t in types)
            raise CommandError(ErrorCode.BAD_ARGS, f"{key} must be {names}, got {value!r}")


def _result(report: Any) -> dict[str, Any]:
    """A report's dict with its text for a person."""
    result: dict[str, Any] = dict(report.as_dict())
    result["text"] = report.text()
    return result


class Commissioning:
    """The commissioning commands and the job under way."""

    def __init__(
        self,
        host: CommissionHost,
        bus: Bus,
        config_map: ServoMap,
        *,
        state_dir: Path,
        latch: EstopLatch,
        period_s: float,
        line: Callable[[], LineInfo],
        grip_fraction: float = DEFAULT_GRIP_FRACTION,
        config_baud: int | None = None,
        sleep: Sleep = asyncio.sleep,
    ) -> None:
        """``config_map``: the config's servos, signs and limits (the procedures apply the
        profile's calibration to it themselves); ``period_s``: the procedures' cycle;
        ``line()``: the line as the profile records it; ``sleep``: the procedures' waits (in
        lockstep a mere yield: the goal packets are the simulator's clock); ``grip_fraction``:
        the grip current, as a fraction of stall, at which ``calibrate press`` measures the hold
        (``grip.current_fraction_of_stall``); ``config_baud``: the config's ``bus.baud``, for
        ``baud`` to say whether the config must change (None: not known)."""
        self._host = host
        self._bus = bus
        self._servo_map = config_map
        self.state_dir = state_dir
        self._latch = latch
        self._period_s = period_s
        self._line = line
        self._sleep = sleep
        self._grip_fraction = grip_fraction
        self._config_baud = config_baud
        self.job: Job | None = None
        self._task: asyncio.Task[dict[str, Any]] | None = None
        self._handlers: dict[str, Callable[[Args], Awaitable[dict[str, Any]]]] = {
            "commission": self.commission,
            "scan": self.scan,
            "servo": self.servo,
            "baud": self.baud,
            "calibrate": self.calibrate,
            "selftest": self.selftest,
            "profile": self.profile,
        }

    @property
    def profile_file(self) -> Path:
        return profile_path(self.state_dir)

    async def handle(self, cmd: str, args: Args) -> dict[str, Any]:
        if cmd != "profile" and self._bus.lost:  # the port itself failed (a silent line is not)
            raise CommandError(
                ErrorCode.REFUSED,
                f"{cmd} needs the port, which is lost ({self._bus.lost_error}); it waits until "
                "the port is back",
            )
        if cmd in NEEDS_COMMISSIONING and self._host.state is not State.COMMISSIONING:
            raise CommandError(
                ErrorCode.REFUSED,
                f"{cmd} needs the commissioning state (no gait runs): `wormctl commission` "
                f"first (the robot is {self._host.state.value})",
            )
        return await self._handlers[cmd](args)

    def as_dict(self) -> dict[str, Any]:
        """``status``'s ``commissioning``: the job under way, and the profile's file."""
        return {
            "job": None if self.job is None else self.job.as_dict(),
            "profile": str(self.profile_file),
        }

    # ------------------------------------------------------------------------- jobs

    async def _run(
        self, name: str, work: Callable[[Job], Coroutine[Any, Any, dict[str, Any]]]
    ) -> dict[str, Any]:
        """Run one job as a task of its own (an estop cancels it); one at a time."""
        if self.job is not None:
            raise CommandError(
                ErrorCode.REFUSED,
                f"{self.job.name} is under way ({self.job.message}); wait for it to finish",
            )
        job = self.job = Job(name, time.monotonic())
        task = self._task = asyncio.create_task(work(job), name=f"commissioning-{name}")
        log.info("commissioning_job", job=name)
        try:
            result = await asyncio.shield(task)
        except CommissioningError as exc:
            log.warning("commissioning_job_failed", job=name, error=str(exc))
            raise CommandError(ErrorCode.REFUSED, str(exc)) from None
        except ProfileError as exc:
            raise CommandError(ErrorCode.REFUSED, str(exc)) from None
        except asyncio.CancelledError:
            if task.cancelled():  # the estop's doing, not the caller's
                raise CommandError(
                    ErrorCode.REFUSED, f"{name} was cancelled by the estop; torque is off"
                ) from None
            raise
        finally:
            if task.done():
                self.job = None
                self._task = None
        log.info("commissioning_job_done", job=name, s=round(time.monotonic() - job.started_s, 1))
        return result

    async def cancel(self) -> bool:
        """Cancel the job under way (the estop: it has turned torque off already); True if one
        was. The job's task is gone when this returns."""
        task = self._task
        if task is None or task.done():
            return False
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
        self.job = None
        self._task = None
        return True

    @staticmethod
    def _progress(job: Job) -> Callable[[float, str], None]:
        def progress(fraction: float, message: str) -> None:
            job.fraction = min(max(float(fraction), 0.0), 1.0)
            job.message = message

        return progress

    # ------------------------------------------------------------------------- the commands

    async def commission(self, args: Args) -> dict[str, Any]:
        _check_args(args, {"action": (str,)})
        action = args.get("action", "enter")
        if action not in COMMISSION_ACTIONS:
            raise CommandError(
                ErrorCode.BAD_ARGS,
                f"action must be one of {', '.join(COMMISSION_ACTIONS)}, got {action!r}",
            )
        state = self._host.state
        if action == "enter":
            if state is State.COMMISSIONING:
                return {"state": state.value, "detail": "commissioning already"}
            self._latch.check("commission")
            if state in (State.WALKING, State.RELEARNING):
                raise CommandError(
                    ErrorCode.REFUSED,
                    f"the robot is {state.value}: `wormctl stop` (and wait for it to hold) first",
                )
            await self._host.enter_commissioning()
            log.warning("commissioning", done="the loop's traffic stopped; no gait runs")
            return {
                "state": State.COMMISSIONING.value,
                "detail": "commissioning: no gait runs; `wormctl commission --done` to leave",
            }
        if state is not State.COMMISSIONING:
            return {"state": state.value, "detail": "not commissioning: nothing to leave"}
        if self.job is not None:
            raise CommandError(
                ErrorCode.REFUSED, f"{self.job.name} is under way; wait for it to finish"
            )
        await self._host.leave_commissioning()
        log.warning("commissioning_done", state=self._host.state.value)
        return {"state": self._host.state.value, "detail": "servos taken over again"}

    async def scan(self, args: Args) -> dict[str, Any]:
        _check_args(args, {"baud": (int,), "all_bauds": (bool,)})
        baud = args.get("baud")
        if baud is not None and args.get("all_bauds"):
            raise CommandError(ErrorCode.BAD_ARGS, "give baud or all_bauds, not both")
        if baud is not None and baud not in proto.BAUD_RATE_CODES.values():
            rates = ", ".join(map(str, proto.BAUD_RATE_CODES.values()))
            raise CommandError(ErrorCode.BAD_ARGS, f"baud must be one of {rates}, got {baud}")
        bauds = ALL_BAUDS if args.get("all_bauds") else (None if baud is None else (baud,))

        async def work(job: Job) -> dict[str, Any]:
            report = await scan(
                self._bus, self._servo_map.all_ids, bauds=bauds, progress=self._progress(job)
            )
            return _result(report)

        return await self._run("scan", work)

    async def servo(self, args: Args) -> dict[str, Any]:
        _check_args(
            args,
            {
                "id": (int,),
                "action": (str,),
                "register": (str,),
                "value": (int, float),
                "flash": (bool,),
                "new": (int,),
            },
        )
        servo_id = args.get("id")
        action = args.get("action")
        if servo_id is None or action not in SERVO_ACTIONS:
            raise CommandError(
                ErrorCode.BAD_ARGS,
                f"servo needs an id and an action ({', '.join(SERVO_ACTIONS)})",
            )
        if action == "get":
            if args.get("register") is None:
                raise CommandError(ErrorCode.BAD_ARGS, "servo get needs a register")

            async def get(job: Job) -> dict[str, Any]:
                return _result(await get_register(self._bus, servo_id, args["register"]))

            return await self._run("servo get", get)
        if action == "set":
            if args.get("register") is None or args.get("value") is None:
                raise CommandError(ErrorCode.BAD_ARGS, "servo set needs a register and a value")

            async def put(job: Job) -> dict[str, Any]:
                written = await set_register(
                    self._bus,
                    servo_id,
                    args["register"],
                    float(args["value"]),
                    flash=bool(args.get("flash", False)),
                )
                return _result(written)

            return await self._run("servo set", put)
        new = args.get("new")
        if new is None:
            raise CommandError(ErrorCode.BAD_ARGS, "servo set-id needs the new ID (new)")

        async def renumber(job: Job) -> dict[str, Any]:
            job.message = f"servo {servo_id} -> {new}: writing, flashing, rebooting"
            moved = await set_id(self._bus, servo_id, new)
            configured = new in self._servo_map.all_ids
            return _result(dataclasses.replace(moved, configured=configured))

        return await self._run("servo set-id", renumber)

    async def baud(self, args: Args) -> dict[str, Any]:
        _check_args(args, {"baud": (int,)})
        baud = args.get("baud")
        if not isinstance(baud, int) or baud not in proto.BAUD_RATE_CODES.values():
            rates = ", ".join(map(str, proto.BAUD_RATE_CODES.values()))
            raise CommandError(ErrorCode.BAD_ARGS, f"baud must be one of {rates}, got {baud!r}")

        async def work(job: Job) -> dict[str, Any]:
            change = await change_baud(
                self._bus, self._servo_map.all_ids, baud, progress=self._progress(job)
            )
            return _result(dataclasses.replace(change, config_baud=self._config_baud))

        return await self._run("baud", work)

    async def calibrate(self, args: Args) -> dict[str, Any]:
        _check_args(args, {"what": (str,), "stage": (str,)})
        what = args.get("what")
        if what not in CALIBRATIONS:
            raise CommandError(
                ErrorCode.BAD_ARGS,
                f"calibrate needs what: one of {', '.join(CALIBRATIONS)}, got {what!r}",
            )
        stage = args.get("stage", "measure")
        if stage not in ZERO_STAGES or (stage == "limp" and what != "zero"):
            raise CommandError(
                ErrorCode.BAD_ARGS,
                f"stage is for calibrate zero: one of {', '.join(ZERO_STAGES)}, got {stage!r}",
            )
        if stage == "limp":  # torque off: a person can now hold the links straight
            return await self._run("calibrate zero", self._limp)
        self._latch.check("calibrate")
        if what == "zero":
            return await self._run("calibrate zero", self._calibrate_zero)
        return await self._run("calibrate press", self._calibrate_press)

    async def _limp(self, job: Job) -> dict[str, Any]:
        await self._bus.write_register(
            self._servo_map.all_ids, "torque_enable", int(proto.TorqueMode.OFF)
        )
        log.warning("commissioning_limp", done="torque off on every servo")
        detail = (
            "torque off on every servo: hold every segment's links straight, then "
            "`wormctl calibrate zero --yes` measures"
        )
        return {"torque": "off", "detail": detail, "text": detail}

    async def _calibrate_zero(self, job: Job) -> dict[str, Any]:
        async def let_go() -> None:
            job.message = f"positions read: let go of the links (the sign check in {LET_GO_S:g} s)"
            await self._sleep(LET_GO_S)

        result = await calibrate_zero(
            self._bus,
            self._servo_map,
            period_s=self._period_s,
            line=self._line(),
            grip_fraction=self._grip_fraction,
            before_sign_check=let_go,
            progress=self._progress(job),
            sleep=self._sleep,
        )
        save_profile(self.profile_file, result.profile)
        log.warning("profile_written", path=str(self.profile_file), calibration="zero")
        return self._saved(_result(result))

    async def _calibrate_press(self, job: Job) -> dict[str, Any]:
        profile = self._load()
        result = await calibrate_press(
            self._bus,
            self._servo_map,
            profile,
            period_s=self._period_s,
            grip_fraction=self._grip_fraction,
            line=self._line(),
            progress=self._progress(job),
            sleep=self._sleep,
        )
        save_profile(self.profile_file, result.profile)
        log.warning("profile_written", path=str(self.profile_file), calibration="press")
        return self._saved(_result(result))

    def _saved(self, result: dict[str, Any]) -> dict[str, Any]:
        result["profile"] = str(self.profile_file)
        result["text"] = f"{result['text']}\nprofile written to {self.profile_file}"
        return result

    def _load(self) -> Profile:
        return load_profile(self.profile_file, self._servo_map.ids)

    async def selftest(self, args: Args) -> dict[str, Any]:
        _check_args(args, {})
        self._latch.check("selftest")

        async def work(job: Job) -> dict[str, Any]:
            report = await selftest(
                self._bus,
                self._servo_map,
                self._load(),
                period_s=self._period_s,
                progress=self._progress(job),
                sleep=self._sleep,
            )
            result = _result(report)
            result["passed"] = report.passed
            return result

        return await self._run("selftest", work)

    async def profile(self, args: Args) -> dict[str, Any]:
        _check_args(args, {})
        path = self.profile_file
        try:
            profile = load_profile(path, self._servo_map.ids)
        except ProfileError as exc:
            raise CommandError(ErrorCode.REFUSED, str(exc)) from None
        result: dict[str, Any] = {"path": str(path), "profile": profile.as_dict()}
        result["age_s"] = round(profile_age_s(profile), 1)
        result["text"] = profile.text()
        return result
