"""``learn cancel`` (``{"cmd": "learn", "args": {"action": "cancel"}}``): the learning run under
way stops, its worker is gone before the answer, nothing is kept; a relearning run leaves the
robot holding. The handlers' checks alone, then the real daemon on the simulated robot."""

from __future__ import annotations

import asyncio
import multiprocessing
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.daemon.commands import CANCELLED_BY
from controller.tools.wormctl import request
from sim.robot import SimRobot
from tests.controller.daemon.test_collaborators import FakeRobot, handlers_on, refused
from tests.controller.daemon.test_daemon import call, make_config, robot_on, running
from wormcore.params import Course, RobotParams
from wormcore.wire import ErrorCode

pytestmark = pytest.mark.timeout(180)

CANCEL = {"action": "cancel"}
#: A relearning run that cannot end by itself within a test.
ENDLESS_RELEARN = {"relearn": {"trials": 200_000, "steps": 140, "budget_s": 3600}}


@pytest.fixture
def short_dir() -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix="lc", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def workers() -> list[multiprocessing.process.BaseProcess]:
    """The learning workers alive (the daemon runs in this process: they are its children)."""
    return [p for p in multiprocessing.active_children() if p.name == "wormd-learn"]


async def until(what: str, check: Any, timeout_s: float = 60.0) -> Any:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        value = await check()
        if value:
            return value
        await asyncio.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout_s} s")


async def learning_under_way(path: Path) -> dict[str, Any]:
    """Once the worker is alive and has reported trials: the status."""

    async def check() -> dict[str, Any] | None:
        status = await call(path, "status")
        learning = status["learning"]
        return status if workers() and learning and learning["trials_done"] > 0 else None

    status: dict[str, Any] = await until("learning under way", check)
    assert status["learning"]["state"] == "running"
    return status


async def refusal(path: Path, args: dict[str, Any]) -> dict[str, Any]:
    reply = await request(path, "learn", args)
    assert reply["ok"] is False, reply
    error: dict[str, Any] = reply["error"]
    return error


# ---- the handlers' checks -------------------------------------------------------------------


async def test_learn_cancel_arguments_and_nothing_to_cancel(tmp_path: Path) -> None:
    robot = FakeRobot()
    handlers, _released = handlers_on(tmp_path, robot)
    error = await refused(handlers, "learn", {"action": "stop"})
    assert error.code is ErrorCode.BAD_ARGS
    assert error.message == "action must be 'start' (the default) or 'cancel', got 'stop'"
    error = await refused(handlers, "learn", {"action": "cancel", "budget_s": 5})
    assert (error.code, error.message) == (
        ErrorCode.BAD_ARGS,
        "learn cancel takes no other arguments, got budget_s",
    )
    error = await refused(handlers, "learn", {"action": 1})
    assert error.code is ErrorCode.BAD_ARGS and "'action' must be str" in error.message
    error = await refused(handlers, "learn", CANCEL)
    assert (error.code, error.message) == (
        ErrorCode.REFUSED,
        "no learning run to cancel: none is running",
    )
    # latched: learn is refused, its cancel is not (it only makes things safer)
    handlers._latch.set("estop command")
    assert (await refused(handlers, "learn", {})).code is ErrorCode.ESTOPPED
    error = await refused(handlers, "learn", CANCEL)
    assert error.code is ErrorCode.REFUSED and "none is running" in error.message
    assert robot.asked == []


# ---- the daemon -----------------------------------------------------------------------------


async def test_cancelling_a_learn_run_kills_its_worker_and_the_robot_walks_on(
    short_dir: Path,
) -> None:
    async with running(make_config(short_dir, "lc-learn"), robot_on()) as (path, _task):
        error = await refusal(path, CANCEL)
        assert error == {
            "code": "refused",
            "message": "no learning run to cancel: none is running",
        }
        await call(path, "walk")
        started = await call(path, "learn", trials=200_000, budget_s=3600)
        assert started["state"] == "running" and started["relearning"] is False
        await learning_under_way(path)
        reply = await call(path, "learn", **CANCEL)
        assert not workers()  # gone before the answer
        assert reply["cancelled"] == "learn" and reply["state"] == "walking"
        assert reply["learning"]["state"] == "cancelled"
        assert 0 < reply["learning"]["trials_done"] < 200_000
        assert reply["detail"].startswith("cancelled the learning run over segments 0 1 2 3 4 5")
        assert "its worker is stopped, nothing was kept; state walking" in reply["detail"]
        status = await call(path, "status")
        assert status["state"] == "walking" and status["reason"] is None
        assert status["learning"]["state"] == "cancelled"
        assert status["learning"]["message"] == f"cancelled by {CANCELLED_BY}; nothing was kept"
        assert not list((short_dir / "state").glob("*.npz"))
        error = await refusal(path, CANCEL)  # a second cancel: nothing left to cancel
        assert error == {
            "code": "refused",
            "message": "no learning run to cancel: none is running (the last one is cancelled; "
            "see status)",
        }
        # and the next learn runs as ever
        await call(path, "learn", trials=200, steps=20, budget_s=60)

        async def done() -> bool:
            return bool((await call(path, "status"))["learning"]["state"] != "running")

        await until("the next learn done", done)
        status = await call(path, "status")
        assert status["learning"]["state"] == "done" and status["state"] == "walking"
        assert (short_dir / "state" / "learned-012345.npz").is_file()


