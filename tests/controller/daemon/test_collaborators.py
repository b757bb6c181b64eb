"""The runtime's collaborators alone: the bus link's bookkeeping on a fake clock, the report from
a snapshot, the command handlers' checks (no bus, no loop, no simulator)."""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import pytest

from controller.bus.bus import Bus, LineCounters
from controller.daemon.commands import (
    MAX_BUDGET_S,
    MAX_LEARN_STEPS,
    MAX_TRIALS,
    MAX_WALK_STEPS,
    CommandHandlers,
    check_args,
)
from controller.daemon.commissioning import Commissioning
from controller.daemon.config import Config, config_from_mapping
from controller.daemon.faults import StepFaults
from controller.daemon.latch import EstopLatch
from controller.daemon.learn import gait_name
from controller.daemon.link import BusLink
from controller.daemon.relearn import RelearnSupervisor
from controller.daemon.report import LoopStats, Report
from controller.daemon.runtime import model_params, servo_map_of
from controller.daemon.state import Snapshot, State
from controller.robot.health import HealthMonitor
from controller.robot.profile import LineInfo
from controller.robot.segments import make_segments
from controller.robot.stepper import builtin_gaits
from wormcore.errors import BusLostError
from wormcore.gaits import Gait
from wormcore.wire import CommandError, ErrorCode

# ---------------------------------------------------------------------------------------------
# Fakes


@dataclass
class FakeTransport:
    name: str = "/dev/fake-rs485"


@dataclass
class FakeBus:
    """What the link and the report read of a bus; ``reopen`` succeeds when ``opens``."""

    transport: FakeTransport = field(default_factory=FakeTransport)
    lost: bool = True
    lost_error: str | None = "write failed: [Errno 5] Input/output error"
    opens: bool = True
    reopens: int = 0
    counters: LineCounters = field(default_factory=LineCounters)

    async def reopen(self) -> None:
        self.reopens += 1
        if not self.opens:
            raise BusLostError("cannot reopen /dev/fake-rs485: No such file")
        self.lost = False


class FakeHost:
    """The runtime as the link sees it: a state, a pause, a take-over that may find nobody."""

    def __init__(self) -> None:
        self.state = State.WALKING
        self.pauses = 0
        self.answers = True
        self.resumed_with: list[bool] = []

    def pause_for_bus(self) -> None:
        self.pauses += 1
        self.state = State.HOLDING

    async def resume_bus(self, estop: bool) -> str | None:
        self.resumed_with.append(estop)
        if not self.answers:
            return None
        return "off" if estop else "on"


@dataclass
class FakeNotifier:
    statuses: list[str] = field(default_factory=list)
    watchdog_interval_s: float | None = None

    def status(self, text: str) -> None:
        self.statuses.append(text)


def config_with(**sections: Any) -> Config:
    return config_from_mapping(sections)


def link_on(
    bus: FakeBus, host: FakeHost, notifier: FakeNotifier | None = None, **settings: Any
) -> BusLink:
    section = config_with(bus={"reconnect_interval_s": 0.5, **settings}).bus
    return BusLink(cast(Bus, bus), section, 3, host, cast(Any, notifier))


def is_lost(link: BusLink) -> bool:
    """``link.lost`` now (a call, so that a type checker does not hold it from an assert)."""
    return link.lost


async def settle() -> None:
    """Let a reopening task run to its end."""
    for _ in range(3):
        await asyncio.sleep(0)


# ---------------------------------------------------------------------------------------------
# The bus link


def test_a_silent_line_is_lost_after_its_cycles_and_an_answer_resets_the_count() -> None:
    link = link_on(FakeBus(), FakeHost())
    link.line_silent()
    link.line_silent()
    link.line_answered()  # the count starts again
    link.line_silent()
    link.line_silent()
    with pytest.raises(BusLostError, match="no servo has answered for 3 cycles"):
        link.line_silent()
    assert not is_lost(link)  # the caller loses it (lose), with its clock


