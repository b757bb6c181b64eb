"""How well the relearning learner itself does on the working sets the fault scenarios leave.

Run from the repository root: ``.venv/bin/python bench/relearn.py [--seeds N] [--only ...]``.
Prints ONE JSON object on stdout (a line per run on stderr).

When a segment fails the daemon relearns a gait over the working segments with
``controller.daemon.learn.learn_in_worker`` (``keep_best=True``: the fastest of the learned gait
and the two reference gaits is walked). Keeping the best hides a weak learner, so this benchmark
scores the learner's OWN greedy gait, ``candidates_mm_per_step["learned"]``:

* 3 and 4 working segments: as a fraction of the exact optimum of that working set
  (``learning.optimum``), target >= ``TARGET_FRACTION_OF_OPTIMUM``;
* 5 working segments (no exact optimum): as a ratio to the faster reference gait
  (``learning.baselines``), target >= ``TARGET_RATIO_TO_REFERENCE``.

The runs reproduce the shipped fault scenarios' chains (``CHAINS``) as the daemon runs them
(``controller.daemon.relearn.RelearnSupervisor.warm_start``): each relearning of a chain starts
warm from the gait walked before it, the six-segment two-motion gait at first, then the gait the
previous run of the chain kept together with the policy file that run wrote (to a temporary
state directory, read back by ``controller.daemon.learn.warm_tables`` exactly as in the daemon).
The budgets are the daemon's (``controller.daemon.learn.relearn_budget``). Every working set is
also learned cold (``warm=None``, as with ``relearn.warm_start: false``). The daemon always
uses seed 0; ``--seeds N`` runs 0..N-1.

Runs are in this process, one at a time; ``wall_s`` is the learner's own time, ``call_s`` that of
the whole ``learn_in_worker`` call (the model, the warm start, the reference gaits, the file).
Neither includes what the daemon's worker adds: a process spawn, its imports, and the CPU it
shares with the control loop.

Keys: ``config`` (budgets, targets), ``chains``, ``runs`` (one record per run), ``sets`` (per mode
and working set, the figures per seed) and ``summary`` (``summarise``): per mode and working
count the smallest learned fraction over seeds and sets, the largest wall time, whether the
target is met, and the same at seed 0 (the daemon's seed).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from learning.baselines import baselines
from learning.mdp import GaitMDP
from learning.optimum import optimum

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.daemon.learn import (
    RELEARN_BUDGETS,
    RELEARN_PARALLEL,
    RELEARN_RATES,
    WARM_RELEARN_BUDGETS,
    WarmStart,
    gait_name,
    learn_in_worker,
    mask_name,
    relearn_budget,
)
from wormcore.cliutil import positive_int
from wormcore.gaits import two_motion_gait
from wormcore.params import RobotParams

N_SEGMENTS = 6
#: The fault scenarios' chains of working sets (``scenarios/``); each run warms from the one
#: before it, the first from the six-segment two-motion gait.
CHAINS: dict[str, tuple[tuple[int, ...], ...]] = {
    "dead-tail": ((1, 2, 3, 4, 5),),
    "dead-middle": ((0, 1, 3, 4, 5),),
    "dead-head": ((0, 1, 2, 3, 4),),
    "two-fail": ((0, 1, 3, 4, 5), (0, 1, 3, 5)),
    "three-fail": ((0, 2, 3, 4, 5), (0, 2, 4, 5), (0, 2, 5)),
}
MODES = ("warm", "cold")
#: The learner's own gait over the exact optimum, 3 and 4 working segments.
TARGET_FRACTION_OF_OPTIMUM = 0.95
#: The learner's own gait over the faster reference gait, 5 working segments.
TARGET_RATIO_TO_REFERENCE = 1.0
#: Up to this many working segments the exact optimum is the yardstick.
MAX_OPTIMUM_K = 4
DEFAULT_SEEDS = 3


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def target_of(k: int) -> tuple[str, float]:
    """(yardstick, target) for ``k`` working segments."""
    if k <= MAX_OPTIMUM_K:
        return "optimum", TARGET_FRACTION_OF_OPTIMUM
    return "reference", TARGET_RATIO_TO_REFERENCE


def summarise(records: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """The summary of raw run records (pure: no learning, no I/O).

    Each record needs ``mode`` ("warm" or "cold"), ``k``, ``mask``, ``seed``, ``fraction`` (the
    learned gait over the yardstick of ``target_of(k)``), ``call_s`` and ``source`` (the gait
    kept). Per mode and k (keys ``<mode>_k<k>_...``): ``fraction_min`` over seeds and sets and
    the set and seed where it is, ``seed0_fraction_min``, ``wall_s_max`` (of ``call_s``),
    ``kept_not_learned`` (runs where a reference gait beat the learner), ``target``, ``met``
    (every run at or above the target) and ``seed0_met``; then per mode ``<mode>_met`` and
    ``<mode>_seed0_met`` over every k that was run.
    """
    groups: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for record in records:
        groups.setdefault((str(record["mode"]), int(record["k"])), []).append(record)
    summary: dict[str, Any] = {}
    met: dict[str, list[bool]] = {}
    seed0_met: dict[str, list[bool]] = {}
    for (mode, k), group in sorted(groups.items()):
        _, target = target_of(k)
        worst = min(group, key=lambda r: (float(r["fraction"]), str(r["mask"]), int(r["seed"])))
        seed0 = [float(r["fraction"]) for r in group if int(r["seed"]) == 0]
        key = f"{mode}_k{k}"
        summary[f"{key}_fraction_min"] = round(float(worst["fraction"]), 4)
        summary[f"{key}_fraction_min_at"] = {"mask": worst["mask"], "seed": int(worst["seed"])}
        summary[f"{key}_seed0_fraction_min"] = round(min(seed0), 4) if seed0 else None
        summary[f"{key}_wall_s_max"] = round(max(float(r["call_s"]) for r in group), 2)
        summary[f"{key}_kept_not_learned"] = sum(r["source"] != "learned" for r in group)
        summary[f"{key}_runs"] = len(group)
        summary[f"{key}_target"] = target
        all_met = all(float(r["fraction"]) >= target for r in group)
        summary[f"{key}_met"] = all_met
        summary[f"{key}_seed0_met"] = (min(seed0) >= target) if seed0 else None
        met.setdefault(mode, []).append(all_met)
        if seed0:
            seed0_met.setdefault(mode, []).append(min(seed0) >= target)
    for mode, flags in met.items():
        summary[f"{mode}_met"] = all(flags)
        summary[f"{mode}_seed0_met"] = all(seed0_met.get(mode, [False]))
    return summary


def by_set(records: Iterable[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per mode and working set: the fractions, kept sources and wall times, seed by seed."""
    table: dict[str, dict[str, Any]] = {mode: {} for mode in MODES}
    for record in sorted(records, key=lambda r: (r["mode"], r["mask"], r["seed"])):
        row = table[record["mode"]].setdefault(
            record["mask"],
            {"k": record["k"], "yardstick": record["yardstick"], "seeds": []},
        )
        row["seeds"].append(
            {
                "seed": record["seed"],
                "learned_mm_per_step": round(record["learned_mm_per_step"], 3),
                "fraction": round(record["fraction"], 4),
                "kept": record["source"],
                "call_s": round(record["call_s"], 2),
            }
        )
    return {mode: rows for mode, rows in table.items() if rows}


