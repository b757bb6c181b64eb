"""The simulated-fault harness: the real daemon against the simulator, scenario by scenario.

    wormsim scenario FILE... [--out DIR] [--keep] [--state-dir DIR]

Each scenario (YAML; ``scenarios/`` has the shipped ones) runs ``wormsim --pty --lockstep`` and
``wormd`` (``loop.clock: lockstep``) as two processes over a pseudo-terminal, on a clock they
share (one control period per goal packet), so a run gives the same cycles on any machine. The
harness drives the daemon through its socket (``fault`` for step faults, then ``walk``), polls
``status``, and writes one JSON result per scenario into ``--out`` (default the current
directory). It prints one verdict line per scenario; exit status 0 when every scenario held its
expectations, 1 when one did not, 2 for a bad argument or scenario file.

A scenario::

    name: dead-middle
    seed: 0
    segments: 6
    course: {wall_width_mm: 250, friction: 0.5, narrowings: [[600, 900, 230]]}
    duration_s: 20                # of walking, on the shared clock
    gait: two-motion              # optional
    faults:                       # sim.faults records, each starting at one of:
      - {kind: dead, segment: 2, at_s: 6.0}              # a time on the shared clock,
      - {kind: weak, servo: 9, factor: 0.5, at_cycle: 300}   # a control cycle,
      - {kind: stuck, servo: 10, at_step: 10}            # or when gait step N begins;
      - {kind: intermittent, servo: 22, fraction: 0.3, at_s: 2.0, duration_s: 5.0}
    world:                        # optional: how the servos differ from the onboard model
      servo: {idle_current_ma: 80}                       # (sim.world; wormsim --world)
      servos: {5: {current_gain: 2.0, zero_offset_deg: 6}}
      reply_latency_s: 0.001
    expect:
      detected_segments: [2]      # in this order; [] for none
      detect_cycles_max: 3        # or detect_steps_max
      resume_s_max: 10
      speed_after_mm_per_s_min: 20
      immobile: false
      false_positives_max: 0
      speed_mm_per_s_min: 50      # over the whole run (a harmless fault)

A fault starts at a time (``at_s``, or ``at_cycle`` x the period) or at a gait step (``at_step``,
counted as ``status`` ``gait.step`` counts, 0 the first step), at most one of the three (none:
from the start), and lasts ``duration_s`` of the shared clock, or to the end. A run lasts
``duration_s``, and longer if need be, until every fault has come to pass and the speed after
the last resume can be measured (``SETTLE_S`` + ``AFTER_S``).

A result holds the detection latencies (cycles, seconds, steps) and the segments named, false
positives, the time from detection to walking again, the true speeds before and after, each
relearning run's kept gait against the references and (k <= 4) the optimum (``relearnings``),
every fault's resolved onset (``faults``), and whether each expectation held.
docs/harness.md describes the shared clock, how step faults reach the simulator, and how each
latency is counted.
"""

from __future__ import annotations

import functools
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

from controller.daemon.config import config_from_mapping, control_period_s
from controller.tools.wormctl import request_sync, wait_for_daemon
from learning.mdp import GaitMDP
from learning.optimum import optimum
from sim.faults import fault_from_dict
from sim.world import check_world, world_from_mapping
from wormcore.cliutil import EXIT_USAGE, OneLineParser
from wormcore.errors import ConfigError
from wormcore.params import RobotParams

SCENARIO_KEYS = {
    "name",
    "seed",
    "segments",
    "course",
    "duration_s",
    "gait",
    "faults",
    "expect",
    "relearn",
    "health",
    "refine",
    "stored_gaits",
    "world",
}
EXPECT_KEYS = {
    "detected_segments",
    "detect_cycles_max",
    "detect_steps_max",
    "resume_s_max",
    "speed_after_mm_per_s_min",
    "immobile",
    "false_positives_max",
    "speed_mm_per_s_min",
    "speed_end_mm_per_s_min",
    "refinements_min",
}
POLL_S = 0.1
#: The keys that say when a fault starts (at most one of them).
ONSET_KEYS = ("at_s", "at_cycle", "at_step")
#: The speed after walking on is measured from this long after the resume ...
SETTLE_S = 2.0
#: ... over this long, on the shared clock.
AFTER_S = 8.0
#: The speed at the end of a run (``speed_end_mm_per_s``) is measured over this last stretch.
END_S = 20.0
#: A step fault whose step has not come is waited for this much longer than the run would last.
STEP_WAIT_S = 120.0
STARTUP_S = 30.0


