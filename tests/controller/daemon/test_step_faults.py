"""Faults at a gait step (``fault`` with ``at_step``): in-process, and forwarded to a wormsim."""

from __future__ import annotations

import asyncio
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.bus.bus import Bus
from controller.daemon.runtime import Runtime
from controller.tools.wormctl import request
from sim.control import SimControlClient
from sim.faults import Fault
from sim.robot import SimRobot
from tests.controller.daemon.test_daemon import call, make_config, running
from wormcore.params import RobotParams

pytestmark = pytest.mark.timeout(120)

Event = tuple[str, int, int]  # (what, the runtime's cycle count, its steps_done)


@pytest.fixture
def short_dir() -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix="sf", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def watched(monkeypatch: pytest.MonkeyPatch) -> list[Event]:
    """Every goal packet and every fault injected, with the cycle and step they came in."""
    events: list[Event] = []
    runtimes: list[Runtime] = []
    start, write_goals, inject = Runtime.start, Bus.write_goals, SimRobot.inject

    async def started(self: Runtime) -> None:
        runtimes.append(self)
        await start(self)

    def note(what: str) -> None:
        if runtimes:
            events.append((what, runtimes[0].health.cycle, runtimes[0].steps_done))

    async def goals(self: Bus, angles_deg: Any, goal_time_s: float | None = None) -> None:
        note("goals")
        await write_goals(self, angles_deg, goal_time_s)

    def injected(self: SimRobot, fault: Fault) -> float:
        note(f"inject {fault.describe()}")
        return inject(self, fault)

    monkeypatch.setattr(Runtime, "start", started)
    monkeypatch.setattr(Bus, "write_goals", goals)
    monkeypatch.setattr(SimRobot, "inject", injected)
    return events


async def wait_for(path: Path, done: Any, timeout_s: float = 60.0) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while loop.time() < deadline:
        status: dict[str, Any] = await call(path, "status")
        if done(status):
            return status
        await asyncio.sleep(0.05)
    raise AssertionError(
        f"not reached in {timeout_s} s: {status['state']} ({status['reason']}) {status['gait']} "
        f"{status['loop']} {status['bus']} {status['step_faults']}"
    )


async def test_a_step_fault_takes_effect_as_its_step_begins(short_dir, watched):
    robot = SimRobot(RobotParams())
    async with running(make_config(short_dir, "step-fault"), robot) as (path, _task):
        pending = await call(
            path, "fault", action="inject", servo=10, kind="stuck", at_step=3, duration_s=30
        )
        assert pending == {"pending": "stuck on servo 10 for 30 s", "at_step": 3, "duration_s": 30}
        assert robot.active_faults() == [] and robot.pending_faults() == []  # the daemon holds it
        await call(path, "walk")
        status = await wait_for(path, lambda s: s["gait"]["step"] >= 4)
    (record,) = status["step_faults"]
    assert record["state"] == "injected" and record["error"] is None
    assert record["fault"] == {"kind": "stuck", "servo": 10, "duration_s": 30.0}
    # the onset is the cycle in which step 3 began: the one in which step 2 ended
    assert record["cycle"] == status["step_end_cycles"][2]
    assert record["sim_at_s"] is not None
    # and it went in after the last goals of step 2 and before the first goals of step 3
    (at,) = [i for i, e in enumerate(watched) if e[0].startswith("inject")]
    assert watched[at] == ("inject stuck on servo 10 for 30 s", record["cycle"], 3)
    assert watched[at - 1] == ("goals", record["cycle"] - 1, 2)
    assert watched[at + 1] == ("goals", record["cycle"], 3)
    assert all(e[2] <= 2 for e in watched[:at]) and all(e[2] >= 3 for e in watched[at:])


