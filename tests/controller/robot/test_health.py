"""Failure detection from synthetic evidence: each kind, its attribution, and what is harmless.

Without a profile (the detectors judged by the siblings only); tests/controller/robot/
test_health_profile.py has the detectors with a calibration profile and on simulated worlds."""

from __future__ import annotations

import pytest

from controller.bus.bus import ReadOutcome
from controller.daemon.config import HealthConfig
from controller.robot.health import OVERHEAT_RECONFIRM_CYCLES, HealthMonitor
from controller.robot.segments import ServoMap, make_segments


class Robot:
    """Three segments of four servos fed by hand, and their monitor (``period_s``: the time a
    cycle takes; 0: the clock stands, as if nothing moved between the cycles)."""

    def __init__(self, **settings):
        self.map = ServoMap.default(3)
        self.segments = make_segments(self.map, 250.0, 180.0, 1)
        self.monitor = HealthMonitor(self.map, HealthConfig(**settings), 110.0)
        self.angles = [40.0, 40.0, 40.0]
        self.currents = dict.fromkeys(self.map.all_ids, 150.0)
        self.positions: dict[int, float] = {}
        self.outcomes = dict.fromkeys(self.map.all_ids, ReadOutcome.OK)
        self.flags = dict.fromkeys(self.map.all_ids, 0)
        self.period_s = 0.0
        self.now_s = 0.0

    def cycle(self, goals=None, pressing=(False, False, False), grip_targets=None):
        goals = goals or self.angles
        for k, ids in enumerate(self.map.ids):
            self.segments[k].grip.aim(goals[k])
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
        self.now_s += self.period_s
        return self.monitor.end_cycle(self.segments, goals, pressing, self.now_s, grip_targets)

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


def test_a_temperature_alarm_is_suspect():
    robot = Robot()
    robot.flags[10] = 0x20
    assert robot.cycle() == []
    assert robot.monitor.health(2)[0] == "suspect"


def test_the_overheat_flag_is_confirmed_by_a_temperature_read():
    robot = Robot()
    robot.flags[10] = 0x80
    assert robot.monitor.overheat_due(10, 0x80) and not robot.monitor.overheat_due(10, 0x20)
    assert robot.cycle() == []  # the flag alone (a lagging indicator): suspect, not failed
    health, reason = robot.monitor.health(2)
    assert health == "suspect" and reason is not None and "not confirmed" in reason
    robot.monitor.observe_temperature(10, 52.0, 1, 80.0)  # cool, torque on: the flag lags
    assert robot.cycle() == []
    health, reason = robot.monitor.health(2)
    assert health == "suspect" and reason is not None and "52 C" in reason
    assert not robot.monitor.overheat_due(10, 0x80)  # confirmed lately: not read every cycle
    robot.run(OVERHEAT_RECONFIRM_CYCLES - 1)
    assert not robot.monitor.overheat_due(10, 0x80)
    robot.run(1)
    assert robot.monitor.overheat_due(10, 0x80)  # ... but again while the flag stays
    robot.monitor.observe_temperature(10, 78.0, 1)  # near its limit (known from the first read)
    (failure,) = robot.cycle()
    assert failure.kind == "overheated" and failure.segment == 2 and failure.servos == (10,)
    assert "78 C" in failure.reason and "80 C" in failure.reason


def test_an_overheat_flag_with_the_torque_off_fails_whatever_the_temperature_reads():
    robot = Robot()
    robot.flags[6] = 0x80
    robot.monitor.observe_temperature(6, 40.0, 0, None)  # torque off; limit never read
    (failure,) = robot.cycle()
    assert failure.kind == "overheated" and failure.servos == (6,)
    assert "torque is off" in failure.reason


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


def pressing_the_wall(robot, wall_deg=74.0):
    """Segments 1 and 2 pressed on the wall at ``wall_deg`` (their goals beyond it), segment 0
    opened to the limit without load."""
    robot.angles = [110.0, wall_deg, wall_deg]
    robot.currents.update(dict.fromkeys(robot.map.ids[0], 45.0))
    for k in (1, 2):
        robot.currents.update(dict.fromkeys(robot.map.ids[k], 1700.0))
    return [110.0, 100.0, 100.0]


def test_opening_to_the_limit_without_load_while_the_others_find_the_wall():
    robot = Robot()
    goals = pressing_the_wall(robot)
    robot.run(3, goals=goals, pressing=(False, True, True))
    assert robot.monitor.contact_deg(1) == pytest.approx(74.0)  # measured, where it gripped
    (failure,) = robot.monitor.end_step(robot.segments, [True, True, True], [False, True, True])
    assert failure.kind == "cannot_press" and failure.segment == 0
    assert "about 74 deg" in failure.reason