async def test_the_link_reopens_at_its_interval_on_its_clock_and_takes_the_servos_over() -> None:
    bus, host, notifier = FakeBus(), FakeHost(), FakeNotifier()
    link = link_on(bus, host, notifier)
    link.lose(BusLostError("ignored: the bus's own error wins"), 10.0)
    assert is_lost(link) and link.lost_since_s == 10.0 and link.losses == 1
    assert link.lost_error == bus.lost_error and host.pauses == 1
    assert notifier.statuses == [
        "bus lost for 0 s (write failed: [Errno 5] Input/output error): the servos hold their "
        "last goals; reopening /dev/fake-rs485 every 0.5 s; holding"
    ]
    await link.poll(10.2)  # before the interval: no attempt
    await settle()
    assert (link.reconnect_attempts, bus.reopens) == (0, 0)
    await link.poll(10.5)
    await settle()
    assert (link.reconnect_attempts, bus.reopens) == (1, 1)
    assert is_lost(link)  # the port is open again, but the servos are taken over next period
    await link.poll(10.52)
    assert not is_lost(link) and link.reconnects == 1 and host.resumed_with == [False]
    assert notifier.statuses[-1] == "bus restored after 0.5 s; holding"
    status = link.as_dict(11.0, lambda t: round(t - 10.0, 3))
    assert status["lost"] is False and status["losses"] == 1 and status["reconnects"] == 1
    assert status["reconnect_attempts"] == 0 and status["reconnect_interval_s"] == 0.5


async def test_a_failed_reopening_is_reported_and_retried_and_silence_is_no_restore() -> None:
    bus, host = FakeBus(opens=False), FakeHost()
    link = link_on(bus, host)
    link.lose(BusLostError("lost"), 0.0)
    await link.poll(0.5)
    await settle()
    await link.poll(0.6)  # the attempt failed: its error is kept
    assert link.reconnect_error == "cannot reopen /dev/fake-rs485: No such file"
    as_dict = link.as_dict(0.75, lambda t: t)
    assert (as_dict["lost_for_s"], as_dict["reconnect_attempts"]) == (0.75, 1)
    bus.opens, host.answers = True, False
    await link.poll(1.0)
    await settle()
    await link.poll(1.02)
    assert is_lost(link) and link.reconnect_error is not None
    assert "open again but no servo answers" in link.reconnect_error
    await link.poll(1.5)  # the port is open: the servos are asked again, at the interval
    assert link.reconnect_attempts == 3 and host.resumed_with == [False, False]
    host.answers = True
    await link.poll(2.0)
    assert not is_lost(link) and link.reconnects == 1


async def test_an_estop_while_lost_is_kept_until_the_bus_is_back_then_dropped() -> None:
    bus, host = FakeBus(lost=False), FakeHost()  # the line went quiet; the port is fine
    link = link_on(bus, host)
    link.lose(BusLostError("no servo has answered"), 0.0)
    error = link.refusal("estop", 0.0)
    link.keep_estop()
    assert error.code is ErrorCode.REFUSED and "sent the moment the bus is back" in error.message
    await link.poll(0.5)
    assert host.resumed_with == [True] and not is_lost(link)
    link.lose(BusLostError("again"), 1.0)
    await link.poll(1.5)
    assert host.resumed_with == [True, False]  # that estop was carried out, not kept


async def test_the_link_gives_up_after_lost_exit_s() -> None:
    link = link_on(FakeBus(opens=False), FakeHost(), lost_exit_s=2.0)
    link.lose(BusLostError("lost"), 0.0)
    await link.poll(1.9)
    with pytest.raises(BusLostError, match=r"lost for 2\.0 s \(bus.lost_exit_s is 2 s\)"):
        await link.poll(2.0)


def test_refusals_while_lost_name_the_command_and_the_reason_leads_with_the_loss() -> None:
    link = link_on(FakeBus(), FakeHost())
    assert link.reason("a reason", 0.0) == "a reason"  # up: the state's own
    link.lose(BusLostError("lost"), 0.0)
    error = link.refusal("walk", 3.0)
    assert error.code is ErrorCode.REFUSED
    assert error.message.startswith("bus lost for 3 s (write failed")
    assert error.message.endswith(". walk waits until the bus is back")
    assert link.reason("a reason", 3.0) == f"{link.lost_text(3.0)}; a reason"
    assert link.reason(None, 3.0) == link.lost_text(3.0)


# ---------------------------------------------------------------------------------------------
# The report