async def test_step_fault_arguments_are_checked_and_a_clear_drops_waiting_ones(short_dir):
    robot = SimRobot(RobotParams())
    async with running(make_config(short_dir, "step-fault-args"), robot) as (path, _task):

        async def refused(**args: Any) -> str:
            reply = await request(path, "fault", {"action": "inject", **args})
            assert not reply["ok"] and reply["error"]["code"] == "bad_args", reply
            return str(reply["error"]["message"])

        assert "at_step must be >= 0" in await refused(servo=1, kind="dead", at_step=-1)
        assert "'at_step' must be int" in await refused(servo=1, kind="dead", at_step=1.5)
        assert "no servo with ID 99" in await refused(servo=99, kind="dead", at_step=4)
        assert "duration_s: expected a duration in seconds > 0" in await refused(
            servo=1, kind="dead", at_step=4, duration_s=0
        )
        await call(path, "fault", action="inject", segment=1, kind="dead", at_step=40)
        await call(path, "fault", action="inject", servo=9, kind="dead", at_step=40)
        await call(path, "fault", action="inject", servo=21, kind="dead", at_step=40)
        # servo 6 is in segment 1: a clear of it covers segment 1's fault, not servo 9's
        assert (await call(path, "fault", action="clear", servo=6))["cleared"] == 1
        assert (await call(path, "fault", action="clear", segment=2))["cleared"] == 1  # servo 9
        await call(path, "walk")
        status = await wait_for(path, lambda s: s["gait"] is not None and s["gait"]["step"] >= 2)
        assert "has begun already" in await refused(servo=1, kind="dead", at_step=0)
        assert [f["state"] for f in status["step_faults"]] == ["cleared", "cleared", "pending"]
        assert (await call(path, "fault", action="clear"))["cleared"] == 1
        status = await call(path, "status")
        assert [f["state"] for f in status["step_faults"]] == ["cleared"] * 3
    assert robot.active_faults() == [] and robot.pending_faults() == []


async def test_faults_go_to_a_separate_simulator_through_its_control_socket(short_dir, processes):
    control = short_dir / "sim.sock"
    _sim, tty = processes.wormsim("--pty", "--control", str(control), must_live=True)
    config = make_config(
        short_dir, "unused", bus={"port": tty}, sim={"control_socket": str(control)}
    )
    simulator = SimControlClient(control)
    try:
        async with running(config) as (path, _task):
            result = await call(path, "fault", action="inject", servo=3, kind="weak", factor=0.5)
            assert result == {"injected": "weak on servo 3 (factor=0.5)", "duration_s": None}
            listed = await simulator.request("faults")
            assert listed["active"] == [{"kind": "weak", "servo": 3, "factor": 0.5}]
            await call(path, "fault", action="inject", servo=14, kind="dead", at_step=2)
            assert (await simulator.request("faults"))["active"] == listed["active"]
            await call(path, "walk")
            status = await wait_for(path, lambda s: s["step_faults"][0]["state"] != "pending")
            (record,) = status["step_faults"]
            assert record["state"] == "injected", record
            assert record["cycle"] == status["step_end_cycles"][1]
            assert record["sim_at_s"] > 0.0
            listed = await simulator.request("faults")
            assert {"kind": "dead", "servo": 14} in listed["active"]
            bad = await request(path, "fault", {"action": "clear", "servo": 99})
            assert bad["error"]["code"] == "bad_args" and "no servo with ID 99" in str(bad)
            assert (await call(path, "fault", action="clear"))["cleared"] == 2
            assert (await simulator.request("faults"))["active"] == []
    finally:
        await simulator.close()


async def test_an_unreachable_control_socket_is_an_error_reply_never_a_crash(short_dir, processes):
    _sim, tty = processes.wormsim("--pty", must_live=True)  # no --control
    nowhere = short_dir / "nowhere.sock"
    config = make_config(
        short_dir, "unused", bus={"port": tty}, sim={"control_socket": str(nowhere)}
    )
    async with running(config) as (path, task):
        reply = await request(path, "fault", {"action": "inject", "servo": 3, "kind": "dead"})
        assert reply["error"]["code"] == "sim_unreachable"
        assert f"no simulator control socket at {nowhere}" in reply["error"]["message"]
        await call(path, "fault", action="inject", servo=3, kind="dead", at_step=1)
        await call(path, "walk")
        status = await wait_for(path, lambda s: s["step_faults"][0]["state"] != "pending")
        (record,) = status["step_faults"]
        assert record["state"] == "failed"
        assert f"no simulator control socket at {nowhere}" in record["error"]
        steps = status["gait"]["step"]
        status = await wait_for(path, lambda s: s["gait"]["step"] >= steps + 2)
        assert status["state"] == "walking" and not task.done()


async def test_without_a_simulator_there_is_no_fault_injection(short_dir, processes):
    _sim, tty = processes.wormsim("--pty", must_live=True)
    async with running(make_config(short_dir, "unused", bus={"port": tty})) as (path, _task):
        reply = await request(path, "fault", {"action": "inject", "servo": 3, "kind": "dead"})
        assert reply["error"]["code"] == "not_sim"
        assert "sim.control_socket" in reply["error"]["message"]
