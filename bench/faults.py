"""The fault-tolerance figures: every shipped scenario through the simulated-fault harness.

Run from the repository root: ``.venv/bin/python bench/faults.py [--only NAME,...]``. Prints ONE
JSON object on stdout (a line per scenario on stderr). Each scenario runs ``wormsim --pty
--lockstep`` and ``wormd`` in their own processes (``sim.scenario``); the keys:

* ``detect_cycles_max``: the slowest detection of a dead, stuck or overheating servo, in control
  cycles from when the fault shows on the line: a dead one from its onset, a stuck one from the
  first cycle it is commanded away from where it sticks (one asked to hold still looks healthy),
  an overheating one from its cut-out (torque off at its temperature limit), both as the
  simulator's report shows them (``sim.scenario``); ``stuck_detect_cycles_max_from_onset``: a
  stuck servo's from the fault's onset, whatever the gait was doing; ``overheat_detect_s_max``: an
  overheating servo's in seconds from the onset of the extra heat, so with the heating up;
* ``detect_steps_max``: the slowest detection of a broken link or a weak servo, in gait steps;
* ``misattributed``: detections naming a segment no fault was put on; ``false_positives`` the
  same over the scenarios that inject only harmless faults or none;
* ``resume_s_max_cold`` / ``resume_s_max_stored``: from detection to walking again without and
  with a stored gait (a second run of the dead-middle scenario on the state the first left);
* ``speed_fraction_k3`` / ``_k4``: the relearned gait's model speed over the exact optimum for
  that working set (three-fail, two-fail); ``k5_speed_vs_best_baseline``: over the faster of the
  two-motion gait and the regressive wave for those five segments (the dead-* scenarios);
* ``refinement``: for the ``refine-*`` scenarios (the onboard model says 250 mm, the pipe is
  narrower or wider), the true speed right after resuming and over the last 20 s, and the gait
  switches, trials and exploring excursions of the online refinement;
* ``scenarios``: every per-scenario result.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim import scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
CYCLE_KINDS = ("dead", "stuck", "overheating")
STEP_KINDS = ("broken-link", "weak")
HARMLESS = ("noisy-current", "intermittent", "slow", "line-noise", "healthy", "narrower")


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def best_baseline_k5(segments: int, working: list[int]) -> float:
    from learning.baselines import baselines  # noqa: PLC0415
    from learning.mdp import GaitMDP  # noqa: PLC0415
    from sim.params import RobotParams  # noqa: PLC0415

    mdp = GaitMDP(RobotParams(n_segments=segments), tuple(working))
    return max(b.mm_per_step for b in baselines(mdp))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0] if __doc__ else None)
    parser.add_argument("--only", help="comma-separated scenario names (default: all)")
    args = parser.parse_args(argv)
    files = sorted(SCENARIOS.glob("*.yaml"))
    if args.only:
        wanted = set(args.only.split(","))
        files = [f for f in files if f.stem in wanted]
    results: dict[str, dict[str, Any]] = {}
    for path in files:
        loaded = scenario.load_scenario_file(path)
        workdir = Path(tempfile.mkdtemp(prefix="bf", dir="/tmp"))
        try:
            results[loaded["name"]] = scenario.run_scenario(loaded, workdir, workdir / "state")
            if loaded["name"] == "dead-middle":  # again, on the gait the first run stored
                results["dead-middle-stored"] = scenario.run_scenario(
                    loaded, workdir / "again", workdir / "state"
                )
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
        result = results[loaded["name"]]
        log(f"{loaded['name']}: {'ok' if result['passed'] else result['failed_expectations']}")
    report: dict[str, Any] = {}

    def detections(prefixes: tuple[str, ...]) -> list[dict[str, Any]]:
        return [
            d
            for name, r in results.items()
            if name.startswith(prefixes)
            for d in r["detections"][:1]
        ]

    cycles = [
        d["latency_cycles"]
        if d["latency_from_shown_cycles"] is None
        else d["latency_from_shown_cycles"]
        for d in detections(CYCLE_KINDS)
        if d["latency_cycles"] is not None
    ]
    steps = [d["latency_steps"] for d in detections(STEP_KINDS) if d["latency_steps"] is not None]
    report["detect_cycles_max"] = max(cycles) if cycles else None
    from_onset = [
        d["latency_cycles"] for d in detections(("stuck",)) if d["latency_cycles"] is not None
    ]
    report["stuck_detect_cycles_max_from_onset"] = max(from_onset) if from_onset else None
    report["detect_steps_max"] = max(steps) if steps else None
    heat = [d["latency_s"] for d in detections(("overheating",)) if d["latency_s"] is not None]
    report["overheat_detect_s_max"] = max(heat) if heat else None
    report["misattributed"] = sum(
        r["false_positives"] for n, r in results.items() if not n.startswith(HARMLESS)
    )
    report["false_positives"] = sum(
        len(r["detections"]) for n, r in results.items() if n.startswith(HARMLESS)
    )
    cold = [
        r["resume_s"]
        for n, r in results.items()
        if r.get("resume_s") is not None and n != "dead-middle-stored"
    ]
    report["resume_s_max_cold"] = max(cold) if cold else None
    stored = results.get("dead-middle-stored", {})
    report["resume_s_max_stored"] = stored.get("resume_s")
    report["speed_fraction_k3"] = results.get("three-fail", {}).get("fraction_of_optimum")
    report["speed_fraction_k4"] = results.get("two-fail", {}).get("fraction_of_optimum")
    ratios = []
    for name, r in results.items():
        if (
            name.startswith("dead-")
            and r.get("learned_mm_per_step")
            and len(r["working_segments"]) == 5
        ):
            ratios.append(r["learned_mm_per_step"] / best_baseline_k5(6, r["working_segments"]))
    report["k5_speed_vs_best_baseline"] = min(ratios) if ratios else None
    refined = {n: r for n, r in results.items() if n.startswith("refine-")}
    report["refinement"] = {
        name: {
            "speed_after_resume_mm_per_s": r["speed_after_mm_per_s"],
            "speed_end_mm_per_s": r["speed_end_mm_per_s"],
            "switches": len(r["refinements"]),
            "trials": (r["refinement"] or {}).get("trials"),
            "excursions": (r["refinement"] or {}).get("excursions"),
        }
        for name, r in refined.items()
    }
    report["scenarios_passed"] = sum(r["passed"] for r in results.values())
    report["scenarios_run"] = len(results)
    report["scenarios"] = results
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
