"""The simulated-fault harness: the real daemon against the simulator, scenario by scenario.

    wormsim scenario FILE... [--out DIR] [--keep] [--state-dir DIR]

Each scenario (YAML; ``scenarios/`` has the shipped ones) runs ``wormsim --pty --lockstep`` and
``wormd`` (``loop.clock: lockstep``) as two processes over a pseudo-terminal, on a clock they
share (one control period per goal packet), so a run gives the same cycles on any machine. The
harness commissions the robot through the daemon's socket (``commission``, ``scan``,
``selftest``, ``commission --done``, with the profile of its kind of robot, calibrated once per
harness run by ``calibrate zero`` and ``calibrate press`` in a run of its own: ``ProfileCache``),
then drives it (``fault`` for step faults, then ``walk``), polls ``status``, and writes one JSON
result per scenario into ``--out`` (default the current directory). It prints one verdict line
per scenario; exit status 0 when every scenario held its expectations, 1 when one did not, 2 for
a bad argument or scenario file.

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
    commission: true              # optional: commissioned before the walk (false: not)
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
every fault's resolved onset (``faults``), the commissioning (``commissioning``: the scan, the
self-test, the profile), and whether each expectation held. Commissioning moves the
simulator's clock and not the daemon's: faults at a time go into the simulator at the end of it,
and its report is moved back by it, so every time in a result counts from the walk's start.
docs/harness.md describes the shared clock, commissioning, how step faults reach the
simulator, and how each latency is counted.
"""

from __future__ import annotations

import asyncio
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
from controller.robot.profile import PROFILE_NAME
from controller.tools.wormctl import request_sync, wait_for_daemon
from learning.mdp import GaitMDP
from learning.optimum import optimum
from sim.control import SimControlClient, SimControlError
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
    "commission",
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
#: How long the harness waits for a commissioning command's answer (a calibration takes
#: seconds here: its goal packets are the simulator's clock).
COMMISSION_TIMEOUT_S = 300.0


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
    data.setdefault("commission", True)
    if not isinstance(data["commission"], bool):
        raise ConfigError(f"{path}: commission: expected true or false, got {data['commission']!r}")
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


def robot_key(scenario: dict[str, Any]) -> str:
    """What makes one scenario's robot another's for its calibration: its segments, its course
    (as the simulator is given it) and its world. Not the seed: it seeds only the random effects
    of faults, and no fault is in effect while a robot is commissioned."""
    course = scenario.get("course") or {}
    return json.dumps(
        {
            "segments": int(scenario["segments"]),
            "wall_width_mm": float(course.get("wall_width_mm", 250.0)),
            "friction": float(course.get("friction", 0.5)),
            "narrowings": [[float(v) for v in n] for n in course.get("narrowings", [])],
            "world": scenario.get("world") or {},
        },
        sort_keys=True,
    )


class ProfileCache:
    """The profiles calibrated in one harness run, one per distinct robot (:func:`robot_key`):
    each entry is the profile file's text, the scenario whose run had it made, and what the
    calibration found."""

    def __init__(self) -> None:
        self._entries: dict[str, dict[str, Any]] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: str) -> dict[str, Any] | None:
        return self._entries.get(key)

    def put(self, key: str, entry: dict[str, Any]) -> None:
        self._entries[key] = entry


def _sim_request(control_path: Path, cmd: str, **fields: Any) -> dict[str, Any]:
    """One request to the simulator's control socket (``sim.control``); its result."""

    async def ask() -> dict[str, Any]:
        client = SimControlClient(control_path, timeout_s=10.0)
        try:
            return await client.request(cmd, **fields)
        finally:
            await client.close()

    try:
        return asyncio.run(ask())
    except SimControlError as exc:
        raise RuntimeError(f"the simulator's control socket, {cmd}: {exc}") from None


