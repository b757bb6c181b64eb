"""Servo maps, readings and grip sensing: the robot as the controller sees it."""

from __future__ import annotations

import math

import pytest

from controller.robot.segments import (
    GRIP_LAG_DEG,
    GripSensor,
    ServoMap,
    ServoReading,
    make_segments,
)
from wormcore.layout import DEFAULT_CALIBRATION


def test_default_map_mirrors_the_simulators_calibration():
    servo_map = ServoMap.default(6)
    assert servo_map.ids[0] == (1, 2, 3, 4) and servo_map.ids[5] == (21, 22, 23, 24)
    for segment in servo_map.ids:
        for slot, sid in enumerate(segment):
            assert servo_map.signs[sid] == DEFAULT_CALIBRATION[slot].sign
    goals = servo_map.goals_deg([100.0] * 6)
    assert goals[1] == 50.0 and goals[2] == -50.0 and goals[3] == -50.0 and goals[4] == 50.0


def test_goals_and_angles_round_trip_through_signs_and_offsets():
    servo_map = ServoMap.build([[7, 3, 9, 1]], sign_overrides={9: 1}, offsets_deg={3: 2.5})
    goals = servo_map.goals_deg([60.0])
    assert goals == {7: 30.0, 3: -27.5, 9: 30.0, 1: 30.0}
    for sid, position in goals.items():
        assert servo_map.servo_angle_deg(sid, position) == pytest.approx(60.0)
    assert servo_map.segment_of(9) == 0
    with pytest.raises(KeyError):
        servo_map.segment_of(2)


def test_goals_only_for_the_chosen_segments():
    servo_map = ServoMap.default(3)
    assert set(servo_map.goals_deg([10.0, 20.0, 30.0], segments=[0, 2])) == {
        1,
        2,
        3,
        4,
        9,
        10,
        11,
        12,
    }


def test_a_map_refuses_repeated_ids_and_bad_signs():
    with pytest.raises(ValueError, match="repeat"):
        ServoMap.build([[1, 2, 3, 4], [4, 5, 6, 7]])
    with pytest.raises(ValueError, match="sign"):
        ServoMap.build([[1, 2, 3, 4]], sign_overrides={2: 0})


def test_grip_hysteresis_and_confirmation():
    grip = GripSensor(threshold_ma=250.0, release_ma=180.0, confirm_cycles=2)
    assert not grip.update(300.0)  # one reading over: not yet
    assert grip.update(300.0)
    assert grip.update(200.0)  # between release and threshold: still gripping
    assert not grip.update(170.0)
    assert not grip.update(300.0)  # must be confirmed again
    assert not grip.update(200.0)
    assert not grip.update(300.0)  # the count restarted
    assert grip.update(300.0)
    assert grip.update(math.nan)  # no reading: keep the judgement


def test_grip_thresholds_must_leave_a_band():
    with pytest.raises(ValueError, match="below the grip threshold"):
        GripSensor(threshold_ma=200.0, release_ma=200.0)
    with pytest.raises(ValueError, match="confirm_cycles"):
        GripSensor(threshold_ma=200.0, release_ma=100.0, confirm_cycles=0)


def test_a_segment_keeps_the_last_position_of_a_silent_servo():
    servo_map = ServoMap.default(1)
    (segment,) = make_segments(servo_map, 250.0, 180.0, 1)
    for reading, position in zip(segment.servos, (20.0, -20.0, -20.0, 20.0), strict=True):
        reading.update({"present_position": position, "present_current": 300.0})
    segment.refresh(servo_map)
    assert segment.angle_deg == pytest.approx(40.0) and segment.gripping
    segment.servos[0].update(None)
    assert not segment.servos[0].ok and segment.servos[0].missed == 1
    segment.refresh(servo_map)
    assert segment.angle_deg == pytest.approx(40.0)  # its last position still counts
    assert segment.current_ma == pytest.approx(300.0)  # from the three that answered


def test_a_reading_reports_unknowns_as_null():
    reading = ServoReading(5)
    assert reading.as_dict()["position_deg"] is None
    reading.update({"present_position": 12.345, "present_temperature": 31.0}, flags=0x80)
    report = reading.as_dict()
    assert report["position_deg"] == 12.35 and report["temperature_c"] == 31.0
    assert report["current_ma"] is None and report["flags"] == 0x80 and report["ok"]


def test_a_segment_at_its_goal_does_not_grip_whatever_its_servos_draw():
    # servos fighting each other draw current standing in free air: no wall holds the segment
    grip = GripSensor(threshold_ma=250.0, release_ma=180.0, confirm_cycles=2)
    for _ in range(5):
        grip.aim(40.0)
        assert not grip.update(345.0, 40.0)
    grip.aim(100.0)  # driven out; the wall stops it at 74 deg
    assert not grip.update(900.0, 74.0)  # the goal before it (40) is not beyond the wall yet
    grip.aim(100.0)
    assert not grip.update(900.0, 74.0)  # one reading held short of both: not yet confirmed
    grip.aim(100.0)
    assert grip.update(1700.0, 74.0)
    grip.aim(0.0)  # pulled back: the readings still show the press the goal before made
    assert grip.update(1700.0, 74.0)
    grip.aim(0.0)
    assert not grip.update(475.0, 74.0)  # let go: no goal beyond the angle any more


def test_the_grip_threshold_counts_from_the_free_air_excess():
    grip = GripSensor(threshold_ma=250.0, release_ma=180.0, confirm_cycles=1, excess_ma=300.0)
    grip.aim(100.0)
    assert not grip.update(450.0, 42.0)  # moving out, drawing its 300 mA more: no grip
    grip.aim(100.0)
    assert grip.update(1151.0, 74.0)  # at the wall
    grip.aim(100.0)
    assert grip.update(500.0, 74.0)  # above its release (180 + 300)
    grip.aim(100.0)
    assert not grip.update(470.0, 74.0)


def test_a_grip_needs_a_goal_beyond_the_wall_by_more_than_the_lag():
    grip = GripSensor(threshold_ma=250.0, release_ma=180.0, confirm_cycles=1)
    grip.aim(74.0 + GRIP_LAG_DEG / 2)
    grip.aim(74.0 + GRIP_LAG_DEG / 2)
    assert grip.held_short(74.0) is False and not grip.update(900.0, 74.0)
    grip.aim(math.nan)
    grip.aim(math.nan)
    assert grip.held_short(74.0) is None and grip.update(900.0, 74.0)  # no goal: current alone
