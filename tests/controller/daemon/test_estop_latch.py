"""The estop latch: refusals while latched, arm, the latch file across restarts, estop winning
every race with walk, and a latch file that cannot be written."""

from __future__ import annotations

import asyncio
import json
import os
import stat
from pathlib import Path

import pytest
import structlog

from controller.daemon.latch import LATCH_MODE, EstopLatch
from controller.tools.wormctl import Connection, request
from tests.controller.daemon.test_daemon import call, make_config, robot_on, running, short_dir
from wormcore.protocol import TorqueMode
from wormcore.wire import ErrorCode

__all__ = ["short_dir"]  # the fixture, used by name

pytestmark = pytest.mark.timeout(120)


def torques(robot) -> set[TorqueMode]:
    return {s.torque_mode for s in robot.servo_states()}


async def working_torques(path: Path, robot) -> set[TorqueMode]:
    """The torque of the servos of the working segments (a segment that a busy host made fail
    goes passive, which says nothing of the latch)."""
    working = set((await call(path, "status"))["working_segments"])
    assert len(working) >= 3
    return {s.torque_mode for s in robot.servo_states() if s.segment in working}


async def refused_estopped(path: Path, cmd: str, **args) -> str:
    reply = await request(path, cmd, args or None)
    assert not reply["ok"], reply
    assert reply["error"]["code"] == ErrorCode.ESTOPPED.value, reply
    message: str = reply["error"]["message"]
    assert "wormctl arm" in message and "estopped" in message
    return message


# ---- the latch on its own ------------------------------------------------------------------


def test_the_latch_file_is_written_0640_with_when_and_why_and_removed_by_clear(tmp_path):
    path = tmp_path / "estop"
    latch = EstopLatch(path)
    assert latch.as_dict()["latched"] is False and not path.exists()
    latch.set("estop command")
    assert latch.latched and latch.persisted
    assert stat.S_IMODE(path.stat().st_mode) == LATCH_MODE
    record = json.loads(path.read_text())
    assert record["reason"] == "estop command" and record["since"]
    assert not (tmp_path / "estop.tmp").exists()
    again = EstopLatch(path)  # a restart
    assert again.latched and again.restored and again.reason == "estop command"
    assert "latched across restarts" in again.refusal("walk").message
    assert again.clear()
    assert not path.exists()
    assert EstopLatch(path).latched is False


def test_a_latch_file_that_cannot_be_read_still_latches(tmp_path):
    path = tmp_path / "estop"
    path.write_text("not json")
    latch = EstopLatch(path)
    assert latch.latched and "unreadable" in (latch.reason or "")


# ---- the daemon ----------------------------------------------------------------------------


async def test_while_estopped_walk_relax_learn_and_health_clear_are_refused(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "latch-refused"), robot) as (path, _task):
        await call(path, "walk")
        await asyncio.sleep(0.5)
        result = await call(path, "estop")
        assert result["state"] == "estop" and result["latched"] is True
        assert torques(robot) == {TorqueMode.OFF}
        message = await refused_estopped(path, "walk")
        assert message.endswith("then walk") and "since" in message
        await refused_estopped(path, "relax")
        await refused_estopped(path, "learn")
        await refused_estopped(path, "health", action="clear")
        await asyncio.sleep(0.3)
        assert torques(robot) == {TorqueMode.OFF}
        status = await call(path, "status")
        assert status["state"] == "estop" and status["torque"] == "off"
        assert status["estop"]["latched"] is True and status["estop"]["reason"]
        assert status["estop"]["since"] and status["estop"]["persisted"] is True
        assert status["learning"] is None
        assert (short_dir / "estop").exists()


async def test_arm_clears_the_latch_with_torque_off_then_walk_walks(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "latch-arm"), robot) as (path, _task):
        first = await call(path, "arm")  # not estopped: ok, and says so
        assert first["was_latched"] is False and "not estopped" in first["detail"]
        await call(path, "estop")
        result = await call(path, "arm")
        assert result["was_latched"] is True and result["state"] == "idle"
        assert not (short_dir / "estop").exists()
        await asyncio.sleep(0.2)
        assert torques(robot) == {TorqueMode.OFF}  # arm alone turns nothing on
        status = await call(path, "status")
        assert status["state"] == "idle" and status["estop"]["latched"] is False
        await call(path, "walk")
        await asyncio.sleep(0.5)
        assert await working_torques(path, robot) == {TorqueMode.ON}
        status = await call(path, "status")
        assert status["state"] in ("walking", "relearning") and status["torque"] == "on"


