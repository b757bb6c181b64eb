"""The fault-tolerance figures: every shipped scenario through the simulated-fault harness.

Run from the repository root: ``.venv/bin/python bench/faults.py [--only NAME,...]``. Prints ONE
JSON object on stdout (a line per scenario on stderr). Each scenario runs ``wormsim --pty
--lockstep`` and ``wormd`` in their own processes (``sim.scenario``), commissioned before it
walks (scanned and self-tested, with the profile of its kind of robot, calibrated once per bench
run: ``commissioning`` in each result, docs/harness.md); the keys:

* ``detect_cycles_max``: the slowest detection of a dead, stuck or overheating servo, in control
  cycles from when the fault shows on the line: a dead one from its onset, a stuck one from the
  first cycle it is commanded away from where it sticks (one asked to hold still looks healthy),
  an overheating one from its cut-out (torque off at its temperature limit), both as the
  simulator's report shows them (``sim.scenario``); ``stuck_detect_cycles_max_from_onset``: a
  stuck servo's from the fault's onset, whatever the gait was doing; ``overheat_detect_s_max``: an
  overheating servo's in seconds from the onset of the extra heat, so with the heating up;
* ``detect_steps_max``: the slowest detection of a broken link or a weak servo, in gait steps;
* a run that named no segment has no latency: these maxima are then null (no finite worst case
  exists), ``..._of_detected`` give the worst over the runs that did detect, and
  ``missed_detections`` counts every expected segment a run did not name (``missed`` lists them);
* ``misattributed``: detections naming a segment no fault was put on, or coming before their
  segment's fault began; ``false_positives``: every detection in the scenarios that inject only
  harmless faults or none;
* ``resume_s_max_cold`` / ``resume_s_max_stored``: from detection to walking again without and
  with a stored gait (a second run of the dead-middle scenario on the state the first left);
  without one, the learning worker's wall time;
* the relearning runs, each judged apart from what it kept (the daemon keeps the faster in the
  model of the learner's own gait and the reference gaits, so the kept gait is never below the
  references whatever the learner did): ``learned_fraction_k3`` / ``_k4``, the learner's own
  gait's model speed over the exact optimum for that working set, the lowest over the runs with
  three or four working segments (three-fail, two-fail); ``learned_k5_vs_best_baseline``, over
  the faster of the two-motion gait and the regressive wave for the five segments left (dead-*,
  the first failure of the others); ``kept_fraction_k3`` / ``_k4`` and
  ``kept_k5_vs_best_baseline``, the same of the gait kept; ``learner_beat_reference``, in how many
  runs of how many the learner's own gait was faster than the better reference; ``kept_counts``;
  ``relearnings``, each run's figures;
* ``targets``: each figure's target, its value and whether it is met (``TARGETS``; a null value
  meets none), and ``targets_met`` of ``targets_run``;
* ``refinement``: for the ``refine-*`` scenarios (the onboard model says 250 mm, the pipe is
  narrower or wider), the true speed right after resuming and over the last 20 s, and the gait
  switches, trials and exploring excursions of the online refinement;
* ``phase_sweep``: a detection's latency depends on where in the gait the fault comes (a stuck
  servo that is holding still, a broken link in a segment that does not press this step, look
  healthy). So each one-fault detection scenario of a dead, stuck, broken-link or weak servo is
  run again with its fault 1 .. ``--sweep``-1 control cycles later (default 10: the two steps of
  the six-segment gait), walked only until the verdict and a little beyond (no relearning); the
  ``detect_*`` figures above are the worst over these runs too, and ``phase_sweep`` lists each
  scenario's latencies by offset (``cycles``, or ``steps`` for broken links and weak servos).
  Overheating is left out: it fails on the cut-out flag, the first reply that carries it;
* ``commissioning``: over every run (the phase sweep's too), ``runs`` commissioned, in how many
  the scan found every servo (``scan_found_all``) and the self-test passed
  (``selftest_passed``), the scenarios a calibration run was made for (``calibrated_for``: one
  per kind of robot) and the longest commissioning of a run (``wall_s_max``, s);
* ``scenarios``: every per-scenario result (the phase-sweep runs only in ``phase_sweep``).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from sim import scenario
from wormcore.cliutil import positive_int

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
CYCLE_KINDS = ("dead", "stuck", "overheating")
STEP_KINDS = ("broken-link", "weak")
HARMLESS = ("noisy-current", "intermittent", "slow", "line-noise", "healthy", "narrower")
SWEEP_KINDS = ("dead", "stuck", "broken-link", "weak")
#: A phase-sweep run walks on this long after its fault (the verdicts come within a second).
SWEEP_AFTER_S = 4.0


def sweep_variants(loaded: dict[str, Any], cycles: int) -> list[dict[str, Any]]:
    """Copies of a one-fault detection scenario with the fault 1 .. cycles-1 periods later, each
    walked ``SWEEP_AFTER_S`` past its fault without relearning; none for other scenarios."""
    faults = loaded["faults"]
    name = loaded["name"]
    if (
        len(faults) != 1
        or "at_s" not in faults[0]
        or not name.startswith(SWEEP_KINDS)
        or "-at-step-" in name
    ):
        return []
    period = scenario.period_s(int(loaded["segments"]))
    variants = []
    for k in range(1, cycles):
        at_s = float(faults[0]["at_s"]) + k * period
        variant = copy.deepcopy(loaded)
        variant["name"] = f"{name}+{k}"
        variant["faults"][0]["at_s"] = at_s
        variant["relearn"] = {"enabled": False}
        variant["refine"] = {"enabled": False}
        variant["duration_s"] = at_s + SWEEP_AFTER_S
        variant["expect"] = {
            key: value
            for key, value in loaded["expect"].items()
            if key in ("detected_segments", "detect_cycles_max", "detect_steps_max")
        }
        variants.append(variant)
    return variants


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


#: Each figure's target: (the comparison, the bound). A figure that is None (nothing measured
#: it, or for the detect_* maxima a missed detection) does not meet its target.
TARGETS: dict[str, tuple[str, float]] = {
    "detect_cycles_max": ("<=", 3),
    "detect_steps_max": ("<=", 2),
    "missed_detections": ("<=", 0),
    "misattributed": ("<=", 0),
    "false_positives": ("<=", 0),
    "resume_s_max_cold": ("<=", 10.0),
    "resume_s_max_stored": ("<=", 1.0),
    "learned_fraction_k3": (">=", 0.95),
    "learned_fraction_k4": (">=", 0.95),
    "learned_k5_vs_best_baseline": (">=", 1.0),
    "kept_fraction_k3": (">=", 0.90),
    "kept_fraction_k4": (">=", 0.90),
    "kept_k5_vs_best_baseline": (">=", 1.0),
}


def expects_detection(run: dict[str, Any]) -> bool:
    return bool(scenario.expected_segments(run))


def first_detection(run: dict[str, Any]) -> dict[str, Any] | None:
    return run["detections"][0] if run["detections"] else None


def cycles_latency(detection: dict[str, Any]) -> int | None:
    """A dead, stuck or overheating servo's detection latency in cycles, from when the fault
    showed on the line where that is known (see ``sim.scenario``)."""
    value = detection[scenario.detection_latency_field(detection)]
    return None if value is None else int(value)


def worst(
    firsts: list[dict[str, Any] | None], latency: Callable[[dict[str, Any]], float | None]
) -> tuple[float | None, float | None]:
    """The largest ``latency`` of the runs' first detections (None where a run detected
    nothing): (over every run, None when one missed its detection or its latency is unknown:
    no finite worst case exists then; over the runs that detected, None where none did)."""
    values = [latency(d) for d in firsts if d is not None]
    known = [v for v in values if v is not None]
    detected = max(known, default=None)
    if None in firsts or len(known) < len(values) or not values:
        return None, detected
    return detected, detected


def summarise(
    results: dict[str, dict[str, Any]], sweeps: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """The report from the per-scenario results (``sim.scenario.summarise``) and the phase
    sweep's: the figures, each target and whether it is met, and the results themselves."""
    report: dict[str, Any] = {}
    judged = results | sweeps  # the detection figures take the phase sweep in

    def runs(prefixes: tuple[str, ...]) -> dict[str, dict[str, Any]]:
        return {name: r for name, r in judged.items() if name.startswith(prefixes)}

    # a fault expected to be found and not named: missed, whatever the latencies of the others
    missed = [
        f"{name}: segment {segment}"
        for name, r in judged.items()
        for segment in scenario.expected_segments(r)
        if segment not in r["segments_named"]
    ]
    # the runs whose fault is to be found (a stuck servo in an end segment is harmless there:
    # its scenario expects no detection, and has no latency)
    cycle_runs = {n: r for n, r in runs(CYCLE_KINDS).items() if expects_detection(r)}
    step_runs = {n: r for n, r in runs(STEP_KINDS).items() if expects_detection(r)}

    def firsts(chosen: dict[str, dict[str, Any]], prefix: str = "") -> list[dict[str, Any] | None]:
        return [first_detection(r) for n, r in chosen.items() if n.startswith(prefix)]

    report["detect_cycles_max"], report["detect_cycles_max_of_detected"] = worst(
        firsts(cycle_runs), cycles_latency
    )
    report["stuck_detect_cycles_max_from_onset"] = worst(
        firsts(cycle_runs, "stuck"), lambda d: d["latency_cycles"]
    )[0]
    report["detect_steps_max"], report["detect_steps_max_of_detected"] = worst(
        firsts(step_runs), lambda d: d["latency_steps"]
    )
    report["overheat_detect_s_max"] = worst(
        firsts(cycle_runs, "overheating"), lambda d: d["latency_s"]
    )[0]
    report["missed_detections"] = len(missed)
    report["missed"] = missed
    report["misattributed"] = sum(
        r["false_positives"] for n, r in judged.items() if not n.startswith(HARMLESS)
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
    report["resume_s_max_stored"] = results.get("dead-middle-stored", {}).get("resume_s")
    relearnings = [
        {"scenario": name, **run}
        for name, r in results.items()
        for run in r.get("relearnings") or []
    ]

    def lowest(k: int, key: str) -> float | None:
        values = [run[key] for run in relearnings if len(run["working_segments"]) == k]
        return None if not values or None in values else min(values)

    for who in ("learned", "kept"):
        report[f"{who}_fraction_k3"] = lowest(3, f"{who}_vs_optimum")
        report[f"{who}_fraction_k4"] = lowest(4, f"{who}_vs_optimum")
        report[f"{who}_k5_vs_best_baseline"] = lowest(5, f"{who}_vs_best_reference")
    beat = sum(run["learner_beat_reference"] for run in relearnings)
    report["learner_beat_reference"] = f"{beat}/{len(relearnings)}"
    report["kept_counts"] = {
        kept: sum(run["kept"] == kept for run in relearnings) for kept in ("learned", "reference")
    }
    report["relearnings"] = relearnings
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
    report["targets"] = {
        key: {
            "target": f"{op} {bound:g}",
            "value": report[key],
            "met": meets(report[key], op, bound),
        }
        for key, (op, bound) in TARGETS.items()
    }
    report["targets_met"] = sum(t["met"] for t in report["targets"].values())
    report["targets_run"] = len(report["targets"])
    report["commissioning"] = commissioning_figures(judged)
    report["scenarios_passed"] = sum(r["passed"] for r in results.values())
    report["scenarios_run"] = len(results)
    report["phase_sweep_passed"] = sum(r["passed"] for r in sweeps.values())
    report["phase_sweep_run"] = len(sweeps)
    report["phase_sweep"] = phase_sweep(results, sweeps)
    report["scenarios"] = results
    return report


def commissioning_figures(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Over the runs commissioned before their walk (the phase sweep's too): how many, in how
    many the scan found every servo and the self-test passed, the scenarios each kind of robot
    was calibrated for (one calibration run each), and the longest commissioning (wall s)."""
    records = [r["commissioning"] for r in runs.values() if r.get("commissioning")]
    return {
        "runs": len(records),
        "scan_found_all": sum(bool(c["scan_found_all"]) for c in records),
        "selftest_passed": sum(bool(c["selftest_passed"]) for c in records),
        "calibrated_for": sorted({c["profile"]["calibrated_for"] for c in records}),
        "wall_s_max": max((c["wall_s"] for c in records), default=None),
    }


def meets(value: float | None, op: str, bound: float) -> bool:
    if value is None:
        return False
    return value <= bound if op == "<=" else value >= bound


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0] if __doc__ else None)
    parser.add_argument("--only", help="comma-separated scenario names (default: all)")
    parser.add_argument(
        "--sweep",
        type=positive_int,
        default=10,
        metavar="N",
        help="run each detection scenario with its fault 1..N-1 cycles later too (1: not)",
    )
    args = parser.parse_args(argv)
    files = sorted(SCENARIOS.glob("*.yaml"))
    if args.only:
        wanted = set(args.only.split(","))
        files = [f for f in files if f.stem in wanted]
    results: dict[str, dict[str, Any]] = {}
    sweeps: dict[str, dict[str, Any]] = {}
    profiles = scenario.ProfileCache()  # each kind of robot calibrated once (docs/harness.md)
    for path in files:
        loaded = scenario.load_scenario_file(path)
        workdir = Path(tempfile.mkdtemp(prefix="bf", dir="/tmp"))
        try:
            results[loaded["name"]] = scenario.run_scenario(
                loaded, workdir, workdir / "state", profiles
            )
            if loaded["name"] == "dead-middle":  # again, on the gait the first run stored
                results["dead-middle-stored"] = scenario.run_scenario(
                    loaded, workdir / "again", workdir / "state", profiles
                )
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
        result = results[loaded["name"]]
        log(f"{loaded['name']}: {'ok' if result['passed'] else result['failed_expectations']}")
        for variant in sweep_variants(loaded, args.sweep):
            workdir = Path(tempfile.mkdtemp(prefix="bf", dir="/tmp"))
            try:
                sweeps[variant["name"]] = scenario.run_scenario(
                    variant, workdir, workdir / "state", profiles
                )
            finally:
                shutil.rmtree(workdir, ignore_errors=True)
            swept = sweeps[variant["name"]]
            if not swept["passed"]:
                log(f"{variant['name']}: {swept['failed_expectations']}")
    report = summarise(results, sweeps)
    print(json.dumps(report))
    return 0


def phase_sweep(
    results: dict[str, dict[str, Any]], sweeps: dict[str, dict[str, Any]]
) -> dict[str, dict[str, list[int | None]]]:
    """Per swept scenario, its first detection's latency at offsets 0, 1, ... (None: none)."""
    table: dict[str, dict[str, list[int | None]]] = {}
    for name, result in results.items():
        later: list[dict[str, Any]] = []
        for k in itertools.count(1):
            swept = sweeps.get(f"{name}+{k}")
            if swept is None:
                break
            later.append(swept)
        if not later:
            continue
        runs = [result, *later]
        firsts = [first_detection(r) for r in runs]
        if name.startswith(STEP_KINDS):
            table[name] = {"steps": [None if d is None else d["latency_steps"] for d in firsts]}
        else:
            table[name] = {"cycles": [None if d is None else cycles_latency(d) for d in firsts]}
    return table


if __name__ == "__main__":
    sys.exit(main())
