"""TorqueControl on the in-process simulated robot: no jump, no torque-on after an estop."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import pytest

from bench._profiles import SimCalibrationLine
from controller.daemon.latch import EstopLatch
from controller.daemon.torque import TorqueControl
from sim.faults import Fault, FaultKind
from sim.robot import SimRobot
from wormcore import protocol as proto
from wormcore.params import RobotParams
from wormcore.wire import CommandError

pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def line() -> Iterator[SimCalibrationLine]:
    with SimCalibrationLine(
        SimRobot(RobotParams(n_segments=3), lockstep_s=0.02), prefix="torque"
    ) as made:
        yield made


def modes(line: SimCalibrationLine) -> set[proto.TorqueMode]:
    return {servo.torque_mode for servo in line.robot.servos}


def control(line: SimCalibrationLine, latch: EstopLatch) -> TorqueControl:
    return TorqueControl(line.bus, line.servo_map, latch, proto.TorqueMode.OFF)


async def nothing() -> None:
    await asyncio.sleep(0)


def test_turn_on_holds_where_the_servos_stand_then_sets_on(line: SimCalibrationLine) -> None:
    torque = control(line, EstopLatch(None))
    seen: list[bool] = []

    async def then() -> None:
        seen.append(torque.on)  # the goals to hold are set before the loop may send any

    asyncio.run(torque.turn_on("walk", then))
    assert seen == [False] and torque.on
    assert modes(line) == {proto.TorqueMode.ON}
    assert torque.status() == {}


def test_an_estop_while_the_servos_are_read_refuses_the_command(line: SimCalibrationLine) -> None:
    latch = EstopLatch(None)
    torque = control(line, latch)

    async def estop_meanwhile() -> None:
        latch.set("estop command")  # what the estop does first: then its torque off
        await torque.off()

    with pytest.raises(CommandError, match="walk"):
        asyncio.run(torque.turn_on("walk", estop_meanwhile))
    assert not torque.on
    assert modes(line) == {proto.TorqueMode.OFF}


def test_latched_before_turn_on_sends_nothing(line: SimCalibrationLine) -> None:
    latch = EstopLatch(None)
    latch.set("estop command")
    torque = control(line, latch)
    with pytest.raises(CommandError):
        asyncio.run(torque.turn_on("relax", nothing))
    assert modes(line) == {proto.TorqueMode.OFF} and not torque.on


def test_take_over_leaves_the_failed_segments_passive_and_a_silent_servo_off(
    line: SimCalibrationLine,
) -> None:
    line.robot.inject(Fault(FaultKind.DEAD, servo=2))
    torque = control(line, EstopLatch(None))
    asyncio.run(torque.take_over([0, 2], proto.TorqueMode.ON, write_limits=False, then=nothing))
    assert torque.on
    by_id = {servo.servo_id: servo.torque_mode for servo in line.robot.servos}
    assert [by_id[sid] for sid in (1, 3, 4)] == [proto.TorqueMode.ON] * 3
    assert [by_id[sid] for sid in (5, 6, 7, 8)] == [proto.TorqueMode.OFF] * 4  # segment 1
    assert [by_id[sid] for sid in (9, 10, 11, 12)] == [proto.TorqueMode.ON] * 4
    assert torque.status() == {"2": "no answer"}


def test_take_over_with_the_latch_set_is_torque_off(line: SimCalibrationLine) -> None:
    latch = EstopLatch(None)
    latch.set("estop command")
    torque = control(line, latch)
    asyncio.run(torque.take_over([0, 1, 2], proto.TorqueMode.ON, write_limits=False, then=nothing))
    assert not torque.on and modes(line) == {proto.TorqueMode.OFF}


def test_restore_follows_the_working_servos_torque(line: SimCalibrationLine) -> None:
    torque = control(line, EstopLatch(None))
    asyncio.run(torque.restore([5, 6, 7, 8]))  # torque is off: they stay off
    assert modes(line) == {proto.TorqueMode.OFF}
    asyncio.run(torque.turn_on("walk", nothing))
    asyncio.run(line.bus.write_register([5, 6, 7, 8], "torque_enable", 0))
    asyncio.run(torque.restore([5, 6, 7, 8]))
    assert modes(line) == {proto.TorqueMode.ON}