def parts(tmp_path: Path, **sections: Any) -> tuple[Config, dict[str, Any]]:
    config = config_with(state_dir=str(tmp_path), **sections)
    params = model_params(config)
    servo_map = servo_map_of(config.robot)
    segments = make_segments(servo_map, 250.0, 180.0, 1)
    health = HealthMonitor(servo_map, config.health, 110.0)
    relearn = RelearnSupervisor(
        params,
        config.relearn,
        config.refine,
        tmp_path,
        builtin_gaits(servo_map.n_segments),
        lockstep=False,
        period_s=0.02,
        cycle=lambda: health.cycle,
    )
    return config, {
        "servo_map": servo_map,
        "segments": segments,
        "health": health,
        "relearn": relearn,
    }


def snapshot(**fields: Any) -> Snapshot:
    base = Snapshot(
        now_s=105.0,
        started_s=100.0,
        state=State.WALKING,
        reason=None,
        working=(0, 1, 2, 3, 4, 5),
        gait_name="two-motion",
        steps_done=7,
        step_index=1,
        segment_phases=["gripped"] * 6,
        torque_on=True,
        odometry_mm=123.456,
        speed_mm_per_s=4.5,
        failures=[],
        step_end_cycles=collections.deque([10, 20]),
    )
    return dataclasses.replace(base, **fields)


def report_on(tmp_path: Path, bus: FakeBus, link: BusLink, **kwargs: Any) -> Report:
    _config, made = parts(tmp_path)
    stats = LoopStats(0.02)
    stats.durations_s.extend([0.001, 0.002, 0.004])
    return Report(
        segments=made["segments"],
        health=made["health"],
        stats=stats,
        bus=cast(Bus, bus),
        link=link,
        relearn=made["relearn"],
        faults=StepFaults(None),
        latch=EstopLatch(None),
        wire_time_s=0.0125,
        telemetry_hz=kwargs.pop("telemetry_hz", 10.0),
        summary_interval_s=kwargs.pop("summary_interval_s", 60.0),
        **kwargs,
    )


def test_status_and_telemetry_come_from_the_snapshot(tmp_path: Path) -> None:
    bus = FakeBus(lost=False, lost_error=None)
    link = link_on(bus, FakeHost())
    report = report_on(tmp_path, bus, link)
    snap = snapshot()
    event = report.telemetry(snap)
    assert event["t_s"] == 5.0 and event["state"] == "walking" and event["step"] == 7
    assert event["gait"] == "two-motion" and event["odometry_mm"] == 123.46
    assert event["bus_lost"] is False and "true_position_mm" not in event
    assert event["angles_deg"] == [None] * 6  # nothing read yet
    assert event["cycle_p99_ms"] == 4.0
    status = report.status(snap)
    assert status["gait"] == {
        "name": "two-motion",
        "step": 7,
        "phase": 1,
        "segment_phases": ["gripped"] * 6,
    }
    assert status["step_end_cycles"] == [10, 20] and status["torque"] == "on"
    assert status["loop"]["wire_time_ms"] == 12.5 and status["sim"] is None
    assert status["bus"]["port"] == "/dev/fake-rs485" and status["bus"]["lost"] is False
    assert [s["health"] for s in status["segments"]] == ["ok"] * 6
    assert report.status(snapshot(gait_name=None, state=State.IDLE))["gait"] is None


def test_a_lost_bus_leads_the_reason_and_the_summary(tmp_path: Path) -> None:
    bus, host, notifier = FakeBus(), FakeHost(), FakeNotifier()
    link = link_on(bus, host)
    published: list[dict[str, Any]] = []
    report = report_on(
        tmp_path,
        bus,
        link,
        telemetry_hz=10.0,
        summary_interval_s=1.0,
        notifier=cast(Any, notifier),
        publish=published.append,
    )
    link.lose(BusLostError("lost"), 101.0)
    report.start(0.0)
    snap = snapshot(state=State.HOLDING, reason="a reason")
    assert report.status(snap)["reason"] == f"{link.lost_text(105.0)}; a reason"
    assert report.status(snap)["bus"]["lost_since_s"] == 1.0
    report.after_cycle(0.5, lambda: snap)  # telemetry (its first), no summary yet
    report.after_cycle(0.55, lambda: snap)  # too soon for another telemetry event
    assert len(published) == 1 and published[0]["bus_lost"] is True and notifier.statuses == []
    report.after_cycle(1.0, lambda: snap)
    assert len(published) == 2
    assert notifier.statuses == [f"{link.lost_text(105.0)}; holding, 123 mm, cycle p99 4.0 ms"]


