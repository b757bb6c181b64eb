"""Tests of the kinematic model: geometry, weighted medians, forces, the scalar Body and gaits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wormcore import gaits
from wormcore.kinematics import (
    Body,
    body_centres_mm,
    contact_angle_deg,
    free_angles_at,
    friction_weights_n,
    pressing_force_n,
    radial_reach_mm,
    segment_length_mm,
    segment_pressing_torque_nm,
    substep_count,
    weighted_median,
    weighted_median_scalar,
)
from wormcore.params import Course, Geometry, RobotParams, ServoSpec

PARAMS = RobotParams()
GEOMETRY = PARAMS.geometry
CONTACT_250 = contact_angle_deg(250.0)


# ---------------------------------------------------------------------------------------------
# Parameters and geometry
# ---------------------------------------------------------------------------------------------


def test_servo_figures() -> None:
    servo = ServoSpec()
    assert servo.max_torque_nm == pytest.approx(2.0594, abs=1e-4)
    assert servo.speed_deg_per_s == pytest.approx(352.94, abs=0.01)


def test_invalid_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="overlap"):
        Course(narrowings=((0.0, 100.0, 200.0), (50.0, 150.0, 220.0)))
    with pytest.raises(ValueError, match="x_start < x_end"):
        Course(narrowings=((100.0, 100.0, 200.0),))
    with pytest.raises(ValueError, match="substep_deg"):
        RobotParams(substep_deg=0.0)
    with pytest.raises(ValueError, match="max_angle_deg"):
        Geometry(min_angle_deg=50.0, max_angle_deg=40.0)


def test_wall_width_along_the_course() -> None:
    course = Course(narrowings=((500.0, 1000.0, 230.0),))
    assert course.wall_width_at_mm(0.0) == 250.0
    assert course.wall_width_at_mm(500.0) == 230.0
    assert course.wall_width_at_mm(999.9) == 230.0
    assert course.wall_width_at_mm(1000.0) == 250.0
    widths = course.wall_width_at_mm(np.array([[0.0, 600.0], [1000.0, 750.0]]))
    np.testing.assert_array_equal(widths, [[250.0, 230.0], [250.0, 230.0]])


def test_contact_angle_for_the_paper_wall() -> None:
    assert contact_angle_deg(250.0) == pytest.approx(73.74, abs=0.01)


def test_reach_at_the_contact_angle_is_half_the_wall() -> None:
    for width in (200.0, 230.0, 250.0, 270.0):
        assert radial_reach_mm(contact_angle_deg(width)) == pytest.approx(width / 2, abs=1e-9)


def test_narrower_wall_contacts_at_a_smaller_angle_wider_at_a_larger() -> None:
    narrow, paper, wide = (contact_angle_deg(w) for w in (230.0, 250.0, 270.0))
    assert 0.0 < narrow < paper < wide < GEOMETRY.max_angle_deg


def test_wall_narrower_than_the_body_contacts_at_once() -> None:
    assert contact_angle_deg(2 * GEOMETRY.axis_offset_mm) == 0.0
    assert contact_angle_deg(150.0) == 0.0


def test_wall_out_of_reach_is_never_contacted() -> None:
    reach_at_max = radial_reach_mm(GEOMETRY.max_angle_deg)
    assert contact_angle_deg(2 * reach_at_max) == math.inf
    assert contact_angle_deg(400.0) == math.inf
    assert contact_angle_deg(2 * reach_at_max - 0.01) < GEOMETRY.max_angle_deg


def test_contact_angle_is_vectorised() -> None:
    widths = np.array([150.0, 230.0, 250.0, 400.0])
    angles = contact_angle_deg(widths)
    expected = [contact_angle_deg(float(w)) for w in widths]
    np.testing.assert_array_equal(angles, expected)


def test_segment_length_and_reach() -> None:
    assert segment_length_mm(0.0) == pytest.approx(100.0)
    assert segment_length_mm(100.0) == pytest.approx(100.0 * math.cos(math.radians(50.0)))
    assert radial_reach_mm(0.0) == pytest.approx(95.0)
    assert radial_reach_mm(100.0) == pytest.approx(95.0 + 50.0 * math.sin(math.radians(50.0)))
    np.testing.assert_allclose(segment_length_mm(np.array([0.0, 60.0])), [100.0, 86.6025403784])


def test_body_centres_by_hand() -> None:
    np.testing.assert_allclose(body_centres_mm(np.zeros(6)), [50, 180, 310, 440, 570, 700])
    short = segment_length_mm(100.0)
    centres = body_centres_mm(np.array([100.0, 0.0, 0.0]))
    np.testing.assert_allclose(centres, [short / 2, short + 30 + 50, short + 30 + 100 + 30 + 50])


def test_body_centres_along_any_axis() -> None:
    rng = np.random.default_rng(3)
    theta = rng.uniform(0, 110, (5, 6))
    np.testing.assert_allclose(
        body_centres_mm(theta, GEOMETRY, axis=0).T, body_centres_mm(theta.T, GEOMETRY)
    )


# ---------------------------------------------------------------------------------------------
# Weighted median
# ---------------------------------------------------------------------------------------------


def reference_median(values: list[float], weights: list[float]) -> float:
    """The brief's tie rule, written out literally."""
    order = sorted(range(len(values)), key=lambda i: values[i])
    v = [values[i] for i in order]
    cumulative = np.cumsum([weights[i] for i in order])
    total = cumulative[-1]
    eps = 1e-9 * total
    lower = next(i for i, c in enumerate(cumulative) if c >= total / 2 - eps)
    upper = next(i for i, c in enumerate(cumulative) if c > total / 2 + eps)
    return (v[lower] + v[upper]) / 2