class Yardsticks:
    """The exact optimum (k <= 4) and the faster reference gait of each working set, computed
    once per set."""

    def __init__(self, params: RobotParams) -> None:
        self.params = params
        self._cache: dict[tuple[int, ...], dict[str, float | None]] = {}

    def __call__(self, working: tuple[int, ...]) -> dict[str, float | None]:
        if working not in self._cache:
            started = time.perf_counter()
            mdp = GaitMDP(self.params, working, dense=len(working) <= MAX_OPTIMUM_K)
            reference = max(b.mm_per_step for b in baselines(mdp))
            best = optimum(mdp).mm_per_step if len(working) <= MAX_OPTIMUM_K else None
            self._cache[working] = {"optimum": best, "reference": reference}
            log(
                f"yardsticks {mask_name(working)}: optimum {best}, reference {reference:.3f} "
                f"({time.perf_counter() - started:.1f} s)"
            )
        return self._cache[working]


def run_one(
    params: RobotParams,
    working: tuple[int, ...],
    warm: WarmStart | None,
    seed: int,
    state_dir: Path,
    yardsticks: Yardsticks,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """One relearning as the daemon runs it; (record, learn_in_worker's answer)."""
    trials, steps = relearn_budget(len(working), warm is not None)
    out_path = state_dir / f"{gait_name(working)}.npz"
    started = time.perf_counter()
    cpu_started = time.process_time()
    result = learn_in_worker(
        params, working, trials, steps, seed, str(out_path), keep_best=True, warm=warm
    )
    call_s = time.perf_counter() - started
    cpu_s = time.process_time() - cpu_started
    k = len(working)
    yardstick, _ = target_of(k)
    sticks = yardsticks(working)
    against = sticks[yardstick]
    assert against is not None
    learned = float(result["candidates_mm_per_step"]["learned"])
    record = {
        "mode": "cold" if warm is None else "warm",
        "mask": mask_name(working),
        "k": k,
        "seed": seed,
        "trials": trials,
        "steps": steps,
        "warm_start": result["warm_start"],
        "learned_mm_per_step": learned,
        "yardstick": yardstick,
        "yardstick_mm_per_step": against,
        "optimum_mm_per_step": sticks["optimum"],
        "reference_mm_per_step": sticks["reference"],
        "fraction": learned / against,
        "source": result["source"],
        "kept_mm_per_step": float(result["mm_per_step"]),
        "wall_s": float(result["wall_s"]),
        "call_s": call_s,
        "cpu_s": cpu_s,
    }
    log(
        f"{record['mode']} {record['mask']} seed {seed}: learned {learned:.3f} mm/step "
        f"({record['fraction']:.3f} of the {yardstick}), kept {record['source']}, "
        f"{call_s:.2f} s, {cpu_s:.2f} s CPU (warm: {record['warm_start']})"
    )
    return record, result


def selected(only: Sequence[str]) -> tuple[list[str], list[str]]:
    """(chains, modes) named by ``--only`` (empty: all)."""
    chains = [name for name in only if name in CHAINS] or list(CHAINS)
    modes = [name for name in only if name in MODES] or list(MODES)
    unknown = set(only) - set(CHAINS) - set(MODES)
    if unknown:
        raise SystemExit(
            f"unknown --only entries {sorted(unknown)}: expected chains {list(CHAINS)} or modes "
            f"{list(MODES)}"
        )
    return chains, modes


def run(seeds: int, only: Sequence[str], keep: Path | None = None) -> dict[str, Any]:
    chains, modes = selected(only)
    params = RobotParams(n_segments=N_SEGMENTS)
    yardsticks = Yardsticks(params)
    records: list[dict[str, Any]] = []
    done: dict[tuple[str, str, int], dict[str, Any]] = {}  # learn_in_worker's answers
    start_gait = two_motion_gait(N_SEGMENTS)
    for seed in range(seeds):
        with tempfile.TemporaryDirectory(prefix="wormd-relearn-") as tmp:
            state_dir = Path(tmp) if keep is None else keep / f"seed-{seed}"
            state_dir.mkdir(parents=True, exist_ok=True)
            if "warm" in modes:
                for chain in chains:
                    warm = WarmStart(start_gait.name, start_gait.steps, None)
                    for working in CHAINS[chain]:
                        key = ("warm", mask_name(working), seed)
                        out_path = state_dir / f"{gait_name(working)}.npz"
                        if key in done:  # the same run (working set, warm start, seed) again
                            result = done[key]
                        else:
                            record, result = run_one(
                                params, working, warm, seed, state_dir, yardsticks
                            )
                            records.append(record)
                            done[key] = result
                        # the daemon walks the kept gait under the learned name, and warms the
                        # next run from it and from the policy file this run wrote
                        warm = WarmStart(
                            gait_name(working),
                            tuple(tuple(float(a) for a in row) for row in result["cycle_deg"]),
                            str(out_path),
                        )
            if "cold" in modes:  # in a directory of their own: the warm files stay as they were
                cold_dir = state_dir / "cold"
                cold_dir.mkdir(exist_ok=True)
                for chain in chains:
                    for working in CHAINS[chain]:
                        key = ("cold", mask_name(working), seed)
                        if key not in done:
                            record, result = run_one(
                                params, working, None, seed, cold_dir, yardsticks
                            )
                            records.append(record)
                            done[key] = result
    return {
        "config": {
            "seeds": list(range(seeds)),
            "relearn_budgets": {str(k): list(v) for k, v in RELEARN_BUDGETS.items()},
            "warm_relearn_budgets": {str(k): list(v) for k, v in WARM_RELEARN_BUDGETS.items()},
            "relearn_parallel": {str(k): v for k, v in RELEARN_PARALLEL.items()},
            "relearn_rates": {str(k): list(v) for k, v in RELEARN_RATES.items()},
            "target_fraction_of_optimum": TARGET_FRACTION_OF_OPTIMUM,
            "target_ratio_to_reference": TARGET_RATIO_TO_REFERENCE,
        },
        "chains": {name: [mask_name(w) for w in CHAINS[name]] for name in chains},
        "runs": records,
        "sets": by_set(records),
        "summary": summarise(records),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seeds", type=positive_int, default=DEFAULT_SEEDS, help="run seeds 0..N-1"
    )
    parser.add_argument(
        "--only",
        default="",
        help=f"comma-separated chains ({', '.join(CHAINS)}) and/or modes ({', '.join(MODES)})",
    )
    parser.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="write the policy files to DIR/seed-N (kept) instead of a temporary directory",
    )
    args = parser.parse_args(argv)
    only = [name for name in args.only.split(",") if name]
    print(json.dumps(run(args.seeds, only, args.keep)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
