"""Commissioning through the daemon: the state, the jobs on the bus, the profile they write and
the daemon driving the servos by it, on a simulated robot unlike the onboard model."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from controller.tools.wormctl import request
from sim.faults import Fault, FaultKind
from sim.robot import SimRobot
from sim.world import ServoWorld, World
from tests.controller.daemon.test_daemon import call, make_config, running, short_dir
from wormcore.params import Course, RobotParams

__all__ = ["short_dir"]  # the fixture, shared

pytestmark = pytest.mark.timeout(180)

#: Zero offsets of the world's servos: the config knows none of them.
OFFSETS = {1: 6.0, 2: -5.0, 6: 4.0, 11: -6.0, 17: 3.0, 24: -4.5}


def _world_robot(**world: Any) -> SimRobot:
    servos = {sid: ServoWorld(zero_offset_deg=off) for sid, off in OFFSETS.items()}
    return SimRobot(
        RobotParams(course=Course(wall_width_mm=250.0)),
        lockstep_s=0.03,
        world=World(servos=servos, **world),
    )


async def refused(path: Path, cmd: str, **args: Any) -> str:
    reply = await request(path, cmd, args or None)
    assert not reply["ok"], reply
    return str(reply["error"]["message"])


async def test_commissioning_from_scan_to_walking(short_dir):
    robot = _world_robot()
    config = make_config(short_dir, "cm-e2e", loop={"clock": "lockstep"})
    async with running(config, robot) as (path, _task):
        assert "commissioning state" in await refused(path, "scan")
        entered = await call(path, "commission", action="enter")
        assert entered["state"] == "commissioning"
        assert "commission --done" in await refused(path, "walk")
        assert (await call(path, "status"))["state"] == "commissioning"

        scan = await call(path, "scan")
        assert scan["found_all"] is True and scan["missing"] == [] and "text" in scan
        got = await call(path, "servo", id=1, action="get", register="max_torque")
        assert got["value"] == 100

        limp = await call(path, "calibrate", what="zero", stage="limp")
        assert limp["torque"] == "off"
        assert all(s.torque_mode.name == "OFF" for s in robot.servos)
        assert robot.straighten() == list(range(6))  # the person's hands
        zero = await call(path, "calibrate", what="zero")
        assert "profile written to" in zero["text"]
        profile = (await call(path, "profile"))["profile"]
        offsets = {s["servo_id"]: s["offset_deg"] for s in profile["servos"]}
        for sid, offset in OFFSETS.items():
            assert offsets[sid] == pytest.approx(offset, abs=0.5), sid
        press = await call(path, "calibrate", what="press")
        assert press["segments"] and "text" in press
        test = await call(path, "selftest")
        assert test["passed"] is True, test["text"]

        done = await call(path, "commission", action="done")
        assert done["state"] == "idle"
        status = await call(path, "status")
        # the daemon reads the angles through the measured offsets: the robot lies straight
        for segment in status["segments"]:
            assert segment["angle_deg"] == pytest.approx(0.0, abs=1.5), segment
        before = robot.true_position_mm
        await call(path, "walk", steps=6)
        for _ in range(400):
            status = await call(path, "status")
            if status["state"] == "holding":
                break
            await asyncio.sleep(0.02)
        assert status["state"] == "holding", status["state"]
        assert robot.true_position_mm - before > 60.0
        assert all(s["health"] == "ok" for s in status["segments"]), status["segments"]


async def test_an_estop_cancels_a_calibration_and_turns_torque_off(short_dir):
    robot = _world_robot()
    config = make_config(short_dir, "cm-estop", loop={"clock": "lockstep"})
    async with running(config, robot) as (path, _task):
        await call(path, "commission", action="enter")
        await call(path, "calibrate", what="zero", stage="limp")
        robot.straighten()
        await call(path, "calibrate", what="zero")
        job = asyncio.ensure_future(request(path, "calibrate", {"what": "press"}))
        for _ in range(400):
            status = await call(path, "status")
            if status["commissioning"]["job"] is not None:
                break
            await asyncio.sleep(0.01)
        assert status["commissioning"]["job"]["name"] == "calibrate press"
        await call(path, "estop")
        reply = await asyncio.wait_for(job, 10)
        assert not reply["ok"] and "cancelled by the estop" in reply["error"]["message"]
        status = await call(path, "status")
        assert status["state"] == "estop" and status["commissioning"]["job"] is None
        assert all(s.torque_mode.name == "OFF" for s in robot.servos)
        assert "estop" in await refused(path, "calibrate", what="press")


async def test_commissioning_refuses_while_walking_and_one_job_at_a_time(short_dir):
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=250.0)), lockstep_s=0.03)
    config = make_config(short_dir, "cm-refuse", loop={"clock": "lockstep"})
    async with running(config, robot) as (path, _task):
        await call(path, "walk")
        assert "stop" in await refused(path, "commission", action="enter")
        await call(path, "stop")
        for _ in range(400):
            if (await call(path, "status"))["state"] != "walking":
                break
            await asyncio.sleep(0.02)
        await call(path, "commission", action="enter")
        await call(path, "calibrate", what="zero", stage="limp")
        robot.straighten()
        first = asyncio.ensure_future(request(path, "calibrate", {"what": "zero"}))
        for _ in range(400):
            if (await call(path, "status"))["commissioning"]["job"] is not None:
                break
            await asyncio.sleep(0.005)
        message = await refused(path, "scan")
        assert "under way" in message
        done = await asyncio.wait_for(first, 30)
        assert done["ok"], done
        assert (await request(path, "scan"))["ok"]  # free again


async def test_a_dead_servo_is_named_by_the_scan_and_fails_its_selftest(short_dir):
    robot = _world_robot()
    config = make_config(short_dir, "cm-dead", loop={"clock": "lockstep"})
    async with running(config, robot) as (path, _task):
        await call(path, "commission", action="enter")
        await call(path, "calibrate", what="zero", stage="limp")
        robot.straighten()
        await call(path, "calibrate", what="zero")
        await call(path, "calibrate", what="press")
        robot.inject(Fault(kind=FaultKind.DEAD, servo=10))
        scan = await call(path, "scan")
        assert scan["missing"] == [10] and scan["found_all"] is False
        test = await call(path, "selftest")
        assert test["passed"] is False
        failed = [s for s in test["segments"] if not s["passed"]]
        assert [s["segment"] for s in failed] == [2], test["text"]


async def test_servos_at_another_baud_are_moved_back_through_commissioning(short_dir):
    """The line check's advice for a wrong baud works: commission, `baud`, done, and the bus
    link takes the servos over once they answer at the configured rate."""
    robot = SimRobot(
        RobotParams(course=Course(wall_width_mm=250.0)),
        baud=460_800,
        world=World(servo_baud=115_200),
    )
    config = make_config(  # bus.baud 460800; the real clock: a silent cycle takes its time
        short_dir, "cm-baud", loop={"period_s": 0.5}, bus={"reconnect_interval_s": 0.2}
    )
    async with running(config, robot) as (path, _task):
        status = await call(path, "status")
        assert "answer at 115200 baud" in status["line"]["diagnosis"]
        for _ in range(400):
            status = await call(path, "status")
            if status["bus"]["lost"]:
                break
            await asyncio.sleep(0.01)
        assert status["bus"]["lost"] is True
        await call(path, "commission", action="enter")
        moved = await call(path, "baud", baud=460_800)
        # the servos came to the config's rate: nothing to change in the config
        assert moved["config_baud_to_set"] is None
        assert "the config's bus.baud is 460800 already" in moved["text"]
        assert all(s.listen_baud == 460_800 for s in robot.servos)
        await call(path, "commission", action="done")
        for _ in range(600):
            status = await call(path, "status")
            if not status["bus"]["lost"]:
                break
            await asyncio.sleep(0.01)
        assert status["bus"]["lost"] is False, status["bus"]
        assert status["state"] == "idle"
        assert all(s.torque_mode.name == "ON" for s in robot.servos)


async def test_set_id_says_whether_the_config_names_the_new_id(short_dir):
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=250.0)), baud=460_800)
    config = make_config(short_dir, "cm-set-id")  # the real clock: the reboot takes its time
    async with running(config, robot) as (path, _task):
        await call(path, "commission", action="enter")
        away = await call(path, "servo", id=24, action="set-id", new=30)
        assert away["configured"] is False
        assert "Put 30 in the config's robot.servo_ids" in away["text"]
        back = await call(path, "servo", id=30, action="set-id", new=24)
        assert back["configured"] is True
        assert "The config's robot.servo_ids has 24 already." in back["text"]
        await call(path, "commission", action="done")


async def test_a_servo_the_torque_on_leaves_off_is_in_status(short_dir):
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=250.0)), lockstep_s=0.03)
    robot.inject(Fault(kind=FaultKind.DEAD, servo=7))
    config = make_config(short_dir, "cm-left-off", loop={"clock": "lockstep"})
    async with running(config, robot) as (path, _task):
        for _ in range(400):  # status answers while the take-over is still under way
            status = await call(path, "status")
            if status["loop"]["cycles"] >= 1:
                break
            await asyncio.sleep(0.01)
        assert status["torque_left_off"] == {"7": "no answer"}
        assert robot.servo(7).torque_mode.name == "OFF"
        assert all(s.torque_mode.name == "ON" for s in robot.servos if s.servo_id != 7)
