"""The step executor: arriving, gripping by current on walls of unknown width, timeouts."""

from __future__ import annotations

import math

import pytest

from controller.robot.stepper import Phase, StepExecutor, StepSettings, builtin_gaits

NOMINAL_DEG = 73.74  # the 250 mm wall's contact angle
SETTINGS = StepSettings(
    nominal_contact_deg=NOMINAL_DEG,
    max_angle_deg=110.0,
    tolerance_deg=2.0,
    search_rate_deg_per_s=100.0,
    step_timeout_s=2.0,
)


def finished(ex: StepExecutor) -> bool:
    return ex.done  # a call, so that mypy does not keep an earlier assert's narrowing


def executor(n: int = 1) -> StepExecutor:
    return StepExecutor(SETTINGS, n, active=tuple(range(n)))


def test_a_free_segment_arrives_at_its_angle():
    ex = executor()
    ex.start([40.0], 0.0, [0.0], [False])
    assert ex.update(0.05, [20.0], [False]) == [40.0]
    assert not finished(ex)
    ex.update(0.10, [39.0], [False])
    assert finished(ex) and not ex.timed_out and ex.phases == ["arrived"]


def test_a_contracting_segment_is_not_done_while_its_grip_flag_lingers():
    # the grip sensor's hysteresis keeps "gripping" for a cycle or two after release starts
    ex = executor()
    ex.start([0.0], 0.0, [74.0], [True])
    ex.update(0.05, [60.0], [True])
    assert not finished(ex)
    ex.update(0.10, [1.0], [False])
    assert finished(ex)


def test_a_narrower_wall_is_gripped_short_of_the_angle_and_pressed_to_the_gaits_depth():
    ex = executor()
    ex.start([100.0], 0.0, [0.0], [False])
    assert ex.update(0.05, [47.0], [False]) == [100.0]  # driven toward the angle
    goals = ex.update(0.10, [47.0], [True])  # the current says: wall
    assert finished(ex) and ex.phases == ["gripped"]
    assert goals[0] == pytest.approx(47.0 + (100.0 - NOMINAL_DEG))


def test_a_wider_wall_is_searched_for_beyond_the_angle():
    ex = executor()
    ex.start([80.0], 0.0, [0.0], [False])
    goal = ex.update(0.05, [79.0], [False])[0]  # at the angle, no wall: open further
    assert ex.phases == ["searching"] and not finished(ex)
    assert goal == pytest.approx(80.0 + 100.0 * 0.05)  # at the search rate
    goal = ex.update(0.10, [84.0], [False])[0]
    assert goal == pytest.approx(90.0)
    goals = ex.update(0.20, [86.0], [True])
    assert finished(ex) and ex.phases == ["gripped"]
    assert goals[0] == pytest.approx(86.0 + (80.0 - NOMINAL_DEG))


def test_no_wall_within_reach_ends_at_the_limit():
    ex = executor()
    ex.start([100.0], 0.0, [0.0], [False])
    t = 0.0
    angle = 0.0
    while not finished(ex) and t < 1.5:
        t += 0.05
        goal = ex.update(t, [angle], [False])[0]
        angle = min(goal, angle + 30.0)
    assert finished(ex) and not ex.timed_out
    assert ex.phases == ["arrived"] and angle == pytest.approx(110.0)


def test_pressing_depth_keeps_the_gaits_difference_between_head_and_tail():
    # head 80 -> 100 and tail 100 -> 80 while both stay on a 230 mm wall (contact 47 deg)
    ex = executor(2)
    ex.start([100.0, 80.0], 0.0, [47.0, 47.0], [True, True])
    goals = ex.update(0.05, [47.0, 47.0], [True, True])
    assert finished(ex)
    assert goals[0] - 47.0 == pytest.approx(100.0 - NOMINAL_DEG)
    assert goals[1] - 47.0 == pytest.approx(80.0 - NOMINAL_DEG)
    assert goals[0] > goals[1]


def test_a_segment_that_stops_short_without_current_has_stopped():
    ex = executor()
    ex.start([40.0], 0.0, [0.0], [False])
    for i in range(1, 5):
        ex.update(0.05 * i, [10.0], [False])  # stuck at 10 deg
    assert finished(ex) and ex.phases == ["arrived"] and not ex.timed_out


def test_a_step_times_out():
    ex = executor()
    ex.start([40.0], 0.0, [0.0], [False])
    for i in range(1, 50):
        ex.update(0.05 * i, [0.6 * i], [False])  # creeping, never there
        if finished(ex):
            break
    assert finished(ex) and ex.timed_out
    assert ex.elapsed_s == pytest.approx(2.0, abs=0.06)


def test_inactive_segments_are_left_alone():
    ex = StepExecutor(SETTINGS, 2, active=(1,))
    ex.start([0.0, 40.0], 0.0, [30.0, 0.0], [False, False])
    ex.update(0.05, [30.0, 40.0], [False, False])
    assert finished(ex) and ex.phases == ["moving", "arrived"]


def test_unread_angles_do_not_count_as_arrived():
    ex = executor()
    ex.start([40.0], 0.0, [math.nan], [False])
    ex.update(0.05, [math.nan], [False])
    assert not finished(ex)
    assert ex.phases == [Phase.MOVING.value]


def test_a_step_needs_one_angle_per_segment():
    with pytest.raises(ValueError, match="2 angles"):
        executor(2).start([0.0], 0.0, [0.0, 0.0], [False, False])


def test_builtin_gaits():
    gaits = builtin_gaits(6)
    assert set(gaits) == {"two-motion", "regressive-wave"}
    assert all(len(step) == 6 for gait in gaits.values() for step in gait.steps)
