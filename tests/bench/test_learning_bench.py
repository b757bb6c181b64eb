"""bench/learning.py's figures from synthetic training runs: fractions of the optimum, headlines.

The runs are what ``run_summary`` gives (a learner's greedy gait's speeds and wall time); the
optimum is a made-up figure, so each fraction is worked out by hand.
"""

from __future__ import annotations

from typing import Any

import pytest

from bench import learning as bench

JOINT, FACTORED = "actor-critic", "actor-critic-factored"
OPTIMA = {"mm_per_step": 10.0, "mm_per_s": 200.0}


def a_run(
    algorithm: str,
    objective: str,
    seed: int,
    mm_per_step: float,
    mm_per_s: float,
    wall_s: float = 1.0,
    gait_deg: list[list[float]] | None = None,
) -> dict[str, Any]:
    return {
        "seed": seed,
        "algorithm": algorithm,
        "objective": objective,
        "mm_per_step": mm_per_step,
        "mm_per_s": mm_per_s,
        "wall_s": wall_s,
        "gait_deg": gait_deg or [[100.0, 0.0, 80.0], [80.0, 100.0, 100.0]],
    }


def test_forms_are_the_learners() -> None:
    assert (bench.JOINT, bench.FACTORED) == (JOINT, FACTORED)


def test_a_learner_below_the_optimum() -> None:
    runs = [a_run(FACTORED, "mm_per_step", seed, v, 0.0) for seed, v in enumerate((5.0, 8.0, 9.0))]
    out = bench.fractions_of_optimum(runs, "mm_per_step", 10.0)
    assert out == {"fraction_of_optimum_median": 0.8, "fraction_of_optimum_min": 0.5}
    assert [r["fraction_of_optimum"] for r in runs] == [0.5, 0.8, 0.9]


def test_a_learner_at_and_above_the_optimum_is_not_clipped() -> None:
    runs = [a_run(FACTORED, "mm_per_s", 0, 0.0, 200.0), a_run(FACTORED, "mm_per_s", 1, 0.0, 250.0)]
    out = bench.fractions_of_optimum(runs, "mm_per_s", 200.0)
    # Above 1 says the optimum is wrong: reported as it is, not hidden.
    assert out["fraction_of_optimum_median"] == pytest.approx(1.125)
    assert out["fraction_of_optimum_min"] == pytest.approx(1.0)
    assert runs[1]["fraction_of_optimum"] == pytest.approx(1.25)


def test_fractions_use_the_objectives_own_unit() -> None:
    # A run fast per step and slow per second: each objective's fraction is of its own unit.
    runs = [
        a_run(JOINT, "mm_per_step", 0, 9.0, 20.0, wall_s=3.0),
        a_run(JOINT, "mm_per_step", 1, 6.0, 20.0, wall_s=5.0),
        a_run(JOINT, "mm_per_step", 2, 7.5, 20.0, wall_s=10.0),
        a_run(FACTORED, "mm_per_step", 0, 10.0, 20.0, wall_s=2.0),
        a_run(JOINT, "mm_per_s", 0, 1.0, 100.0, wall_s=7.0),
        a_run(FACTORED, "mm_per_s", 0, 1.0, 150.0, wall_s=4.0),
        a_run(FACTORED, "mm_per_s", 1, 1.0, 190.0, wall_s=6.0),
    ]
    out = bench.form_summaries(runs, OPTIMA)
    assert sorted(out) == [
        "factored_mm_per_s",
        "factored_mm_per_step",
        "joint_mm_per_s",
        "joint_mm_per_step",
    ]
    assert out["joint_mm_per_step"]["fraction_of_optimum_median"] == pytest.approx(0.75)
    assert out["joint_mm_per_step"]["fraction_of_optimum_min"] == pytest.approx(0.6)
    assert out["joint_mm_per_step"]["wall_s_median"] == pytest.approx(5.0)  # the mean: 6
    assert out["factored_mm_per_step"]["fraction_of_optimum_median"] == pytest.approx(1.0)
    assert out["joint_mm_per_s"]["fraction_of_optimum_median"] == pytest.approx(0.5)
    assert out["factored_mm_per_s"]["fraction_of_optimum_median"] == pytest.approx(0.85)
    assert out["factored_mm_per_s"]["fraction_of_optimum_min"] == pytest.approx(0.75)
    assert out["factored_mm_per_s"]["wall_s_median"] == pytest.approx(5.0)
    assert [r["seed"] for r in out["factored_mm_per_s"]["runs"]] == [0, 1]


def test_speed_summary() -> None:
    runs = [
        a_run(FACTORED, "mm_per_step", s, v, 0.0) for s, v in enumerate((30.0, 40.0, 35.0, 20.0))
    ]
    out = bench.speed_summary(runs)
    assert out["mm_per_step_median"] == pytest.approx(32.5)
    assert out["mm_per_step_min"] == pytest.approx(20.0)
    assert out["runs"] == runs


