"""Tests of the vectorised model: it must give the scalar Body's numbers, and converge."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest

from wormcore import gaits
from wormcore.batch import (
    PARALLEL_MIN_ROWS,
    random_level_transitions,
    shutdown_workers,
    transition_batch,
)
from wormcore.kinematics import Body, contact_angle_deg
from wormcore.params import PAPER_LEVELS_DEG, Course, RobotParams

PARAMS = RobotParams()

#: The Futaba RS601CR's rated no-load speed (its datasheet, and the paper): 0.17 s per 60 deg.
RS601CR_S_PER_60DEG = 0.17


def servo_time_s(start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """How long each row's transition takes, from the servo's rated speed alone.

    A servo's shaft sits at half its segment's angle (``sim/robot.py``: sign theta / 2 + offset), so
    it turns half the segment's change, at its rated speed; the transition lasts until the servo
    with the farthest to go has arrived. Angles outside the 0-110 deg range stop there.
    """
    segment_deg = np.abs(np.clip(goal, 0.0, 110.0) - np.clip(start, 0.0, 110.0))
    shaft_deg = segment_deg.max(axis=1) / 2
    seconds: np.ndarray = shaft_deg * (RS601CR_S_PER_60DEG / 60)
    return seconds


def scalar_transitions(
    params: RobotParams,
    start: np.ndarray,
    goal: np.ndarray,
    limp: np.ndarray | None = None,
    torque_cap_nm: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    results = []
    for row in range(start.shape[0]):
        body = Body(params, angles_deg=start[row])
        results.append(
            body.transition(
                goal[row],
                torque_cap_nm=None if torque_cap_nm is None else torque_cap_nm[row],
                limp=None if limp is None else limp[row],
            )
        )
    moved, duration = np.array(results).T
    return moved, duration


def gait_mm_per_step(params: RobotParams, gait: gaits.Gait) -> float:
    """Steady-state mm per step: on a uniform course each step's move depends on the step only."""
    steps = gait.as_array()
    moved, _ = transition_batch(steps, np.roll(steps, -1, axis=0), params)
    return float(moved.mean())


def test_batch_equals_scalar_between_the_paper_levels() -> None:
    rng = np.random.default_rng(2024)
    start, goal = random_level_transitions(rng, 60, 6, PAPER_LEVELS_DEG)
    moved, duration = transition_batch(start, goal, PARAMS)
    expected_moved, expected_duration = scalar_transitions(PARAMS, start, goal)
    np.testing.assert_allclose(moved, expected_moved, rtol=0, atol=1e-9)
    np.testing.assert_allclose(duration, servo_time_s(start, goal), rtol=1e-12, atol=0)
    np.testing.assert_allclose(expected_duration, servo_time_s(start, goal), rtol=1e-12, atol=0)
    assert np.count_nonzero(np.abs(moved) > 1.0) > 30  # the comparison is not vacuous


def test_batch_equals_scalar_at_continuous_angles() -> None:
    rng = np.random.default_rng(7)
    start = rng.uniform(-10.0, 120.0, (60, 6))  # beyond the mechanical range: clipped
    goal = rng.uniform(-10.0, 120.0, (60, 6))
    goal[:10, :3] = start[:10, :3]  # some segments stay put
    moved, duration = transition_batch(start, goal, PARAMS)
    expected_moved, expected_duration = scalar_transitions(PARAMS, start, goal)
    np.testing.assert_allclose(moved, expected_moved, rtol=0, atol=1e-9)
    np.testing.assert_allclose(duration, servo_time_s(start, goal), rtol=1e-12, atol=0)
    np.testing.assert_allclose(expected_duration, servo_time_s(start, goal), rtol=1e-12, atol=0)