# ---------------------------------------------------------------------------------------------
# The command handlers


class FakeRobot:
    """The runtime as the handlers see it; records what they ask of it."""

    def __init__(self) -> None:
        self.state = State.IDLE
        self.reason: str | None = None
        self.working: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
        self.gait_name: str | None = None
        self.asked: list[tuple[Any, ...]] = []

    def now_s(self) -> float:
        return 0.0

    def next_step(self) -> int:
        return 0

    def status(self) -> dict[str, Any]:
        return {"state": self.state.value}

    async def walk(self, name: str, gait: Gait, steps: int | None) -> None:
        self.asked.append(("walk", name, steps))
        self.state = State.WALKING

    async def walk_after_relearning(self, steps: int | None) -> None:
        self.asked.append(("relearn", steps))
        self.state = State.RELEARNING

    def stop(self) -> bool:
        return self.state is State.WALKING

    async def estop(self) -> None:
        self.asked.append(("estop",))

    def estop_while_lost(self) -> None:
        self.asked.append(("estop_while_lost",))

    def arm(self) -> bool:
        self.asked.append(("arm",))
        return False

    async def relax(self) -> None:
        self.asked.append(("relax",))

    async def clear_failures(self, segment: int | None) -> list[int]:
        self.asked.append(("clear", segment))
        return []


def handlers_on(
    tmp_path: Path, robot: FakeRobot, link: BusLink | None = None
) -> tuple[CommandHandlers, list[int]]:
    config, made = parts(tmp_path)
    released: list[int] = []
    handlers = CommandHandlers(
        robot,
        commissioning=Commissioning(
            robot,  # type: ignore[arg-type]
            FakeBus(lost=False, lost_error=None),  # type: ignore[arg-type]
            made["servo_map"],
            state_dir=tmp_path,
            latch=EstopLatch(None),
            period_s=0.02,
            line=lambda: LineInfo(port="sim://x", baud=115200, echo=False),
        ),
        link=link or link_on(FakeBus(lost=False, lost_error=None), FakeHost()),
        relearn=made["relearn"],
        faults=StepFaults(None),
        latch=EstopLatch(None),
        gait=config.gait,
        relearn_settings=config.relearn,
        servo_map=made["servo_map"],
        release_clock=lambda: released.append(1),
    )
    return handlers, released


async def refused(handlers: CommandHandlers, cmd: str, args: dict[str, Any]) -> CommandError:
    with pytest.raises(CommandError) as info:
        await handlers.handle(cmd, args)
    return info.value


def test_check_args_refuses_unknown_arguments_and_wrong_types() -> None:
    allowed = {"steps": (int,), "budget_s": (int, float)}
    check_args({"steps": 3, "budget_s": 1.5}, allowed)
    check_args({"steps": None}, allowed)  # None is "not given"
    with pytest.raises(
        CommandError, match=r"unknown argument 'gait' \(arguments: steps, budget_s\)"
    ):
        check_args({"gait": "x"}, allowed)
    with pytest.raises(CommandError, match="argument 'steps' must be int, got True"):
        check_args({"steps": True}, allowed)  # a bool is no int
    with pytest.raises(CommandError, match="argument 'budget_s' must be int or float, got '1'"):
        check_args({"budget_s": "1"}, allowed)
    with pytest.raises(CommandError, match=r"\(arguments: none\)") as info:
        check_args({"x": 1}, {})
    assert info.value.code is ErrorCode.BAD_ARGS


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_check_args_refuses_numbers_that_are_not_finite(value: float) -> None:
    with pytest.raises(CommandError, match="argument 'budget_s' must be a finite number") as info:
        check_args({"budget_s": value}, {"budget_s": (int, float)})
    assert info.value.code is ErrorCode.BAD_ARGS


