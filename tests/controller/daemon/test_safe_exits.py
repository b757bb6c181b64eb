"""Every way out of wormd leaves the servos in a safe state, read back from the simulator.

SIGTERM with ``safety.on_shutdown: hold``: the light hold is sent (no servo left pressing near
stall); an unexpected exception in the loop: torque off, exit 1; a goal that is not finite is
never sent; the watchdog follows the loop's progress, not a count of overruns. (SIGKILL and the
watchdog's abort are covered by the ExecStopPost helper: tests/controller/tools/test_safestop.py.)
"""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import socket
import tempfile
from pathlib import Path

import pytest
import structlog

from controller.daemon import main as daemon
from controller.daemon.report import OVERRUN_MIN_CYCLES
from controller.daemon.runtime import HOLD_PRESS_DEG, Runtime
from controller.daemon.sdnotify import Notifier
from controller.robot.segments import ServoMap
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from tests.controller.daemon.test_daemon import (  # the daemon's end-to-end fixtures
    call,
    make_config,
    robot_on,
    running,
)
from wormcore.params import ServoSpec
from wormcore.protocol import TorqueMode

pytestmark = pytest.mark.timeout(120)

STALL_NM = ServoSpec().max_torque_nm


@pytest.fixture
def short_dir():
    path = Path(tempfile.mkdtemp(prefix="wx", dir="/tmp"))  # a socket path must be short
    yield path
    shutil.rmtree(path, ignore_errors=True)


def settle(robot: SimRobot, seconds: float = 1.0) -> None:
    """Let the simulated servos act on the last goals they were sent, with no daemon."""
    robot.advance_to(robot.clock.now() + seconds)


def hardest_press(robot: SimRobot) -> float:
    """The largest torque any servo exerts, as a fraction of stall."""
    return max(abs(s.torque_nm) for s in robot.servo_states()) / STALL_NM


async def walk_until_pressing(path: Path, robot: SimRobot, timeout_s: float = 10.0) -> float:
    """Walk until some servo presses at over 70 % of stall (a step's grip); the press."""
    await call(path, "walk")
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        press = hardest_press(robot)
        if press > 0.7:
            return press
        await asyncio.sleep(0.01)
    raise AssertionError(f"no servo pressed over 70 % of stall in {timeout_s} s")


async def test_sigterm_while_walking_sends_the_light_hold(short_dir):
    robot = robot_on()
    config = make_config(short_dir, "exit-hold", safety={"on_shutdown": "hold"})
    async with running(config, robot) as (path, _task):
        walking_press = await walk_until_pressing(path, robot)
    # running() sent SIGTERM while the robot pressed, and saw exit status 0
    settle(robot)
    states = robot.servo_states()
    assert {s.torque_mode for s in states} == {TorqueMode.ON}  # hold: torque stays on
    press = hardest_press(robot)
    assert press < 0.6 < walking_press, (press, walking_press)
    # every goal is where its segment stands, or a light press beyond it
    servo_map = ServoMap.default(6)
    for state in states:
        goal = servo_map.servo_angle_deg(state.servo_id, state.goal_deg)
        at = servo_map.servo_angle_deg(state.servo_id, state.position_deg)
        assert goal <= at + HOLD_PRESS_DEG + 0.5, (state, goal, at)


async def test_an_exception_in_the_loop_turns_torque_off_and_exits_1(short_dir, monkeypatch):
    robot = robot_on()
    name = "exit-crash"
    config = make_config(short_dir, name, safety={"on_shutdown": "hold"})
    original = Runtime._advance
    armed = asyncio.Event()

    def advance(self, now_s, angles, grips, currents):
        if armed.is_set():
            raise ValueError("cannot convert float NaN to integer")  # a bug, as once seen
        original(self, now_s, angles, grips, currents)

    monkeypatch.setattr(Runtime, "_advance", advance)
    register_robot(name, robot)
    try:
        task = asyncio.create_task(daemon.run(config, Notifier(None)))
        path = Path(config.socket.path)
        for _ in range(200):
            if os.path.exists(path):  # noqa: ASYNC240 - a stat
                break
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        await walk_until_pressing(path, robot)
        with structlog.testing.capture_logs() as logs:
            armed.set()
            status = await asyncio.wait_for(task, 10)
    finally:
        unregister(name)
    assert status == daemon.EXIT_FAILURE
    assert {s.torque_mode for s in robot.servo_states()} == {TorqueMode.OFF}
    failed = [entry for entry in logs if entry["event"] == "control_loop_failed"]
    assert len(failed) == 1 and failed[0]["torque_off"] is True  # the traceback, logged once
    assert any(entry["event"] == "emergency_stop" for entry in logs)
    assert not os.path.exists(path)  # noqa: ASYNC240 - the socket is removed as on any exit


