"""How well and how fast the Actor-Critic learns gaits, against the exact optimum and the baselines.

Run from the repository root: ``.venv/bin/python bench/learning.py [--only three,four,six]``.
Prints ONE JSON object on stdout (progress goes to stderr). Parts:

* ``three``: 3 segments, the paper's budget (3000 trials x 40 steps, alpha 0.6, gamma 0.9), both
  forms, seeds 0-4: the greedy gait's mm/step as a fraction of the exact optimum
  (``learning.optimum``), median over the seeds; the same for the mm/s objective against
  ``optimum(mdp, "mm_per_s")``.
* ``four``: 4 segments, both forms, seeds 0-4, with the budget in ``BUDGETS["four"]``, against
  the exact optimum computed in the run; and the mm/s objective.
* ``six``: 6 segments, the paper's full budget (45,000 trials x 140 steps = 6.3 million steps,
  alpha 0.4, gamma 0.7), seed 0 (``--six-seeds`` for more), timed alone: wall time, the greedy
  gait's speed against the paper's two-motion gait and the regressive wave, the tables' bytes,
  the outcome cache's hit rate.

Not run by default (``--only``; EXPERIMENTS.md):

* ``qlearning``: experiment 1's other half, Q-learning with the paper's settings (alpha 0.7,
  gamma 0.4, Boltzmann selection, sequential trials) on 3 segments, the same budget and seeds;
  with ``three`` in the same run, each seed's Q-learning gait is compared with the Actor-Critic
  gaits (``same_gait_as_*``: the same cycle of states, whatever step it starts on).
* ``five``: 5 segments (no exact optimum: 6^5 states make the transition graph 60 million
  edges), both forms with the six-segment budget, against the two-motion gait and the wave.

The headline keys (``three_seg_fraction_of_optimum_median``, ``four_seg_...``, ``six_seg_...``)
are those of the factored form (``headline_form``), the one that reaches the targets; the paper's
joint form has the same figures under ``*_joint_*`` keys. Every figure is measured, none is
entered by hand.

Training runs of the ``three`` and ``four`` parts are shared among ``--jobs`` processes (forked
after the outcome tables are computed, so each has them); the six-segment runs run one at a time
in this process, so their wall time is that of one learner on its own. ``peak_rss_bytes`` is the
larger of this process's and its largest child's peak resident set. The measured figures, and
how the learner's defaults were chosen, are in EXPERIMENTS.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from learning.actor_critic import FORMS
from learning.learners import evaluate, train
from learning.mdp import GaitMDP
from learning.optimum import optimum
from learning.runs import TrainConfig, TrainResult
from wormcore.gaits import regressive_wave, two_motion_gait
from wormcore.params import RobotParams

PARTS = ("three", "four", "six", "qlearning", "five")
DEFAULT_PARTS = ("three", "four", "six")
SEEDS = (0, 1, 2, 3, 4)
JOINT, FACTORED = FORMS
HEADLINE_FORM = FACTORED
OBJECTIVES = ("mm_per_step", "mm_per_s")

#: The training budgets (TrainConfig fields) per part.
BUDGETS: dict[str, dict[str, Any]] = {
    "three": {"trials": 3000, "steps": 40, "alpha": 0.6, "gamma": 0.9, "parallel_episodes": 8},
    "four": {"trials": 10000, "steps": 80, "alpha": 0.6, "gamma": 0.9, "parallel_episodes": 8},
    "six": {"trials": 45000, "steps": 140, "alpha": 0.4, "gamma": 0.7, "parallel_episodes": 1024},
    "qlearning": {"trials": 3000, "steps": 40, "alpha": 0.7, "gamma": 0.4, "parallel_episodes": 1},
    "five": {"trials": 45000, "steps": 140, "alpha": 0.4, "gamma": 0.7, "parallel_episodes": 1024},
}
SEGMENTS = {"three": 3, "four": 4, "six": 6, "qlearning": 3, "five": 5}


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def peak_rss() -> dict[str, int]:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
    return {"self": own, "children": children, "peak": max(own, children)}


def run_summary(mdp: GaitMDP, result: TrainResult) -> dict[str, Any]:
    """The figures of one training run."""
    gait = evaluate(mdp, result.greedy_cycle)
    extra = result.extra
    return {
        "seed": result.config.seed,
        "algorithm": result.config.algorithm,
        "objective": result.config.objective,
        "mm_per_step": gait["mm_per_step"],
        "mm_per_s": gait["mm_per_s"],
        "gait_deg": gait["cycle_deg"],
        "wall_s": result.wall_s,
        "table_bytes": result.table_bytes,
        "table_dtypes": extra.get("dtypes"),
        "transitions": extra.get("transitions"),
        "computed_transitions": extra.get("computed_transitions"),
        "cache": extra.get("cache"),
        "cache_hit_rate": extra.get("cache_hit_rate"),
        "neighbour_copies": extra.get("neighbour_copies"),
        "last_100_trials_mean_reward": float(result.trial_rewards[-100:].mean()),
        "rho_mm_per_s": extra.get("rho_mm_per_s"),
    }


# Training runs of one part, shared among forked workers that inherit the part's MDP.
_MDP: GaitMDP | None = None


Job = tuple[str, str, int, str]  # (part, algorithm, seed, objective)


def _train_job(job: Job) -> dict[str, Any]:
    part, algorithm, seed, objective = job
    assert _MDP is not None
    config = TrainConfig(algorithm=algorithm, seed=seed, objective=objective, **BUDGETS[part])
    return run_summary(_MDP, train(_MDP, config))


def run_jobs(mdp: GaitMDP, jobs: Sequence[Job], processes: int) -> list[dict[str, Any]]:
    global _MDP  # noqa: PLW0603 - the forked workers inherit it
    _MDP = mdp
    if processes <= 1:
        return [_train_job(job) for job in jobs]
    with mp.get_context("fork").Pool(processes) as pool:
        return pool.map(_train_job, jobs, chunksize=1)


def small_part(part: str, seeds: Sequence[int], processes: int) -> dict[str, Any]:
    """Three or four segments: every form and objective against the exact optimum."""
    n = SEGMENTS[part]
    started = time.perf_counter()
    mdp = GaitMDP(RobotParams(n_segments=n))
    best = {objective: optimum(mdp, objective) for objective in OBJECTIVES}
    log(
        f"[{part}] optimum {best['mm_per_step'].mm_per_step:.3f} mm/step, "
        f"{best['mm_per_s'].mm_per_s:.2f} mm/s ({time.perf_counter() - started:.1f} s)"
    )
    jobs: list[Job] = [
        (part, algorithm, seed, objective)
        for objective in OBJECTIVES
        for algorithm in FORMS
        for seed in seeds
    ]
    runs = run_jobs(mdp, jobs, processes)
    out: dict[str, Any] = {
        "segments": n,
        "budget": BUDGETS[part],
        "seeds": list(seeds),
        "optimum_mm_per_step": best["mm_per_step"].mm_per_step,
        "optimum_gait_deg": [list(mdp.describe_state(s)) for s in best["mm_per_step"].cycle],
        "optimum_mm_per_s": best["mm_per_s"].mm_per_s,
        "optimum_mm_per_s_gait_deg": [list(mdp.describe_state(s)) for s in best["mm_per_s"].cycle],
        "two_motion_mm_per_step": mdp.cycle_speed(mdp.gait_states(two_motion_gait(n)))[0],
        "regressive_wave_mm_per_step": mdp.cycle_speed(mdp.gait_states(regressive_wave(n)))[0],
    }
    optima = {
        "mm_per_step": best["mm_per_step"].mm_per_step,
        "mm_per_s": best["mm_per_s"].mm_per_s,
    }
    out.update(form_summaries(runs, optima))
    for key, summary in out.items():
        if isinstance(summary, dict) and "runs" in summary:
            fractions = [r["fraction_of_optimum"] for r in summary["runs"]]
            log(
                f"[{part}] {key}: median {summary['fraction_of_optimum_median']:.3f} "
                f"of the optimum, per seed {[round(f, 3) for f in fractions]}"
            )
    out["part_wall_s"] = time.perf_counter() - started
    return out


def fractions_of_optimum(
    runs: Sequence[dict[str, Any]], unit: str, optimum_value: float
) -> dict[str, Any]:
    """Each run's ``unit`` (``mm_per_step`` or ``mm_per_s``) over the optimum, set on the run as
    ``fraction_of_optimum``; their median and minimum. Nothing is clipped: a fraction above 1
    would say the optimum is wrong."""
    if not runs:
        raise ValueError("no runs to summarise")
    if not optimum_value > 0:
        raise ValueError(f"the optimum must be positive, got {optimum_value}")
    fractions = [run[unit] / optimum_value for run in runs]
    for run, fraction in zip(runs, fractions, strict=True):
        run["fraction_of_optimum"] = fraction
    return {
        "fraction_of_optimum_median": statistics.median(fractions),
        "fraction_of_optimum_min": min(fractions),
    }


def form_summaries(
    runs: Sequence[dict[str, Any]], optima: dict[str, float]
) -> dict[str, dict[str, Any]]:
    """Per form and objective (``factored_mm_per_step``, ``joint_mm_per_s``, ...): the fractions
    of ``optima[objective]`` (the objective's own unit), the median wall time and the runs."""
    out: dict[str, dict[str, Any]] = {}
    for objective in OBJECTIVES:
        for algorithm in FORMS:
            mine = [r for r in runs if r["algorithm"] == algorithm and r["objective"] == objective]
            key = f"{'factored' if algorithm == FACTORED else 'joint'}_{objective}"
            out[key] = {
                **fractions_of_optimum(mine, objective, optima[objective]),
                "wall_s_median": statistics.median(r["wall_s"] for r in mine),
                "runs": mine,
            }
    return out


def speed_summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Median and minimum mm/step of ``runs`` (where there is no exact optimum to compare with)."""
    if not runs:
        raise ValueError("no runs to summarise")
    speeds = [r["mm_per_step"] for r in runs]
    return {
        "mm_per_step_median": statistics.median(speeds),
        "mm_per_step_min": min(speeds),
        "runs": list(runs),
    }


def same_cycle(a: Sequence[int], b: Sequence[int]) -> bool:
    """Whether two gaits are the same cycle of states, whatever step each starts on."""
    if len(a) != len(b):
        return False
    return any(list(a[i:]) + list(a[:i]) == list(b) for i in range(len(a)))


def qlearning_part(seeds: Sequence[int], processes: int) -> dict[str, Any]:
    """Experiment 1's Q-learning: 3 segments, the paper's settings, against the exact optimum."""
    mdp = GaitMDP(RobotParams(n_segments=SEGMENTS["qlearning"]))
    best = optimum(mdp, "mm_per_step")
    runs = run_jobs(
        mdp, [("qlearning", "q-learning", seed, "mm_per_step") for seed in seeds], processes
    )
    summary = fractions_of_optimum(runs, "mm_per_step", best.mm_per_step)
    fractions = [run["fraction_of_optimum"] for run in runs]
    log(
        f"[qlearning] median {summary['fraction_of_optimum_median']:.3f}, "
        f"per seed {[round(f, 3) for f in fractions]}"
    )
    return {
        "segments": mdp.params.n_segments,
        "budget": BUDGETS["qlearning"],
        "seeds": list(seeds),
        "optimum_mm_per_step": best.mm_per_step,
        **summary,
        "runs": runs,
    }


def five_part(seeds: Sequence[int], processes: int) -> dict[str, Any]:
    """Five segments: both forms against the baselines (no exact optimum at this size)."""
    n = SEGMENTS["five"]
    mdp = GaitMDP(RobotParams(n_segments=n))
    out: dict[str, Any] = {
        "segments": n,
        "budget": BUDGETS["five"],
        "seeds": list(seeds),
        "two_motion_mm_per_step": mdp.cycle_speed(mdp.gait_states(two_motion_gait(n)))[0],
        "regressive_wave_mm_per_step": mdp.cycle_speed(mdp.gait_states(regressive_wave(n)))[0],
    }
    jobs: list[Job] = [
        ("five", algorithm, seed, "mm_per_step") for algorithm in FORMS for seed in seeds
    ]
    runs = run_jobs(mdp, jobs, processes)
    for algorithm in FORMS:
        mine = [r for r in runs if r["algorithm"] == algorithm]
        out["factored" if algorithm == FACTORED else "joint"] = speed_summary(mine)
        log(f"[five] {algorithm}: per seed {[round(r['mm_per_step'], 2) for r in mine]} mm/step")
    return out


def six_part(seeds: Sequence[int]) -> dict[str, Any]:
    """Six segments, the paper's full budget, each run timed on its own."""
    mdp = GaitMDP(RobotParams(n_segments=6))
    out: dict[str, Any] = {
        "segments": 6,
        "budget": BUDGETS["six"],
        "seeds": list(seeds),
        "two_motion_mm_per_step": mdp.cycle_speed(mdp.gait_states(two_motion_gait(6)))[0],
        "regressive_wave_mm_per_step": mdp.cycle_speed(mdp.gait_states(regressive_wave(6)))[0],
    }
    for algorithm in FORMS:
        runs = []
        for seed in seeds:
            fresh = GaitMDP(RobotParams(n_segments=6))  # no cache carried over between runs
            config = TrainConfig(algorithm=algorithm, seed=seed, **BUDGETS["six"])
            last = [time.perf_counter()]

            def progress(done: int, last: list[float] = last, name: str = algorithm) -> None:
                if time.perf_counter() - last[0] > 10.0:
                    last[0] = time.perf_counter()
                    log(f"[six] {name}: {done} trials")

            result = train(fresh, config, progress)
            summary = run_summary(fresh, result)
            runs.append(summary)
            log(
                f"[six] {algorithm} seed {seed}: {summary['mm_per_step']:.2f} mm/step in "
                f"{summary['wall_s']:.1f} s, cache hit rate {summary['cache_hit_rate']:.3f}"
            )
        out["factored" if algorithm == FACTORED else "joint"] = {"runs": runs}
    return out


def headline(parts: dict[str, Any]) -> dict[str, Any]:
    """The flat keys the issue asks for, from the parts that ran."""
    flat: dict[str, Any] = {"headline_form": HEADLINE_FORM}
    for part, prefix in (("three", "three_seg"), ("four", "four_seg")):
        if part in parts:
            data = parts[part]
            flat[f"{prefix}_fraction_of_optimum_median"] = data["factored_mm_per_step"][
                "fraction_of_optimum_median"
            ]
            flat[f"{prefix}_joint_fraction_of_optimum_median"] = data["joint_mm_per_step"][
                "fraction_of_optimum_median"
            ]
            flat[f"{prefix}_mm_per_s_fraction_of_optimum_median"] = data["factored_mm_per_s"][
                "fraction_of_optimum_median"
            ]
            flat[f"{prefix}_joint_mm_per_s_fraction_of_optimum_median"] = data["joint_mm_per_s"][
                "fraction_of_optimum_median"
            ]
    if "qlearning" in parts:
        data = parts["qlearning"]
        flat["three_seg_qlearning_fraction_of_optimum_median"] = data["fraction_of_optimum_median"]
        if "three" in parts:
            for form in ("joint", "factored"):
                by_seed = {r["seed"]: r for r in parts["three"][f"{form}_mm_per_step"]["runs"]}
                same = []
                for run in data["runs"]:
                    other = by_seed.get(run["seed"])
                    if other is not None:
                        run[f"same_gait_as_{form}"] = same_cycle(run["gait_deg"], other["gait_deg"])
                        same.append(run[f"same_gait_as_{form}"])
                flat[f"three_seg_qlearning_same_gait_as_{form}_seeds"] = sum(same)
    if "five" in parts:
        data = parts["five"]
        flat["five_seg_speed_mm_per_step_median"] = data["factored"]["mm_per_step_median"]
        flat["five_seg_joint_speed_mm_per_step_median"] = data["joint"]["mm_per_step_median"]
        flat["five_seg_two_motion_mm_per_step"] = data["two_motion_mm_per_step"]
        flat["five_seg_regressive_wave_mm_per_step"] = data["regressive_wave_mm_per_step"]
    if "six" in parts:
        data = parts["six"]
        best = data["factored"]["runs"][0]
        joint = data["joint"]["runs"][0]
        flat.update(
            {
                "six_seg_wall_s": best["wall_s"],
                "six_seg_speed_mm_per_step": best["mm_per_step"],
                "six_seg_speed_mm_per_s": best["mm_per_s"],
                "six_seg_gait_deg": best["gait_deg"],
                "six_seg_two_motion_mm_per_step": data["two_motion_mm_per_step"],
                "six_seg_regressive_wave_mm_per_step": data["regressive_wave_mm_per_step"],
                "six_seg_table_bytes": best["table_bytes"],
                "six_seg_cache_hit_rate": best["cache_hit_rate"],
                "six_seg_joint_wall_s": joint["wall_s"],
                "six_seg_joint_speed_mm_per_step": joint["mm_per_step"],
                "six_seg_joint_table_bytes": joint["table_bytes"],
                "six_seg_joint_cache_hit_rate": joint["cache_hit_rate"],
            }
        )
    return flat


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument(
        "--only",
        default=",".join(DEFAULT_PARTS),
        help=f"comma-separated parts to run, of {', '.join(PARTS)} "
        f"(default: {','.join(DEFAULT_PARTS)})",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        default=len(SEEDS),
        help="seeds 0..N-1 for every part but six (default 5)",
    )
    parser.add_argument(
        "--six-seeds", type=int, default=1, help="seeds 0..N-1 for the six-segment part (default 1)"
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=2,
        help="processes for the runs of every part but six (default 2)",
    )
    args = parser.parse_args(argv)
    wanted = [part.strip() for part in args.only.split(",") if part.strip()]
    unknown = sorted(set(wanted) - set(PARTS))
    if unknown or not wanted:
        parser.error(f"--only takes some of {', '.join(PARTS)}; got {args.only!r}")
    if args.seeds < 1 or args.six_seeds < 1 or args.jobs < 1:
        parser.error("--seeds, --six-seeds and --jobs must be at least 1")
    started = time.perf_counter()
    steps: dict[str, Callable[[], dict[str, Any]]] = {
        "three": lambda: small_part("three", range(args.seeds), args.jobs),
        "four": lambda: small_part("four", range(args.seeds), args.jobs),
        "six": lambda: six_part(range(args.six_seeds)),
        "qlearning": lambda: qlearning_part(range(args.seeds), args.jobs),
        "five": lambda: five_part(range(args.seeds), args.jobs),
    }
    parts = {part: steps[part]() for part in PARTS if part in wanted}
    rss = peak_rss()
    report: dict[str, Any] = headline(parts)
    report.update(
        {
            "peak_rss_bytes": rss["peak"],
            "peak_rss_self_bytes": rss["self"],
            "peak_rss_children_bytes": rss["children"],
            "total_wall_s": time.perf_counter() - started,
            "parts": parts,
        }
    )
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
