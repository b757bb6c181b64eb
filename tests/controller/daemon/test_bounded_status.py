"""Status's logs are bounded: the newest STATUS_LOG_LIMIT entries of ``failures``, ``resumes``,
``refinements`` and ``step_faults``, with ``<key>_total`` and ``<key>_dropped``, so that status
stays one line of the socket (``MAX_LINE_BYTES``) however long the daemon runs."""

from __future__ import annotations

import collections
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import pytest

from controller.bus.bus import Bus
from controller.daemon.faults import StepFaults
from controller.daemon.latch import EstopLatch
from controller.daemon.learn import LearnJob
from controller.daemon.relearn import RelearnSupervisor
from controller.daemon.report import LoopStats, Report
from controller.daemon.state import STATUS_LOG_LIMIT, BoundedLog
from controller.tools import statusview
from sim.backend import parse_fault
from tests.controller.daemon.test_collaborators import FakeBus, FakeHost, link_on, parts, snapshot
from tests.controller.daemon.test_daemon import call, make_config, robot_on, running
from wormcore.wire import MAX_LINE_BYTES, encode_line

pytestmark = pytest.mark.timeout(120)

#: How many entries each log gets in these tests: far past the bound.
FILL = 250
LOGS = ("failures", "resumes", "refinements", "step_faults")
LEVELS = (100.0, 80.0, 0.0, 100.0, 60.0, 40.0)


@pytest.fixture
def short_dir() -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix="bs", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def test_a_bounded_log_keeps_the_newest_and_counts_them_all() -> None:
    log = BoundedLog(range(3), limit=5)
    assert (list(log), log.total, log.dropped, len(log)) == ([0, 1, 2], 3, 0, 3)
    log.extend(range(3, 12))
    assert list(log) == [7, 8, 9, 10, 11] and log[0] == 7 and log[-1] == 11
    assert log[1:3] == [8, 9] and (log.total, log.dropped, log.limit) == (12, 7, 5)
    assert log.as_status("xs", str) == {
        "xs": ["7", "8", "9", "10", "11"],
        "xs_total": 12,
        "xs_dropped": 7,
    }
    assert BoundedLog[int]().limit == STATUS_LOG_LIMIT and not BoundedLog[int]()
    whole = list(range(100))  # a log kept elsewhere as a plain list: status shows its newest
    view = BoundedLog.newest_of(whole)
    assert list(view) == whole[-STATUS_LOG_LIMIT:] and view.total == 100
    assert view.dropped == 100 - STATUS_LOG_LIMIT
    assert BoundedLog.newest_of(log) is log
    with pytest.raises(ValueError, match="at least one entry"):
        BoundedLog(limit=0)


# ---- status with every log full of long entries ---------------------------------------------


def failure(k: int) -> dict[str, Any]:
    return {
        "segment": 2,
        "servos": [9, 10, 11, 12],
        "kind": "weak",
        "reason": "servo 10: presses with 123 mA against its siblings' 456 mA for 3 steps",
        "cycle": 1_000_000 + k,
        "step": 123_456,
        "at_s": 37_037.012,
        "state": "walking",
    }


def resume(k: int) -> dict[str, Any]:
    return {
        "gait": "learned-01345",
        "kept": "reference",
        "working_segments": [0, 1, 3, 4, 5],
        "at_s": 37_037.012,
        "cycle": 1_000_000 + k,
        "reference": "regressive-wave",
        "learned_mm_per_step": 29.7712,
        "kept_mm_per_step": 29.7712,
        "references_mm_per_step": {"two-motion": 29.5312, "regressive-wave": 21.1234},
        "learn_wall_s": 4.21,
        "warm_start": "policy learned-012345",
    }


def refinement(k: int, n_segments: int) -> dict[str, Any]:
    return {
        "gait": "refined-01345",
        "steps_deg": [[LEVELS[(j + s) % 6] for j in range(n_segments)] for s in range(8)],
        "mm_per_s": 93.1,
        "was_mm_per_s": 86.1,
        "steps_measured": 123_456,
        "at_s": 37_037.012,
        "cycle": 1_000_000 + k,
    }


@dataclass
class FakeInjector:
    """What StepFaults asks of a fault injector: injects at once (no separate simulator)."""

    forwards: bool = False
    injected: int = 0

    async def inject(self, fault: Any) -> float:
        self.injected += 1
        return 12.5

    def true_position_mm(self) -> float | None:
        return 1234.5


def full_status(tmp_path: Path, n_segments: int, as_list: bool) -> dict[str, Any]:
    """A report over a robot of ``n_segments`` whose every log got FILL long entries, and the
    status it gives (the failures the runtime's way: a whole list, or a BoundedLog)."""
    config, made = parts(tmp_path, robot={"segments": n_segments})
    relearn: RelearnSupervisor = made["relearn"]
    faults = StepFaults(cast(Any, FakeInjector()))
    ids = made["servo_map"].all_ids
    for k in range(FILL):
        relearn.resumes.append(resume(k))
        relearn.refinements.append(refinement(k, n_segments))
        fault = parse_fault(
            {"kind": "weak", "servo": 10, "factor": 0.5, "duration_s": 12.5}, n_segments, ids
        )
        faults.hold(1_000_000 + k, fault)
    for pending in faults.faults:  # the longest form: failed, with its error
        pending.state, pending.cycle, pending.sim_at_s = "failed", 1_234_567, 37_037.012
        pending.error = "the simulator's control socket /run/wormsim/c.sock did not answer in 2 s"
    job = LearnJob(tuple(range(n_segments)), 200_000, 1000, 3600.0, relearning=True)
    job.result = {
        "mm_per_step": 29.77,
        "mm_per_s": 93.1,
        "source": "learned",
        "warm_start": "gait two-motion",
        "candidates_mm_per_step": {"learned": 29.77, "two-motion": 29.53, "regressive-wave": 21.1},
    }
    relearn.learn_job = job
    records = [failure(k) for k in range(FILL)]
    bus = FakeBus(lost=False, lost_error=None)
    report = Report(
        segments=made["segments"],
        health=made["health"],
        stats=LoopStats(0.02),
        bus=cast(Bus, bus),
        link=link_on(bus, FakeHost()),
        relearn=relearn,
        faults=faults,
        latch=EstopLatch(None),
        wire_time_s=0.0125,
        telemetry_hz=10.0,
        summary_interval_s=60.0,
    )
    snap = snapshot(
        working=tuple(range(n_segments)),
        segment_phases=["gripped"] * n_segments,
        failures=records if as_list else BoundedLog(records),
        # the runtime keeps the last STATS_WINDOW step ends: seven-digit cycles after days
        step_end_cycles=collections.deque(range(9_000_000, 9_002_000)),
    )
    assert config.robot.segments == n_segments
    return report.status(snap)