def load_scenario_file(path: Path) -> dict[str, Any]:
    """Read and check a scenario; a bad one is a ConfigError naming the key."""
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot read the scenario: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a scenario is a mapping of {', '.join(sorted(SCENARIO_KEYS))}")
    unknown = sorted(set(data) - SCENARIO_KEYS)
    if unknown:
        raise ConfigError(f"{path}: unknown scenario key {unknown[0]!r}")
    expect = data.get("expect") or {}
    if not isinstance(expect, dict) or set(expect) - EXPECT_KEYS:
        bad = sorted(set(expect) - EXPECT_KEYS) if isinstance(expect, dict) else [expect]
        raise ConfigError(f"{path}: unknown expect key {bad[0]!r}")
    data.setdefault("name", path.stem)
    data.setdefault("seed", 0)
    data.setdefault("segments", 6)
    data.setdefault("course", {})
    data.setdefault("duration_s", 20.0)
    data.setdefault("faults", [])
    if not isinstance(data["faults"], list):
        raise ConfigError(f"{path}: faults: expected a list of faults, got {data['faults']!r}")
    for i, fault in enumerate(data["faults"]):
        _check_fault(path, i, fault)
    if data.get("world") is not None:
        _check_world(path, data["world"], data["segments"])
    data["expect"] = expect
    return data


def _check_world(path: Path, world: object, segments: object) -> None:
    """A scenario's world is a sim.world mapping that fits its robot."""
    try:
        loaded = world_from_mapping(world, "world")
        if isinstance(segments, int) and not isinstance(segments, bool) and segments > 0:
            check_world(loaded, segments, range(1, 4 * segments + 1))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _check_fault(path: Path, i: int, fault: object) -> None:
    """A scenario fault is a sim.faults record with at_s, at_cycle or at_step (or none)."""
    where = f"{path}: faults[{i}]"
    if not isinstance(fault, dict):
        raise ConfigError(
            f"{where}: expected a mapping like {{kind: dead, servo: 3}}, got {fault!r}"
        )
    onsets = [key for key in ONSET_KEYS if key in fault]
    if len(onsets) > 1:
        raise ConfigError(
            f"{where}: give one of {', '.join(ONSET_KEYS)}, not {' and '.join(onsets)}"
        )
    for key, types, what in (
        ("at_cycle", (int, float), "a cycle number >= 0"),
        ("at_step", (int,), "a step number >= 0"),
    ):
        value = fault.get(key)
        if key in fault and (isinstance(value, bool) or not isinstance(value, types) or value < 0):
            raise ConfigError(f"{where}.{key}: expected {what}, got {value!r}")
    record = {k: v for k, v in fault.items() if k not in ("at_cycle", "at_step")}
    try:
        fault_from_dict(record, f"faults[{i}]")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def period_s(segments: int) -> float:
    """The control period (s) of a robot of ``segments`` segments by default: its run's clock."""

    return control_period_s(config_from_mapping({"robot": {"segments": segments}}))


