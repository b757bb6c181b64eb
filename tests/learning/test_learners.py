"""The learner dispatch and the speed of a gait."""

from __future__ import annotations

import numpy as np
import pytest

from learning import learners
from learning.actor_critic import train_actor_critic
from learning.learners import evaluate, train
from learning.mdp import GaitMDP
from learning.runs import TrainConfig, TrainResult
from wormcore.gaits import two_motion_gait
from wormcore.params import RobotParams


@pytest.fixture(scope="module")
def three() -> GaitMDP:
    mdp = GaitMDP(RobotParams(n_segments=3))
    mdp.tables()
    return mdp


@pytest.mark.parametrize("algorithm", ["actor-critic", "actor-critic-factored"])
def test_actor_critic_forms_go_to_the_actor_critic(three, algorithm):
    config = TrainConfig(algorithm=algorithm, trials=40, steps=10, seed=4, parallel_episodes=4)
    seen: list[int] = []
    result = train(three, config, seen.append)
    direct = train_actor_critic(three, config)
    assert isinstance(result, TrainResult)
    assert result.config is config
    np.testing.assert_array_equal(result.arrays["mean"], direct.arrays["mean"])
    np.testing.assert_array_equal(result.trial_rewards, direct.trial_rewards)
    assert seen == list(range(4, 41, 4))  # progress after every lockstep round


def test_q_learning_goes_to_train_q(three, monkeypatch):
    calls: list[tuple[object, ...]] = []
    sentinel = object()

    def fake_train_q(mdp: GaitMDP, config: TrainConfig, progress: object) -> object:
        calls.append((mdp, config, progress))
        return sentinel

    monkeypatch.setattr(learners, "train_q", fake_train_q)
    config = TrainConfig(algorithm="q-learning", trials=5, steps=5)
    progress = print
    assert train(three, config, progress) is sentinel
    assert calls == [(three, config, progress)]


def test_q_learning_really_trains(three):
    config = TrainConfig(algorithm="q-learning", trials=50, steps=20, alpha=0.7, gamma=0.4)
    result = train(three, config)
    assert result.config.algorithm == "q-learning"
    assert len(result.trial_rewards) == 50


def test_unknown_algorithm_is_refused_by_the_config():
    with pytest.raises(ValueError, match="unknown algorithm"):
        TrainConfig(algorithm="sarsa")


def test_evaluate_gives_both_speeds(three):
    cycle = three.gait_states(two_motion_gait(3))
    figures = evaluate(three, cycle)
    per_step, per_s = three.cycle_speed(cycle)
    assert figures["mm_per_step"] == per_step == pytest.approx(9.85, abs=0.01)
    assert figures["mm_per_s"] == per_s
    assert figures["cycle_length"] == 2
    assert figures["cycle_deg"] == [list(step) for step in two_motion_gait(3).steps]


def test_evaluate_standing_still_and_empty(three):
    assert evaluate(three, [0])["mm_per_step"] == 0.0
    assert evaluate(three, [0])["mm_per_s"] == 0.0
    with pytest.raises(ValueError, match="empty cycle"):
        evaluate(three, [])
