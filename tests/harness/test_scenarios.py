"""The simulated-fault harness on a few shipped scenarios (the rest: bench/faults.py)."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pytest

from controller.errors import ConfigError
from sim import scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


@pytest.fixture
def workdir():
    path = Path(tempfile.mkdtemp(prefix="hs", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def run(name: str, workdir: Path) -> dict[str, Any]:
    loaded = scenario.load_scenario_file(SCENARIOS / f"{name}.yaml")
    # the wall-time target (resume_s_max: it includes the learning worker's time) belongs to the
    # benchmark, bench/faults.py; the tests check what the shared clock makes deterministic
    loaded["expect"].pop("resume_s_max", None)
    return scenario.run_scenario(loaded, workdir, workdir / "state")


@pytest.mark.timeout(120)
def test_a_dead_middle_segment_is_found_and_walked_around(workdir):
    result = run("dead-middle", workdir)
    assert result["passed"], result["failed_expectations"]
    (detection,) = result["detections"]
    assert detection["segment"] == 2 and detection["latency_cycles"] <= 3
    assert result["working_segments"] == [0, 1, 3, 4, 5]
    assert result["speed_after_mm_per_s"] > 10.0


@pytest.mark.timeout(120)
def test_the_figures_do_not_depend_on_the_machines_pace(workdir):
    first = run("stuck-head", workdir / "a")
    second = run("stuck-head", workdir / "b")
    for key in ("detections", "speed_before_mm_per_s", "speed_after_mm_per_s"):
        assert first[key] == second[key], key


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


def test_a_bad_scenario_names_its_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("name: x\nfautls: []\n")
    with pytest.raises(ConfigError, match="unknown scenario key 'fautls'"):
        scenario.load_scenario_file(path)
    path.write_text("expect: {detected: [1]}\n")
    with pytest.raises(ConfigError, match="unknown expect key 'detected'"):
        scenario.load_scenario_file(path)


def test_expectations_are_checked():
    result = {
        "detections": [{"latency_cycles": 5, "latency_steps": 1}],
        "segments_named": [3],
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
    assert len(failed) == 6, failed
    assert scenario.check({}, result | {"false_positives": 0}) == []


def test_every_shipped_scenario_loads():
    files = sorted(SCENARIOS.glob("*.yaml"))
    assert len(files) >= 30
    for path in files:
        loaded = scenario.load_scenario_file(path)
        assert loaded["name"] == path.stem
        json.dumps(loaded)