def run_scenario(scenario: dict[str, Any], workdir: Path, state_dir: Path) -> dict[str, Any]:
    """Run one scenario; returns its result record."""

    workdir.mkdir(parents=True, exist_ok=True)
    segments = int(scenario["segments"])
    period = period_s(segments)
    faults = []  # to the simulator: those at a time
    step_faults = []  # to the daemon, which forwards them at their step (see the docstring)
    for fault in scenario["faults"]:
        record = dict(fault)
        if "at_step" in record:
            step_faults.append({"action": "inject", **record})
            continue
        if "at_cycle" in record:
            record["at_s"] = float(record.pop("at_cycle")) * period
        faults.append(record)
    faults_path = workdir / "faults.yaml"
    faults_path.write_text(yaml.safe_dump({"faults": faults}))
    control_path = workdir / "sim.sock"
    report_path = workdir / "positions.jsonl"
    course = scenario["course"]
    sim_cmd = [
        sys.executable, "-m", "sim.cli", "--pty", "--lockstep", f"{period:.9f}",
        "--segments", str(segments), "--seed", str(scenario["seed"]),
        "--faults", str(faults_path), "--report", str(report_path),
        "--control", str(control_path),
        "--wall-width-mm", str(course.get("wall_width_mm", 250.0)),
        "--friction", str(course.get("friction", 0.5)),
    ]  # fmt: skip
    for x0, x1, width in course.get("narrowings", []):
        sim_cmd += ["--narrowing", f"{x0}:{x1}:{width}"]
    if scenario.get("world") is not None:
        world_path = workdir / "world.yaml"
        world_path.write_text(yaml.safe_dump({"world": scenario["world"]}))
        sim_cmd += ["--world", str(world_path)]
    sim = subprocess.Popen(sim_cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    daemon: subprocess.Popen[bytes] | None = None
    polls: list[dict[str, Any]] = []
    try:
        assert sim.stdout is not None
        tty = sim.stdout.readline().decode().strip()
        if not tty.startswith("/dev/"):
            raise RuntimeError(f"wormsim did not start: {tty!r}")
        socket_path = workdir / "wormd.sock"
        config = {
            "robot": {"segments": segments},
            "bus": {"port": tty},
            "loop": {"clock": "lockstep"},
            "logging": {"format": "json"},
            "socket": {"path": str(socket_path)},
            "state_dir": str(state_dir),
            "relearn": scenario.get("relearn", {}),
            "health": scenario.get("health", {}),
            "refine": scenario.get("refine", {}),
            "sim": {"control_socket": str(control_path)},
        }
        config_path = workdir / "wormd.yaml"
        config_path.write_text(yaml.safe_dump(config))
        with (workdir / "wormd.log").open("wb") as log_file:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "controller.daemon.main", "--config", str(config_path)],
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
            wait_for_daemon(socket_path, daemon, STARTUP_S)
            # its socket answers before its first cycle: wait for that cycle, after which its
            # clock stands until the walk, so the walk begins on cycle 1 however fast this is
            started = time.monotonic()
            while request_sync(socket_path, "status")["result"]["loop"]["cycles"] < 1:
                if time.monotonic() - started > STARTUP_S:
                    raise RuntimeError("wormd ran no control cycle")
                time.sleep(0.01)
            for args in step_faults:
                reply = request_sync(socket_path, "fault", args)
                if not reply.get("ok"):
                    raise RuntimeError(f"step fault {args} refused: {reply.get('error')}")
            walk_args = {"gait": scenario["gait"]} if scenario.get("gait") else {}
            reply = request_sync(socket_path, "walk", walk_args)
            if not reply.get("ok"):
                raise RuntimeError(f"walk refused: {reply.get('error')}")
            duration = float(scenario["duration_s"])
            deadline = time.monotonic() + 20.0 * duration + 120.0  # a stuck run still ends
            while time.monotonic() < deadline:
                status = request_sync(socket_path, "status")["result"]
                polls.append(status)
                virtual = status["loop"]["cycles"] * period
                resumes = status.get("resumes") or []
                # every time fault comes to pass, however long the learning held the clock
                end = max(
                    [duration] + [f["at_s"] + SETTLE_S + AFTER_S for f in faults if "at_s" in f]
                )
                if resumes:  # walk on long enough to measure the speed after
                    end = max(end, resumes[-1]["at_s"] + SETTLE_S + AFTER_S)
                # and every step fault, while the robot can still walk to its step
                records = status.get("step_faults") or []
                for record in records:
                    if record.get("cycle") is not None:
                        end = max(end, record["cycle"] * period + SETTLE_S + AFTER_S)
                waiting = any(f["state"] == "pending" for f in records)
                if waiting and status["state"] != "immobile" and virtual < end + STEP_WAIT_S:
                    end = virtual + 1.0
                if virtual >= end and status["state"] != "relearning":
                    break
                time.sleep(POLL_S)
            final = request_sync(socket_path, "status")["result"]
            daemon.send_signal(signal.SIGTERM)
            daemon_status = daemon.wait(timeout=20)
    finally:
        for process in (daemon, sim):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    process.kill()
    positions = [json.loads(line) for line in report_path.read_text().splitlines() if line]
    return summarise(scenario, final, positions, period, daemon_status)


