"""Q-learning: the memory wall for six segments, reproducibility, and that it learns to crawl."""

from __future__ import annotations

import dataclasses
import tracemalloc

import numpy as np
import pytest

from learning.mdp import GaitMDP
from learning.optimum import optimum
from learning.qlearning import (
    MemoryBudgetError,
    _scaled_gumbel,
    check_memory_budget,
    format_bytes,
    q_table_bytes,
    train_q,
)
from learning.runs import TrainConfig
from wormcore.errors import WormdError
from wormcore.params import RobotParams

PAPER = TrainConfig(algorithm="q-learning", alpha=0.7, gamma=0.4, trials=3000, steps=40, seed=1)
SHORT = dataclasses.replace(PAPER, trials=200, seed=7)


@pytest.fixture(scope="module")
def three() -> GaitMDP:
    mdp = GaitMDP(RobotParams(n_segments=3))
    mdp.tables()
    return mdp


def test_six_segments_need_17_4_gb_and_are_refused():
    six = GaitMDP()
    assert q_table_bytes(six) == 2_176_782_336 * 8 == 17_414_258_688
    with pytest.raises(MemoryBudgetError) as info:
        train_q(six, PAPER)
    message = str(info.value)
    assert "17.4 GB" in message
    assert "16.2 GiB" in message
    assert "2,176,782,336 entries x 8 bytes = 17,414,258,688 bytes" in message
    assert "6 working segments" in message
    assert isinstance(info.value, WormdError)
    assert six.computed_transitions == 0  # refused before any outcome was computed
    # A budget that covers it passes the check (the table is not allocated by the check).
    assert check_memory_budget(six, 20 * 10**9) == 17_414_258_688


def test_the_refusal_comes_before_any_allocation():
    mdp = GaitMDP(RobotParams(n_segments=3))  # a 373,248-byte table: over a 100 kB budget
    tracemalloc.start()
    try:
        with pytest.raises(MemoryBudgetError, match=r"373,248 bytes"):
            train_q(mdp, SHORT, memory_budget_bytes=100_000)
        _current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 100_000
    assert mdp.computed_transitions == 0
    with pytest.raises(ValueError, match=">= 0"):
        check_memory_budget(mdp, -1)


def test_format_bytes():
    assert format_bytes(17_414_258_688) == "17,414,258,688 bytes (17.4 GB, 16.2 GiB)"
    assert format_bytes(1 << 30) == "1,073,741,824 bytes (1.1 GB, 1.0 GiB)"
    assert format_bytes(373_248) == "373,248 bytes (373.2 kB, 364.5 KiB)"
    assert format_bytes(26_873_856) == "26,873,856 bytes (26.9 MB, 25.6 MiB)"


def test_a_seeded_run_is_reproducible_bit_for_bit(three):
    a = train_q(three, SHORT)
    b = train_q(three, SHORT)
    assert a.arrays["q"].tobytes() == b.arrays["q"].tobytes()
    assert a.trial_rewards.tobytes() == b.trial_rewards.tobytes()
    assert a.greedy_cycle == b.greedy_cycle
    assert a.greedy_path == b.greedy_path
    other = train_q(three, dataclasses.replace(SHORT, seed=8))
    assert not np.array_equal(other.arrays["q"], a.arrays["q"])
    assert a.trial_rewards.shape == (SHORT.trials,)
    assert a.table_bytes == 216 * 216 * 8
    assert len(a.greedy_path) == SHORT.steps


def test_lockstep_episodes_are_reproducible_and_counted(three):
    config = dataclasses.replace(SHORT, parallel_episodes=16, trials=203)
    seen: list[int] = []
    a = train_q(three, config, progress=seen.append)
    b = train_q(three, config)
    assert a.arrays["q"].tobytes() == b.arrays["q"].tobytes()
    assert a.trial_rewards.shape == (203,)
    assert seen[-1] == 203 and seen == sorted(seen) and len(seen) == 13  # 12 x 16 + 11


def test_q_learning_finds_a_forward_gait_for_three_segments(three):
    seen: list[int] = []
    result = train_q(three, PAPER, progress=seen.append)
    per_step, per_s = three.cycle_speed(result.greedy_cycle)
    best = optimum(three)
    assert per_step > 0.5 * best.mm_per_step > 0
    assert per_s > 0
    assert seen[-1] == PAPER.trials
    # The learning curve rises: the last 500 trials earn more than the first 500.
    assert result.trial_rewards[-500:].mean() > result.trial_rewards[:500].mean() + 1.0
    assert result.wall_s < 5.0


def test_the_repeat_penalty_drives_standing_still_negative(three):
    q = train_q(three, SHORT).arrays["q"]
    diagonal = np.diag(q)  # action == state: the previous action repeated
    assert np.all(diagonal <= 0.0)
    assert np.count_nonzero(diagonal < 0.0) > 5
    # The penalty is exactly -1 per visit: after m visits Q = -(1 - (1 - alpha)^m).
    visits = np.log1p(diagonal[diagonal < 0.0]) / np.log1p(-SHORT.alpha)
    np.testing.assert_allclose(visits, np.rint(visits), atol=1e-6)


def test_the_per_second_objective_learns_a_forward_gait(three):
    result = train_q(three, dataclasses.replace(PAPER, objective="mm_per_s"))
    _per_step, per_s = three.cycle_speed(result.greedy_cycle)
    assert per_s > 0.4 * optimum(three, "mm_per_s").mm_per_s
    # rho, the rate the rewards are measured against, is a real greedy cycle's speed: never
    # above the optimum, and raised from 0 during the run.
    assert 0.0 < result.extra["rho_mm_per_s"] <= optimum(three, "mm_per_s").mm_per_s + 1e-9
    plain = train_q(three, PAPER)
    assert not np.array_equal(plain.trial_rewards, result.trial_rewards)


def test_gumbel_max_draws_are_boltzmann_distributed():
    rng = np.random.default_rng(0)
    q = np.array([0.0, 1.0, 2.0, -1.0])
    for temperature in (0.5, 2.0):
        noise = _scaled_gumbel(rng, (200_000, q.size), temperature)
        counts = np.bincount((noise + q).argmax(axis=1), minlength=q.size)
        boltzmann = np.exp(q / temperature) / np.exp(q / temperature).sum()
        np.testing.assert_allclose(counts / counts.sum(), boltzmann, atol=0.005)
