"""bench/sim.py's figures from synthetic timings: medians of rates, not means, nor the best."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench import sim as sim_bench
from wormcore.params import RobotParams


def figures(**overrides: object) -> dict[str, object]:
    timings: dict[str, object] = {
        "batch_size": 1000,
        "elapsed_s": [0.5, 2.0, 1.0, 0.25, 4.0],  # 2000, 500, 1000, 4000, 250 per s
        "single_elapsed_s": [2.0, 2.5, 4.0],  # 500, 400, 250
        "continuous_elapsed_s": [1.0, 0.8],  # 1000, 1250
        "substeps": 31.456,
        "params": RobotParams(),
        "workers": 2,
    } | overrides
    return sim_bench.summarise(**timings)  # type: ignore[arg-type]


def test_rates_are_transitions_over_seconds() -> None:
    assert sim_bench.rates(1000, [0.5, 2.0]) == [2000.0, 500.0]


def test_the_headline_is_the_median_rate() -> None:
    out = figures()
    assert out["transitions_per_s"] == 1000  # the median of the rates (the mean would be 1550)
    assert out["transitions_per_s_best"] == 4000
    assert out["transitions_per_s_1_thread"] == 400
    assert out["transitions_per_s_continuous"] == 1125  # an even count: the middle two's mean
    assert out["seconds"] == pytest.approx(7.75 + 8.5 + 1.8)
    assert out["repeats"] == 5
    assert out["workers"] == 2
    assert out["batch_size"] == 1000
    assert out["mean_substeps"] == 31.46
    assert (out["segments"], out["substep_deg"]) == (6, 2.5)


def test_the_parameters_are_reported() -> None:
    params = dataclasses.replace(RobotParams(n_segments=4), substep_deg=7.0)
    out = figures(params=params)
    assert (out["segments"], out["substep_deg"]) == (4, 7.0)


def test_timings_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        figures(elapsed_s=[1.0, 0.0])
    with pytest.raises(ValueError, match="positive"):
        figures(single_elapsed_s=[])


def test_mean_substeps() -> None:
    start = np.array([[0.0, 0.0], [0.0, 100.0], [50.0, 50.0], [10.0, 0.0]])
    goal = np.array([[100.0, 20.0], [0.0, 0.0], [50.0, 50.0], [11.0, 0.0]])
    # Largest changes 100, 100, 0, 1 deg at 2.5 deg a sub-step: 40, 40, 1 (at least one), 1.
    assert sim_bench.mean_substeps(start, goal, 2.5) == pytest.approx(82 / 4)
    # 7 deg a sub-step: ceil(100 / 7) = 15.
    assert sim_bench.mean_substeps(start, goal, 7.0) == pytest.approx(32 / 4)
