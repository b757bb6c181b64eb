"""The self-test against the simulated robot: passing on healthy robots unlike the model after
their calibration, failing the right segment for the right reason on a fault.

Each world is calibrated once (``test_calibrate.calibrated``: the simulator is deterministic);
each test then builds a fresh robot of that world, injects its fault and runs the self-test with
the calibrated profile, in lockstep (no wall time spent waiting).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from typing import Any

import pytest

from controller.robot.commission.selftest import SelftestReport, selftest
from controller.robot.profile import ProfileError
from sim.faults import Fault, FaultKind
from tests.controller.robot.commission.test_calibrate import (
    PERIOD_S,
    WALL_DEG,
    SimLine,
    all_off_at_full_torque,
    calibrated,
    needs_world,
    no_wait,
    robot_of,
)
from wormcore import protocol as p

with contextlib.suppress(ImportError):  # without sim.world the tests that need it skip
    from sim.world import ServoWorld, World


def run_selftest(
    key: str,
    fault: Fault | None = None,
    *,
    robot: dict[str, Any] | None = None,
    **kwargs: Any,
) -> tuple[SelftestReport, dict[int, tuple[p.TorqueMode, int]]]:
    """The self-test of a fresh robot of world ``key`` (or ``robot``: other SimRobot arguments),
    with ``fault``, against the profile calibrated in world ``key``; and each servo's torque
    mode and max torque afterwards."""
    profile = calibrated(key).profile
    line = SimLine(3, **(robot if robot is not None else robot_of(key)))
    try:
        if fault is not None:
            line.robot.inject(fault)
        report = asyncio.run(
            selftest(line.bus, line.servo_map, profile, period_s=PERIOD_S, sleep=no_wait, **kwargs)
        )
        torque = line.torque()
    finally:
        line.close()
    return report, torque


HEALTHY = [
    "model",
    "no wall",
    pytest.param("stiffness x0.4", marks=needs_world),
    pytest.param("stiffness x2.5", marks=needs_world),
    pytest.param("gain x0.4", marks=needs_world),
    pytest.param("gain x2.5", marks=needs_world),
    pytest.param("world no wall", marks=needs_world),
]
WALLED = [
    "model",
    pytest.param("stiffness x0.4", marks=needs_world),
    pytest.param("stiffness x2.5", marks=needs_world),
]


@pytest.mark.parametrize("key", HEALTHY)
def test_a_healthy_robot_passes_after_its_calibration(key: str) -> None:
    report, torque = run_selftest(key)
    assert report.passed, report.text()
    assert report.failed == []
    for check in report.segments:
        if check.contact_deg is None:
            assert any("no wall within its reach" in note for note in check.notes)
            continue
        assert check.stopped_deg == pytest.approx(check.contact_deg, abs=1.0)
        assert check.felt_at_deg is not None
        assert check.threshold_ma is not None and check.grip_ma is not None
        assert check.grip_ma > check.threshold_ma
        assert check.released_ma is not None and check.release_ma is not None
        assert check.released_ma < check.release_ma
    assert all_off_at_full_torque(torque)
    assert report.duration_s < 25.0  # three segments


@pytest.mark.parametrize("key", WALLED)
def test_a_broken_link_fails_its_segment_it_cannot_press(key: str) -> None:
    report, torque = run_selftest(key, Fault(FaultKind.BROKEN_LINK, servo=6))
    assert report.failed == [1], report.text()
    (reason,) = report.segments[1].reasons
    assert "past the wall" in reason and "cannot press (a broken link?)" in reason
    assert all_off_at_full_torque(torque)


@pytest.mark.parametrize("key", WALLED)
def test_a_weak_servo_is_named(key: str) -> None:
    report, _ = run_selftest(key, Fault(FaultKind.WEAK, servo=10, value=0.3))
    assert report.failed == [2], report.text()
    (reason,) = report.segments[2].reasons
    assert reason.startswith("servo 10 presses with ") and "(weak?)" in reason


def test_a_stuck_servo_is_named() -> None:
    report, _ = run_selftest("model", Fault(FaultKind.STUCK, servo=3))
    assert report.failed == [0], report.text()
    first = report.segments[0].reasons[0]
    assert "servo 3 is at" in first and "stuck" in first


def test_a_dead_servo_fails_its_segment_and_the_others_are_tested() -> None:
    report, torque = run_selftest("model", Fault(FaultKind.DEAD, servo=5))
    assert report.failed == [1]
    assert "no answer from servo 5" in report.segments[1].reasons[0]
    assert report.segments[0].passed and report.segments[2].passed
    assert all(torque[sid][0] is p.TorqueMode.OFF for sid in (6, 7, 8))


@needs_world
def test_servos_fighting_each_other_are_reported() -> None:
    # calibrated healthy; now segment 1's servos draw 300 mA more each, standing still
    fighting = World(servos={sid: ServoWorld(current_offset_ma=300.0) for sid in (5, 6, 7, 8)})
    report, _ = run_selftest("model", robot={"world": fighting})
    assert report.failed == [1], report.text()
    reasons = report.segments[1].reasons
    assert reasons[0].startswith("servo 5 draws 345 mA standing still in free air where the ")
    assert all("fighting its siblings?" in reason for reason in reasons[:4])
    # its grip lets go to the fight's current, which is below the release level at a grip of
    # half of stall (at 0.3 of stall it was above it: "the grip did not let go")
    assert len(reasons) == 4
    assert report.segments[1].released_ma == pytest.approx(345.0, abs=15.0)


def test_the_report_as_json_and_as_a_table() -> None:
    report, _ = run_selftest("model", Fault(FaultKind.BROKEN_LINK, servo=12))
    data = report.as_dict()
    assert json.loads(json.dumps(data)) == data
    assert data["passed"] is False and data["failed"] == [2]
    assert data["segments"][0]["passed"] is True
    assert data["segments"][2]["contact_deg"] == pytest.approx(WALL_DEG, abs=0.5)
    assert data["max_torque_pct"] == 75
    text = report.text()
    assert text.splitlines()[0].startswith("segment  result  contact deg")
    assert "FAIL" in text and "segment 2 FAIL: opened to" in text
    assert text.splitlines()[-1].startswith("selftest FAILED (segments 2) in ")


def test_the_selftest_needs_a_press_calibrated_profile() -> None:
    zero_only = calibrated("model").zero.profile
    line = SimLine(3)
    try:
        with pytest.raises(ProfileError, match="calibrate press"):
            asyncio.run(selftest(line.bus, line.servo_map, zero_only, sleep=no_wait))
    finally:
        line.close()