def _speed_between(positions: list[dict[str, Any]], t0_s: float, t1_s: float) -> float:
    """The true mean speed (mm/s) from ``t0_s`` to ``t1_s`` on the shared clock."""
    return (_x_at(positions, t1_s) - _x_at(positions, t0_s)) / max(t1_s - t0_s, 1e-9)


def _x_at(positions: list[dict[str, Any]], t_s: float) -> float:
    before = [p for p in positions if p["t_s"] <= t_s]
    return before[-1]["x_mm"] if before else (positions[0]["x_mm"] if positions else 0.0)


def summarise(
    scenario: dict[str, Any],
    final: dict[str, Any],
    positions: list[dict[str, Any]],
    period: float,
    daemon_status: int,
) -> dict[str, Any]:
    faults = scenario["faults"]
    onsets = fault_onsets(faults, final, period)
    resolved = [o for o in onsets if o is not None]

    def segment_of(fault: dict[str, Any]) -> int | None:
        if "segment" in fault:
            return int(fault["segment"])
        if "servo" in fault:
            return (int(fault["servo"]) - 1) // 4
        return None

    # the segments a fault took effect on (a step fault whose step never came: none)
    faulted = {
        k
        for f, o in zip(faults, onsets, strict=True)
        if o is not None and (k := segment_of(f)) is not None
    }
    failures = final.get("failures") or []
    step_ends = final.get("step_end_cycles") or []
    resumes = final.get("resumes") or []
    first_onset = min(resolved) if resolved else None

    detections = []
    for failure in failures:
        at_s = failure["cycle"] * period
        # the onset of the fault put on that segment (else the latest one before the verdict)
        own = [
            (o, "at_step" in f)
            for f, o in zip(faults, onsets, strict=True)
            if o is not None and segment_of(f) == failure["segment"]
        ]
        earlier = [o for o in resolved if o <= at_s + 1e-9]
        first_own = min(own) if own else None  # (onset, at a step) of the earliest
        onset = first_own[0] if first_own else (max(earlier) if earlier else first_onset)
        # a verdict before its segment's fault began cannot be of that fault
        early = first_own is not None and failure["cycle"] < round(first_own[0] / period)
        # a step fault starts as a step begins, in the cycle the step before it ended: that
        # step is not one the detection took
        at_boundary = first_own is not None and first_own[1]
        # when the fault first showed on the line, as the simulator reported it (the reads of
        # daemon cycle c see the simulator at c periods, one per goal packet)
        shows = SHOWS.get(failure["kind"])
        servos = set(failure.get("servos") or ())
        shown_s = next(
            (
                p["t_s"]
                for p in positions
                if shows is not None
                and (onset is None or p["t_s"] >= onset - 1e-9)
                and servos & set(p.get(shows, ()))
            ),
            None,
        )
        shown_cycle = None if shown_s is None else round(shown_s / period)
        detections.append(
            {
                "shown_cycle": shown_cycle,
                "latency_from_shown_cycles": None
                if shown_cycle is None
                else failure["cycle"] - shown_cycle,
                "segment": failure["segment"],
                "early": early,
                "kind": failure["kind"],
                "reason": failure["reason"],
                "cycle": failure["cycle"],
                "latency_cycles": None
                if onset is None
                else failure["cycle"] - round(onset / period),
                "latency_s": None if onset is None else at_s - onset,
                "step": failure["step"],
                # gait steps that ended between the fault's onset and the verdict
                "latency_steps": None
                if onset is None
                else sum(
                    1
                    for c in step_ends
                    if (c > round(onset / period) if at_boundary else onset / period <= c)
                    and c <= failure["cycle"]
                ),
            }
        )
    resume_s = None
    resume_cycles = None
    if failures and resumes:
        last_failure_cycle = failures[-1]["cycle"]
        after = [r for r in resumes if r["cycle"] >= last_failure_cycle]
        if after:
            # with a stored gait the resume is a matter of cycles on the shared clock; when a
            # gait was learned, the learning's wall time (on the shared clock a relearning run
            # takes a fixed time, controller.daemon.relearn.LOCKSTEP_LEARN_S)
            resume_cycles = after[0]["cycle"] - last_failure_cycle
            if after[0].get("learn_wall_s") is not None:
                resume_s = float(after[0]["learn_wall_s"])
            else:
                resume_s = resume_cycles * period
    # fixed windows on the shared clock, not the last cycle the harness happened to see
    last_s = positions[-1]["t_s"] if positions else 0.0
    end_s = min(last_s, float(scenario["duration_s"]))
    if first_onset is not None and first_onset < end_s:
        start_s = min(2.0, first_onset / 2)
        before = (_x_at(positions, first_onset) - _x_at(positions, start_s)) / max(
            first_onset - start_s, 1e-9
        )
    else:
        before = (_x_at(positions, end_s) - _x_at(positions, 2.0)) / max(end_s - 2.0, 1e-9)
    after_speed = None
    if resumes:
        resumed_s = resumes[-1]["at_s"] + SETTLE_S  # settle into the new gait first
        if resumed_s + AFTER_S <= last_s + 1e-9:
            after_speed = (
                _x_at(positions, resumed_s + AFTER_S) - _x_at(positions, resumed_s)
            ) / AFTER_S
    working = final.get("working_segments") or []
    result = {
        "scenario": scenario["name"],
        "state": final["state"],
        "reason": final.get("reason"),
        "faults": [
            {
                **f,
                "onset_cycle": None if o is None else round(o / period),
                "onset_s": o,
                "until_s": None if o is None or "duration_s" not in f else o + f["duration_s"],
            }
            | (
                {}
                if "at_step" not in f
                else {  # as the daemon saw it, and the simulator's clock when it went in
                    "state": (r or {}).get("state", "not given to the daemon"),
                    "error": (r or {}).get("error"),
                    "sim_at_s": (r or {}).get("sim_at_s"),
                }
            )
            for f, o, r in zip(faults, onsets, step_fault_records(faults, final), strict=True)
        ],
        "working_segments": working,
        "detections": detections,
        "segments_named": [d["segment"] for d in detections],
        "faulted_segments": sorted(faulted),
        "expected_segments": scenario["expect"].get("detected_segments"),
        "false_positives": sum(1 for d in detections if d["segment"] not in faulted or d["early"]),
        "resume_s": resume_s,
        "resume_cycles": resume_cycles,
        "resumes": resumes,
        "kept": resumes[-1]["kept"] if resumes else None,
        "relearnings": relearnings(scenario, failures, resumes),
        "speed_before_mm_per_s": before,
        "speed_after_mm_per_s": after_speed,
        "speed_overall_mm_per_s": (_x_at(positions, end_s) - _x_at(positions, 2.0))
        / max(end_s - 2.0, 1e-9),
        "speed_end_mm_per_s": _speed_between(positions, end_s - END_S, end_s)
        if end_s - END_S >= (resumes[-1]["at_s"] if resumes else 0.0)
        else None,
        "refinements": [
            {k: v for k, v in r.items() if k != "steps_deg"} for r in final.get("refinements") or []
        ],
        "refinement": final.get("refinement"),
        "cycles": final["loop"]["cycles"],
        "period_s": period,
        "daemon_exit_status": daemon_status,
    }
    result["failed_expectations"] = check(scenario["expect"], result)
    result["passed"] = not result["failed_expectations"]
    return result