def test_a_broken_link_is_judged_within_the_step_once_it_opened_to_the_limit():
    robot = Robot()
    goals = pressing_the_wall(robot)
    targets = (True, True, True)
    (failure,) = robot.run(3, goals=goals, pressing=(False, True, True), grip_targets=targets)
    assert failure.kind == "cannot_press" and failure.segment == 0
    assert robot.monitor.step == 0  # before the step ended


def test_the_wall_comes_from_measured_contacts_only():
    robot = Robot()
    robot.angles = [110.0, 74.0, 74.0]  # the others stand at 74 deg, but nobody pressed there
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 45.0))
    assert robot.run(3, grip_targets=(True, True, True)) == []
    assert robot.monitor.contact_deg(1) is None
    assert robot.monitor.end_step(robot.segments, [True] * 3, [False] * 3) == []


def test_a_wall_the_others_met_long_ago_is_no_wall_now():
    robot = Robot()
    goals = pressing_the_wall(robot)
    robot.run(2, goals=goals, pressing=(False, True, True))
    robot.angles = [40.0, 40.0, 40.0]  # then five steps in a wide section: nobody grips
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 150.0))
    for _ in range(5):
        robot.run(2)
        robot.monitor.end_step(robot.segments, [False] * 3, [False] * 3)
    robot.angles = [110.0, 110.0, 110.0]
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 45.0))
    assert robot.run(3, grip_targets=(True, True, True)) == []


def test_no_wall_within_anyones_reach_is_no_fault():
    robot = Robot()
    robot.angles = [110.0, 110.0, 110.0]
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 45.0))
    robot.run(3, grip_targets=(True, True, True))
    assert robot.monitor.end_step(robot.segments, [True] * 3, [False] * 3) == []


def pressing_step(robot, goals, pressed):
    found = robot.run(5, goals=goals, pressing=pressed)
    return found + robot.monitor.end_step(robot.segments, list(pressed), list(pressed))


def test_a_weak_servo_presses_with_less_current_than_its_siblings():
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]
    robot.currents.update({1: 1700.0, 2: 1700.0, 3: 900.0, 4: 1700.0})
    (failure,) = pressing_step(robot, goals, (True, False, False))
    assert failure.kind == "weak" and failure.servos == (3,)


def test_without_a_profile_a_segment_is_judged_by_its_siblings_only():
    # the old model-based check called this segment weak (the model's press explains ~1660 mA
    # at 26 deg past the wall): a robot whose servos press with less current than the model's
    # is not weak for that; with a profile its calibrated curve judges it
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]
    robot.currents.update(dict.fromkeys(robot.map.ids[0], 920.0))
    for _ in range(5):
        assert pressing_step(robot, goals, (True, False, False)) == []


def test_a_weak_servo_is_found_within_the_step_from_its_first_settled_press():
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]
    robot.currents.update({1: 1700.0, 2: 1700.0, 3: 500.0, 4: 1700.0})
    assert robot.cycle(goals=goals, pressing=(True, False, False)) == []  # the goal just moved
    (failure,) = robot.cycle(goals=goals, pressing=(True, False, False))
    assert failure.kind == "weak" and failure.servos == (3,) and robot.monitor.step == 0


def test_a_press_whose_currents_still_change_is_not_judged():
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [100.0, 74.0, 74.0]
    robot.cycle(goals=goals, pressing=(True, False, False))
    for rising in (600.0, 1000.0, 1400.0):  # the setpoints still slew: the currents rise
        robot.currents.update({1: rising, 2: rising, 3: 500.0, 4: rising})
        assert robot.cycle(goals=goals, pressing=(True, False, False)) == []


def test_noise_on_a_light_press_is_no_weakness():
    robot = Robot()
    robot.angles = [74.0, 74.0, 74.0]
    goals = [80.0, 74.0, 74.0]
    robot.currents.update({1: 520.0, 2: 520.0, 3: 360.0, 4: 520.0})  # 0.69 of them, 160 mA short
    for _ in range(5):
        assert pressing_step(robot, goals, (True, False, False)) == []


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


