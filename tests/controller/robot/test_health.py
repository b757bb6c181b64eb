"""Failure detection from synthetic evidence: each kind, its attribution, and what is harmless."""

from __future__ import annotations

import pytest

from controller.bus.bus import ReadOutcome
from controller.daemon.config import HealthConfig
from controller.robot.health import HealthMonitor
from controller.robot.segments import ServoMap, make_segments
from wormcore.params import ServoSpec

SPEC = ServoSpec()


class Robot:
    """Two segments of four servos fed by hand, and their monitor."""

    def __init__(self, **settings):
        self.map = ServoMap.default(3)
        self.segments = make_segments(self.map, 250.0, 180.0, 1)
        self.monitor = HealthMonitor(self.map, HealthConfig(**settings), 110.0, SPEC)
        self.angles = [40.0, 40.0, 40.0]
        self.currents = dict.fromkeys(self.map.all_ids, 150.0)
        self.positions: dict[int, float] = {}
        self.outcomes = dict.fromkeys(self.map.all_ids, ReadOutcome.OK)
        self.flags = dict.fromkeys(self.map.all_ids, 0)

    def cycle(self, goals=None, pressing=(False, False, False)):
        for k, ids in enumerate(self.map.ids):
            for reading in self.segments[k].servos:
                sid = reading.servo_id
                outcome = self.outcomes[sid]
                position = self.positions.get(sid, self.map.servo_goal_deg(sid, self.angles[k]))
                if outcome == ReadOutcome.OK:
                    reading.update(
                        {"present_position": position, "present_current": self.currents[sid]},
                        self.flags[sid],
                    )
                else:
                    reading.update(None)
                self.monitor.observe_read(sid, outcome, self.flags[sid])
            self.segments[k].refresh(self.map)
            assert ids
        return self.monitor.end_cycle(self.segments, goals or self.angles, pressing, 0.0)

    def run(self, cycles, **kwargs):
        found = []
        for _ in range(cycles):
            found += self.cycle(**kwargs)
        return found


def test_a_healthy_robot_has_no_failures():
    robot = Robot()
    assert robot.run(200) == []
    assert [robot.monitor.health(k) for k in range(3)] == [("ok", None)] * 3


def test_a_dead_servo_fails_its_segment_on_the_third_missed_reply():
    robot = Robot()
    robot.run(5)
    robot.outcomes[6] = ReadOutcome.TIMEOUT
    assert robot.cycle() == [] and robot.cycle() == []
    (failure,) = robot.cycle()
    assert failure.segment == 1 and failure.servos == (6,) and failure.kind == "no_reply"
    assert robot.monitor.health(1) == ("failed", "servo 6: no reply for 3 cycles")
    assert robot.monitor.failed(1) and not robot.monitor.failed(0)
    robot.outcomes[6] = ReadOutcome.OK
    robot.run(100)
    assert robot.monitor.failed(1)  # latched
    assert robot.monitor.clear(1) == [1]
    assert robot.monitor.health(1) == ("ok", None)


def test_corrupted_replies_are_the_lines_fault_not_the_servos():
    robot = Robot()
    robot.outcomes[6] = ReadOutcome.CHECKSUM
    assert robot.run(100) == []


def test_a_few_lost_replies_make_a_segment_suspect_not_failed():
    robot = Robot()
    for i in range(100):
        robot.outcomes[6] = ReadOutcome.TIMEOUT if i % 10 == 0 else ReadOutcome.OK  # 10 %
        assert robot.cycle() == []
    health, reason = robot.monitor.health(1)
    assert health == "suspect" and reason is not None and "servo 6" in reason


def test_many_lost_replies_fail_the_servo():
    robot = Robot()
    found = []
    for i in range(60):
        robot.outcomes[6] = ReadOutcome.TIMEOUT if i % 3 == 0 else ReadOutcome.OK  # a third
        found += robot.cycle()
    (failure,) = found
    assert failure.kind == "drops_replies" and failure.servos == (6,)


