"""The tabular Actor-Critic: update rules, reproducibility, bounds, memory, and that it learns."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from learning.actor_critic import (
    ACTOR_STEP_RATIO,
    DEFAULT_SIGMA_MIN,
    IMITATE_MARGIN,
    REPEAT_PENALTY,
    SIGMA_STEP_RATIO,
    TABLE_BUDGET_BYTES,
    ActorCriticSettings,
    OutcomeCache,
    apply_update,
    greedy_of,
    imitate_neighbours,
    neighbour_states,
    sample_to_index,
    table_bytes,
    table_dtypes,
    td_errors,
    train_actor_critic,
)
from learning.learners import train
from learning.mdp import GaitMDP
from learning.optimum import optimum
from learning.policy import greedy_actions
from learning.runs import TrainConfig
from wormcore.params import RobotParams

JOINT = "actor-critic"
FACTORED = "actor-critic-factored"
SHORT = TrainConfig(trials=96, steps=20, seed=3, parallel_episodes=8)


@pytest.fixture(scope="module")
def three() -> GaitMDP:
    mdp = GaitMDP(RobotParams(n_segments=3))
    mdp.tables()
    return mdp


@pytest.fixture(scope="module")
def tiny() -> GaitMDP:
    """Three segments with two levels (0 and 100 deg): 8 states."""
    mdp = GaitMDP(RobotParams(n_segments=3), levels_deg=(0.0, 100.0))
    mdp.tables()
    return mdp


def settings_for(config: TrainConfig, mdp: GaitMDP, **overrides: object) -> ActorCriticSettings:
    return ActorCriticSettings.from_config(config, mdp, **overrides)


# ----------------------------------------------------------------------------- reproducibility


@pytest.mark.parametrize("algorithm", [JOINT, FACTORED])
def test_same_seed_same_run_bit_for_bit(three, algorithm):
    config = dataclasses.replace(SHORT, algorithm=algorithm)
    first = train_actor_critic(three, config)
    second = train_actor_critic(three, config)
    assert first.arrays.keys() == second.arrays.keys() == {"mean", "sigma", "value"}
    for name in first.arrays:
        np.testing.assert_array_equal(first.arrays[name], second.arrays[name])
    np.testing.assert_array_equal(first.trial_rewards, second.trial_rewards)
    assert first.greedy_cycle == second.greedy_cycle
    assert first.greedy_path == second.greedy_path


@pytest.mark.parametrize("algorithm", [JOINT, FACTORED])
def test_another_seed_another_run(three, algorithm):
    config = dataclasses.replace(SHORT, algorithm=algorithm)
    first = train_actor_critic(three, config)
    other = train_actor_critic(three, dataclasses.replace(config, seed=config.seed + 1))
    assert not np.array_equal(first.arrays["mean"], other.arrays["mean"])
    assert not np.array_equal(first.trial_rewards, other.trial_rewards)


def test_lockstep_width_changes_the_run_but_not_the_budget(three):
    sequential = train_actor_critic(three, dataclasses.replace(SHORT, parallel_episodes=1))
    lockstep = train_actor_critic(three, SHORT)
    assert len(sequential.trial_rewards) == len(lockstep.trial_rewards) == SHORT.trials
    assert sequential.extra["transitions"] == lockstep.extra["transitions"]
    assert lockstep.extra["transitions"] == SHORT.trials * SHORT.steps
    assert not np.array_equal(sequential.trial_rewards, lockstep.trial_rewards)


def test_a_last_partial_round_still_runs_every_trial(three):
    config = dataclasses.replace(SHORT, trials=21, parallel_episodes=8)
    result = train_actor_critic(three, config)
    assert result.trial_rewards.shape == (21,)
    assert result.extra["transitions"] == 21 * config.steps
    assert np.all(result.trial_rewards != 0.0)


# ----------------------------------------------------------------------------- the update


def unit_settings(**overrides: object) -> ActorCriticSettings:
    values: dict[str, object] = {
        "critic_step": 0.5,
        "actor_step": 0.1,
        "sigma_step": 0.1,
        "sigma_init": 4.0,
        "sigma_min": 0.5,
    }
    values.update(overrides)
    return ActorCriticSettings(**values)  # type: ignore[arg-type]


def test_standing_still_gets_the_repeat_penalty():
    value = np.array([0.0, 5.0, 2.0])
    states = np.array([1, 1, 2])
    actions = np.array([1, 2, 0])  # the first repeats the previous action (a = s)
    rewards = np.array([3.0, 0.4, -0.2])
    delta = td_errors(states, actions, rewards, value, gamma=0.9)
    assert delta[0] == REPEAT_PENALTY == -1.0  # not 3 + 0.9 * 5 - 5
    assert delta[1] == pytest.approx(0.4 + 0.9 * 2.0 - 5.0)
    assert delta[2] == pytest.approx(-0.2 + 0.9 * 0.0 - 2.0)


def test_repeat_penalty_lowers_value_and_pushes_the_mean_away():
    settings = unit_settings()
    tables = {
        "mean": np.array([3.0, 3.0]),
        "sigma": np.array([2.0, 2.0]),
        "value": np.array([1.0, 1.0]),
    }
    states = np.array([1])
    x = np.array([1.2])  # rounds to action 1 = the state itself
    delta = td_errors(states, np.array([1]), np.array([10.0]), tables["value"], gamma=0.9)
    apply_update(states, x, delta, tables, settings, sigma_ceiling=4.0, mean_max=5.0)
    assert tables["value"][1] == pytest.approx(1.0 - 0.5)
    assert tables["mean"][1] == pytest.approx(3.0 - 0.1 * (1.2 - 3.0))  # away from x
    # x lay within one sigma: a bad sample there widens the distribution
    assert tables["sigma"][1] == pytest.approx(2.0 - 0.1 * ((1.2 - 3.0) ** 2 - 4.0) / 2.0)
    assert tables["mean"][0] == 3.0 and tables["value"][0] == 1.0  # untouched


def test_gaussian_policy_gradient_update():
    settings = unit_settings()
    tables = {"mean": np.array([2.0]), "sigma": np.array([1.0]), "value": np.array([0.0])}
    apply_update(np.array([0]), np.array([4.0]), np.array([2.0]), tables, settings, 4.0, 5.0)
    assert tables["value"][0] == pytest.approx(0.5 * 2.0)
    assert tables["mean"][0] == pytest.approx(2.0 + 0.1 * 2.0 * (4.0 - 2.0))
    assert tables["sigma"][0] == pytest.approx(1.0 + 0.1 * 2.0 * (4.0 - 1.0) / 1.0)


def test_one_sample_never_throws_the_mean_past_itself():
    settings = unit_settings(actor_step=0.5)
    tables = {"mean": np.array([1.0]), "sigma": np.array([1.0]), "value": np.array([0.0])}
    apply_update(np.array([0]), np.array([3.0]), np.array([10.0]), tables, settings, 4.0, 5.0)
    assert tables["mean"][0] == pytest.approx(3.0)  # step clipped to 1: lands on the sample


def test_duplicate_states_get_the_mean_of_their_updates():
    settings = unit_settings()
    base = {
        "mean": np.array([2.0, 2.0]),
        "sigma": np.array([1.0, 1.0]),
        "value": np.array([0.0, 0.0]),
    }
    samples, deltas = [np.array([3.0]), np.array([0.5])], [np.array([1.0]), np.array([-0.5])]
    alone = []
    for x, delta in zip(samples, deltas, strict=True):
        tables = {k: v.copy() for k, v in base.items()}
        apply_update(np.array([0]), x, delta, tables, settings, 4.0, 5.0)
        alone.append(tables)
    together = {k: v.copy() for k, v in base.items()}
    updated = apply_update(
        np.array([0, 0]),
        np.concatenate(samples),
        np.concatenate(deltas),
        together,
        settings,
        4.0,
        5.0,
    )
    np.testing.assert_array_equal(updated, [0])
    for name in base:
        expected = (alone[0][name][0] + alone[1][name][0]) / 2.0
        assert together[name][0] == pytest.approx(expected)


def test_factored_update_moves_each_segment():
    settings = unit_settings()
    tables = {"mean": np.array([[1.0, 4.0, 2.0]]), "sigma": np.ones((1, 3)), "value": np.zeros(1)}
    x = np.array([[2.0, 3.0, 2.0]])
    apply_update(np.array([0]), x, np.array([1.0]), tables, settings, 4.0, 5.0)
    np.testing.assert_allclose(tables["mean"][0], [1.1, 3.9, 2.0])
    np.testing.assert_allclose(tables["sigma"][0], [1.0, 1.0, 0.9])


def test_sigma_is_clipped_to_its_bounds():
    settings = unit_settings(sigma_step=1.0)
    tables = {"mean": np.array([2.0, 2.0]), "sigma": np.array([1.0, 1.0]), "value": np.zeros(2)}
    # far good sample: the gradient would widen far beyond the ceiling; near one: below the floor
    apply_update(
        np.array([0, 1]),
        np.array([9.0, 2.0]),
        np.array([5.0, 5.0]),
        tables,
        settings,
        sigma_ceiling=1.5,
        mean_max=5.0,
    )
    assert tables["sigma"][0] == 1.5
    assert tables["sigma"][1] == settings.sigma_min


@pytest.mark.parametrize("algorithm", [JOINT, FACTORED])
def test_sigma_stays_within_bounds_through_training(three, algorithm):
    config = dataclasses.replace(SHORT, algorithm=algorithm, sigma_min=0.4)
    settings = settings_for(config, three)
    result = train_actor_critic(three, config, settings=settings)
    sigma = result.arrays["sigma"]
    assert sigma.min() >= 0.4
    assert sigma.max() <= settings.sigma_init
    # the schedule has come down to the floor by the end of the run
    np.testing.assert_array_equal(sigma, np.full_like(sigma, 0.4))


def test_sigma_ceiling_schedule():
    settings = unit_settings(schedule_end=0.5)
    assert settings.sigma_ceiling(0, 100) == 4.0
    assert settings.sigma_ceiling(25, 100) == pytest.approx((4.0 * 0.5) ** 0.5)  # geometric
    assert settings.sigma_ceiling(50, 100) == 0.5
    assert settings.sigma_ceiling(99, 100) == 0.5


# ----------------------------------------------------------------------------- actions


def test_sample_to_index_boundaries():
    x = np.array([-1.4, -0.6, -0.4, 0.4, 2.6, 4.4, 4.6, 5.4, 6.0])
    np.testing.assert_array_equal(sample_to_index(x, 5, "clip"), [0, 0, 0, 0, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(sample_to_index(x, 5, "wrap"), [4, 4, 0, 0, 3, 4, 0, 0, 1])
    np.testing.assert_array_equal(sample_to_index(x, 5, "reflect"), [0, 0, 0, 0, 3, 4, 4, 4, 3])
    with pytest.raises(ValueError, match="unknown boundary"):
        sample_to_index(x, 5, "bounce")


def test_wide_samples_reflected_or_wrapped_are_close_to_uniform():
    rng = np.random.default_rng(0)
    x = 3.0 + 40.0 * rng.standard_normal(200_000)
    for boundary in ("wrap", "reflect"):
        share = np.bincount(sample_to_index(x, 8, boundary), minlength=8) / len(x)
        np.testing.assert_allclose(share, 1 / 8, atol=0.01)
    clipped = np.bincount(sample_to_index(x, 8, "clip"), minlength=8) / len(x)
    assert clipped[0] > 0.4 and clipped[-1] > 0.4  # clipping piles the mass on the ends


def test_greedy_of_matches_the_policy_module(three):
    rng = np.random.default_rng(5)
    joint = rng.uniform(0, three.n_actions - 1, three.n_states)
    factored = rng.uniform(0, three.n_levels - 1, (three.n_states, three.k))
    np.testing.assert_array_equal(
        greedy_of(JOINT, joint, three), greedy_actions(JOINT, {"mean": joint}, three)
    )
    np.testing.assert_array_equal(
        greedy_of(FACTORED, factored, three), greedy_actions(FACTORED, {"mean": factored}, three)
    )


# ----------------------------------------------------------------------------- neighbours


def test_neighbour_states_differ_in_one_segment_by_one_level(three):
    state = three.state_of([0, 3, 5])
    neighbours = neighbour_states(np.array([state]), three)[0]
    expected = [
        -1,
        three.state_of([1, 3, 5]),
        three.state_of([0, 2, 5]),
        three.state_of([0, 4, 5]),
        three.state_of([0, 3, 4]),
        -1,
    ]
    assert neighbours.tolist() == expected


def test_a_state_copies_the_actor_of_a_much_better_neighbour(three):
    state, better, other = three.state_of([2, 2, 2]), three.state_of([2, 3, 2]), 100
    tables = {
        "mean": np.full(three.n_states, float(other)),
        "sigma": np.full(three.n_states, 1.0),
        "value": np.zeros(three.n_states),
    }
    tables["mean"][better], tables["sigma"][better] = 40.0, 0.5
    tables["value"][better] = 2.0
    assert imitate_neighbours(JOINT, np.array([state]), tables, three, margin=2.5) == 0
    assert tables["mean"][state] == other
    assert imitate_neighbours(JOINT, np.array([state, state]), tables, three, margin=1.5) == 1
    assert tables["mean"][state] == 40.0 and tables["sigma"][state] == 0.5
    assert tables["value"][state] == 0.0  # the critic keeps its own estimate


def test_no_copy_that_would_make_a_state_stand_still(three):
    state, better = three.state_of([2, 2, 2]), three.state_of([2, 3, 2])
    tables = {
        "mean": np.full(three.n_states, 7.0),
        "sigma": np.ones(three.n_states),
        "value": np.zeros(three.n_states),
    }
    tables["mean"][better], tables["value"][better] = float(state), 5.0  # better -> state
    assert imitate_neighbours(JOINT, np.array([state]), tables, three, margin=1.0) == 0
    assert tables["mean"][state] == 7.0


def test_neighbour_copying_is_off_by_default_on_coarse_levels(three, tiny):
    assert settings_for(SHORT, three).imitate_margin == IMITATE_MARGIN[JOINT]
    assert settings_for(SHORT, tiny).imitate_margin == 0.0


# ----------------------------------------------------------------------------- learning


@pytest.mark.parametrize("algorithm", [JOINT, FACTORED])
def test_learns_on_a_tiny_mdp(tiny, algorithm):
    config = TrainConfig(algorithm=algorithm, trials=400, steps=20, seed=0, parallel_episodes=4)
    result = train_actor_critic(tiny, config)
    best = optimum(tiny).mm_per_step
    per_step, _per_s = tiny.cycle_speed(result.greedy_cycle)
    # random actions make no progress on average; the learned gait walks forward
    disp = tiny.tables()[0]
    assert abs(disp.mean()) < 1e-9
    assert per_step >= 0.7 * best
    early, late = result.trial_rewards[:40].mean(), result.trial_rewards[-40:].mean()
    assert late > early + 3.0


@pytest.mark.parametrize("algorithm", [JOINT, FACTORED])
def test_short_run_walks_but_never_beats_the_optimum(three, algorithm):
    config = TrainConfig(algorithm=algorithm, trials=600, steps=40, seed=1, parallel_episodes=8)
    result = train_actor_critic(three, config)
    best = optimum(three).mm_per_step
    per_step, _ = three.cycle_speed(result.greedy_cycle)
    assert per_step <= best + 1e-9
    assert per_step >= 0.5 * best
    assert len(result.greedy_path) == config.steps
    assert result.greedy_path[0] == 0


def test_mm_per_s_objective_raises_rho_toward_the_optimum(three):
    config = TrainConfig(
        trials=600, steps=40, seed=2, parallel_episodes=8, objective="mm_per_s", algorithm=FACTORED
    )
    result = train_actor_critic(three, config)
    best = optimum(three, "mm_per_s").mm_per_s
    history = result.extra["rho_history"]
    rhos = [rho for _trial, rho in history]
    assert rhos == sorted(rhos) and rhos[-1] == result.extra["rho_mm_per_s"]
    assert 0.0 < result.extra["rho_mm_per_s"] <= best + 1e-9
    _per_step, per_s = three.cycle_speed(result.greedy_cycle)
    assert 0.0 < per_s <= best + 1e-9


# ----------------------------------------------------------------------------- memory


def test_table_bytes_formula(three):
    s, k = three.n_states, three.k
    assert table_bytes(JOINT, three) == (2 + 1) * s * 8
    assert table_bytes(FACTORED, three) == (2 * k + 1) * s * 8
    assert table_bytes(JOINT, three, "compact") == s * (4 + 2) + s * 4
    assert table_bytes(FACTORED, three, "compact") == s * k * (4 + 2) + s * 4
    for algorithm in (JOINT, FACTORED):
        result = train_actor_critic(three, dataclasses.replace(SHORT, algorithm=algorithm))
        assert result.table_bytes == table_bytes(algorithm, three)
        assert {str(a.dtype) for a in result.arrays.values()} == {"float64"}


def test_six_segment_tables_fit_in_two_megabytes():
    six = GaitMDP()
    assert six.n_states == 46_656
    assert table_bytes(JOINT, six) == 1_119_744  # float64 already fits
    assert table_dtypes(JOINT, six)["mean"] == np.float64
    assert table_bytes(FACTORED, six) == 4_852_224  # float64 would not ...
    assert table_dtypes(FACTORED, six)["sigma"] == np.float16  # ... so it is stored compactly
    assert table_bytes(FACTORED, six, "compact") == 1_866_240
    assert table_bytes(FACTORED, six, "compact") <= TABLE_BUDGET_BYTES == 2_000_000


def test_compact_storage_trains_and_reports_its_bytes(three):
    config = dataclasses.replace(SHORT, algorithm=FACTORED)
    result = train_actor_critic(
        three, config, settings=settings_for(config, three, storage="compact")
    )
    assert result.arrays["mean"].dtype == np.float32
    assert result.arrays["sigma"].dtype == np.float16
    assert result.table_bytes == table_bytes(FACTORED, three, "compact")


# ----------------------------------------------------------------------------- the cache


def test_outcome_cache_matches_the_model_and_counts_hits():
    five = GaitMDP(RobotParams(n_segments=5))  # 7776 states: too many pairs for dense tables
    cache = OutcomeCache(five, capacity_log2=4)  # tiny, so that it must grow
    assert not cache.dense
    rng = np.random.default_rng(11)
    states = rng.integers(0, five.n_states, 300)
    actions = rng.integers(0, five.n_states, 300)
    states[:50], actions[:50] = states[50:100], actions[50:100]  # duplicates within the batch
    disp, dur = cache.outcomes(states, actions)
    expected_disp, expected_dur = five.outcomes(states, actions)
    np.testing.assert_array_equal(disp, expected_disp)
    np.testing.assert_array_equal(dur, expected_dur)
    distinct = len(set(zip(states.tolist(), actions.tolist(), strict=True)))
    assert cache.computed == cache.size == distinct
    again_disp, again_dur = cache.outcomes(states[::-1].copy(), actions[::-1].copy())
    np.testing.assert_array_equal(again_disp, expected_disp[::-1])
    np.testing.assert_array_equal(again_dur, expected_dur[::-1])
    assert cache.computed == distinct  # all hits the second time
    assert cache.requested == 600
    assert cache.hit_rate == pytest.approx(1 - distinct / 600)


def test_dense_mdps_use_their_tables(three):
    cache = OutcomeCache(three)
    assert cache.dense and cache.nbytes == 0
    disp, dur = cache.outcomes(np.array([0, 5]), np.array([7, 5]))
    table_disp, table_dur = three.tables()
    np.testing.assert_array_equal(disp, table_disp[[0, 5], [7, 5]])
    np.testing.assert_array_equal(dur, table_dur[[0, 5], [7, 5]])
    assert cache.hit_rate is None


# ----------------------------------------------------------------------------- bad input


def test_defaults_follow_the_config(three):
    settings = settings_for(TrainConfig(alpha=0.4), three)
    assert settings.critic_step == 0.4
    assert settings.actor_step == pytest.approx(0.4 * ACTOR_STEP_RATIO)
    assert settings.sigma_step == pytest.approx(0.4 * SIGMA_STEP_RATIO)
    assert settings.sigma_init == (three.n_actions - 1) / 2
    assert settings.sigma_min == DEFAULT_SIGMA_MIN
    factored = settings_for(TrainConfig(algorithm=FACTORED, sigma_init=1.5, sigma_min=0.2), three)
    assert (factored.sigma_init, factored.sigma_min) == (1.5, 0.2)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"sigma_min": 0.0}, "sigma_min must be a positive number"),
        ({"sigma_min": float("nan")}, "sigma_min must be a positive number"),
        ({"sigma_init": 0.1, "sigma_min": 0.3}, "sigma_init must be a number >= sigma_min"),
        ({"actor_step": 1.5}, "actor_step must be in"),
        ({"sigma_step": 0.0}, "sigma_step must be in"),
        ({"schedule_end": 0.0}, "schedule_end must be in"),
        ({"imitate_margin": -1.0}, "imitate_margin must be >= 0"),
        ({"boundary": "bounce"}, "unknown boundary"),
        ({"storage": "float8"}, "unknown storage"),
        ({"rho_every_trials": 0}, "rho_every_trials must be at least 1"),
        ({"temperature": 2.0}, "unknown actor-critic settings: temperature"),
    ],
)
def test_bad_settings_are_rejected(three, overrides, message):
    with pytest.raises(ValueError, match=message):
        settings_for(SHORT, three, **overrides)


def test_bad_config_values_are_rejected(three):
    with pytest.raises(ValueError, match="not an actor-critic form"):
        train_actor_critic(three, TrainConfig(algorithm="q-learning"))
    with pytest.raises(ValueError, match="sigma_init must be"):
        train_actor_critic(three, TrainConfig(sigma_init=0.1, sigma_min=0.5))
    with pytest.raises(ValueError, match="sigma_min must be"):
        train_actor_critic(three, TrainConfig(sigma_min=-1.0))
    with pytest.raises(ValueError, match="parallel_episodes must be at least 1"):
        TrainConfig(parallel_episodes=0)


def test_a_sparse_mdp_learns_exactly_what_the_dense_one_does():
    config = TrainConfig(
        algorithm="actor-critic-factored", trials=200, steps=20, seed=3, parallel_episodes=8
    )
    dense = train(GaitMDP(RobotParams(n_segments=3)), config)
    sparse = train(GaitMDP(RobotParams(n_segments=3), dense=False), config)
    assert sparse.greedy_cycle == dense.greedy_cycle
    assert np.array_equal(sparse.trial_rewards, dense.trial_rewards)
    assert sparse.extra["cache"] == "hash" and dense.extra["cache"] == "dense"