def expected_segments(result: dict[str, Any]) -> list[int]:
    """The segments a run's scenario expects verdicts on: ``detected_segments``, or where it
    does not say, the segments a fault was put on."""
    expected = result.get("expected_segments")
    return list(result.get("faulted_segments") or [] if expected is None else expected)


def detection_latency_field(detection: dict[str, Any]) -> str:
    """The latency in cycles a detection is judged by: from when its fault showed on the line,
    where that is known (a stuck or overheating servo), else from the fault's onset."""
    if detection["latency_from_shown_cycles"] is None:
        return "latency_cycles"
    return "latency_from_shown_cycles"


#: Failure kinds (``controller.robot.health``) timed also from when the fault showed: the key of the
#: simulator's report that says so (see ``SimRobot.faults_showing``).
SHOWS = {"overheated": "cut_out", "stuck": "stuck_away"}


def step_fault_records(
    faults: Sequence[dict[str, Any]], final: dict[str, Any]
) -> list[dict[str, Any] | None]:
    """For each step fault, the daemon's record of it (``status`` ``step_faults``, in the order
    the harness gave them); None for a fault at a time."""
    records = iter(final.get("step_faults") or [])
    return [next(records, None) if "at_step" in fault else None for fault in faults]


def fault_onsets(
    faults: Sequence[dict[str, Any]], final: dict[str, Any], period: float
) -> list[float | None]:
    """Each fault's onset on the shared clock (s); a step fault's is the cycle its step began
    in, as the daemon recorded it; None for one that never took effect."""
    onsets: list[float | None] = []
    for fault, record in zip(faults, step_fault_records(faults, final), strict=True):
        if "at_step" in fault:
            if (
                record is not None
                and record.get("at_step") == fault["at_step"]
                and record.get("state") == "injected"
                and record.get("cycle") is not None
            ):
                onsets.append(float(record["cycle"]) * period)
            else:
                onsets.append(None)
        elif "at_cycle" in fault:
            onsets.append(float(fault["at_cycle"]) * period)
        else:
            onsets.append(float(fault.get("at_s", 0.0)))
    return onsets