async def test_a_goal_that_is_not_finite_is_never_sent(short_dir, monkeypatch):
    robot = robot_on()
    original = Runtime._advance
    armed = asyncio.Event()

    def advance(self, now_s, angles, grips, currents):
        original(self, now_s, angles, grips, currents)
        if armed.is_set() and self.goal_angles is not None:
            self.goal_angles[2] = math.nan  # a bug upstream of the bus

    monkeypatch.setattr(Runtime, "_advance", advance)
    async with running(make_config(short_dir, "exit-nan"), robot) as (path, _task):
        await call(path, "walk")
        await asyncio.sleep(0.3)
        with structlog.testing.capture_logs() as logs:
            armed.set()
            await asyncio.sleep(0.5)
            status = await call(path, "status")
            armed.clear()
        assert status["state"] == "walking"  # the daemon lives on
        uncounted = status["misses_not_counted"]  # what the host's starvation explained
        assert set(uncounted) == {"host_late_misses", "misses_disproved", "servos"}
        assert status["loop"]["refused_goals"] > 5
        refused = [entry for entry in logs if entry["event"] == "goal_not_finite"]
        assert len(refused) == 1 and refused[0]["segments"] == [2]  # once per spell
        goals = [s.goal_deg for s in robot.servo_states()]
        assert all(math.isfinite(g) for g in goals), goals


def test_goals_are_clamped_to_the_geometry_and_non_finite_ones_skipped():
    servo_map = ServoMap.build(((1, 2, 3, 4), (5, 6, 7, 8)), limits_deg=(0.0, 110.0))
    goals = servo_map.goals_deg([1e9, math.nan])
    assert set(goals) == {1, 2, 3, 4}  # segment 1's servos get no goal: they keep theirs
    assert {servo_map.servo_angle_deg(sid, g) for sid, g in goals.items()} == {110.0}
    assert servo_map.unusable([1e9, math.nan], (0, 1)) == [1]
    low = servo_map.goals_deg([-40.0, math.inf])
    assert {servo_map.servo_angle_deg(sid, g) for sid, g in low.items()} == {0.0}
    with pytest.raises(ValueError, match="low < high"):
        ServoMap.build(((1, 2, 3, 4),), limits_deg=(10.0, 10.0))


async def test_the_watchdog_follows_progress_not_overruns(short_dir, monkeypatch):
    """Every cycle overruns (a line slower than the period): the loop still pings, and status
    and STATUS= say it overruns. A stalled loop: no pings."""
    notify_path = short_dir / "notify"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(notify_path))
    receiver.setblocking(False)
    notifier = Notifier(str(notify_path), watchdog_usec=400_000)  # a ping every 0.1 s
    loop = asyncio.get_running_loop()
    original = Runtime._cycle
    stall = asyncio.Event()
    stalled = asyncio.Event()

    async def slow_cycle(self, now_s):
        await asyncio.sleep(1.6 * self.period_s)  # each cycle ends after the next deadline
        if stall.is_set():
            stalled.set()
            await asyncio.sleep(1.5)
            stall.clear()
        await original(self, now_s)

    monkeypatch.setattr(Runtime, "_cycle", slow_cycle)

    async def messages(seconds: float) -> list[str]:
        got: list[str] = []
        end = loop.time() + seconds
        while loop.time() < end:
            try:
                got.append(receiver.recv(4096).decode())
            except BlockingIOError:
                await asyncio.sleep(0.01)
        return got

    config = make_config(short_dir, "exit-watchdog", loop={"summary_interval_s": 0.5})
    try:
        async with running(config, robot_on(), notifier) as (path, _task):
            got = await messages(2.0)
            pings = sum(m == "WATCHDOG=1" for m in got)
            # ~ every 0.1 s although every cycle overran (the old rule, no ping after three
            # overruns in a row, sent none at all)
            assert pings >= 8, got
            for _ in range(40):  # until the window holds OVERRUN_MIN_CYCLES cycles of ~60 ms
                status = await call(path, "status")
                if status["loop"]["cycles"] > OVERRUN_MIN_CYCLES:
                    break
                got += await messages(0.25)
            assert status["loop"]["overrun_fraction"] > 0.9
            assert "overrunning" in status["loop"]["overrunning"]
            assert "set loop.period_s >=" in status["loop"]["overrunning"]
            got += await messages(0.6)  # and a summary after it
            statuses = [m for m in got if m.startswith("STATUS=")]
            assert any("overrunning" in m for m in statuses), statuses
            stall.set()
            await asyncio.wait_for(stalled.wait(), 5.0)  # the stalled cycle has begun
            await messages(0.05)  # what the cycles before it sent
            during = await messages(1.0)
            assert "WATCHDOG=1" not in during  # a cycle 1.5 s late: the loop is not progressing
    finally:
        receiver.close()
