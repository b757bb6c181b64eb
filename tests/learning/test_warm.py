"""Warm starts (learning.warm, controller.daemon.learn.warm_tables) for a smaller working set."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller.daemon.learn import WarmStart, warm_tables
from learning.baselines import two_motion
from learning.learners import train
from learning.mdp import GaitMDP
from learning.optimum import optimum
from learning.policy import follow, greedy_actions
from learning.runs import TrainConfig
from learning.store import save_gait, save_result
from learning.warm import follow_cycle, gait_policy, project_policy
from wormcore.params import RobotParams

pytestmark = pytest.mark.timeout(120)

FACTORED = "actor-critic-factored"


def test_projection_takes_each_state_from_the_old_state_the_old_critic_valued_most():
    params = RobotParams(n_segments=4)
    old = GaitMDP(params, (0, 1, 2, 3), dense=False)
    rng = np.random.default_rng(0)
    arrays = {
        "mean": rng.uniform(0, 5, size=(old.n_states, 4)),
        "value": rng.normal(size=old.n_states),
    }
    new = GaitMDP(params, (0, 1, 3), dense=False)
    tables = project_policy(old, arrays, new)
    assert tables["mean"].shape == (new.n_states, 3)
    for state in (0, 7, 100, new.n_states - 1):
        a, b, d = new.levels_of(state)
        # the old states that agree on segments 0, 1 and 3: one per level of segment 2
        candidates = [old.state_of([a, b, level, d]) for level in range(old.n_levels)]
        source = max(candidates, key=lambda s: arrays["value"][s])
        np.testing.assert_array_equal(tables["mean"][state], arrays["mean"][source][[0, 1, 3]])
        assert tables["value"][state] == arrays["value"][source]
    # where the old critic cannot tell them apart, the failed segment at rest (level 0, 0 deg)
    flat = project_policy(old, arrays | {"value": np.zeros(old.n_states)}, new)
    for state in (0, 7, 100, new.n_states - 1):
        a, b, d = new.levels_of(state)
        source = old.state_of([a, b, 0, d])
        np.testing.assert_array_equal(flat["mean"][state], arrays["mean"][source][[0, 1, 3]])
    with pytest.raises(ValueError, match="were not in it"):
        project_policy(new, tables, old)
    with pytest.raises(ValueError, match="expected factored tables"):
        project_policy(old, {"mean": arrays["mean"][:5], "value": arrays["value"]}, new)


def test_a_gait_policy_joins_the_gait_from_every_state():
    mdp = GaitMDP(RobotParams(), (0, 1, 3, 5), dense=False)
    gait = two_motion(mdp)
    tables = gait_policy(mdp, list(gait.cycle))
    greedy = greedy_actions(FACTORED, tables | {"sigma": tables["mean"]}, mdp)
    for start in (0, 17, 500, mdp.n_states - 1):
        _path, cycle = follow(greedy, 1, start=start)
        assert sorted(cycle) == sorted(gait.cycle)


def test_a_warm_start_learns_at_least_the_gait_it_started_from():
    mdp = GaitMDP(RobotParams(), (0, 1, 2), dense=False)
    start = two_motion(mdp)
    config = TrainConfig(
        algorithm=FACTORED, trials=600, steps=40, alpha=0.4, gamma=0.7, sigma_init=1.0, seed=1
    )
    result = train(mdp, config, initial=gait_policy(mdp, list(start.cycle)))
    learned = mdp.cycle_speed(result.greedy_cycle)[0]
    assert learned >= start.mm_per_step - 1e-9
    assert learned >= 0.9 * optimum(GaitMDP(RobotParams(), (0, 1, 2))).mm_per_step
    with pytest.raises(ValueError, match="initial mean table has shape"):
        train(mdp, config, initial={"mean": np.zeros((3, 3)), "value": np.zeros(mdp.n_states)})
    with pytest.raises(ValueError, match="factored form only"):
        train(mdp, TrainConfig(algorithm="actor-critic"), initial=gait_policy(mdp, [0, 1]))


def test_follow_cycle_makes_the_tables_walk_the_kept_gait():
    mdp = GaitMDP(RobotParams(), (0, 1, 2), dense=False)
    mean = np.zeros((mdp.n_states, 3))
    cycle = list(two_motion(mdp).cycle)
    follow_cycle(mdp, mean, cycle)
    greedy = greedy_actions(FACTORED, {"mean": mean}, mdp)
    assert [int(greedy[s]) for s in cycle] == cycle[1:] + cycle[:1]


def test_warm_tables_prefer_the_policy_then_the_gait_then_nothing(tmp_path):
    params = RobotParams()
    old = GaitMDP(params, (0, 1, 2, 3), dense=False)
    result = train(old, TrainConfig(algorithm=FACTORED, trials=64, steps=10, parallel_episodes=64))
    gait_file = save_gait(tmp_path / "gait.npz", old, list(two_motion(old).cycle), "g")
    new = GaitMDP(params, (0, 1, 3), dense=False)
    steps = tuple(tuple(old.describe_state(s)) for s in two_motion(old).cycle)

    # a policy that walks the optimum over the segments left (segment 2 resting) is kept
    best = list(optimum(GaitMDP(params, (0, 1, 3))).cycle)
    lifted = [old.state_of([*new.levels_of(s)[:2], 0, new.levels_of(s)[2]]) for s in best]
    good = save_result(
        tmp_path / "learned-0123.npz",
        old,
        dataclasses.replace(result, arrays=gait_policy(old, lifted)),
    )
    tables, source, passed = warm_tables(new, WarmStart("learned-0123", steps, str(good)))
    assert source == "policy learned-0123" and passed == []
    assert tables is not None
    np.testing.assert_array_equal(
        tables["mean"], project_policy(old, gait_policy(old, lifted), new)["mean"]
    )

    # one that walks slower there than a reference gait laid onto them gives way to it
    slow = save_result(tmp_path / "slow-0123.npz", old, result)
    tables, source, passed = warm_tables(new, WarmStart("slow-0123", steps, str(slow)))
    projected = project_policy(old, result.arrays, new)
    walks = new.cycle_speed(follow(greedy_actions(FACTORED, projected, new), 1)[1])[0]
    assert walks < two_motion(new).mm_per_step  # the 64-trial learner's, projected
    assert source == "gait two-motion" and passed[0].startswith("policy slow-0123: walks")
    assert tables is not None
    np.testing.assert_array_equal(
        tables["mean"], gait_policy(new, list(two_motion(new).cycle))["mean"]
    )

    # a gait file is no policy: the gait it was started from is (two-motion here, the fastest)
    tables, source, passed = warm_tables(new, WarmStart("g", steps, str(gait_file)))
    assert source == "gait g" and "holds a gait" in passed[0]

    corrupt = tmp_path / "bad.npz"
    corrupt.write_bytes(b"not a zip")
    tables, source, passed = warm_tables(new, WarmStart("g", steps, str(corrupt)))
    assert source == "gait g" and str(corrupt) in passed[0]

    odd = ((33.0,) * 6, (0.0,) * 6)
    tables, source, passed = warm_tables(new, WarmStart("odd", odd))
    assert tables is None and source is None and "not one of the levels" in passed[0]