@pytest.mark.parametrize(
    ("values", "weights", "expected"),
    [
        ([1.0, 2.0, 3.0], [1.0, 1.0, 1.0], 2.0),
        ([1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0], 2.5),  # even count, equal weights: tie
        ([4.0, 1.0, 3.0, 2.0], [1.0, 1.0, 1.0, 1.0], 2.5),  # order does not matter
        ([1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 3.0], 3.5),  # cumulative hits W/2 exactly at 3
        ([1.0, 2.0, 3.0], [1.0, 0.0, 1.0], 2.0),  # zero weight in the middle: midpoint of 1, 3
        ([5.0, -3.0, 8.0], [0.1, 10.0, 0.1], -3.0),  # one weight dominates
        ([2.0, 2.0, 1.0, 3.0], [1.0, 1.0, 1.0, 1.0], 2.0),  # tied values
        ([0.0, 10.0], [1.0, 1.0 + 1e-12], 5.0),  # within eps of a tie counts as a tie
        ([0.0, 10.0], [1.0, 1.001], 10.0),  # clearly not a tie
        ([1.0, 5.0, 2.0], [0.0, 0.0, 0.0], 2.0),  # no weight at all: plain median
        ([7.0], [0.25], 7.0),
    ],
)
def test_weighted_median_by_hand(
    values: list[float], weights: list[float], expected: float
) -> None:
    assert float(weighted_median(values, weights)) == pytest.approx(expected, abs=1e-12)
    assert weighted_median_scalar(values, weights) == pytest.approx(expected, abs=1e-12)


finite = st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False)
lattice = st.integers(-5, 5).map(float)  # many exact ties of values
weight = st.one_of(st.floats(0.01, 100.0), st.sampled_from([0.0, 0.25, 0.25, 1.0, 40.0]))


@settings(derandomize=True, max_examples=200, deadline=None)
@given(
    st.integers(1, 20).flatmap(
        lambda n: st.tuples(
            st.lists(st.one_of(finite, lattice), min_size=n, max_size=n),
            st.lists(weight, min_size=n, max_size=n),
        )
    )
)
def test_weighted_median_minimises_the_friction_work(
    case: tuple[list[float], list[float]],
) -> None:
    values, weights = case
    if sum(weights) == 0.0:
        weights = [1.0] * len(weights)
    median = float(weighted_median(values, weights))
    work = lambda x: sum(w * abs(x - v) for v, w in zip(values, weights, strict=True))  # noqa: E731
    best = min(work(v) for v in values)  # convex, piecewise linear: a value is a minimiser
    assert work(median) <= best + 1e-9 * (1.0 + best), (values, weights, median)
    assert median == pytest.approx(reference_median(values, weights), abs=1e-12)
    assert weighted_median_scalar(values, weights) == median


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    st.integers(1, 20).flatmap(
        lambda n: st.tuples(
            st.lists(st.one_of(finite, lattice), min_size=n, max_size=n),
            st.lists(st.sampled_from([0.0, 0.25, 0.5, 1.0, 40.0]), min_size=n, max_size=n),
        )
    )
)
def test_scalar_and_vectorised_weighted_medians_agree(
    case: tuple[list[float], list[float]],
) -> None:
    # Weights from a few values (exact sums: many exact ties, all-zero weights too) and values on
    # a lattice: the tie rule decides most cases. The two implementations must agree exactly.
    values, weights = case
    assert weighted_median_scalar(values, weights) == float(weighted_median(values, weights))