def test_nothing_to_summarise_is_refused() -> None:
    with pytest.raises(ValueError, match="no runs"):
        bench.fractions_of_optimum([], "mm_per_step", 10.0)
    with pytest.raises(ValueError, match="positive"):
        bench.fractions_of_optimum([a_run(JOINT, "mm_per_step", 0, 1.0, 1.0)], "mm_per_step", 0.0)
    with pytest.raises(ValueError, match="no runs"):
        bench.speed_summary([])


def small_part(factored: float, joint: float) -> dict[str, Any]:
    """A part's summaries: every factored run at ``factored`` of the optimum, joint ``joint``."""
    runs = [
        a_run(
            form, objective, seed, fraction * OPTIMA["mm_per_step"], fraction * OPTIMA["mm_per_s"]
        )
        for objective in bench.OBJECTIVES
        for form, fraction in ((JOINT, joint), (FACTORED, factored))
        for seed in range(3)
    ]
    return bench.form_summaries(runs, OPTIMA)


def test_headline_takes_the_factored_form_and_names_the_joint_one() -> None:
    flat = bench.headline({"three": small_part(0.95, 0.7), "four": small_part(0.9, 0.6)})
    assert flat["headline_form"] == FACTORED
    assert flat["three_seg_fraction_of_optimum_median"] == pytest.approx(0.95)
    assert flat["three_seg_joint_fraction_of_optimum_median"] == pytest.approx(0.7)
    assert flat["three_seg_mm_per_s_fraction_of_optimum_median"] == pytest.approx(0.95)
    assert flat["three_seg_joint_mm_per_s_fraction_of_optimum_median"] == pytest.approx(0.7)
    assert flat["four_seg_fraction_of_optimum_median"] == pytest.approx(0.9)
    assert flat["four_seg_joint_fraction_of_optimum_median"] == pytest.approx(0.6)
    assert not any(key.startswith(("six_seg", "five_seg")) for key in flat)


def test_headline_six_takes_the_first_run_of_each_form() -> None:
    def six_run(mm: float, wall: float) -> dict[str, Any]:
        return a_run(FACTORED, "mm_per_step", 0, mm, 10 * mm, wall_s=wall) | {
            "table_bytes": 1000,
            "cache_hit_rate": 0.9,
        }

    parts = {
        "six": {
            "two_motion_mm_per_step": 39.4,
            "regressive_wave_mm_per_step": 13.3,
            "factored": {"runs": [six_run(41.0, 50.0), six_run(30.0, 55.0)]},
            "joint": {"runs": [six_run(35.0, 60.0)]},
        }
    }
    flat = bench.headline(parts)
    assert flat["six_seg_speed_mm_per_step"] == 41.0
    assert flat["six_seg_speed_mm_per_s"] == 410.0
    assert flat["six_seg_wall_s"] == 50.0
    assert flat["six_seg_joint_speed_mm_per_step"] == 35.0
    assert flat["six_seg_joint_wall_s"] == 60.0
    assert flat["six_seg_two_motion_mm_per_step"] == 39.4
    assert flat["six_seg_regressive_wave_mm_per_step"] == 13.3


def test_headline_qlearning_counts_the_seeds_with_the_same_gait() -> None:
    gait = [[100.0, 0.0, 80.0], [80.0, 100.0, 100.0]]
    shifted = [gait[1], gait[0]]  # the same cycle, started on its other step
    other = [[0.0, 100.0, 100.0], [100.0, 100.0, 0.0]]
    three = small_part(1.0, 0.8)
    for form in ("joint", "factored"):
        for run in three[f"{form}_mm_per_step"]["runs"]:
            run["gait_deg"] = gait
    q_runs = [
        a_run("q-learning", "mm_per_step", 0, 8.0, 0.0, gait_deg=shifted),
        a_run("q-learning", "mm_per_step", 1, 7.0, 0.0, gait_deg=other),
        a_run("q-learning", "mm_per_step", 2, 8.0, 0.0, gait_deg=gait),
    ]
    qlearning = {**bench.fractions_of_optimum(q_runs, "mm_per_step", 10.0), "runs": q_runs}
    flat = bench.headline({"three": three, "qlearning": qlearning})
    assert flat["three_seg_qlearning_fraction_of_optimum_median"] == pytest.approx(0.8)
    assert flat["three_seg_qlearning_same_gait_as_joint_seeds"] == 2
    assert flat["three_seg_qlearning_same_gait_as_factored_seeds"] == 2
    assert [r["same_gait_as_factored"] for r in q_runs] == [True, False, True]


def test_same_cycle() -> None:
    assert bench.same_cycle([1, 2, 3], [2, 3, 1])
    assert bench.same_cycle([1, 2, 3], [1, 2, 3])
    assert not bench.same_cycle([1, 2, 3], [3, 2, 1])  # reversed is another gait
    assert not bench.same_cycle([1, 2], [1, 2, 1])