@pytest.mark.parametrize("as_list", [False, True], ids=["bounded-log", "whole-list"])
@pytest.mark.parametrize("n_segments", [6, 12])
def test_status_with_every_log_full_stays_one_line(
    tmp_path: Path, n_segments: int, as_list: bool
) -> None:
    assert FILL > STATUS_LOG_LIMIT
    status = full_status(tmp_path, n_segments, as_list)
    line = encode_line({"id": 2**31, "ok": True, "result": status})  # as the server answers
    assert len(line) - 1 <= MAX_LINE_BYTES, f"status is {len(line) - 1} bytes"
    for key in LOGS:
        assert len(status[key]) == STATUS_LOG_LIMIT, key
        assert status[f"{key}_total"] == FILL, key
        assert status[f"{key}_dropped"] == FILL - STATUS_LOG_LIMIT, key
    # the newest are kept, oldest first
    newest = [1_000_000 + k for k in range(FILL - STATUS_LOG_LIMIT, FILL)]
    assert [f["cycle"] for f in status["failures"]] == newest
    assert [r["cycle"] for r in status["resumes"]] == newest
    assert [r["cycle"] for r in status["refinements"]] == newest
    assert [f["at_step"] for f in status["step_faults"]] == newest
    assert status["step_faults"][0]["fault"] == {
        "kind": "weak",
        "servo": 10,
        "factor": 0.5,
        "duration_s": 12.5,
    }
    # wormctl says what it left out, and not the counts one by one
    text = statusview.format_status(status)
    dropped = FILL - STATUS_LOG_LIMIT
    assert (
        "older entries left out of status (the newest are shown): "
        f"failures {dropped} of {FILL}, resumes {dropped} of {FILL}, "
        f"refinements {dropped} of {FILL}, step_faults {dropped} of {FILL}"
    ) in text
    assert "_total" not in text and "_dropped" not in text


def test_empty_logs_have_zero_counts_and_wormctl_says_nothing_of_them(tmp_path: Path) -> None:
    _config, made = parts(tmp_path)
    bus = FakeBus(lost=False, lost_error=None)
    report = Report(
        segments=made["segments"],
        health=made["health"],
        stats=LoopStats(0.02),
        bus=cast(Bus, bus),
        link=link_on(bus, FakeHost()),
        relearn=made["relearn"],
        faults=StepFaults(None),
        latch=EstopLatch(None),
        wire_time_s=0.0125,
        telemetry_hz=10.0,
        summary_interval_s=60.0,
    )
    status = report.status(snapshot())
    for key in LOGS:
        assert (status[key], status[f"{key}_total"], status[f"{key}_dropped"]) == ([], 0, 0)
    assert "left out" not in statusview.format_status(status)


async def test_a_waiting_step_fault_takes_effect_though_status_dropped_it(tmp_path: Path) -> None:
    injector = FakeInjector()
    faults = StepFaults(cast(Any, injector))
    _config, made = parts(tmp_path)
    ids = made["servo_map"].all_ids

    def fault(servo: int) -> Any:
        return parse_fault({"kind": "dead", "servo": servo}, 6, ids)

    faults.hold(5, fault(9))  # the oldest: status will have dropped it when its step comes
    for _ in range(FILL):
        faults.hold(1_000_000, fault(13))
    faults.hold(5, fault(17))
    assert faults.held
    assert all(f["at_step"] == 1_000_000 for f in faults.as_status()["step_faults"][:-1])
    faults.began(5, 400)
    assert faults.due
    await faults.forward()
    assert injector.injected == 2  # both faults of step 5, the dropped one too
    # a clear reaches the waiting faults that status no longer shows
    assert faults.drop(13, None, made["servo_map"].ids) == FILL
    status = faults.as_status()
    assert status["step_faults_total"] == FILL + 2
    assert status["step_faults"][-1]["state"] == "injected"
    assert {f["state"] for f in status["step_faults"][:-1]} == {"cleared"}


async def test_status_over_the_socket_stays_bounded_with_many_step_faults(short_dir: Path) -> None:
    async with running(make_config(short_dir, "bounded-faults"), robot_on()) as (path, _task):
        for k in range(STATUS_LOG_LIMIT + 5):
            await call(path, "fault", action="inject", kind="dead", servo=10, at_step=1000 + k)
        status = await call(path, "status")
        assert len(status["step_faults"]) == STATUS_LOG_LIMIT
        assert status["step_faults_total"] == STATUS_LOG_LIMIT + 5
        assert status["step_faults_dropped"] == 5
        assert status["step_faults"][0]["at_step"] == 1005
        assert status["failures_total"] == 0 and status["resumes_total"] == 0
