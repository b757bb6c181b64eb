"""Benchmark of the vectorised kinematic model: transitions per second of ``transition_batch``.

Measures how many six-segment transitions per second ``wormcore.batch.transition_batch`` computes on
random transitions between the paper's angle levels {0, 20, ..., 100} deg (each segment's from
and to level drawn independently and uniformly), with the default parameters (``substep_deg``
2.5 deg: about 31 sub-steps per transition on average).

Honesty rules: every timed repeat draws fresh random transitions; nothing is cached between or
within repeats; every transition counted is computed (the model skips only rows with no change
at all, which move by exactly 0: about 2e-5 of the rows). An untimed warm-up starts the helper
processes. The headline ``transitions_per_s`` is the median over the repeats with ``--workers``
processes (default: one per CPU); the median with one process, and the figure for random
continuous angles (uniform in [0, 110] deg, with ``--workers``), are reported too.

Run from the repository root: ``.venv/bin/python bench/sim.py`` (prints one JSON object).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from wormcore.batch import random_level_transitions, transition_batch
from wormcore.params import PAPER_LEVELS_DEG, RobotParams


def _timings(
    params: RobotParams,
    batch_size: int,
    repeats: int,
    workers: int,
    rng: np.random.Generator,
    continuous: bool,
) -> tuple[list[float], float]:
    """Seconds of each repeat's ``transition_batch``, and the mean sub-steps per row."""
    elapsed: list[float] = []
    substeps: list[float] = []
    n = params.n_segments
    for _ in range(repeats):
        if continuous:
            start = rng.uniform(0.0, 110.0, (batch_size, n))
            goal = rng.uniform(0.0, 110.0, (batch_size, n))
        else:
            start, goal = random_level_transitions(rng, batch_size, n, PAPER_LEVELS_DEG)
        began = time.perf_counter()
        transition_batch(start, goal, params, workers=workers)
        elapsed.append(time.perf_counter() - began)
        substeps.append(mean_substeps(start, goal, params.substep_deg))
    return elapsed, statistics.fmean(substeps)


def mean_substeps(start: np.ndarray, goal: np.ndarray, substep_deg: float) -> float:
    """Mean sub-steps per row: the largest angle change over ``substep_deg``, rounded up, at
    least one."""
    change = np.max(np.abs(goal - start), axis=1)
    return float(np.mean(np.maximum(1, np.ceil(change / substep_deg))))


def rates(batch_size: int, elapsed_s: Sequence[float]) -> list[float]:
    """Transitions per second of each repeat of ``batch_size`` rows."""
    if not elapsed_s or min(elapsed_s) <= 0:
        raise ValueError(f"need positive timings, got {list(elapsed_s)}")
    return [batch_size / seconds for seconds in elapsed_s]


def summarise(
    *,
    batch_size: int,
    elapsed_s: Sequence[float],
    single_elapsed_s: Sequence[float],
    continuous_elapsed_s: Sequence[float],
    substeps: float,
    params: RobotParams,
    workers: int,
) -> dict[str, Any]:
    """The reported figures from the timings of the three series of repeats (``--workers``
    processes, one, and continuous angles with ``--workers``)."""
    measured = rates(batch_size, elapsed_s)
    return {
        "transitions_per_s": round(statistics.median(measured)),
        "transitions_per_s_best": round(max(measured)),
        "transitions_per_s_1_thread": round(statistics.median(rates(batch_size, single_elapsed_s))),
        "transitions_per_s_continuous": round(
            statistics.median(rates(batch_size, continuous_elapsed_s))
        ),
        "batch_size": batch_size,
        "segments": params.n_segments,
        "substep_deg": params.substep_deg,
        "mean_substeps": round(substeps, 2),
        "workers": workers,
        "repeats": len(elapsed_s),
        "seconds": round(sum(elapsed_s) + sum(single_elapsed_s) + sum(continuous_elapsed_s), 3),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=65536)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--substep-deg", type=float, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    params = RobotParams()
    if args.substep_deg is not None:
        params = dataclasses.replace(params, substep_deg=args.substep_deg)
    rng = np.random.default_rng(args.seed)
    # Warm-up (untimed): starts the helper processes and fills the caches of both processes.
    for _ in range(2):
        warm_start, warm_goal = random_level_transitions(
            rng, 16384, params.n_segments, PAPER_LEVELS_DEG
        )
        transition_batch(warm_start, warm_goal, params, workers=args.workers)

    elapsed, substeps = _timings(
        params, args.batch_size, args.repeats, args.workers, rng, continuous=False
    )
    single, _ = _timings(params, args.batch_size, args.repeats, 1, rng, continuous=False)
    continuous, _ = _timings(
        params, args.batch_size, args.repeats, args.workers, rng, continuous=True
    )
    result = summarise(
        batch_size=args.batch_size,
        elapsed_s=elapsed,
        single_elapsed_s=single,
        continuous_elapsed_s=continuous,
        substeps=substeps,
        params=params,
        workers=args.workers,
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