#: Hand-picked transitions (start, goal, limp segments) and their duration worked out by hand:
#: the largest segment-angle change, halved (the servo shaft's turn), at 0.17 s per 60 deg.
HAND_DURATIONS = [
    ((0, 0, 0, 0, 0, 0), (100, 0, 0, 0, 0, 0), (), 50 * 0.17 / 60),  # one segment 0 -> 100
    ((0, 20, 40, 60, 80, 100), (100, 80, 60, 40, 20, 0), (), 50 * 0.17 / 60),  # both ways
    ((20, 20, 20, 20, 20, 20), (80, 40, 0, 20, 20, 20), (), 30 * 0.17 / 60),  # largest: 60
    ((37.5, 10, 0, 0, 0, 0), (12.5, 15, 0, 0, 0, 0), (), 12.5 * 0.17 / 60),  # largest: 25
    ((-10, 0, 0, 0, 0, 0), (120, 0, 0, 0, 0, 0), (), 55 * 0.17 / 60),  # stops at 0 and 110
    ((0, 0, 0, 0, 0, 0), (20, 20, 100, 20, 20, 20), (2,), 10 * 0.17 / 60),  # the limp one stays
    ((60, 60, 60, 60, 60, 60), (60, 60, 60, 60, 60, 60), (), 0.0),  # nothing moves
]


def test_durations_worked_out_by_hand_from_the_servo_speed() -> None:
    assert PARAMS.servo.speed_s_per_60deg == RS601CR_S_PER_60DEG  # the hand figures' servo
    start = np.array([row[0] for row in HAND_DURATIONS], dtype=np.float64)
    goal = np.array([row[1] for row in HAND_DURATIONS], dtype=np.float64)
    limp = np.zeros(start.shape, dtype=bool)
    for r, row in enumerate(HAND_DURATIONS):
        limp[r, list(row[2])] = True
    expected = np.array([row[3] for row in HAND_DURATIONS])
    _, duration = transition_batch(start, goal, PARAMS, limp=limp)
    np.testing.assert_allclose(duration, expected, rtol=1e-12, atol=0)
    _, scalar = scalar_transitions(PARAMS, start, goal, limp=limp)
    np.testing.assert_allclose(scalar, expected, rtol=1e-12, atol=0)
    # A servo twice as slow takes twice as long.
    slow = dataclasses.replace(
        PARAMS, servo=dataclasses.replace(PARAMS.servo, speed_s_per_60deg=0.34)
    )
    np.testing.assert_allclose(
        transition_batch(start, goal, slow, limp=limp)[1], 2 * expected, rtol=1e-12, atol=0
    )


def test_batch_equals_scalar_with_limp_segments_and_torque_caps() -> None:
    rng = np.random.default_rng(8)
    start, goal = random_level_transitions(rng, 40, 6, PAPER_LEVELS_DEG)
    limp = rng.random((40, 6)) < 0.2
    caps = rng.uniform(0.2, 2.5, (40, 6))
    moved, _ = transition_batch(start, goal, PARAMS, limp=limp, torque_cap_nm=caps)
    expected, _ = scalar_transitions(PARAMS, start, goal, limp=limp, torque_cap_nm=caps)
    np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-9)
    one_limp = np.array([False, False, True, False, False, False])
    moved, _ = transition_batch(start, goal, PARAMS, limp=one_limp)
    expected, _ = scalar_transitions(PARAMS, start, goal, limp=np.tile(one_limp, (40, 1)))
    np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-9)


def test_batch_equals_scalar_for_other_courses_and_robots() -> None:
    rng = np.random.default_rng(9)
    for params in (
        RobotParams(n_segments=4, course=Course(wall_width_mm=230.0, grip_friction=0.3)),
        RobotParams(n_segments=8, course=Course(wall_width_mm=180.0)),  # touching at 0 deg
        RobotParams(course=Course(wall_width_mm=400.0)),  # never reached
        RobotParams(substep_deg=7.0),
    ):
        n = params.n_segments
        start, goal = random_level_transitions(rng, 25, n, PAPER_LEVELS_DEG)
        moved, _ = transition_batch(start, goal, params)
        expected, _ = scalar_transitions(params, start, goal)
        np.testing.assert_allclose(moved, expected, rtol=0, atol=1e-9, err_msg=str(params))


def test_no_change_no_move() -> None:
    rng = np.random.default_rng(10)
    start, _ = random_level_transitions(rng, 30, 6, PAPER_LEVELS_DEG)
    moved, duration = transition_batch(start, start, PARAMS)
    np.testing.assert_array_equal(moved, 0.0)
    np.testing.assert_array_equal(duration, 0.0)
    moved, _ = transition_batch(np.empty((0, 6)), np.empty((0, 6)), PARAMS)
    assert moved.shape == (0,)