async def test_cancelling_a_relearning_run_leaves_the_robot_holding(short_dir: Path) -> None:
    robot = robot_on()
    config = make_config(short_dir, "lc-relearn", **ENDLESS_RELEARN)
    async with running(config, robot) as (path, _task):
        await call(path, "walk")
        await asyncio.sleep(1.0)
        await call(path, "fault", action="inject", segment=2, kind="dead")
        status = await learning_under_way(path)
        assert status["state"] == "relearning" and status["learning"]["relearning"] is True
        reply = await call(path, "learn", **CANCEL)
        assert not workers()
        assert reply["cancelled"] == "relearning" and reply["state"] == "holding"
        reason = (
            f"relearning cancelled by {CANCELLED_BY} (a gait over segments 0, 1, 3, 4, 5); walk "
            "learns one again, walk GAIT walks a known gait"
        )
        assert reply["reason"] == reason
        assert reply["detail"].endswith("state holding (walk learns a gait again)")
        # the robot holds, torque on, on the segments that work; it stays so
        held_at = robot.true_position_mm
        await asyncio.sleep(1.0)
        status = await call(path, "status")
        assert status["state"] == "holding" and status["reason"] == reason
        assert status["torque"] == "on" and status["working_segments"] == [0, 1, 3, 4, 5]
        assert status["learning"]["state"] == "cancelled" and status["resumes"] == []
        assert abs(robot.true_position_mm - held_at) < 5.0
        assert not list((short_dir / "state").glob("*.npz"))
        error = await refusal(path, CANCEL)
        assert error["code"] == "refused" and "the last one is cancelled" in error["message"]
        # walk learns again; that run can be cancelled too
        assert (await call(path, "walk"))["state"] == "relearning"
        await learning_under_way(path)
        reply = await call(path, "learn", **CANCEL)
        assert reply["cancelled"] == "relearning" and reply["state"] == "holding"
        assert not workers()


async def test_learn_cancel_is_allowed_while_estopped(short_dir: Path) -> None:
    async with running(make_config(short_dir, "lc-estop"), robot_on()) as (path, _task):
        await call(path, "learn", trials=200_000, budget_s=3600)
        await learning_under_way(path)
        await call(path, "estop")
        assert (await refusal(path, {}))["code"] == "estopped"  # a new run is refused
        reply = await call(path, "learn", **CANCEL)
        assert reply["cancelled"] == "learn" and reply["state"] == "estop"
        assert not workers()
        error = await refusal(path, CANCEL)
        assert error["code"] == "refused" and "none is running" in error["message"]
        status = await call(path, "status")
        assert status["state"] == "estop" and status["torque"] == "off"
        assert status["estop"]["latched"] is True


async def test_in_lockstep_a_cancelled_relearning_run_lets_the_clock_run_on(
    short_dir: Path,
) -> None:
    # lockstep: after LOCKSTEP_LEARN_S of the shared clock the loop waits for the worker, the
    # clock standing; cancelling the run must hold the robot and let the clock run again
    config = make_config(short_dir, "lc-lockstep", loop={"clock": "lockstep"}, **ENDLESS_RELEARN)
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=250.0)), lockstep_s=0.03)
    async with running(config, robot) as (path, _task):
        await call(path, "walk")
        await call(path, "fault", action="inject", segment=2, kind="dead")
        await learning_under_way(path)

        async def standing() -> int | None:
            before = (await call(path, "status"))["loop"]["cycles"]
            await asyncio.sleep(0.3)
            status = await call(path, "status")
            still = status["state"] == "relearning" and status["loop"]["cycles"] == before
            return before if still else None

        stood_at = await until("the shared clock standing for the worker", standing)
        reply = await call(path, "learn", **CANCEL)
        assert reply["cancelled"] == "relearning" and reply["state"] == "holding"
        assert not workers()

        async def running_on() -> bool:
            return bool((await call(path, "status"))["loop"]["cycles"] > stood_at + 20)

        await until("the clock running again", running_on, 20.0)
        assert (await call(path, "status"))["state"] == "holding"