def test_scalar_and_vectorised_weighted_medians_agree_on_random_rows() -> None:
    rng = np.random.default_rng(21)
    for n in (1, 2, 3, 5, 6, 8, 17, 25):  # 17 and 25: the vectorised one sorts
        values = rng.integers(-3, 4, (300, n)).astype(float) + rng.choice(
            [0.0, 0.5, 1e-3], (300, n)
        )
        weights = np.where(
            rng.random((300, n)) < 0.5,
            rng.choice([0.0, 0.25, 0.25, 40.0], (300, n)),
            rng.uniform(0.0, 100.0, (300, n)),
        )
        weights[::7] = 0.25  # equal weights (an even n ties)
        weights[::11] = 0.0  # no weight at all: the plain median
        scalar = [
            weighted_median_scalar(list(v), list(w)) for v, w in zip(values, weights, strict=True)
        ]
        np.testing.assert_array_equal(weighted_median(values, weights), scalar, err_msg=f"n={n}")
    with pytest.raises(ValueError, match="empty"):
        weighted_median_scalar([], [])


def test_weighted_median_vectorised_equals_row_by_row() -> None:
    rng = np.random.default_rng(11)
    values = rng.integers(-3, 4, (200, 6)).astype(float) + rng.choice([0.0, 0.5], (200, 6))
    weights = rng.choice([0.25, 0.25, 10.0, 40.0, 98.0], (200, 6))
    rows = [float(weighted_median(v, w)) for v, w in zip(values, weights, strict=True)]
    np.testing.assert_array_equal(weighted_median(values, weights), rows)
    np.testing.assert_array_equal(weighted_median(values.T, weights.T, axis=0), rows)
    cube = weighted_median(values.reshape(20, 10, 6), weights.reshape(20, 10, 6))
    np.testing.assert_array_equal(cube.reshape(-1), rows)