@functools.cache
def optimum_mm_per_step(segments: int, working: tuple[int, ...]) -> float:
    """The exact optimum's model speed over ``working`` (computable up to four segments)."""

    return optimum(GaitMDP(RobotParams(n_segments=segments), working)).mm_per_step


#: The exact optimum is computed for relearnings over at most this many working segments.
OPTIMUM_MAX_WORKING = 4


def relearnings(
    scenario: dict[str, Any],
    failures: Sequence[dict[str, Any]],
    resumes: Sequence[dict[str, Any]],
    optimum: Callable[[int, tuple[int, ...]], float] | None = None,
) -> list[dict[str, Any]]:
    """Each relearning run that resumed the walk: what it kept, and the learner's own gait's
    model speed apart from the kept gait's, against the exact optimum (up to
    ``OPTIMUM_MAX_WORKING`` working segments) and against the better reference gait. A learner
    that walks backward then shows, whatever the kept gait does. ``optimum``: (segments,
    working) -> mm per step, by default ``optimum_mm_per_step``."""
    optimum = optimum or optimum_mm_per_step
    runs = []
    for resume in resumes:
        if resume.get("learned_mm_per_step") is None:
            continue  # a stored gait: nothing was learned
        working = tuple(resume["working_segments"])
        learned = float(resume["learned_mm_per_step"])
        kept = float(resume["kept_mm_per_step"])
        best_reference = max(resume["references_mm_per_step"].values())
        best = (
            optimum(int(scenario["segments"]), working)
            if len(working) <= OPTIMUM_MAX_WORKING
            else None
        )
        failed_before = [f["cycle"] for f in failures if f["cycle"] <= resume["cycle"]]
        runs.append(
            {
                "working_segments": list(working),
                "kept": resume["kept"],
                "reference": resume.get("reference"),
                "learned_mm_per_step": learned,
                "kept_mm_per_step": kept,
                "best_reference_mm_per_step": best_reference,
                "optimum_mm_per_step": best,
                "learned_vs_optimum": None if best is None else learned / best,
                "kept_vs_optimum": None if best is None else kept / best,
                "learned_vs_best_reference": learned / best_reference,
                "kept_vs_best_reference": kept / best_reference,
                "learner_beat_reference": learned > best_reference,
                "learn_wall_s": resume.get("learn_wall_s"),
                "resume_cycles": resume["cycle"] - max(failed_before) if failed_before else None,
            }
        )
    return runs