def test_servos_fighting_in_free_air_are_reported_not_failed():
    robot = Robot()
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 45.0))
    robot.currents.update(dict.fromkeys(robot.map.ids[1], 345.0))  # +300 mA each, standing still
    assert robot.run(10) == []
    health, reason = robot.monitor.health(1)
    assert health == "suspect" and reason is not None
    assert "servos 5, 6, 7, 8 draw 345, 345, 345, 345 mA standing still in free air" in reason
    assert "45, 45, 45, 45" in reason  # what the other segments draw
    assert robot.monitor.fighting() == {
        1: {
            "servos": [5, 6, 7, 8],
            "free_air_ma": [345, 345, 345, 345],
            "expected_ma": [45, 45, 45, 45],
            "by": "other segments",
        }
    }
    # its grip threshold counts from what it draws in free air: the fight is no grip
    assert robot.segments[1].grip.excess_ma == pytest.approx(300.0)
    assert robot.segments[0].grip.excess_ma == 0.0 and robot.monitor.health(0) == ("ok", None)


def test_one_servo_fighting_its_siblings_is_named_alone():
    robot = Robot()
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 45.0))
    robot.currents.update({5: 190.0, 6: 575.0, 7: 190.0, 8: 190.0})  # servo 6 off its zero
    robot.run(5)
    assert robot.monitor.fighting()[1]["servos"] == [6]


def test_a_stuck_servo_that_strains_against_its_siblings_is_stuck_at_once():
    robot = Robot()
    robot.run(3)
    robot.positions[2] = robot.map.servo_goal_deg(2, 40.0)  # frozen at 40 deg
    robot.angles[0] = 10.0  # its siblings go to 10 deg, pulled back by it
    robot.currents.update({1: 450.0, 2: 1800.0, 3: 450.0, 4: 450.0})
    (failure,) = robot.cycle()
    assert failure.kind == "stuck" and failure.servos == (2,)
    assert "drawing 1650 mA of load against its siblings' 300" in failure.reason


def test_a_servo_stuck_near_its_goal_is_found_by_its_strain():
    robot = Robot()
    robot.angles = [0.0, 40.0, 40.0]
    robot.currents.update(dict.fromkeys(robot.map.all_ids, 45.0))
    robot.run(3)
    goals = [0.0, 40.0, 40.0]
    robot.positions[2] = robot.map.servo_goal_deg(2, 8.0)  # stuck 8 deg out while contracting
    robot.angles[0] = 2.0  # its siblings hold at 2 deg: only 6 deg apart
    robot.currents.update({1: 177.0, 2: 571.0, 3: 177.0, 4: 177.0})
    assert robot.cycle(goals=goals) == []
    (failure,) = robot.cycle(goals=goals)
    assert failure.kind == "stuck" and failure.servos == (2,)


def test_a_servo_off_its_siblings_by_less_than_stuck_deg_without_strain_is_no_fault():
    robot = Robot()
    robot.run(3)
    robot.positions[2] = robot.map.servo_goal_deg(2, 46.0)  # 6 deg off, drawing what they do
    assert robot.run(20) == []


def moving_out_to_the_wall(robot, per_cycle_deg):
    """Segment 0 driven from 0 toward 100 deg at ``per_cycle_deg`` a cycle (what the monitor
    learns of its speed) until the wall stops it at 74 deg."""
    robot.period_s = 0.05
    robot.angles = [0.0, 40.0, 40.0]
    robot.run(2)
    goals = [100.0, 40.0, 40.0]
    targets = (True, False, False)
    while robot.angles[0] + per_cycle_deg < 74.0:
        robot.angles[0] += per_cycle_deg
        assert robot.cycle(goals=goals, grip_targets=targets) == []
    robot.angles[0] = 74.0
    robot.currents.update({1: 827.0, 2: 827.0, 3: 676.0, 4: 827.0})  # at the wall, still rising
    assert robot.cycle(goals=goals, grip_targets=targets) == []
    robot.currents.update({1: 1800.0, 2: 1800.0, 3: 572.0, 4: 1800.0})  # servo 3 at its cap
    return robot.cycle(goals=goals, grip_targets=targets)


def test_a_press_is_judged_once_the_setpoints_have_reached_its_goal():
    # the goal moves on as the step ends: the one cycle in which the setpoints have reached it
    # (at the fastest the segment was seen to move) is the evidence, currents rising or not
    (failure,) = moving_out_to_the_wall(Robot(), 35.0)
    assert failure.kind == "weak" and failure.servos == (3,)


def test_a_press_whose_setpoints_may_still_slew_is_not_judged():
    # seen moving no faster than 15 deg a cycle: its setpoints cannot have reached 100 deg yet
    assert moving_out_to_the_wall(Robot(), 15.0) == []
