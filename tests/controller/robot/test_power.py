"""Safe power against the simulated servos: goal = present before torque on, read back."""

from __future__ import annotations

import asyncio
import itertools
import os
from collections.abc import Iterator

import pytest

from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialTransport
from controller.robot.power import PowerError, safe_torque_on
from sim.clock import ManualClock
from sim.faults import Fault, FaultKind
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from wormcore import protocol as p

_names = itertools.count()
IDS = tuple(range(1, 9))


@pytest.fixture
def robot_url() -> Iterator[tuple[SimRobot, ManualClock, str]]:
    clock = ManualClock()
    robot = SimRobot(clock=clock, seed=1)
    name = f"power-test-{os.getpid()}-{next(_names)}"
    register_robot(name, robot)
    yield robot, clock, f"sim://{name}"
    unregister(name)


def _open_then_limp(robot: SimRobot, clock: ManualClock, angle_deg: float = 40.0) -> None:
    """Open segments 0 and 1 to ``angle_deg`` with torque on, then torque off: the shafts rest
    away from 0, the goals hold where they went."""
    ids = list(IDS)
    goals = {sid: robot.calibration[(sid - 1) % 4].servo_deg(angle_deg) for sid in ids}
    robot.handle(p.long_write(0x24, {sid: bytes((1,)) for sid in ids}))
    robot.handle(p.goal_positions(goals))
    clock.advance(1.0)
    robot.advance_to(clock.now())
    robot.handle(p.long_write(0x24, {sid: bytes((0,)) for sid in ids}))
    clock.advance(0.1)
    robot.advance_to(clock.now())


def _goal_zero(robot: SimRobot, servo_id: int) -> None:
    """A servo whose goal register holds 0 (as a real one may at power-on): raw codec write."""
    robot.handle(p.write_register(servo_id, "goal_position", 0.0))


def _bus(url: str) -> Bus:
    return Bus(SerialTransport.open(url), BusConfig(retries=1, timeout_margin_s=0.002))


def test_torque_on_does_not_move_a_servo_whose_goal_held_zero(robot_url):
    robot, clock, url = robot_url
    _open_then_limp(robot, clock)
    # two servos' goals to 0 while torque is off (nothing moves: torque is off)
    for sid in (1, 6):
        _goal_zero(robot, sid)
    before = {sid: robot.servo(sid).position_deg for sid in IDS}
    assert abs(before[1]) > 5.0 and abs(before[6]) > 5.0  # else the test proves nothing

    async def go():
        bus = _bus(url)
        report = await safe_torque_on(bus, IDS)
        bus.close()
        return report

    report = asyncio.run(go())
    assert sorted(report.torque_on) == list(IDS)
    assert report.jump_risk_deg()[1] == pytest.approx(abs(before[1]), abs=0.2)
    clock.advance(0.5)
    robot.advance_to(clock.now())
    for sid in IDS:
        servo = robot.servo(sid)
        assert servo.torque_mode is p.TorqueMode.ON
        assert abs(servo.position_deg - before[sid]) <= 1.0, sid


def test_without_the_preset_the_same_servo_jumps(robot_url):
    """The check above can fail: torque on straight away moves a servo whose goal held 0."""
    robot, clock, _url = robot_url
    _open_then_limp(robot, clock)
    _goal_zero(robot, 1)
    before = robot.servo(1).position_deg
    robot.handle(p.write_register(1, "torque_enable", int(p.TorqueMode.ON)))
    clock.advance(0.5)
    robot.advance_to(clock.now())
    assert abs(robot.servo(1).position_deg - before) > 5.0


def test_a_silent_servo_is_left_off_and_named(robot_url):
    robot, _clock, url = robot_url
    robot.inject(Fault(kind=FaultKind.DEAD, servo=3))

    async def go():
        bus = _bus(url)
        report = await safe_torque_on(bus, IDS)
        bus.close()
        return report

    report = asyncio.run(go())
    assert report.silent == [3]
    assert 3 not in report.torque_on and len(report.torque_on) == len(IDS) - 1
    assert robot.servo(3).torque_mode is p.TorqueMode.OFF


def test_a_goal_outside_the_angle_limits_is_refused(robot_url):
    robot, _clock, url = robot_url
    # the shaft stands outside a narrowed angle-limit register: the goal clamps, torque stays off
    position = robot.servo(2).position_deg
    limit = position - 5.0 if position > 0 else position + 5.0
    name = "cw_angle_limit" if position > 0 else "ccw_angle_limit"
    robot.handle(p.write_register(2, name, limit))

    async def go():
        bus = _bus(url)
        report = await safe_torque_on(bus, IDS)
        bus.close()
        return report

    report = asyncio.run(go())
    assert 2 in report.refused and "angle-limit" in report.refused[2]
    assert robot.servo(2).torque_mode is p.TorqueMode.OFF


def test_servos_already_on_are_left_alone(robot_url):
    robot, _clock, url = robot_url
    robot.handle(p.write_register(4, "torque_enable", int(p.TorqueMode.ON)))

    async def go():
        bus = _bus(url)
        report = await safe_torque_on(bus, IDS)
        bus.close()
        return report

    report = asyncio.run(go())
    assert report.already_on == [4] and 4 not in report.torque_on


def test_a_silent_line_raises_with_the_servos_named(robot_url):
    robot, _clock, url = robot_url
    for sid in IDS:
        robot.inject(Fault(kind=FaultKind.DEAD, servo=sid))

    async def go():
        bus = _bus(url)
        try:
            await safe_torque_on(bus, IDS)
        finally:
            bus.close()

    with pytest.raises(PowerError, match="no answer from servos 1, 2"):
        asyncio.run(go())
