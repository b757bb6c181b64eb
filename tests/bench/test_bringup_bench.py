"""bench/bringup.py: its worlds, its report from synthetic world records, two worlds that must
fail a check (a missing servo; a torque-on made blind), and the quick run end to end.

The report's verdicts are worked out by hand from records the bench could get (a fault named
late, one missed, a false verdict, a torque-on that jumped); the two failing worlds run the real
daemon in this process, so that their figures come from the run and not from the bench's hand;
and ``bench/bringup.py --quick`` prints one JSON object with every key, its totals those of its
worlds' records.
"""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from bench import _bringup_run as run
from bench import bringup
from controller.bus.bus import Bus
from controller.daemon import torque
from controller.robot.power import PowerReport
from sim.world import World
from wormcore import protocol as proto
from wormcore.kinematics import contact_angle_deg

REPO = Path(__file__).resolve().parents[2]
TOP_KEYS = {
    "worlds",
    "wall_widths_mm",
    "scan_found_all",
    "selftest_passed",
    "line_check_ok",
    "false_verdicts",
    "missed",
    "misattributed",
    "detect_cycles_max",
    "detect_steps_max",
    "late",
    "torque_on_jump_deg_max",
    "torque_on_jump_by_phase",
    "period_115200",
    "period_460800",
    "targets",
    "targets_met",
    "targets_run",
    "errors",
    "quick",
    "settings",
    "duration_s",
}
WORLD_KEYS = {
    "name",
    "why",
    "knobs",
    "line",
    "line_check_ok",
    "scan_found_all",
    "selftest_passed",
    "walk",
    "faults",
    "torque_on",
    "error",
    "duration_s",
}


# ------------------------------------------------------------------------- the worlds


def test_the_walls_are_at_the_contact_angles_named() -> None:
    widths = bringup.wall_widths_mm()
    assert float(contact_angle_deg(widths["60_deg"])) == pytest.approx(60.0, abs=0.01)
    assert float(contact_angle_deg(widths["90_deg"])) == pytest.approx(90.0, abs=0.01)
    assert float(contact_angle_deg(widths["74_deg"])) == pytest.approx(73.7, abs=0.1)
    assert math.isinf(float(contact_angle_deg(widths["out_of_reach"])))
    assert math.isfinite(float(contact_angle_deg(widths["out_of_reach"] - 25.0)))


def test_the_design_puts_every_knob_at_its_extremes() -> None:
    specs = bringup.design()
    names = [s.name for s in specs]
    assert len(set(names)) == len(names) and 12 <= len(specs) <= 17
    assert set(bringup.QUICK_WORLDS) <= set(names)
    by_name = {s.name: s for s in specs}
    assert by_name["default"].world == World()
    servo = by_name["press-current-x0.4"].world.servo
    assert servo is not None and servo.stiffness_nm_per_deg == pytest.approx(0.06)
    offsets = [w.zero_offset_deg for w in by_name["zero-offsets-8deg"].world.servos.values()]
    assert max(abs(o) for o in offsets) == pytest.approx(8.0) and len(offsets) == 24
    gains = [w.current_gain for w in by_name["gain-spread"].world.servos.values()]
    assert min(gains) == pytest.approx(0.4) and max(gains) == pytest.approx(2.5)
    assert by_name["echo"].world.echo is True
    assert by_name["power-on-goal-zero"].world.power_on_goal == "zero"
    assert by_name["latency-3ms"].world.reply_latency_s == pytest.approx(0.003)
    assert set(by_name["wall-out-of-reach"].faults_undetectable) == {"weak", "broken_link"}


def test_the_line_check_is_ok_only_with_every_servo_and_the_echo_as_it_is() -> None:
    echo = next(s for s in bringup.design() if s.name == "echo")
    plain = next(s for s in bringup.design() if s.name == "default")
    line = {"answered": 24, "echo_found": True, "diagnosis": None}
    assert run.line_ok(line, echo, 24) is True
    assert run.line_ok(line, plain, 24) is False  # an echo the world does not have
    assert run.line_ok(line | {"echo_found": False}, echo, 24) is False  # one not found
    assert run.line_ok(line | {"answered": 23}, echo, 24) is False
    assert run.line_ok(line | {"diagnosis": "no power?"}, echo, 24) is False
    assert run.line_ok(None, echo, 24) is False