async def test_learn_and_walk_arguments_are_bounded(tmp_path: Path) -> None:
    robot = FakeRobot()
    handlers, _released = handlers_on(tmp_path, robot)
    cases = [
        ("learn", {"budget_s": json.loads("Infinity")}, "must be a finite number, got inf"),
        ("learn", {"budget_s": MAX_BUDGET_S + 1}, f"budget_s may be at most {MAX_BUDGET_S:g}"),
        ("learn", {"trials": 10**8}, f"trials may be at most {MAX_TRIALS}, got 100000000"),
        ("learn", {"steps": MAX_LEARN_STEPS + 1}, f"steps may be at most {MAX_LEARN_STEPS}"),
        ("walk", {"steps": MAX_WALK_STEPS + 1}, f"steps may be at most {MAX_WALK_STEPS}"),
    ]
    for cmd, args, message in cases:
        error = await refused(handlers, cmd, args)
        assert error.code is ErrorCode.BAD_ARGS and message in error.message, (cmd, args)
    assert robot.asked == []
    reply = await handlers.handle("walk", {"steps": MAX_WALK_STEPS})
    assert reply["steps"] == MAX_WALK_STEPS  # the bound itself is allowed


async def test_the_handlers_check_arguments_and_state_before_asking_the_robot(
    tmp_path: Path,
) -> None:
    robot = FakeRobot()
    handlers, released = handlers_on(tmp_path, robot)
    error = await refused(handlers, "dance", {})
    assert (error.code, error.message) == (ErrorCode.UNKNOWN_COMMAND, "unknown command 'dance'")
    error = await refused(handlers, "walk", {"steps": 0})
    assert (error.code, error.message) == (ErrorCode.BAD_ARGS, "steps must be at least 1, got 0")
    error = await refused(handlers, "walk", {"gait": "moonwalk"})
    assert error.code is ErrorCode.BAD_ARGS and error.message.startswith("unknown gait 'moonwalk'")
    error = await refused(handlers, "health", {"action": "reset"})
    assert error.message == "action must be 'clear', got 'reset'"
    error = await refused(handlers, "health", {"action": "clear", "segment": 6})
    assert error.message == "segment must be 0..5, got 6"
    error = await refused(handlers, "learn", {"budget_s": 0})
    assert error.message == "budget_s must be positive, trials and steps at least 1"
    error = await refused(handlers, "fault", {"action": "inject"})
    assert error.code is ErrorCode.NOT_SIM
    robot.state, robot.reason = State.IMMOBILE, "only 2 segments work"
    error = await refused(handlers, "walk", {})
    assert (error.code, error.message) == (
        ErrorCode.REFUSED,
        "the robot is immobile: only 2 segments work",
    )
    assert robot.asked == []  # nothing refused reached the robot
    assert await handlers.handle("status", {}) == {"state": "immobile"}
    assert released == [1] * 6  # every command but the queries and the unknown one
    robot.state = State.IDLE
    reply = await handlers.handle("walk", {"steps": 2})
    assert reply == {"state": "walking", "gait": "two-motion", "steps": 2}
    assert robot.asked == [("walk", "two-motion", 2)]
    assert await handlers.handle("stop", {}) == {
        "state": "stopping",
        "detail": "finishing the step, then holding",
    }


async def test_a_walk_with_failed_segments_and_no_gait_for_the_rest_relearns_first(
    tmp_path: Path,
) -> None:
    robot = FakeRobot()
    robot.working = (0, 1, 2, 4, 5)
    handlers, _released = handlers_on(tmp_path, robot)
    assert gait_name(robot.working) not in handlers._relearn.gaits
    reply = await handlers.handle("walk", {"steps": 3})
    assert reply == {"state": "relearning", "gait": None, "steps": 3}
    assert robot.asked == [("relearn", 3)]


async def test_while_the_bus_is_lost_bus_commands_are_refused_and_an_estop_kept(
    tmp_path: Path,
) -> None:
    robot, host = FakeRobot(), FakeHost()
    link = link_on(FakeBus(), host)
    link.lose(BusLostError("lost"), 0.0)
    handlers, released = handlers_on(tmp_path, robot, link)
    error = await refused(handlers, "walk", {})
    assert error.code is ErrorCode.REFUSED and error.message.endswith(
        "walk waits until the bus is back"
    )
    error = await refused(handlers, "estop", {})
    assert "Torque off cannot reach the servos now" in error.message
    assert robot.asked == [("estop_while_lost",)] and released == []
    assert (await handlers.handle("status", {}))["state"] == "idle"  # no bus needed
    await link.poll(0.5)  # the port reopens ...
    await settle()
    await link.poll(0.52)  # ... and the servos are taken over
    assert host.resumed_with == [True]  # the kept estop: torque off at the take-over