def test_limp_segments_never_grip_in_the_batch() -> None:
    # A limp segment at 100 deg is as short as at its contact angle and holds like a free one:
    # exactly a working segment held at the contact angle (there it touches but does not press).
    contact = contact_angle_deg(PARAMS.course.wall_width_mm)
    rng = np.random.default_rng(12)
    start, goal = random_level_transitions(rng, 50, 6, PAPER_LEVELS_DEG)
    start[:, 1] = goal[:, 1] = 100.0
    limp = np.array([False, True, False, False, False, False])
    moved_limp, _ = transition_batch(start, goal, PARAMS, limp=limp)
    start[:, 1] = goal[:, 1] = contact
    moved_touching, _ = transition_batch(start, goal, PARAMS)
    np.testing.assert_allclose(moved_limp, moved_touching, rtol=0, atol=1e-9)


def test_narrowings_are_ignored_by_the_batch() -> None:
    rng = np.random.default_rng(13)
    start, goal = random_level_transitions(rng, 20, 6, PAPER_LEVELS_DEG)
    narrowed = RobotParams(course=Course(narrowings=((0.0, 5000.0, 200.0),)))
    np.testing.assert_array_equal(
        transition_batch(start, goal, narrowed)[0], transition_batch(start, goal, PARAMS)[0]
    )


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match=r"shape \(B, 6\)"):
        transition_batch(np.zeros((3, 5)), np.zeros((3, 5)), PARAMS)
    with pytest.raises(ValueError, match=r"shape \(B, 6\)"):
        transition_batch(np.zeros((3, 6)), np.zeros((2, 6)), PARAMS)


def test_chunking_does_not_change_the_result() -> None:
    rng = np.random.default_rng(14)
    start, goal = random_level_transitions(rng, 500, 6, PAPER_LEVELS_DEG)
    whole, _ = transition_batch(start, goal, PARAMS, chunk_elements=1 << 20)
    tiny, _ = transition_batch(start, goal, PARAMS, chunk_elements=1)
    np.testing.assert_allclose(whole, tiny, rtol=0, atol=1e-12)  # summation order only


@pytest.fixture
def helper_processes() -> Iterator[None]:
    yield
    shutdown_workers()


@pytest.mark.usefixtures("helper_processes")
def test_helper_processes_give_the_same_numbers() -> None:
    rng = np.random.default_rng(15)
    start, goal = random_level_transitions(rng, PARALLEL_MIN_ROWS + 100, 6, PAPER_LEVELS_DEG)
    alone, duration_alone = transition_batch(start, goal, PARAMS)
    shared, duration_shared = transition_batch(start, goal, PARAMS, workers=2)
    np.testing.assert_allclose(alone, shared, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(duration_alone, duration_shared)


def test_walking_the_gaits_matches_the_batch() -> None:
    for gait in (gaits.two_motion_gait(), gaits.regressive_wave(6)):
        scalar = gaits.mm_per_step(PARAMS, gait, n_cycles=3)
        assert scalar == pytest.approx(gait_mm_per_step(PARAMS, gait), abs=1e-9), gait.name


def test_default_substep_is_within_one_percent_of_a_ten_times_finer_one() -> None:
    fine = dataclasses.replace(PARAMS, substep_deg=PARAMS.substep_deg / 10)
    for gait in (gaits.two_motion_gait(), gaits.regressive_wave(6)):
        default_mm = gait_mm_per_step(PARAMS, gait)
        fine_mm = gait_mm_per_step(fine, gait)
        error = abs(default_mm / fine_mm - 1.0)
        assert error < 0.01, (
            f"{gait.name}: {default_mm:.4f} mm/step at {PARAMS.substep_deg} deg, "
            f"{fine_mm:.4f} at {fine.substep_deg} deg ({100 * error:.2f} %)"
        )


def test_default_substep_is_about_one_percent_accurate_on_random_transitions() -> None:
    rng = np.random.default_rng(16)
    start, goal = random_level_transitions(rng, 400, 6, PAPER_LEVELS_DEG)
    fine = dataclasses.replace(PARAMS, substep_deg=PARAMS.substep_deg / 10)
    default_mm, _ = transition_batch(start, goal, PARAMS)
    fine_mm, _ = transition_batch(start, goal, fine)
    relative = np.abs(default_mm - fine_mm).sum() / np.abs(fine_mm).sum()
    assert relative < 0.015, f"{100 * relative:.2f} % of the moved distance"
