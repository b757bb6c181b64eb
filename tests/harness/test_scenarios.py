"""The simulated-fault harness on a few shipped scenarios (the rest: bench/faults.py)."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pytest
import yaml

from sim import scenario
from wormcore.errors import ConfigError

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


@pytest.fixture
def workdir():
    path = Path(tempfile.mkdtemp(prefix="hs", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


#: The profiles calibrated by these tests' runs (one calibration run per kind of robot), as one
#: harness run shares them.
PROFILES = scenario.ProfileCache()


def run(name: str, workdir: Path) -> dict[str, Any]:
    loaded = scenario.load_scenario_file(SCENARIOS / f"{name}.yaml")
    # the wall-time target (resume_s_max: it includes the learning worker's time) belongs to the
    # benchmark, bench/faults.py; the tests check what the shared clock makes deterministic
    loaded["expect"].pop("resume_s_max", None)
    return scenario.run_scenario(loaded, workdir, workdir / "state", PROFILES)


def inline(tmp: Path, **data: Any) -> dict[str, Any]:
    """A scenario written as a file and loaded as the harness loads one."""
    path = tmp / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data))
    return scenario.load_scenario_file(path)


#: Servos whose shafts' zeros are off (servo degrees): only the calibration can know them.
ZERO_OFFSETS = {6: 4.0, 11: -5.0}


@pytest.mark.timeout(150)
def test_a_scenario_is_commissioned_before_it_walks_and_the_next_of_its_kind_reuses_the_profile(
    workdir,
):
    world = {"servos": {sid: {"zero_offset_deg": off} for sid, off in ZERO_OFFSETS.items()}}
    profiles = scenario.ProfileCache()
    first, second = (
        inline(workdir, name=name, duration_s=3.0, world=world, expect={"detected_segments": []})
        for name in ("offsets-a", "offsets-b")
    )
    one = scenario.run_scenario(first, workdir / "a", workdir / "a" / "state", profiles)
    two = scenario.run_scenario(second, workdir / "b", workdir / "b" / "state", profiles)
    assert one["passed"], one["failed_expectations"]
    assert two["passed"], two["failed_expectations"]
    for result, state in ((one, workdir / "a" / "state"), (two, workdir / "b" / "state")):
        assert (state / "profile.yaml").exists()
        commissioned = result["commissioning"]
        assert commissioned["scan_found_all"] is True and commissioned["scan_missing"] == []
        assert commissioned["selftest_passed"] is True and commissioned["selftest_failed"] == []
        assert commissioned["state"] == "idle"
        # the self-test's goal packets moved the simulator's clock; the walk's starts after
        assert commissioned["sim_s"] > 5.0
        profile = commissioned["profile"]
        assert profile["calibrated_for"] == "offsets-a"
        assert profile["calibration_scan_found_all"] and profile["calibration_selftest_passed"]
        assert profile["calibration_straightened"] == list(range(6))  # the hands held them
        offsets = profile["calibration"]["zero"]["offsets_deg"]
        for sid, offset in ZERO_OFFSETS.items():
            assert offsets[str(sid)] == pytest.approx(offset, abs=0.5), sid
    assert one["commissioning"]["profile"]["cached"] is False
    assert two["commissioning"]["profile"]["cached"] is True
    assert len(profiles) == 1
    # the same robot, the same walk: the figures do not depend on which run had it calibrated
    for key in ("speed_before_mm_per_s", "speed_overall_mm_per_s", "detections"):
        assert one[key] == two[key], key


@pytest.mark.timeout(150)
def test_a_fault_at_a_time_counts_from_the_walk_whether_commissioned_or_not(workdir):
    # dead at 2.5 s of walking: the commissioned robot's simulator has run the self-test's
    # seconds before the walk, the uncommissioned one's none; the fault begins, and its verdict
    # (three silent cycles) comes, at the same cycle of the walk (the gaits' steps may differ:
    # only one of them walks by a profile)
    data = {
        "duration_s": 4.0,
        "relearn": {"enabled": False},
        "faults": [{"kind": "dead", "segment": 3, "at_s": 2.5}],
        "expect": {"detected_segments": [3], "detect_cycles_max": 3},
    }
    commissioned = inline(workdir, name="dead-commissioned", **data)
    bare = inline(workdir, name="dead-bare", commission=False, **data)
    with_it = scenario.run_scenario(commissioned, workdir / "c", workdir / "c" / "state", PROFILES)
    without = scenario.run_scenario(bare, workdir / "n", workdir / "n" / "state", PROFILES)
    assert with_it["passed"], with_it["failed_expectations"]
    assert without["passed"], without["failed_expectations"]
    assert without["commissioning"] is None and with_it["commissioning"]["sim_s"] > 5.0
    (fault,) = with_it["faults"]
    period = with_it["period_s"]
    assert fault["onset_cycle"] == round(2.5 / period) == without["faults"][0]["onset_cycle"]
    (detection,) = with_it["detections"]
    (bare_detection,) = without["detections"]
    for key in ("segment", "kind", "cycle", "latency_cycles", "early"):
        assert detection[key] == bare_detection[key], key
    assert not detection["early"] and 0 <= detection["latency_cycles"] <= 3
    assert with_it["speed_before_mm_per_s"] > 50.0  # the report is the walk's, from its start


@pytest.mark.timeout(120)
def test_a_dead_middle_segment_is_found_and_walked_around(workdir):
    result = run("dead-middle", workdir)
    assert result["passed"], result["failed_expectations"]
    (detection,) = result["detections"]
    assert detection["segment"] == 2 and detection["latency_cycles"] <= 3
    assert result["working_segments"] == [0, 1, 3, 4, 5]
    assert result["speed_after_mm_per_s"] > 10.0


@pytest.mark.timeout(180)
def test_the_figures_do_not_depend_on_the_machines_pace(workdir):
    # a run that relearns: the learning worker's wall time differs between the runs, and on the
    # shared clock a relearning run takes a fixed time, so the cycles do not
    first = run("dead-middle", workdir / "a")
    second = run("dead-middle", workdir / "b")
    (relearning,) = first["relearnings"]
    assert relearning["resume_cycles"] is not None and first["speed_after_mm_per_s"] > 10.0
    # (the speed after resuming differed by 0.4 % when the refiner's tables, read in a thread,
    # were attached in whichever cycle the thread finished)
    for key in ("detections", "resume_cycles", "speed_before_mm_per_s", "speed_after_mm_per_s"):
        assert first[key] == second[key], key
    for key in ("working_segments", "kept", "learned_mm_per_step", "kept_mm_per_step"):
        assert first["relearnings"][0][key] == second["relearnings"][0][key], key


@pytest.mark.timeout(120)
def test_four_failures_leave_the_robot_immobile(workdir):
    result = run("four-fail", workdir)
    assert result["passed"], result["failed_expectations"]
    assert result["state"] == "immobile" and "peristalsis needs 3" in result["reason"]


@pytest.mark.timeout(120)
def test_noisy_currents_are_no_failure(workdir):
    result = run("noisy-current-middle", workdir)
    assert result["passed"], result["failed_expectations"]
    assert result["detections"] == [] and result["false_positives"] == 0


@pytest.mark.timeout(120)
def test_a_fault_at_a_gait_step_starts_in_the_cycle_that_step_begins(workdir):
    loaded = scenario.load_scenario_file(SCENARIOS / "stuck-at-step-middle.yaml")
    # short: the detection is the point here (the walk on after it: bench/faults.py)
    loaded["duration_s"] = 6.0
    loaded["relearn"] = {"enabled": False}
    for key in ("resume_s_max", "speed_after_mm_per_s_min"):
        loaded["expect"].pop(key)
    result = scenario.run_scenario(loaded, workdir, workdir / "state", PROFILES)
    assert result["passed"], result["failed_expectations"]
    (fault,) = result["faults"]
    assert fault["at_step"] == 10 and fault["state"] == "injected"
    period = result["period_s"]
    assert fault["onset_s"] == pytest.approx(fault["onset_cycle"] * period)
    # the daemon handed it over between two goal packets, in the cycle step 10 began: the
    # simulator's lockstep clock read a whole number of periods, one per goal packet since the
    # walk's start (the torque-on write before the first cycle does not move it; the
    # commissioning's goal packets before the walk are taken off: commissioning.sim_s)
    assert fault["sim_at_s"] / period == pytest.approx(fault["onset_cycle"], abs=1e-6)
    (detection,) = result["detections"]
    assert detection["segment"] == 2 and 0 <= detection["latency_cycles"] <= 3
    assert detection["step"] == 10 and detection["latency_steps"] == 0


def test_step_and_timed_faults_are_summarised_from_their_onsets():
    period = 0.05
    loaded = {
        "name": "x",
        "segments": 6,
        "duration_s": 10.0,
        "expect": {"detected_segments": [2]},
        "faults": [
            {"kind": "intermittent", "servo": 22, "fraction": 0.3, "at_s": 1.0, "duration_s": 2},
            {"kind": "stuck", "servo": 10, "at_step": 4},
            {"kind": "dead", "segment": 4, "at_step": 90},  # the walk never got there
        ],
    }
    final = {
        "state": "holding",
        "loop": {"cycles": 200},
        "failures": [
            {"segment": 2, "kind": "stuck", "reason": "r", "cycle": 102, "step": 4},
        ],
        "step_end_cycles": [20, 40, 60, 80, 100, 120],
        "step_faults": [
            {"at_step": 4, "state": "injected", "cycle": 100, "sim_at_s": 5.05, "error": None},
            {"at_step": 90, "state": "pending", "cycle": None, "sim_at_s": None, "error": None},
        ],
    }
    positions = [{"t_s": i * period, "x_mm": i * 1.0} for i in range(201)]
    result = scenario.summarise(loaded, final, positions, period, 0)
    timed, stepped, never = result["faults"]
    assert (timed["onset_cycle"], timed["onset_s"], timed["until_s"]) == (20, 1.0, 3.0)
    assert (stepped["onset_cycle"], stepped["sim_at_s"]) == (100, 5.05)
    assert never["onset_s"] is None and never["state"] == "pending"
    (detection,) = result["detections"]
    # from the step fault on its segment: step 4 began at cycle 100, as step 3 ended
    assert detection["latency_cycles"] == 2 and detection["latency_steps"] == 0
    assert result["false_positives"] == 0
    assert result["speed_before_mm_per_s"] == pytest.approx(20.0)  # up to the first onset
    assert result["failed_expectations"] == ["faults[2] (dead at step 90) never took effect"]


def test_faults_that_show_late_are_timed_from_when_they_show_as_well_as_from_the_onset():
    period = 0.05
    loaded = {
        "name": "x",
        "segments": 6,
        "duration_s": 10.0,
        "expect": {"detected_segments": [2, 4], "detect_cycles_max": 3},
        "faults": [
            {"kind": "overheating", "servo": 10, "heat_w": 400.0, "at_s": 1.0},
            {"kind": "stuck", "servo": 18, "at_s": 7.0},
        ],
    }
    final = {
        "state": "holding",
        "loop": {"cycles": 200},
        "failures": [
            {"segment": 2, "servos": [10], "kind": "overheated", "reason": "r", "cycle": 121,
             "step": 9},
            {"segment": 4, "servos": [18], "kind": "stuck", "reason": "r", "cycle": 150,
             "step": 11},
        ],
    }  # fmt: skip

    # servo 10 cut out from 6.0 s: 120 periods, which the reads of daemon cycle 120 see (one
    # period per goal packet); servo 18 stuck from 7.0 s but
    # commanded away only from 7.3 s (it was stuck_away once before its onset: that does not
    # count); a hot servo of another segment is not these detections'
    def shown(i: int) -> dict[str, list[int]]:
        return {
            "cut_out": [10] if i >= 120 else [3] if i >= 60 else [],
            "stuck_away": [18] if i >= 146 or i == 100 else [],
        }

    positions = [
        {"t_s": i * period, "x_mm": i * 1.0} | {k: v for k, v in shown(i).items() if v}
        for i in range(201)
    ]
    result = scenario.summarise(loaded, final, positions, period, 0)
    hot, stuck = result["detections"]
    assert hot["shown_cycle"] == 120 and hot["latency_from_shown_cycles"] == 1
    assert hot["latency_cycles"] == 101 and hot["latency_s"] == pytest.approx(5.05)
    assert stuck["shown_cycle"] == 146 and stuck["latency_from_shown_cycles"] == 4
    assert stuck["latency_cycles"] == 10
    assert result["failed_expectations"] == ["segment 4: latency_from_shown_cycles 4 > 3"]


@pytest.mark.parametrize(
    ("fault", "message"),
    [
        ({"kind": "dead", "servo": 3, "at_s": 1, "at_step": 2}, "give one of at_s, at_cycle"),
        ({"kind": "dead", "servo": 3, "at_step": -1}, "faults[0].at_step: expected a step"),
        ({"kind": "dead", "servo": 3, "at_step": 2.5}, "faults[0].at_step: expected a step"),
        ({"kind": "dead", "servo": 3, "at_cycle": "x"}, "faults[0].at_cycle: expected a cycle"),
        ({"kind": "dead", "servo": 3, "duration_s": 0}, "faults[0].duration_s: expected a dur"),
        ({"kind": "dead", "servo": 3, "for_s": 5}, "faults[0].for_s: unknown key"),
        ({"kind": "weak", "servo": 3, "at_step": 2}, "faults[0].factor: missing"),
        ("dead", "faults[0]: expected a mapping"),
    ],
)
def test_a_bad_scenario_fault_names_its_key(tmp_path, fault, message):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"faults": [fault]}))
    with pytest.raises(ConfigError) as caught:
        scenario.load_scenario_file(path)
    assert str(caught.value).startswith(f"{path}: ")
    assert message in str(caught.value)


def test_a_bad_scenario_names_its_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nfautls: []\n")
    with pytest.raises(ConfigError, match="unknown scenario key 'fautls'"):
        scenario.load_scenario_file(path)
    path.write_text("expect: {detected: [1]}\n")
    with pytest.raises(ConfigError, match="unknown expect key 'detected'"):
        scenario.load_scenario_file(path)
    path.write_text("commission: maybe\n")
    with pytest.raises(ConfigError, match="commission: expected true or false, got 'maybe'"):
        scenario.load_scenario_file(path)


def test_a_robot_that_did_not_commission_fails_its_scenario():
    commissioned = {
        "scan_found_all": False,
        "scan_missing": [10],
        "scan_unexpected": [],
        "selftest_passed": False,
        "selftest_failed": [2],
    }
    result = {
        "detections": [],
        "segments_named": [],
        "state": "holding",
        "false_positives": 0,
        "daemon_exit_status": 0,
    }
    assert scenario.check({}, result | {"commissioning": commissioned}) == [
        "the scan did not find every servo (missing [10], unexpected [])",
        "the self-test failed (segments [2])",
    ]
    good = commissioned | {"scan_found_all": True, "selftest_passed": True}
    assert scenario.check({}, result | {"commissioning": good}) == []
    assert scenario.check({}, result | {"commissioning": None}) == []


def test_the_simulators_report_is_moved_onto_the_walks_clock():
    period = 0.05
    # 100 periods of commissioning before the daemon's cycle 1 (the walk's clock's first)
    positions = [{"t_s": (i + 100) * period, "x_mm": float(i)} for i in range(-5, 20)]
    moved = scenario.on_walk_clock(positions, 100 * period - period, period)
    assert moved[0]["t_s"] == pytest.approx(period) and moved[0]["x_mm"] == 0.0
    assert [round(p["t_s"] / period) for p in moved] == list(range(1, 21))
    assert scenario.on_walk_clock(positions[5:], 0.0, period) == positions[5:]


def test_expectations_are_checked():
    result = {
        "detections": [
            {
                "segment": 3,
                "latency_cycles": 5,
                "latency_from_shown_cycles": None,
                "latency_steps": 1,
            }
        ],
        "segments_named": [3],
        "faulted_segments": [2],
        "resume_s": 12.0,
        "speed_after_mm_per_s": 4.0,
        "state": "walking",
        "false_positives": 1,
        "daemon_exit_status": 0,
    }
    expect = {
        "detected_segments": [2],
        "detect_cycles_max": 3,
        "resume_s_max": 10,
        "speed_after_mm_per_s_min": 20,
        "immobile": True,
    }
    failed = scenario.check(expect, result)
    # segments, segment 2 missed, segment 3's latency, resume, speed, immobile, false positive
    assert len(failed) == 7, failed
    assert scenario.check({}, result | {"false_positives": 0}) == []


def test_every_shipped_scenario_loads():
    files = sorted(SCENARIOS.glob("*.yaml"))
    assert len(files) >= 30
    for path in files:
        loaded = scenario.load_scenario_file(path)
        assert loaded["name"] == path.stem
        json.dumps(loaded)


def summarised(expect: dict[str, Any], failures: list[dict[str, Any]], **final: Any):
    """A dead segment 2 from cycle 100 (5.0 s at 0.05 s), judged by ``expect``."""
    period = 0.05
    loaded = {
        "name": "x",
        "segments": 6,
        "duration_s": 10.0,
        "expect": expect,
        "faults": [{"kind": "dead", "segment": 2, "at_s": 5.0}],
    }
    status = {
        "state": "holding",
        "loop": {"cycles": 200},
        "failures": failures,
        "step_end_cycles": [20, 40, 60, 80, 100, 120],
    } | final
    positions = [{"t_s": i * period, "x_mm": i * 1.0} for i in range(201)]
    return scenario.summarise(loaded, status, positions, period, 0)


def failure(cycle: int, segment: int = 2) -> dict[str, Any]:
    return {"segment": segment, "kind": "no_reply", "reason": "r", "cycle": cycle, "step": 4}


def test_a_verdict_before_the_fault_began_is_a_false_positive():
    result = summarised({"detected_segments": [2], "detect_cycles_max": 3}, [failure(40)])
    (detection,) = result["detections"]
    assert detection["early"] and detection["latency_cycles"] == -60
    assert result["false_positives"] == 1
    assert "1 false positives" in result["failed_expectations"]
    on_time = summarised({"detected_segments": [2], "detect_cycles_max": 3}, [failure(102)])
    assert on_time["passed"], on_time["failed_expectations"]
    assert on_time["false_positives"] == 0 and not on_time["detections"][0]["early"]


def test_a_missed_detection_fails_the_latency_expectation():
    result = summarised({"detect_cycles_max": 3}, [])
    assert result["failed_expectations"] == [
        "segment 2 not detected: no latency within detect_cycles_max 3"
    ]
    steps = summarised({"detect_steps_max": 2, "detected_segments": [2]}, [])
    assert (
        "segment 2 not detected: no latency within detect_steps_max 2"
        in steps["failed_expectations"]
    )


def test_a_detection_without_a_latency_fails_the_latency_expectation():
    # no fault was put on segment 2 here: the verdict has no onset to count from
    loaded = {
        "name": "x",
        "segments": 6,
        "duration_s": 10.0,
        "expect": {"detect_cycles_max": 3, "false_positives_max": 1},
        "faults": [],
    }
    final = {"state": "holding", "loop": {"cycles": 200}, "failures": [failure(102)]}
    result = scenario.summarise(loaded, final, [], 0.05, 0)
    assert result["detections"][0]["latency_cycles"] is None
    assert result["failed_expectations"] == [
        "segment 2: latency_cycles unknown, detect_cycles_max 3 not shown"
    ]


def test_a_late_detection_fails_the_latency_expectation():
    result = summarised({"detect_cycles_max": 3}, [failure(104)])
    assert result["failed_expectations"] == ["segment 2: latency_cycles 4 > 3"]


def resume(kept: str, learned: float, kept_mm: float, working=(0, 1, 3, 4, 5), cycle=150):
    return {
        "gait": "learned-" + "".join(map(str, working)),
        "kept": kept,
        "reference": None if kept == "learned" else "two-motion",
        "working_segments": list(working),
        "at_s": cycle * 0.05,
        "cycle": cycle,
        "learned_mm_per_step": learned,
        "kept_mm_per_step": kept_mm,
        "references_mm_per_step": {"two-motion": 29.53, "regressive-wave": 12.0},
        "learn_wall_s": 3.2,
    }


def test_relearnings_report_the_learners_own_gait_apart_from_the_kept_one():
    walked_backward = resume("reference", -6.62, 29.53)
    result = summarised({}, [failure(102)], resumes=[walked_backward])
    (run,) = result["relearnings"]
    assert run["kept"] == "reference" and result["kept"] == "reference"
    assert run["learned_vs_best_reference"] == pytest.approx(-6.62 / 29.53)
    assert run["kept_vs_best_reference"] == pytest.approx(1.0)
    assert run["learner_beat_reference"] is False
    assert run["optimum_mm_per_step"] is None  # five segments: not computable
    assert run["resume_cycles"] == 48 and result["resume_s"] == 3.2


def test_relearnings_over_three_or_four_segments_are_held_to_the_exact_optimum():
    runs = scenario.relearnings(
        {"segments": 6},
        [failure(102), failure(300, segment=1), failure(500, segment=3)],
        [
            resume("learned", 30.0, 30.0, cycle=150),
            resume("learned", 19.5, 19.5, working=(0, 2, 4, 5), cycle=350),
            resume("reference", 8.5, 9.83, working=(0, 2, 5), cycle=550),
            {"gait": "learned-025", "kept": "stored", "working_segments": [0, 2, 5], "cycle": 600},
        ],
        optimum=lambda segments, working: {3: 10.07, 4: 20.0}[len(working)],
    )
    assert [r["kept"] for r in runs] == ["learned", "learned", "reference"]  # stored: no run
    assert runs[0]["learned_vs_optimum"] is None
    assert runs[1]["learned_vs_optimum"] == pytest.approx(19.5 / 20.0)
    assert runs[2]["learned_vs_optimum"] == pytest.approx(8.5 / 10.07)
    assert runs[2]["kept_vs_optimum"] == pytest.approx(9.83 / 10.07)
    assert [r["learner_beat_reference"] for r in runs] == [True, False, False]
    assert [r["resume_cycles"] for r in runs] == [48, 50, 50]