def check(expect: dict[str, Any], result: dict[str, Any]) -> list[str]:
    """The expectations that did not hold, each as a sentence."""
    failed = []
    detections = result["detections"]
    for i, fault in enumerate(result.get("faults") or []):
        if fault["onset_s"] is None:
            failed.append(
                f"faults[{i}] ({fault['kind']} at step {fault.get('at_step')}) never took effect"
            )
    if "detected_segments" in expect and result["segments_named"] != list(
        expect["detected_segments"]
    ):
        failed.append(
            f"detected segments {result['segments_named']}, expected {expect['detected_segments']}"
        )
    for key in ("detect_cycles_max", "detect_steps_max"):
        if key not in expect:
            continue
        limit = expect[key]
        # a fault no verdict named has no latency to hold to the limit: it fails it
        missed = sorted(set(expected_segments(result)) - set(result["segments_named"]))
        for segment in missed:
            failed.append(f"segment {segment} not detected: no latency within {key} {limit}")
        if not detections and not missed:
            failed.append(f"no detection: no latency within {key} {limit}")
        for d in detections:
            field = detection_latency_field(d) if key == "detect_cycles_max" else "latency_steps"
            if d[field] is None:
                failed.append(f"segment {d['segment']}: {field} unknown, {key} {limit} not shown")
            elif d[field] > limit:
                failed.append(f"segment {d['segment']}: {field} {d[field]} > {limit}")
    if "resume_s_max" in expect and (
        result["resume_s"] is None or result["resume_s"] > expect["resume_s_max"]
    ):
        failed.append(f"resume_s {result['resume_s']} > {expect['resume_s_max']}")
    if "refinements_min" in expect and len(result["refinements"]) < expect["refinements_min"]:
        failed.append(
            f"{len(result['refinements'])} gait switches by refinement, expected at least "
            f"{expect['refinements_min']}"
        )
    if "speed_end_mm_per_s_min" in expect and (
        result["speed_end_mm_per_s"] is None
        or result["speed_end_mm_per_s"] < expect["speed_end_mm_per_s_min"]
    ):
        failed.append(
            f"speed at the end {result['speed_end_mm_per_s']} < {expect['speed_end_mm_per_s_min']}"
        )
    if "speed_after_mm_per_s_min" in expect and (
        result["speed_after_mm_per_s"] is None
        or result["speed_after_mm_per_s"] < expect["speed_after_mm_per_s_min"]
    ):
        failed.append(
            f"speed after {result['speed_after_mm_per_s']} < {expect['speed_after_mm_per_s_min']}"
        )
    if "speed_mm_per_s_min" in expect and (
        result["speed_overall_mm_per_s"] < expect["speed_mm_per_s_min"]
    ):
        failed.append(
            f"speed {result['speed_overall_mm_per_s']:.1f} < {expect['speed_mm_per_s_min']}"
        )
    if "immobile" in expect and (result["state"] == "immobile") != bool(expect["immobile"]):
        failed.append(f"state {result['state']}, immobile expected: {expect['immobile']}")
    if result["false_positives"] > expect.get("false_positives_max", 0):
        failed.append(f"{result['false_positives']} false positives")
    if result["daemon_exit_status"] != 0:
        failed.append(f"wormd exited with status {result['daemon_exit_status']}")
    return failed


def main(argv: Sequence[str] | None = None) -> int:

    parser = OneLineParser(prog="wormsim scenario", description="Run fault scenarios.")
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE")
    parser.add_argument("--out", type=Path, default=Path("."), help="where results go")
    parser.add_argument("--keep", action="store_true", help="keep each run's directory")
    parser.add_argument(
        "--state-dir", type=Path, help="a state directory shared by the runs (stored gaits)"
    )
    args = parser.parse_args(argv)
    try:
        scenarios = [load_scenario_file(path) for path in args.files]
    except ConfigError as exc:
        print(f"wormsim scenario: {exc}", file=sys.stderr)
        return EXIT_USAGE
    args.out.mkdir(parents=True, exist_ok=True)
    failures = 0
    for scenario in scenarios:
        workdir = Path(tempfile.mkdtemp(prefix="wsc", dir="/tmp"))
        state_dir = args.state_dir or (workdir / "state")
        try:
            result = run_scenario(scenario, workdir, state_dir)
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            result = {"scenario": scenario["name"], "passed": False, "error": str(exc)}
        (args.out / f"{scenario['name']}.json").write_text(json.dumps(result, indent=1))
        failures += not result["passed"]
        verdict = (
            "ok"
            if result["passed"]
            else "FAILED: "
            + "; ".join(result.get("failed_expectations") or [result.get("error", "?")])
        )
        print(f"{scenario['name']}: {verdict}", flush=True)
        if not args.keep and result["passed"]:
            shutil.rmtree(workdir, ignore_errors=True)
        elif not result["passed"]:
            print(f"  its files: {workdir}", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
