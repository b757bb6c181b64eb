"""The gait MDP: indexing, working masks, outcomes against the kinematics, gaits as cycles."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from learning.mdp import GaitMDP
from learning.policy import follow, greedy_actions
from wormcore.batch import transition_batch
from wormcore.gaits import regressive_wave, two_motion_gait
from wormcore.kinematics import Body
from wormcore.params import RobotParams

SIX = GaitMDP()
THREE = GaitMDP(RobotParams(n_segments=3))


@given(st.integers(0, SIX.n_states - 1))
def test_state_indexing_round_trips(state):
    levels = SIX.levels_of(state)
    assert SIX.state_of(levels) == state
    angles = SIX.describe_state(state)
    assert SIX.state_of_angles(angles) == state
    assert angles == tuple(SIX.levels_deg[x] for x in levels)


def test_state_digits_are_tail_first():
    # Only the tail at level 1 (20 deg) is state 1; only the head at level 5 is 5 * 6^5.
    assert SIX.describe_state(1) == (20.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert SIX.describe_state(5 * 6**5) == (0.0, 0.0, 0.0, 0.0, 0.0, 100.0)
    assert SIX.n_states == 46656


def test_failed_segments_rest_limp_and_are_not_in_the_state():
    mdp = GaitMDP(working=(0, 1, 3, 4, 5), rest_deg=0.0)
    assert mdp.k == 5
    assert mdp.n_states == 6**5
    assert mdp.working_mask == (True, True, False, True, True, True)
    assert mdp.describe_state(mdp.n_states - 1) == (100.0, 100.0, 0.0, 100.0, 100.0, 100.0)


def test_bad_working_sets_are_refused():
    with pytest.raises(ValueError, match="distinct indices"):
        GaitMDP(working=(0, 0, 1))
    with pytest.raises(ValueError, match="distinct indices"):
        GaitMDP(working=(0, 1, 6))
    with pytest.raises(ValueError, match="not one of the levels"):
        SIX.state_of_angles((10.0, 0, 0, 0, 0, 0))


def test_outcomes_equal_the_kinematic_model():
    rng = np.random.default_rng(3)
    s = rng.integers(0, SIX.n_states, 50)
    a = rng.integers(0, SIX.n_states, 50)
    disp, dur = SIX.outcomes(s, a)
    ref_d, ref_t = transition_batch(SIX.angles_deg(s), SIX.angles_deg(a), SIX.params)
    np.testing.assert_allclose(disp, ref_d, atol=1e-9)
    np.testing.assert_allclose(dur, ref_t, atol=1e-12)
    # Asked again, the cache answers, and the model is not asked twice.
    before = SIX.computed_transitions
    again_d, _ = SIX.outcomes(s, a)
    assert SIX.computed_transitions == before
    np.testing.assert_array_equal(again_d, disp)


def test_a_failed_segment_is_dragged_limp():
    mdp = GaitMDP(working=(0, 1, 3, 4, 5))
    params = mdp.params
    for step in two_motion_gait(5).steps:
        state = mdp.gait_states(type(two_motion_gait(5))("x", (step,)))[0]
        body = Body(params, angles_deg=mdp.describe_state(0))
        d_body, _ = body.transition(mdp.describe_state(state), limp=mdp.limp)
        assert mdp.outcome(0, state).displacement_mm == pytest.approx(d_body, abs=1e-9)


def test_dense_tables_for_three_segments():
    disp, dur = THREE.tables()
    assert disp.shape == (216, 216)
    assert np.all(np.diag(disp) == 0.0)  # standing still moves nothing
    assert np.all(np.diag(dur) == 0.0)
    assert dur[0, THREE.n_states - 1] == pytest.approx(50.0 / (60.0 / 0.17))


def test_reference_gaits_as_cycles():
    per_step, per_s = SIX.cycle_speed(SIX.gait_states(two_motion_gait(6)))
    wave, _ = SIX.cycle_speed(SIX.gait_states(regressive_wave(6)))
    assert per_step == pytest.approx(39.4, abs=0.2)
    assert wave == pytest.approx(13.3, abs=0.2)
    assert per_step > 2.5 * wave
    assert per_s > 0


def test_greedy_read_off_and_follow():
    mean = np.zeros(THREE.n_states)
    a = THREE.state_of((5, 5, 5))
    b = THREE.state_of((0, 5, 0))
    mean[0] = a
    mean[a] = b + 0.3
    mean[b] = a - 0.2
    actions = greedy_actions("actor-critic", {"mean": mean}, THREE)
    path, cycle = follow(actions, 5)
    assert path == [0, a, b, a, b]
    assert cycle == [a, b]
    factored = np.zeros((THREE.n_states, 3))
    factored[0] = (4.6, 0.2, 5.4)
    assert greedy_actions("actor-critic-factored", {"mean": factored}, THREE)[0] == THREE.state_of(
        (5, 0, 5)
    )
    with pytest.raises(ValueError, match="shape"):
        greedy_actions("actor-critic", {"mean": np.zeros(3)}, THREE)


def test_follow_finds_the_cycle_even_for_a_short_path():
    # Found in review: a walk shorter than the way into the cycle reported a wrong cycle.
    assert follow(np.array([1, 2, 1]), 1) == ([0], [1, 2])
    assert follow(np.array([1, 2, 3, 1]), 6) == ([0, 1, 2, 3, 1, 2], [1, 2, 3])
    assert follow(np.array([0]), 3) == ([0, 0, 0], [0])