def test_weighted_median_of_many_values_sorts() -> None:
    rng = np.random.default_rng(12)
    values = rng.integers(0, 6, (50, 25)).astype(float)
    weights = rng.choice([0.25, 1.0, 40.0], (50, 25))
    expected = [reference_median(list(v), list(w)) for v, w in zip(values, weights, strict=True)]
    np.testing.assert_allclose(weighted_median(values, weights), expected, atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Forces
# ---------------------------------------------------------------------------------------------


def test_pressing_force_by_virtual_work() -> None:
    # At the 250 mm wall cos(theta_c / 2) = 0.8 exactly (sin = 0.6), so F = tau / 0.04 m.
    assert float(pressing_force_n(4.0, CONTACT_250)) == pytest.approx(100.0)
    assert float(pressing_force_n([1.0, 1.0, 1.5, 0.5], CONTACT_250, per_servo=True)) == (
        pytest.approx(100.0)
    )
    np.testing.assert_allclose(
        pressing_force_n(
            np.array([[1.0] * 4, [2.0] * 4]), np.array([CONTACT_250, 0.0]), per_servo=True
        ),
        [100.0, 8.0 / 0.05],
    )
    assert float(pressing_force_n(-1.0, CONTACT_250)) == 0.0
    assert float(pressing_force_n(4.0, math.inf)) == 0.0


def test_servo_torque_saturates_at_the_cap() -> None:
    servo = PARAMS.servo
    torque = segment_pressing_torque_nm(100.0, CONTACT_250, servo)
    assert float(torque) == pytest.approx(4 * 0.15 * (100.0 - CONTACT_250) / 2)
    assert float(segment_pressing_torque_nm(110.0, 0.0, servo)) == pytest.approx(
        4 * servo.max_torque_nm
    )
    assert float(segment_pressing_torque_nm(110.0, 0.0, servo, 0.5)) == pytest.approx(2.0)
    assert float(segment_pressing_torque_nm(60.0, CONTACT_250, servo)) == 0.0


def test_friction_weights() -> None:
    free = np.array([0.0, 60.0, 80.0, 100.0, 100.0, 100.0])
    contact = np.full(6, CONTACT_250)
    limp = np.array([False, False, False, False, True, False])
    weights = friction_weights_n(free, contact, PARAMS, torque_cap_nm=1.0, limp=limp)
    force_80 = 4 * 0.15 * (80.0 - CONTACT_250) / 2 / 0.04
    np.testing.assert_allclose(
        weights, [0.25, 0.25, 0.5 * force_80, 0.5 * 4.0 / 0.04, 0.25, 0.5 * 4.0 / 0.04]
    )
    given_torques = friction_weights_n(free, contact, PARAMS, pressing_torques_nm=np.full(6, 2.0))
    np.testing.assert_allclose(given_torques, [0.25, 0.25, 25.0, 25.0, 25.0, 25.0])


# ---------------------------------------------------------------------------------------------
# The scalar body
# ---------------------------------------------------------------------------------------------


def test_a_body_starts_where_it_is_put() -> None:
    body = Body(PARAMS)
    np.testing.assert_array_equal(body.angles_deg, np.zeros(6))
    np.testing.assert_allclose(body.segment_centres_x_mm(), [50, 180, 310, 440, 570, 700])
    pressed = Body(PARAMS, tail_x_mm=10.0, angles_deg=[100, 0, 0, 0, 0, 120])
    np.testing.assert_allclose(pressed.angles_deg, [CONTACT_250, 0, 0, 0, 0, CONTACT_250])
    np.testing.assert_allclose(pressed.free_angles_deg, [100, 0, 0, 0, 0, 110])
    with pytest.raises(ValueError, match="6 segment angles"):
        Body(PARAMS, angles_deg=[0.0] * 5)


def test_transition_duration_follows_the_servo_speed() -> None:
    body = Body(PARAMS)
    _, duration = body.transition([100.0] * 6)
    assert duration == pytest.approx(50.0 / 352.941176, rel=1e-6)
    _, duration = body.transition([80.0] + [100.0] * 5)
    assert duration == pytest.approx(10.0 / 352.941176, rel=1e-6)
    assert substep_count(100.0, 2.0) == 50
    assert substep_count(0.0, 2.0) == 1


def test_small_changes_finish_first() -> None:
    free = free_angles_at([0.0, 0.0, 100.0], [100.0, 20.0, 80.0], 50.0)
    np.testing.assert_array_equal(free, [50.0, 20.0, 80.0])


def test_a_single_gripping_segment_does_not_move() -> None:
    body = Body(PARAMS, tail_x_mm=100.0, angles_deg=[0, 0, 100, 0, 0, 0])
    anchor = body.segment_centres_x_mm()[2]
    lengths_changed = False
    for target in ([60, 60, 100, 60, 60, 60], [0, 0, 100, 0, 0, 0], [20, 40, 100, 60, 0, 30]):
        start = body.free_angles_deg.copy()
        change = float(np.max(np.abs(np.asarray(target) - start)))
        n_substeps = substep_count(change, PARAMS.substep_deg)
        for k in range(1, n_substeps + 1):
            before = body.angles_deg.copy()
            body.advance(free_angles_at(start, target, change * k / n_substeps))
            lengths_changed |= bool(np.any(body.angles_deg != before))
            assert abs(body.segment_centres_x_mm()[2] - anchor) < 1e-9
    assert lengths_changed
    assert body.tail_x_mm != pytest.approx(100.0)  # the tail did move


@pytest.mark.parametrize("angle", [0.0, 40.0, 80.0, 100.0, 110.0])
def test_a_constant_angle_vector_never_moves(angle: float) -> None:
    body = Body(PARAMS, angles_deg=[angle] * 6)
    for _ in range(3):
        displacement, _ = body.transition([angle] * 6)
        assert displacement == 0.0
    assert body.tail_x_mm == 0.0
    still = gaits.Gait("still", ((angle,) * 6, (angle,) * 6))
    np.testing.assert_array_equal(gaits.walk(PARAMS, still, 3, start=[angle] * 6), 0.0)


def test_all_segments_at_zero_never_move_from_the_start() -> None:
    positions = gaits.walk(PARAMS, gaits.Gait("zero", ((0.0,) * 6,)), 5)
    np.testing.assert_array_equal(positions, 0.0)


def test_displacement_does_not_depend_on_the_position_on_a_uniform_course() -> None:
    rng = np.random.default_rng(5)
    targets = rng.choice([0.0, 20.0, 40.0, 60.0, 80.0, 100.0], (6, 6))
    here, there = Body(PARAMS), Body(PARAMS, tail_x_mm=1234.5)
    for target in targets:
        moved_here, _ = here.transition(target)
        moved_there, _ = there.transition(target)
        assert moved_here == pytest.approx(moved_there, abs=1e-9)
    assert there.tail_x_mm - 1234.5 == pytest.approx(here.tail_x_mm, abs=1e-9)


def test_a_segment_in_a_narrower_section_grips_at_a_smaller_angle() -> None:
    course = Course(narrowings=((400.0, 500.0, 230.0),))
    params = RobotParams(course=course)
    body = Body(params, tail_x_mm=0.0)  # segment 3's centre at 440 mm: in the narrowing
    np.testing.assert_array_equal(
        body.contact_angles_deg() == contact_angle_deg(230.0),
        [False, False, False, True, False, False],
    )
    body.transition([100.0] * 6)
    narrow, wide = contact_angle_deg(230.0), CONTACT_250
    assert body.angles_deg[3] == pytest.approx(narrow)
    np.testing.assert_allclose(np.delete(body.angles_deg, 3), wide)
    assert narrow < wide


def test_crawling_into_a_narrowing_grips_earlier() -> None:
    course = Course(narrowings=((900.0, 3000.0, 230.0),))
    body = Body(RobotParams(course=course))
    gait = gaits.two_motion_gait()
    narrow = contact_angle_deg(230.0)
    gripped_narrow = False
    for _ in range(12):
        for step in gait.steps:
            body.transition(step)
            inside = body.segment_centres_x_mm() >= 900.0
            gripped_narrow |= bool(np.any(np.isclose(body.angles_deg[inside], narrow)))
    assert gripped_narrow
    assert body.tail_x_mm > 300.0


def test_limp_segments_never_grip() -> None:
    limp = np.array([False, False, True, False, False, False])
    body = Body(PARAMS, angles_deg=[100, 0, 100, 0, 0, 100])
    weights = body.weights_n(limp=limp)
    assert weights[2] == PARAMS.course.rolling_drag_n
    assert weights[0] > 10 * PARAMS.course.rolling_drag_n
    body.transition([0.0, 100.0, 0.0, 100.0, 100.0, 0.0], limp=limp)
    assert body.free_angles_deg[2] == 100.0  # a limp segment's angle stays where it is
    for step in gaits.two_motion_gait().steps * 3:
        body.transition(step, limp=limp)
        assert body.weights_n(limp=limp)[2] == PARAMS.course.rolling_drag_n


def test_advance_takes_torques_from_a_servo_level_model() -> None:
    body = Body(PARAMS, angles_deg=[100.0] * 6)
    np.testing.assert_allclose(body.weights_n(pressing_torques_nm=np.zeros(6)), 0.0)
    np.testing.assert_allclose(body.weights_n(pressing_torques_nm=np.full(6, 2.0)), 25.0)
    # The head grips hard, everything else barely: elongating segment 0 moves only the tail.
    torques = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 8.0])
    dtail = body.advance([90.0] + [100.0] * 5, pressing_torques_nm=torques)
    assert dtail == 0.0
    dtail = body.advance([60.0] + [100.0] * 5, pressing_torques_nm=torques)
    assert dtail == pytest.approx(-(segment_length_mm(60.0) - segment_length_mm(CONTACT_250)))


