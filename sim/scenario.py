"""The simulated-fault harness: the real daemon against the simulator, scenario by scenario.

    wormsim scenario FILE... [--out DIR] [--keep]

Each scenario (YAML, ``scenarios/`` has the shipped ones) runs ``wormsim --pty --lockstep`` and
``wormd`` as two processes over the pseudo-terminal, with ``loop.clock: lockstep``: the simulator's
clock advances one control period at each goal packet, and the daemon's time is its cycle count
times that period, so both agree on the time and a run gives the same cycles on any machine
(wall time enters only through the learning worker, reported apart). The harness drives the
daemon through its socket (``walk``), polls ``status``, and writes one JSON result per scenario
(``--out``, default the current directory): detection latency in cycles and seconds, the segment
named, the time from detection to walking again, the true speed before and after (from the
simulator's position report), the relearned gait's model speed as a fraction of the exact
optimum where that is computable (k <= 4), false positives, and whether the expectations held.

A scenario::

    name: dead-middle
    seed: 0
    segments: 6
    course: {wall_width_mm: 250, friction: 0.5, narrowings: [[600, 900, 230]]}
    duration_s: 20                # of walking, on the shared clock
    gait: two-motion              # optional
    faults:                       # sim.faults records; at_s on the shared clock, or at_cycle
      - {kind: dead, segment: 2, at_s: 6.0}
    expect:
      detected_segments: [2]      # in this order; [] for none
      detect_cycles_max: 3        # or detect_steps_max
      resume_s_max: 10
      speed_after_mm_per_s_min: 20
      immobile: false
      false_positives_max: 0
      speed_mm_per_s_min: 50      # over the whole run (a harmless fault)

Faults take effect at a time (``at_s`` or ``at_cycle``), not at a gait step: the simulator cannot
see steps and an injection through the socket would depend on how fast the harness polls.
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from controller.errors import ConfigError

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
    "stored_gaits",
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
}
POLL_S = 0.1
#: The speed after walking on is measured from this long after the resume ...
SETTLE_S = 2.0
#: ... over this long, on the shared clock.
AFTER_S = 8.0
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
    data["expect"] = expect
    return data


def _period_s(segments: int) -> float:
    from controller.config import config_from_mapping, control_period_s  # noqa: PLC0415

    return control_period_s(config_from_mapping({"robot": {"segments": segments}}))


def run_scenario(scenario: dict[str, Any], workdir: Path, state_dir: Path) -> dict[str, Any]:
    """Run one scenario; returns its result record."""
    from controller.wormctl import request_sync, wait_for_daemon  # noqa: PLC0415

    workdir.mkdir(parents=True, exist_ok=True)
    segments = int(scenario["segments"])
    period = _period_s(segments)
    faults = []
    for fault in scenario["faults"]:
        record = dict(fault)
        if "at_cycle" in record:
            record["at_s"] = float(record.pop("at_cycle")) * period
        faults.append(record)
    faults_path = workdir / "faults.yaml"
    faults_path.write_text(yaml.safe_dump({"faults": faults}))
    report_path = workdir / "positions.jsonl"
    course = scenario["course"]
    sim_cmd = [
        sys.executable, "-m", "sim.cli", "--pty", "--lockstep", f"{period:.9f}",
        "--segments", str(segments), "--seed", str(scenario["seed"]),
        "--faults", str(faults_path), "--report", str(report_path),
        "--wall-width-mm", str(course.get("wall_width_mm", 250.0)),
        "--friction", str(course.get("friction", 0.5)),
    ]  # fmt: skip
    for x0, x1, width in course.get("narrowings", []):
        sim_cmd += ["--narrowing", f"{x0}:{x1}:{width}"]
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
        }
        config_path = workdir / "wormd.yaml"
        config_path.write_text(yaml.safe_dump(config))
        with (workdir / "wormd.log").open("wb") as log_file:
            daemon = subprocess.Popen(
                [sys.executable, "-m", "controller.daemon", "--config", str(config_path)],
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
            wait_for_daemon(socket_path, daemon, STARTUP_S)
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
                end = duration
                if resumes:  # walk on long enough to measure the speed after
                    end = max(end, resumes[-1]["at_s"] + SETTLE_S + AFTER_S)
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


def _x_at(positions: list[dict[str, float]], t_s: float) -> float:
    before = [p for p in positions if p["t_s"] <= t_s]
    return before[-1]["x_mm"] if before else (positions[0]["x_mm"] if positions else 0.0)


def summarise(
    scenario: dict[str, Any],
    final: dict[str, Any],
    positions: list[dict[str, float]],
    period: float,
    daemon_status: int,
) -> dict[str, Any]:
    faults = scenario["faults"]
    onsets = [
        float(f["at_cycle"]) * period if "at_cycle" in f else float(f.get("at_s", 0.0))
        for f in faults
    ]
    faulted = {
        int(f["segment"]) if "segment" in f else (int(f["servo"]) - 1) // 4
        for f in faults
        if "segment" in f or "servo" in f
    }
    failures = final.get("failures") or []
    step_ends = final.get("step_end_cycles") or []
    resumes = final.get("resumes") or []
    first_onset = min(onsets) if onsets else None

    def segment_of(fault: dict[str, Any]) -> int | None:
        if "segment" in fault:
            return int(fault["segment"])
        if "servo" in fault:
            return (int(fault["servo"]) - 1) // 4
        return None

    detections = []
    for failure in failures:
        at_s = failure["cycle"] * period
        # the onset of the fault put on that segment (else the latest one before the verdict)
        own = [
            o for f, o in zip(faults, onsets, strict=True) if segment_of(f) == failure["segment"]
        ]
        earlier = [o for o in onsets if o <= at_s + 1e-9]
        onset = min(own) if own else (max(earlier) if earlier else first_onset)
        detections.append(
            {
                "segment": failure["segment"],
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
                else sum(1 for c in step_ends if onset / period <= c <= failure["cycle"]),
            }
        )
    learning = final.get("learning") or {}
    resume_s = None
    resume_cycles = None
    if failures and resumes:
        last_failure_cycle = failures[-1]["cycle"]
        after = [r for r in resumes if r["cycle"] >= last_failure_cycle]
        if after:
            # with a stored gait the resume is a matter of cycles on the shared clock; when a
            # gait was learned, the learning's wall time (the loop holds, cycling on meanwhile)
            resume_cycles = after[0]["cycle"] - last_failure_cycle
            if after[0]["source"] == "learned":
                resume_s = float(learning.get("elapsed_s") or 0.0)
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
    fraction = None
    if learning.get("mm_per_step") is not None and 3 <= len(working) <= 4:
        fraction = learning["mm_per_step"] / optimum_mm_per_step(scenario["segments"], working)
    result = {
        "scenario": scenario["name"],
        "state": final["state"],
        "reason": final.get("reason"),
        "working_segments": working,
        "detections": detections,
        "segments_named": [d["segment"] for d in detections],
        "false_positives": sum(1 for d in detections if d["segment"] not in faulted),
        "resume_s": resume_s,
        "resume_cycles": resume_cycles,
        "learn_wall_s": learning.get("elapsed_s"),
        "learned_source": learning.get("source"),
        "learned_mm_per_step": learning.get("mm_per_step"),
        "fraction_of_optimum": fraction,
        "speed_before_mm_per_s": before,
        "speed_after_mm_per_s": after_speed,
        "speed_overall_mm_per_s": (_x_at(positions, end_s) - _x_at(positions, 2.0))
        / max(end_s - 2.0, 1e-9),
        "cycles": final["loop"]["cycles"],
        "period_s": period,
        "daemon_exit_status": daemon_status,
    }
    result["failed_expectations"] = check(scenario["expect"], result)
    result["passed"] = not result["failed_expectations"]
    return result


def optimum_mm_per_step(segments: int, working: Sequence[int]) -> float:
    from learning.mdp import GaitMDP  # noqa: PLC0415
    from learning.optimum import optimum  # noqa: PLC0415
    from sim.params import RobotParams  # noqa: PLC0415

    return optimum(GaitMDP(RobotParams(n_segments=segments), tuple(working))).mm_per_step


def check(expect: dict[str, Any], result: dict[str, Any]) -> list[str]:
    """The expectations that did not hold, each as a sentence."""
    failed = []
    detections = result["detections"]
    if "detected_segments" in expect and result["segments_named"] != list(
        expect["detected_segments"]
    ):
        failed.append(
            f"detected segments {result['segments_named']}, expected {expect['detected_segments']}"
        )
    for key, field in (
        ("detect_cycles_max", "latency_cycles"),
        ("detect_steps_max", "latency_steps"),
    ):
        if key in expect and detections:
            worst = max(d[field] or 0 for d in detections)
            if worst > expect[key]:
                failed.append(f"{field} {worst} > {expect[key]}")
    if "resume_s_max" in expect and (
        result["resume_s"] is None or result["resume_s"] > expect["resume_s_max"]
    ):
        failed.append(f"resume_s {result['resume_s']} > {expect['resume_s_max']}")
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
    from controller.cliutil import EXIT_USAGE, OneLineParser  # noqa: PLC0415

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