# ------------------------------------------------------------------------- the report


def fault_record(
    name: str, *, detected: bool = True, latency: int = 1, wrong: int = 0, expected: bool = True
) -> dict[str, Any]:
    wrongs = [
        {"segment": 5, "kind": "weak", "reason": "servo 21: presses with less", "cycle": 3}
    ] * wrong
    record: dict[str, Any] = {"expected": expected, "detected": detected, "misattributed": wrongs}
    if detected:
        record |= {"latency_cycles": latency, "latency_steps": latency, "kind": name}
    return record


def world_record(
    name: str,
    *,
    false_verdicts: int = 0,
    jump_deg: float = 0.1,
    scan: bool = True,
    faults: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    return {
        "name": name,
        "line_check_ok": True,
        "scan_found_all": scan,
        "selftest_passed": True,
        "walk": {"false_verdicts": {"count": false_verdicts}},
        "faults": faults
        if faults is not None
        else {f.name: fault_record(f.name) for f in bringup.FAULTS},
        "torque_on": [
            {"phase": "start", "jump_deg": jump_deg},
            {"phase": "commissioning", "jump_deg": 5.0},  # a procedure's: reported apart
        ],
        "error": None,
    }


def test_a_clean_report_meets_every_target() -> None:
    report = bringup.summarise([world_record("a"), world_record("b")], {})
    assert report["targets_met"] == report["targets_run"] == len(bringup.TARGETS)
    assert report["torque_on_jump_deg_max"] == 0.1
    assert report["torque_on_jump_deg_max_procedures"] == 5.0
    assert report["detect_cycles_max"] == 1 and report["detect_steps_max"] == 1


def test_the_report_counts_what_the_worlds_say() -> None:
    faults = {
        "weak": fault_record("weak", latency=3),  # late: over 2 steps
        "dead": fault_record("dead", detected=False, wrong=1),  # missed and misattributed
        "broken_link": fault_record("broken_link", detected=False, expected=False),
    }
    worlds = [
        world_record("a", false_verdicts=2, jump_deg=1.5, faults=faults),
        world_record("b", scan=False),
    ]
    report = bringup.summarise(worlds, {})
    assert report["false_verdicts"] == {"total": 2, "target": 0, "per_world": {"a": 2, "b": 0}}
    assert report["missed"]["which"] == ["a: dead"]  # the undetectable one is not missed
    assert report["missed"]["shown_suspect"] == []
    assert (
        report["misattributed"]["total"] == 1 and "segment 5" in report["misattributed"]["which"][0]
    )
    assert report["late"] == ["a: weak: 3 steps"]
    assert report["detect_cycles_max"] is None  # a dead servo missed: no finite worst case
    assert report["detect_steps_max"] == 3  # the broken link could not show: not a miss
    assert report["targets"]["detect_steps_max"]["met"] is False
    assert report["torque_on_jump_deg_max"] == 1.5
    assert report["torque_on_jump_worst"]["world"] == "a"
    targets = report["targets"]
    for key in ("scan_found_all", "false_verdicts", "missed", "misattributed"):
        assert targets[key]["met"] is False, key
    assert targets["torque_on_jump_deg_max"] == {"target": "<= 1", "value": 1.5, "met": False}
    assert targets["selftest_passed_all"]["met"] is True


def test_a_world_that_stopped_misses_the_faults_it_did_not_run() -> None:
    broken = world_record("a", faults={}) | {
        "error": "RefusedError: calibrate refused",
        "walk": None,
    }
    report = bringup.summarise([broken], {})
    assert report["missed"]["total"] == len(bringup.FAULTS)
    assert report["false_verdicts"]["total"] is None
    assert report["targets"]["false_verdicts"]["met"] is False
    assert report["errors"] == {"a": "RefusedError: calibrate refused"}


def failure(segment: int, cycle: int, kind: str = "weak") -> dict[str, Any]:
    return {
        "segment": segment,
        "servos": [4 * segment + 1],
        "kind": kind,
        "reason": f"segment {segment}: {kind}",
        "cycle": cycle,
        "step": 0,
    }


def fault_status(onset: int | None, step_ends: list[int]) -> dict[str, Any]:
    step_faults = [] if onset is None else [{"state": "injected", "cycle": onset}]
    return {"step_faults": step_faults, "step_end_cycles": step_ends, "reason": "held"}


def judged(failures: list[dict[str, Any]], status: dict[str, Any]) -> dict[str, Any]:
    verdicts = run.Verdicts()
    verdicts.failures = failures
    return run.judge_fault(bringup.FAULTS[0], verdicts, status)  # weak, in segment 2


def test_a_fault_is_detected_in_its_segment_within_the_window() -> None:
    ends = list(range(10, 400, 20))  # a step every 20 cycles
    found = judged([failure(2, 75)], fault_status(50, ends))
    assert found["detected"] is True and found["injected"] is True
    assert found["latency_cycles"] == 25 and found["latency_steps"] == 1  # the step ended at 70
    assert found["misattributed"] == []
    window = run.DETECT_WINDOW_STEPS
    too_late = judged([failure(2, 50 + 20 * (window + 1))], fault_status(50, ends))
    assert too_late["detected"] is False


def test_another_segment_or_before_the_onset_is_misattributed() -> None:
    ends = list(range(10, 400, 20))
    result = judged([failure(2, 40), failure(4, 60), failure(2, 80)], fault_status(50, ends))
    assert [f["cycle"] for f in result["misattributed"]] == [40, 60]
    assert result["detected"] is True and result["latency_cycles"] == 30
    stopped = judged([failure(3, 20)], fault_status(None, ends))
    assert stopped["injected"] is False and stopped["detected"] is False
    assert "held" in stopped["why_not_injected"]
    assert [f["segment"] for f in stopped["misattributed"]] == [3]


# ------------------------------------------------------------------------- worlds that must fail


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A temporary directory under /tmp (a socket path must be short)."""
    path = Path(tempfile.mkdtemp(prefix="tb", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def one_world(spec: run.WorldSpec, workdir: Path, walk_s: float = 2.0) -> dict[str, Any]:
    """One world through bring-up and a short walk, no fault runs, in this process."""
    workdir.mkdir(exist_ok=True)
    lines: list[str] = []
    settings = run.Settings(walk_s=walk_s, faults=())
    record = asyncio.run(run.run_world(spec, settings, workdir, lines.append))
    assert lines, "no progress reported"
    return record


@pytest.mark.timeout(60)
def test_a_missing_servo_fails_the_scan_and_the_line_check(short_dir: Path) -> None:
    rows: list[tuple[int | None, ...]] = [tuple(range(4 * k + 1, 4 * k + 5)) for k in range(6)]
    rows[2] = (9, None, 11, 12)  # servo 10 is not there
    spec = run.WorldSpec("missing-10", "servo 10 missing", {}, World(servo_ids=tuple(rows)))
    record = one_world(spec, short_dir)
    assert record["line"]["answered"] == 23 and record["line"]["silent"] == [10]
    assert record["line_check_ok"] is False
    assert record["scan_found_all"] is False and record["scan_missing"] == [10]
    assert record["selftest_passed"] is not True  # calibrate refuses without servo 10
    report = bringup.summarise([record], {}, faults=())
    assert report["scan_found_all"] is False
    assert report["targets"]["scan_found_all"]["met"] is False
    assert report["targets"]["line_check_ok_all"]["met"] is False


async def _blind_torque_on(
    bus: Bus,
    servo_ids: Sequence[int],
    *,
    mode: proto.TorqueMode = proto.TorqueMode.ON,
    before_torque: Any = None,
) -> PowerReport:
    """Torque on as it was before safe power: no goal = present first."""
    if before_torque is not None:
        before_torque()
    await bus.write_register(list(servo_ids), "torque_enable", int(mode))
    report = PowerReport()
    report.torque_on = list(servo_ids)
    return report


@pytest.mark.timeout(60)
def test_a_blind_torque_on_jumps_and_the_figure_shows_it(
    short_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = next(s for s in bringup.design() if s.name == "power-on-goal-zero")
    safe = one_world(spec, short_dir / "safe", walk_s=1.0)
    monkeypatch.setattr(torque, "safe_torque_on", _blind_torque_on)
    blind = one_world(spec, short_dir / "blind", walk_s=1.0)
    start = [t for t in safe["torque_on"] if t["phase"] == "start"]
    assert start and start[0]["servos"] == 24 and start[0]["jump_deg"] <= 1.0
    # the goals held 0, the links were bent 30 deg: each shaft 15 servo deg from its goal
    jumped = [t for t in blind["torque_on"] if t["phase"] == "start"]
    assert jumped[0]["jump_deg"] > 10.0
    report = bringup.summarise([blind], {}, faults=())
    assert report["torque_on_jump_deg_max"] > 10.0
    assert report["torque_on_jump_worst"]["phase"] == "start"
    assert report["targets"]["torque_on_jump_deg_max"]["met"] is False


# ------------------------------------------------------------------------- the quick run


@pytest.mark.timeout(150)
def test_the_quick_run_prints_one_json_object_its_totals_those_of_its_worlds() -> None:
    done = subprocess.run(
        [sys.executable, str(REPO / "bench" / "bringup.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=140,
        cwd=REPO,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout)  # one object, nothing else on stdout
    assert set(out) >= TOP_KEYS, TOP_KEYS - set(out)
    assert out["quick"] is True
    worlds = out["worlds"]
    assert [w["name"] for w in worlds] == list(bringup.QUICK_WORLDS)
    for w in worlds:
        assert set(w) >= WORLD_KEYS, (w["name"], WORLD_KEYS - set(w))
        assert f"{w['name']}: " in done.stderr  # progress, world by world
        # line_check_ok is what the line said: every servo, the adapter's echo as it is
        line = w["line"]
        echoes = w["name"] != "default"  # the echo and the combined-stiff worlds echo
        assert w["line_check_ok"] is (
            line["answered"] == 24 and line["echo_found"] is echoes and line["diagnosis"] is None
        )
        assert line["echo_configured"] is False
        assert isinstance(w["scan_found_all"], bool) and isinstance(w["selftest_passed"], bool)
        assert w["walk"]["walked_s"] >= 8.0 and w["error"] is None
        assert set(w["faults"]) == {f.name for f in bringup.FAULTS}
        assert {t["phase"] for t in w["torque_on"]} >= {"start", "commission done"}
    per_world = out["false_verdicts"]["per_world"]
    assert per_world == {w["name"]: w["walk"]["false_verdicts"]["count"] for w in worlds}
    assert out["false_verdicts"]["total"] == sum(per_world.values())
    missed = [
        f"{w['name']}: {name}"
        for w in worlds
        for name, f in w["faults"].items()
        if f["expected"] and not f["detected"]
    ]
    assert out["missed"]["which"] == missed and out["missed"]["total"] == len(missed)
    assert out["scan_found_all"] is all(w["scan_found_all"] for w in worlds)
    assert out["selftest_passed"]["count"] == sum(w["selftest_passed"] for w in worlds)
    jumps = [
        t["jump_deg"]
        for w in worlds
        for t in w["torque_on"]
        if t["phase"] != bringup.PROCEDURE_PHASE
    ]
    assert out["torque_on_jump_deg_max"] == max(jumps)
    for key, target in out["targets"].items():
        assert {"target", "value", "met"} == set(target), key
    # the self-check's period covers the measured cycle; 460800 baud cuts the wire time ~4x
    for key in ("period_115200", "period_460800"):
        period = out[key]
        assert period["period_s"] * 1000.0 >= period["cycle_ms"] >= period["wire_cycle_ms"] > 0
    ratio = out["period_115200"]["wire_cycle_ms"] / out["period_460800"]["wire_cycle_ms"]
    assert 3.0 < ratio < 4.0


def test_a_missed_fault_whose_segment_was_shown_suspect_is_listed_so() -> None:
    shown = fault_record("weak", detected=False) | {
        "injected": True,
        "segment": 2,
        "suspect": [
            {"segment": 1, "reason": "servo 6: 1 replies missing lately"},
            {"segment": 2, "reason": "servo 10: presses with 527 mA of load where ..."},
        ],
    }
    elsewhere = fault_record("dead", detected=False) | {
        "injected": True,
        "segment": 3,
        "suspect": [{"segment": 2, "reason": "servo 10: presses with ..."}],
    }
    unseen = fault_record("broken_link", detected=False, expected=False)
    faults = {"weak": shown, "dead": elsewhere, "broken_link": unseen}
    report = bringup.summarise([world_record("a", faults=faults)], {})
    assert report["missed"]["which"] == ["a: weak", "a: dead"]
    assert report["missed"]["shown_suspect"] == ["a: weak"]
    assert "suspect there: servo 10" in run._fault_line(shown)
    assert "suspect there" not in run._fault_line(elsewhere)
