"""bench/relearn.py's summary from synthetic run records: a bench that cannot fail is caught.

Each case is a set of records the runs could give (a learner below and above the targets, seed 0
good and another seed bad, a reference gait kept over the learner) and the figures and verdicts
``relearn.summarise`` must make of them.
"""

from __future__ import annotations

from typing import Any

import pytest

from bench import relearn


def record(
    mask: str, fraction: float, seed: int = 0, mode: str = "warm", call_s: float = 2.0, **extra: Any
) -> dict[str, Any]:
    return {
        "mode": mode,
        "mask": mask,
        "k": len(mask),
        "seed": seed,
        "fraction": fraction,
        "call_s": call_s,
        "source": "learned" if fraction >= relearn.target_of(len(mask))[1] else "two-motion",
    } | extra


def test_a_learner_above_every_target_meets_them():
    records = [
        record("025", 1.0, call_s=1.2),
        record("0135", 0.97, call_s=2.5),
        record("0245", 1.0, call_s=3.1),
        record("01345", 1.008, call_s=3.0),
        record("12345", 1.016, call_s=4.25),
    ]
    summary = relearn.summarise(records)
    assert summary["warm_k3_fraction_min"] == 1.0
    assert summary["warm_k4_fraction_min"] == 0.97
    assert summary["warm_k4_fraction_min_at"] == {"mask": "0135", "seed": 0}
    assert summary["warm_k5_fraction_min"] == 1.008
    assert summary["warm_k4_wall_s_max"] == 3.1
    assert summary["warm_k5_wall_s_max"] == 4.25
    assert summary["warm_k3_target"] == 0.95 and summary["warm_k5_target"] == 1.0
    assert summary["warm_k4_runs"] == 2
    assert summary["warm_k5_kept_not_learned"] == 0
    for k in (3, 4, 5):
        assert summary[f"warm_k{k}_met"] is True
        assert summary[f"warm_k{k}_seed0_met"] is True
    assert summary["warm_met"] is True and summary["warm_seed0_met"] is True


def test_a_learner_below_a_target_misses_it_where_it_is_below():
    records = [
        record("025", 0.618),  # three working: below 0.95 of the optimum
        record("0245", 0.95),  # exactly on the target: met
        record("12345", 0.81),  # five working: below the reference gait
        record("01345", 1.008),
    ]
    summary = relearn.summarise(records)
    assert summary["warm_k3_fraction_min"] == 0.618
    assert summary["warm_k3_met"] is False and summary["warm_k3_seed0_met"] is False
    assert summary["warm_k4_met"] is True
    assert summary["warm_k5_fraction_min"] == 0.81
    assert summary["warm_k5_fraction_min_at"] == {"mask": "12345", "seed": 0}
    assert summary["warm_k5_met"] is False
    assert summary["warm_k3_kept_not_learned"] == 1 and summary["warm_k5_kept_not_learned"] == 1
    assert summary["warm_met"] is False and summary["warm_seed0_met"] is False


def test_a_bad_seed_other_than_the_daemons_fails_all_seeds_but_not_seed_0():
    records = [
        record("025", 1.0, seed=0),
        record("025", 0.646, seed=2),
        record("025", 0.99, seed=1),
    ]
    summary = relearn.summarise(records)
    assert summary["warm_k3_fraction_min"] == 0.646
    assert summary["warm_k3_fraction_min_at"] == {"mask": "025", "seed": 2}
    assert summary["warm_k3_seed0_fraction_min"] == 1.0
    assert summary["warm_k3_met"] is False
    assert summary["warm_k3_seed0_met"] is True
    assert summary["warm_seed0_met"] is True and summary["warm_met"] is False


def test_warm_and_cold_are_summarised_apart():
    records = [
        record("0135", 1.0, call_s=2.0),
        record("0135", 0.73, mode="cold", call_s=9.5),
        record("12345", 1.016, mode="cold", call_s=12.5),
    ]
    summary = relearn.summarise(records)
    assert summary["warm_k4_fraction_min"] == 1.0 and summary["warm_k4_wall_s_max"] == 2.0
    assert summary["cold_k4_fraction_min"] == 0.73 and summary["cold_k4_wall_s_max"] == 9.5
    assert summary["cold_k5_met"] is True and summary["cold_k4_met"] is False
    assert summary["warm_met"] is True and summary["cold_met"] is False
    assert "warm_k5_fraction_min" not in summary  # no warm five-segment runs: no figure


@pytest.mark.parametrize(
    ("k", "yardstick", "target"),
    [(3, "optimum", 0.95), (4, "optimum", 0.95), (5, "reference", 1.0)],
)
def test_the_yardstick_is_the_optimum_up_to_four_working_segments(k, yardstick, target):
    assert relearn.target_of(k) == (yardstick, target)


def test_by_set_lists_each_seed_of_each_working_set():
    records = [
        record("025", 1.0, seed=1, learned_mm_per_step=10.11, yardstick="optimum"),
        record("025", 0.6463, seed=0, learned_mm_per_step=6.54, yardstick="optimum"),
    ]
    table = relearn.by_set(records)
    assert list(table) == ["warm"]
    row = table["warm"]["025"]
    assert row["k"] == 3 and row["yardstick"] == "optimum"
    assert [s["seed"] for s in row["seeds"]] == [0, 1]
    assert row["seeds"][0]["fraction"] == 0.6463 and row["seeds"][0]["kept"] == "two-motion"