def _command(socket_path: Path, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
    """A daemon command that must be answered ok (a commissioning job: seconds); its result."""
    reply = request_sync(socket_path, cmd, args, timeout_s=COMMISSION_TIMEOUT_S)
    if not reply.get("ok"):
        what = " ".join([cmd, *(str(v) for v in (args or {}).values())])
        raise RuntimeError(f"{what} refused: {(reply.get('error') or {}).get('message')}")
    result: dict[str, Any] = reply["result"]
    return result


def _without_text(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if k not in ("text", "profile")}


def commission(socket_path: Path, control_path: Path, *, calibrate: bool) -> dict[str, Any]:
    """Commission the daemon's robot through its socket, as a person does with wormctl:
    ``commission``, ``scan``, with ``calibrate`` ``calibrate zero`` stage ``limp``, the
    simulator's hands straightening the limp links (``straighten`` on its control socket),
    ``calibrate zero`` and ``calibrate press``, then ``selftest`` and ``commission --done``.
    Without ``calibrate`` the profile must be in the state directory already. Returns what
    they found (a refusal is a RuntimeError naming the command)."""
    started = time.monotonic()
    _command(socket_path, "commission", {"action": "enter"})
    scan = _command(socket_path, "scan")
    record: dict[str, Any] = {
        "calibrated": calibrate,
        "scan_found_all": scan["found_all"],
        "scan_missing": scan["missing"],
        "scan_unexpected": scan["unexpected"],
    }
    if calibrate:
        _command(socket_path, "calibrate", {"what": "zero", "stage": "limp"})
        record["straightened"] = _sim_request(control_path, "straighten")["placed"]
        zero = _command(socket_path, "calibrate", {"what": "zero"})
        press = _command(socket_path, "calibrate", {"what": "press"})
        record["calibration"] = {"zero": _without_text(zero), "press": _without_text(press)}
    selftest = _command(socket_path, "selftest")
    record["selftest_passed"] = bool(selftest["passed"])
    record["selftest_failed"] = selftest["failed"]
    record["state"] = _command(socket_path, "commission", {"action": "done"})["state"]
    record["wall_s"] = round(time.monotonic() - started, 2)
    return record


def _install_profile(state_dir: Path, text: str) -> None:
    """The cached profile into ``state_dir``, as the daemon writes it (whole, mode 0640)."""
    state_dir.mkdir(parents=True, exist_ok=True)
    target = state_dir / PROFILE_NAME
    partial = target.with_name(f".{PROFILE_NAME}.harness")
    partial.write_text(text, encoding="utf-8")
    partial.chmod(0o640)
    partial.replace(target)


class _Run:
    """``wormsim --pty --lockstep`` and ``wormd`` on its terminal, as a scenario runs them."""

    def __init__(
        self,
        scenario: dict[str, Any],
        workdir: Path,
        state_dir: Path,
        *,
        faults_path: Path | None = None,
        report_path: Path | None = None,
    ) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        segments = int(scenario["segments"])
        self.period = period_s(segments)
        self.control_path = workdir / "sim.sock"
        self.socket_path = workdir / "wormd.sock"
        course = scenario["course"]
        sim_cmd = [
            sys.executable, "-m", "sim.cli", "--pty", "--lockstep", f"{self.period:.9f}",
            "--segments", str(segments), "--seed", str(scenario["seed"]),
            "--control", str(self.control_path),
            "--wall-width-mm", str(course.get("wall_width_mm", 250.0)),
            "--friction", str(course.get("friction", 0.5)),
        ]  # fmt: skip
        if faults_path is not None:
            sim_cmd += ["--faults", str(faults_path)]
        if report_path is not None:
            sim_cmd += ["--report", str(report_path)]
        for x0, x1, width in course.get("narrowings", []):
            sim_cmd += ["--narrowing", f"{x0}:{x1}:{width}"]
        if scenario.get("world") is not None:
            world_path = workdir / "world.yaml"
            world_path.write_text(yaml.safe_dump({"world": scenario["world"]}))
            sim_cmd += ["--world", str(world_path)]
        self.sim = subprocess.Popen(sim_cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        self.daemon: subprocess.Popen[bytes] | None = None
        try:
            assert self.sim.stdout is not None
            tty = self.sim.stdout.readline().decode().strip()
            if not tty.startswith("/dev/"):
                raise RuntimeError(f"wormsim did not start: {tty!r}")
            config = {
                "robot": {"segments": segments},
                "bus": {"port": tty},
                "loop": {"clock": "lockstep"},
                "logging": {"format": "json"},
                "socket": {"path": str(self.socket_path)},
                "state_dir": str(state_dir),
                "relearn": scenario.get("relearn", {}),
                "health": scenario.get("health", {}),
                "refine": scenario.get("refine", {}),
                "sim": {"control_socket": str(self.control_path)},
            }
            config_path = workdir / "wormd.yaml"
            config_path.write_text(yaml.safe_dump(config))
            with (workdir / "wormd.log").open("wb") as log_file:
                self.daemon = subprocess.Popen(
                    [sys.executable, "-m", "controller.daemon.main", "--config", str(config_path)],
                    stdout=log_file,
                    stderr=subprocess.STDOUT,
                )
            wait_for_daemon(self.socket_path, self.daemon, STARTUP_S)
            # its socket answers before its first cycle: wait for that cycle, after which its
            # clock stands until the walk, so the walk begins on cycle 1 however fast this is
            started = time.monotonic()
            while self.cycles() < 1:
                if time.monotonic() - started > STARTUP_S:
                    raise RuntimeError("wormd ran no control cycle")
                time.sleep(0.01)
        except BaseException:
            self.close()
            raise

    def cycles(self) -> int:
        cycles: int = request_sync(self.socket_path, "status")["result"]["loop"]["cycles"]
        return cycles

    def stop_daemon(self) -> int:
        """SIGTERM to the daemon (its safe stop); its exit status."""
        assert self.daemon is not None
        self.daemon.send_signal(signal.SIGTERM)
        return self.daemon.wait(timeout=20)

    def close(self) -> None:
        for process in (self.daemon, self.sim):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    process.kill()


def calibrate_robot(scenario: dict[str, Any], workdir: Path) -> dict[str, Any]:
    """A calibration run of ``scenario``'s robot (its own simulator and daemon, no fault):
    commissioned with the calibrations; the profile's text and what was found (a ProfileCache
    entry)."""
    state_dir = workdir / "state"
    run = _Run(scenario, workdir, state_dir)
    try:
        record = commission(run.socket_path, run.control_path, calibrate=True)
        text = (state_dir / PROFILE_NAME).read_text(encoding="utf-8")
        run.stop_daemon()
    finally:
        run.close()
    return {"profile_text": text, "calibrated_for": scenario["name"], "record": record}


def run_scenario(
    scenario: dict[str, Any],
    workdir: Path,
    state_dir: Path,
    profiles: ProfileCache | None = None,
) -> dict[str, Any]:
    """Run one scenario; returns its result record.

    Unless the scenario says ``commission: false``, its robot is commissioned before it walks
    (docs/harness.md): the profile of its kind of robot comes from ``profiles`` or, the first
    time, from a calibration run (then kept in ``profiles``), and is put into ``state_dir``
    before the daemon starts; the daemon then goes through ``commission``, ``scan``,
    ``selftest`` and ``commission --done``, and the faults at a time go in through the
    simulator's control socket, on the walk's clock."""

    workdir.mkdir(parents=True, exist_ok=True)
    segments = int(scenario["segments"])
    period = period_s(segments)
    commissioned = scenario.get("commission", True)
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
    faults_path = None
    profile: dict[str, Any] | None = None
    cached = False
    if commissioned:
        key = robot_key(scenario)
        profile = None if profiles is None else profiles.get(key)
        cached = profile is not None
        if profile is None:
            profile = calibrate_robot(scenario, workdir / "calibration")
            if profiles is not None:
                profiles.put(key, profile)
        _install_profile(state_dir, profile["profile_text"])
    else:  # on the simulator's clock from its start, which is the walk's
        faults_path = workdir / "faults.yaml"
        faults_path.write_text(yaml.safe_dump({"faults": faults}))
    report_path = workdir / "positions.jsonl"
    run = _Run(scenario, workdir, state_dir, faults_path=faults_path, report_path=report_path)
    socket_path = run.socket_path
    polls: list[dict[str, Any]] = []
    commissioning: dict[str, Any] | None = None
    offset_s = 0.0  # the simulator's clock less the walk's (the daemon's)
    try:
        if commissioned:
            assert profile is not None
            commissioning = commission(socket_path, run.control_path, calibrate=False)
            commissioning["profile"] = {
                "calibrated_for": profile["calibrated_for"],
                "cached": cached,
                "calibration": profile["record"].get("calibration"),
                "calibration_straightened": profile["record"].get("straightened"),
                "calibration_scan_found_all": profile["record"]["scan_found_all"],
                "calibration_selftest_passed": profile["record"]["selftest_passed"],
                "calibration_wall_s": profile["record"]["wall_s"],
            }
            # the daemon's clock stood through it (no cycle: the jobs' goal packets moved the
            # simulator's alone), so the walk still begins on the daemon's cycle 1
            cycles = run.cycles()
            if cycles != 1:
                raise RuntimeError(
                    f"wormd's lockstep clock ran while commissioning (cycle {cycles} before the "
                    "walk, 1 expected): the walk would not begin on cycle 1"
                )
            offset_s = _sim_request(run.control_path, "faults")["t_s"] - cycles * period
            commissioning["sim_s"] = round(offset_s, 9)
            for record in faults:  # a fault at a time counts from the walk's start
                moved = dict(record, at_s=float(record.get("at_s", 0.0)) + offset_s)
                _sim_request(run.control_path, "inject", fault=moved)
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
            end = max([duration] + [f["at_s"] + SETTLE_S + AFTER_S for f in faults if "at_s" in f])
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
        daemon_status = run.stop_daemon()
    finally:
        run.close()
    positions = on_walk_clock(
        [json.loads(line) for line in report_path.read_text().splitlines() if line],
        offset_s,
        period,
    )
    for record in final.get("step_faults") or []:
        if record.get("sim_at_s") is not None:
            record["sim_at_s"] = record["sim_at_s"] - offset_s
    return summarise(scenario, final, positions, period, daemon_status, commissioning)


def on_walk_clock(
    positions: list[dict[str, Any]], offset_s: float, period: float
) -> list[dict[str, Any]]:
    """The simulator's report on the walk's clock: its times less ``offset_s`` (the simulated
    time commissioning took), from the daemon's cycle 1 on (the reports of the commissioning's
    own cycles before it are left out)."""
    moved = [p | {"t_s": p["t_s"] - offset_s} for p in positions]
    return [p for p in moved if p["t_s"] >= period - 1e-6]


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
    commissioning: dict[str, Any] | None = None,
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
        "commissioning": commissioning,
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
    commissioning = result.get("commissioning")
    if commissioning is not None:
        if not commissioning["scan_found_all"]:
            failed.append(
                f"the scan did not find every servo (missing {commissioning['scan_missing']}, "
                f"unexpected {commissioning['scan_unexpected']})"
            )
        if not commissioning["selftest_passed"]:
            failed.append(f"the self-test failed (segments {commissioning['selftest_failed']})")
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
    profiles = ProfileCache()  # one calibration per kind of robot in this run
    for scenario in scenarios:
        workdir = Path(tempfile.mkdtemp(prefix="wsc", dir="/tmp"))
        state_dir = args.state_dir or (workdir / "state")
        try:
            result = run_scenario(scenario, workdir, state_dir, profiles)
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
