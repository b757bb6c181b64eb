"""Odometry from measured angles and currents, against the simulator's true position."""

from __future__ import annotations

import math

import pytest

from controller.robot.odometry import Odometer
from controller.robot.segments import ServoMap, make_segments
from sim.clock import ManualClock
from sim.robot import SimRobot
from wormcore import protocol as proto
from wormcore.gaits import regressive_wave, two_motion_gait
from wormcore.params import Course, RobotParams


def walk_and_measure(gait, cycles: int, wall_mm: float = 250.0, period_s: float = 0.02):
    """Walk ``gait`` on a simulated robot, sampling its servos every ``period_s`` like the loop."""
    clock = ManualClock()
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=wall_mm)), clock=clock)
    servo_map = ServoMap.default(6)
    segments = make_segments(servo_map, 250.0, 180.0, 2)
    odometer = Odometer(RobotParams())  # the onboard model assumes the nominal 250 mm wall
    ids = servo_map.all_ids
    robot.handle(
        proto.long_write(proto.REGISTER["torque_enable"].address, {i: bytes([1]) for i in ids})
    )
    for _ in range(cycles):
        for step in gait.steps:
            robot.handle(proto.goal_positions(servo_map.goals_deg(step)))
            for _ in range(int(0.4 / period_s)):
                clock.advance(period_s)
                robot.advance_to(clock.now())
                for state in robot.servo_states():
                    reading = segments[servo_map.segment_of(state.servo_id)].servos[
                        servo_map.ids[servo_map.segment_of(state.servo_id)].index(state.servo_id)
                    ]
                    reading.update(
                        {
                            "present_position": state.position_deg,
                            "present_current": state.current_ma,
                        }
                    )
                for segment in segments:
                    segment.refresh(servo_map)
                odometer.update(
                    [s.angle_deg for s in segments],
                    [s.current_ma for s in segments],
                    [s.gripping for s in segments],
                )
    return robot.true_position_mm, odometer.distance_mm


@pytest.mark.parametrize("gait", [two_motion_gait(6), regressive_wave(6)], ids=lambda g: g.name)
def test_odometry_follows_the_true_position(gait):
    true_mm, estimate_mm = walk_and_measure(gait, cycles=3)
    assert true_mm > 60.0
    assert estimate_mm == pytest.approx(true_mm, rel=0.05)


@pytest.mark.parametrize(
    ("gait", "wall_mm"), [(regressive_wave(6), 230.0), (two_motion_gait(6), 270.0)]
)
def test_odometry_on_walls_the_model_does_not_know(gait, wall_mm):
    # the gaits are played open loop here (no grip by current), so they crawl slowly, but the
    # estimate learns each segment's contact angle from its grips and still follows
    true_mm, estimate_mm = walk_and_measure(gait, cycles=3, wall_mm=wall_mm)
    assert true_mm > 30.0
    assert estimate_mm == pytest.approx(true_mm, rel=0.10)


def test_nothing_moves_nothing_counts():
    odometer = Odometer(RobotParams())
    angles = [30.0] * 6
    assert odometer.update(angles, [45.0] * 6, [False] * 6) == 0.0
    assert odometer.update(angles, [45.0] * 6, [False] * 6) == 0.0
    assert odometer.update([math.nan] * 6, [45.0] * 6, [False] * 6) == 0.0
    assert odometer.distance_mm == 0.0


def test_friction_from_current():
    odometer = Odometer(RobotParams())
    assert odometer.friction_n(90.0, 1000.0, False) == pytest.approx(0.25)  # rolling drag only
    light = odometer.friction_n(80.0, 400.0, True)
    hard = odometer.friction_n(80.0, 1600.0, True)
    assert hard > light > 10 * 0.25