def test_an_unwalled_segment_is_not_stopped_and_never_presses() -> None:
    unwalled = [False, True, False, False, False, False]
    body = Body(PARAMS, angles_deg=[100.0, 0.0, 0.0, 0.0, 0.0, 100.0])
    body.transition([100.0] * 6, unwalled=unwalled)
    assert body.angles_deg[1] == 100.0  # past the wall's contact angle: nothing stops it
    assert body.angles_deg[2] == pytest.approx(CONTACT_250)
    weights = body.weights_n(unwalled=unwalled)
    assert weights[1] == PARAMS.course.rolling_drag_n
    assert weights[2] > 10 * PARAMS.course.rolling_drag_n
    assert body.weights_n()[1] > 10 * PARAMS.course.rolling_drag_n  # walled, it would press


def test_a_relaxed_segment_rests_where_it_is() -> None:
    body = Body(PARAMS, angles_deg=[100.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert body.free_deg[0] == 100.0
    body.relax(0)
    assert body.free_deg[0] == body.actual_deg[0] == pytest.approx(CONTACT_250)
    assert body.weights_n()[0] == PARAMS.course.rolling_drag_n  # touching, no longer pressing


def test_the_tuple_and_array_views_of_the_state_agree() -> None:
    body = Body(PARAMS, tail_x_mm=3.0, angles_deg=np.array([100.0, 20.0, 0.0, 0.0, 40.0, 120.0]))
    body.transition([0.0, 100.0, 0.0, 100.0, 100.0, 0.0])
    for view, array in (
        (body.actual_deg, body.angles_deg),
        (body.free_deg, body.free_angles_deg),
        (body.contact_deg, body.contact_angles_deg()),
    ):
        assert isinstance(view, tuple)
        assert all(type(x) is float for x in view)
        np.testing.assert_array_equal(array, view)
    array = body.angles_deg
    array[:] = -1.0  # a copy: the body is untouched
    assert body.actual_deg[0] != -1.0


def test_moving_the_tail_by_hand_updates_the_contact_angles() -> None:
    body = Body(RobotParams(course=Course(narrowings=((1000.0, 2000.0, 230.0),))))
    np.testing.assert_array_equal(body.contact_angles_deg(), CONTACT_250)
    body.tail_x_mm = 1000.0
    np.testing.assert_array_equal(body.contact_angles_deg(), contact_angle_deg(230.0))
    np.testing.assert_allclose(body.segment_centres_x_mm(), 1000.0 + body_centres_mm(np.zeros(6)))


def brute_force_tail_move(moves: np.ndarray, weights: np.ndarray) -> float:
    """The tail move minimising the friction work, found by trying every candidate.

    The work ``sum_i w_i |x + m_i|`` is convex and piecewise linear with kinks at x = -m_i, so its
    minimisers are an interval between two kinks; the model takes the interval's midpoint.
    """
    if not np.any(weights > 0.0):
        weights = np.ones_like(weights)
    candidates = -moves
    work = np.array([np.sum(weights * np.abs(x + moves)) for x in candidates])
    best = work.min()
    minimisers = candidates[work <= best + 1e-12 * (1.0 + best)]
    return float(0.5 * (minimisers.min() + minimisers.max()))


@pytest.mark.parametrize(
    "course",
    [Course(), Course(narrowings=((40.0, 300.0, 220.0), (300.0, 500.0, 320.0)))],
    ids=["uniform", "narrowings"],
)
def test_a_body_sub_step_is_the_model_written_out(course: Course) -> None:
    """Body.advance against the model built from the vectorised functions, brute-force minimised.

    Random walks of the free angles with limp, unwalled and relaxed segments, torque caps and
    servo-level torques: the same tail, actual and free angles, sub-step by sub-step.
    """
    params = RobotParams(course=course)
    geometry = params.geometry
    body = Body(params)
    tail, actual, free = 0.0, np.zeros(6), np.zeros(6)
    rng = np.random.default_rng(7)
    command = np.zeros(6)
    seen = {"pressing": 0, "unwalled past the wall": 0, "limp pressing": 0, "equal weights": 0}
    for step in range(600):
        command = np.clip(command + rng.normal(0.0, 3.0, 6), -5.0, 115.0)
        if step % 9 == 0:
            command[rng.integers(6)] = rng.choice([0.0, 100.0, 110.0])
        limp = rng.random(6) < 0.1
        unwalled = rng.random(6) < 0.15
        torques = rng.random(6) * 8.0 if step % 2 else None
        caps = rng.uniform(-0.2, 2.5, 6) if step % 3 == 0 else None
        if step % 13 == 0:
            j = int(rng.integers(6))
            body.relax(j)
            free[j] = actual[j]

        # The model, written out with the vectorised functions.
        contact = contact_angle_deg(
            course.wall_width_at_mm(tail + body_centres_mm(actual, geometry)), geometry
        )
        walls = np.where(unwalled, np.inf, contact)
        free = np.where(limp, free, np.clip(command, geometry.min_angle_deg, 110.0))
        new_actual = np.clip(np.minimum(free, walls), geometry.min_angle_deg, 110.0)
        moves = body_centres_mm(new_actual, geometry) - body_centres_mm(actual, geometry)
        weights = friction_weights_n(free, walls, params, caps, limp, torques)
        expected = brute_force_tail_move(moves, weights)
        np.testing.assert_allclose(
            body.weights_n(free, caps, limp, torques, unwalled), weights, rtol=1e-12
        )
        tail += expected
        actual = new_actual

        dtail = body.advance(command, caps, limp, torques, unwalled)
        assert dtail == pytest.approx(expected, abs=1e-9), step
        assert body.tail_x_mm == pytest.approx(tail, abs=1e-9)
        np.testing.assert_allclose(body.angles_deg, actual, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(body.free_angles_deg, free)

        pressing = free > walls
        seen["pressing"] += int(np.any(pressing & ~limp))
        seen["limp pressing"] += int(np.any((free > contact) & limp & ~unwalled))
        seen["unwalled past the wall"] += int(np.any(unwalled & (free > contact)))
        seen["equal weights"] += int(np.any(moves != 0.0) and len(set(weights)) < 6)
    assert min(seen.values()) > 20, seen  # every case was exercised
    assert abs(body.tail_x_mm) > 1.0  # the walk went somewhere


# ---------------------------------------------------------------------------------------------
# Gaits
# ---------------------------------------------------------------------------------------------


def test_reference_gaits_are_as_the_paper_describes() -> None:
    two = gaits.two_motion_gait()
    assert two.steps == (
        (80.0, 100.0, 100.0, 100.0, 100.0, 100.0),
        (100.0, 0.0, 0.0, 0.0, 0.0, 80.0),
    )
    wave = gaits.regressive_wave(6)
    assert len(wave.steps) == 6
    assert wave.steps[0] == (0.0, 0.0, 0.0, 0.0, 100.0, 100.0)  # gripping starts at the head
    assert wave.steps[4] == (100.0, 100.0, 0.0, 0.0, 0.0, 0.0)
    assert wave.steps[5] == (100.0, 0.0, 0.0, 0.0, 0.0, 100.0)  # and wraps around
    assert gaits.reversed(wave).steps == wave.steps[::-1]
    assert wave.n_segments == 6
    assert wave.as_array().shape == (6, 6)
    with pytest.raises(ValueError, match="different lengths"):
        gaits.Gait("bad", ((0.0, 0.0), (0.0,)))


def test_reference_gaits_move_toward_the_target() -> None:
    cycles = 4
    two = gaits.walk(PARAMS, gaits.two_motion_gait(), cycles)
    wave = gaits.walk(PARAMS, gaits.regressive_wave(6), cycles)
    two_per_step = gaits.mm_per_step(PARAMS, gaits.two_motion_gait(), cycles)
    wave_per_step = gaits.mm_per_step(PARAMS, gaits.regressive_wave(6), cycles)
    report = f"two-motion {two_per_step:.3f} mm/step, regressive wave {wave_per_step:.3f} mm/step"
    assert two[-1] > 200.0, report
    assert wave[-1] > 200.0, report
    assert np.all(np.diff(two) >= -1e-9), report  # never a step backward
    assert two_per_step > 2 * wave_per_step, report  # the paper's finding: fewer, longer steps
    assert wave_per_step > 5.0, report


def test_the_other_phase_of_the_two_motion_gait_walks_backward() -> None:
    # Why two_motion_gait() has the tail at 80 when the centre grips: swapped, it reverses.
    two = gaits.two_motion_gait()
    swapped = gaits.Gait("swapped", tuple(step[::-1] for step in two.steps))
    assert gaits.mm_per_step(PARAMS, swapped, 4) < -10.0
    assert gaits.mm_per_step(PARAMS, two, 4) > 10.0


def test_the_regressive_wave_played_backward_moves_away() -> None:
    backward = gaits.walk(PARAMS, gaits.reversed(gaits.regressive_wave(6)), 4)
    assert backward[-1] < -200.0
    assert gaits.mm_per_step(PARAMS, gaits.reversed(gaits.regressive_wave(6)), 4) < -5.0


@pytest.mark.parametrize("n", [3, 4, 5, 8])
def test_reference_gaits_move_forward_for_other_segment_counts(n: int) -> None:
    params = RobotParams(n_segments=n)
    assert gaits.mm_per_step(params, gaits.regressive_wave(n), 3) > 0.0
    assert gaits.mm_per_step(params, gaits.two_motion_gait(n), 3) > 0.0