def test_a_temperature_error_fails_at_once_an_alarm_is_suspect():
    robot = Robot()
    robot.flags[10] = 0x20
    assert robot.cycle() == []
    assert robot.monitor.health(2)[0] == "suspect"
    robot.flags[10] = 0x80
    (failure,) = robot.cycle()
    assert failure.kind == "overheated" and failure.segment == 2


def test_a_stuck_servo_disagrees_with_its_siblings():
    robot = Robot()
    robot.run(3)
    robot.positions[2] = robot.map.servo_goal_deg(2, 40.0)  # frozen at 40 deg
    robot.angles[0] = 10.0  # its siblings go to 10 deg
    found = robot.run(3)
    (failure,) = found
    assert failure.kind == "stuck" and failure.servos == (2,) and failure.segment == 0


def test_a_segment_that_does_not_contract_does_not_move():
    robot = Robot()
    robot.run(3)
    goals = [40.0, 0.0, 40.0]  # segment 1 commanded to contract; it stays at 40 deg
    found = robot.run(3, goals=goals)
    (failure,) = found
    assert failure.kind == "does_not_move" and failure.segment == 1


def test_an_expanding_segment_stopped_by_the_wall_is_gripping_not_stuck():
    robot = Robot()
    goals = [100.0, 40.0, 40.0]  # segment 0 presses toward 100 deg, the wall holds it at 40
    robot.currents.update({1: 1700.0, 2: 1700.0, 3: 1700.0, 4: 1700.0})
    assert robot.run(100, goals=goals, pressing=(True, False, False)) == []


def test_opening_to_the_limit_without_load_while_the_others_find_the_wall():
    robot = Robot()
    robot.angles = [110.0, 74.0, 74.0]
    robot.currents.update(dict.fromkeys(robot.map.ids[0], 45.0))
    robot.run(3)
    (failure,) = robot.monitor.end_step(
        robot.segments, [True, True, True], [False, True, True], [110.0, 74.0, 74.0]
    )
    assert failure.kind == "cannot_press" and failure.segment == 0


def test_no_wall_within_anyones_reach_is_no_fault():
    robot = Robot()
    robot.angles = [110.0, 110.0, 110.0]
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 45.0))
    robot.run(3)
    assert robot.monitor.end_step(robot.segments, [True] * 3, [False] * 3, [110.0] * 3) == []


def pressing_step(robot, goals, pressed):
    robot.run(5, goals=goals, pressing=pressed)
    return robot.monitor.end_step(robot.segments, list(pressed), list(pressed), [74.0] * 3)


def test_a_weak_servo_presses_with_less_current_than_its_siblings():
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]
    robot.currents.update({1: 1700.0, 2: 1700.0, 3: 900.0, 4: 1700.0})
    (failure,) = pressing_step(robot, goals, (True, False, False))
    assert failure.kind == "weak" and failure.servos == (3,)


def test_a_weak_segment_presses_with_less_than_its_press_explains():
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]  # 13 servo-deg beyond the wall: ~1.95 N m, ~1660 mA of load
    robot.currents.update(dict.fromkeys(robot.map.ids[0], 920.0))
    (failure,) = pressing_step(robot, goals, (True, False, False))
    assert failure.kind == "weak" and failure.servos == robot.map.ids[0]


def test_a_full_press_is_no_weakness():
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]
    robot.currents.update(dict.fromkeys(robot.map.ids[0], 1700.0))
    for _ in range(10):
        assert pressing_step(robot, goals, (True, False, False)) == []


@pytest.mark.parametrize("evidence", [1, 2])
def test_step_evidence_sets_how_many_steps_it_takes(evidence):
    robot = Robot(step_evidence=evidence)
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]
    robot.currents.update({1: 1700.0, 2: 1700.0, 3: 900.0, 4: 1700.0})
    found: list[object] = []
    steps = 0
    while not found:
        found = pressing_step(robot, goals, (True, False, False))
        steps += 1
    assert steps == evidence