async def test_the_latch_survives_a_restart(short_dir):
    config = make_config(short_dir, "latch-restart", safety={"on_shutdown": "hold"})
    robot = robot_on()
    async with running(config, robot) as (path, _task):
        await call(path, "walk")
        await asyncio.sleep(0.5)
        await call(path, "estop")
    assert torques(robot) == {TorqueMode.OFF}  # SIGTERM on a latched daemon: torque stays off
    assert (short_dir / "estop").exists()
    robot = robot_on()  # the new daemon's robot, its servos left energised by whatever ran
    for servo in robot.servos:
        servo.torque_mode = TorqueMode.ON
    async with running(config, robot) as (path, _task):
        status = await call(path, "status")
        assert status["state"] == "estop" and status["torque"] == "off"
        assert status["estop"]["latched"] is True and status["estop"]["restored"] is True
        assert len(robot.servo_states()) == 24 and torques(robot) == {TorqueMode.OFF}
        message = await refused_estopped(path, "walk")
        assert "latched across restarts" in message
        await asyncio.sleep(0.3)
        assert torques(robot) == {TorqueMode.OFF}
        await call(path, "arm")
        await call(path, "walk")
        await asyncio.sleep(0.5)
        assert await working_torques(path, robot) == {TorqueMode.ON}
    assert not (short_dir / "estop").exists()


@pytest.mark.parametrize("estop_first", [False, True])
async def test_estop_wins_every_race_with_walk(short_dir, estop_first):
    robot = robot_on()
    name = f"latch-race-{int(estop_first)}"
    async with running(make_config(short_dir, name), robot) as (path, _task):
        walker, stopper = await Connection.open(path), await Connection.open(path)
        try:
            for attempt in range(20):
                assert (await stopper.call("arm"))["ok"]
                walk = walker.call("walk")
                estop = stopper.call("estop")
                pair = (estop, walk) if estop_first else (walk, estop)
                replies = await asyncio.gather(*pair)
                estop_reply = replies[0] if estop_first else replies[1]
                walk_reply = replies[1] if estop_first else replies[0]
                assert estop_reply["ok"], estop_reply
                assert walk_reply["ok"] or walk_reply["error"]["code"] == "estopped", walk_reply
                for _ in range(2):  # at once, and a few cycles later
                    status = (await stopper.call("status"))["result"]
                    assert status["state"] == "estop", (attempt, status["state"])
                    assert status["torque"] == "off", attempt
                    assert torques(robot) == {TorqueMode.OFF}, attempt
                    await asyncio.sleep(0.06)
        finally:
            await walker.close()
            await stopper.close()


async def test_a_latch_file_that_cannot_be_written_still_latches_in_memory(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "latch-readonly"), robot) as (path, _task):
        mode = short_dir.stat().st_mode
        os.chmod(short_dir, 0o500)  # read-only
        blocker = short_dir / "estop.tmp"
        if os.geteuid() == 0:  # root writes a read-only directory all the same
            os.chmod(short_dir, mode)
            (blocker / "x").mkdir(parents=True)
        try:
            await call(path, "walk")
            await asyncio.sleep(0.3)
            with structlog.testing.capture_logs() as logs:
                result = await call(path, "estop")
            assert result["state"] == "estop"
            assert torques(robot) == {TorqueMode.OFF}
            assert not (short_dir / "estop").exists()
            errors = [e for e in logs if e["event"] == "estop_latch_not_written"]
            assert errors and errors[0]["log_level"] == "error", logs
            assert any(e["event"] == "estop" for e in logs)
            await refused_estopped(path, "walk")
            status = await call(path, "status")
            assert status["estop"]["latched"] is True and status["estop"]["persisted"] is False
        finally:
            os.chmod(short_dir, mode)
            if blocker.exists():
                (blocker / "x").rmdir()
                blocker.rmdir()
