"""wormd end to end: the real daemon on the simulated robot, driven through its socket."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.daemon import main as daemon
from controller.daemon.config import config_from_mapping
from controller.daemon.relearn import RelearnSupervisor
from controller.daemon.runtime import Runtime
from controller.daemon.sdnotify import Notifier
from controller.daemon.server import AlreadyRunningError
from controller.tools.wormctl import Connection, request
from learning.baselines import two_motion
from learning.mdp import GaitMDP
from learning.runs import TrainConfig, TrainResult
from learning.store import save_result
from learning.warm import gait_policy
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from wormcore.params import Course, RobotParams
from wormcore.protocol import TorqueMode

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def short_dir():
    path = Path(tempfile.mkdtemp(prefix="wd", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def make_config(short_dir: Path, name: str, **sections):
    data: dict[str, object] = {
        "bus": {"port": f"sim://{name}", "baud": 460_800},  # the test robots answer at once
        "socket": {"path": str(short_dir / "wormd.sock")},
        "loop": {"period_s": 0.03},
        "logging": {"level": "warning", "format": "json"},
        "state_dir": str(short_dir / "state"),
    }
    for key, value in sections.items():
        section = data.setdefault(key, {})
        assert isinstance(section, dict)
        section.update(value)
    return config_from_mapping(data)


@contextlib.asynccontextmanager
async def running(config, robot: SimRobot | None = None, notifier: Notifier | None = None):
    """The daemon in this event loop (its own task), on ``robot`` if given."""
    name = config.bus.port.removeprefix("sim://")
    if robot is not None:
        register_robot(name, robot)
    task = asyncio.create_task(daemon.run(config, notifier or Notifier(None)))
    path = Path(config.socket.path)
    try:
        for _ in range(600):
            if task.done():
                task.result()  # raises what stopped it
            if os.path.exists(path):  # noqa: ASYNC240 - a stat, no I/O worth a thread
                reply = await request(path, "status")
                if reply["ok"]:
                    break
            await asyncio.sleep(0.05)
        else:
            raise AssertionError(f"wormd did not answer status within 30 s on {path}")
        yield path, task
    finally:
        if not task.done():
            if signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:  # not installed: it would
                task.cancel()  # kill the test process; the daemon has not started its loop
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            else:
                os.kill(os.getpid(), signal.SIGTERM)  # the daemon's handler: a safe stop
                assert await asyncio.wait_for(task, 10) == 0
        if robot is not None:
            unregister(name)


async def call(path: Path, cmd: str, **args):
    reply = await request(path, cmd, args or None)
    assert reply["ok"], reply
    return reply["result"]


async def walk_for(path: Path, seconds: float, **args):
    await call(path, "walk", **args)
    await asyncio.sleep(seconds)
    return await call(path, "status")


def robot_on(wall_mm: float = 250.0) -> SimRobot:
    return SimRobot(RobotParams(course=Course(wall_width_mm=wall_mm)))


async def test_walk_moves_toward_the_target_and_odometry_agrees(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "e2e-walk"), robot) as (path, _task):
        before = robot.true_position_mm
        status = await walk_for(path, 4.0)
        assert status["state"] == "walking" and status["gait"]["name"] == "two-motion"
        moved = robot.true_position_mm - before
        assert moved > 150.0, status
        assert status["odometry_mm"] == pytest.approx(status["sim"]["true_position_mm"], rel=0.10)
        assert status["sim"]["true_position_mm"] == pytest.approx(robot.true_position_mm, abs=40)
        assert status["loop"]["cycles"] > 50
        assert len(status["segments"]) == 6
        assert all(len(seg["servos"]) == 4 for seg in status["segments"])
        servo = status["segments"][0]["servos"][0]
        assert {"id", "ok", "position_deg", "current_ma", "temperature_c", "voltage_v"} <= set(
            servo
        )
        assert servo["temperature_c"] is not None and servo["voltage_v"] is not None


async def test_a_lockstep_clock_stands_until_a_command_moves_the_robot(short_dir):
    # the harness's runs begin their walk on the same cycle on any machine: until then the
    # lockstep daemon has run its first cycle only, whatever status, gaits or fault asked
    config = make_config(short_dir, "e2e-lockstep", loop={"clock": "lockstep"})
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=250.0)), lockstep_s=0.03)
    async with running(config, robot) as (path, _task):
        await asyncio.sleep(0.5)
        await call(path, "gaits")
        await call(path, "fault", action="inject", kind="dead", servo=3, at_step=50)
        assert (await call(path, "status"))["loop"]["cycles"] == 1
        await call(path, "walk")
        for _ in range(100):
            status = await call(path, "status")
            if status["loop"]["cycles"] > 100:
                break
            await asyncio.sleep(0.02)
        assert status["loop"]["cycles"] > 100 and status["state"] == "walking"


async def test_stop_finishes_the_step_and_holds(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "e2e-stop"), robot) as (path, _task):
        await walk_for(path, 1.5)
        reply = await call(path, "stop")
        assert reply["state"] in ("stopping", "holding")
        for _ in range(60):
            status = await call(path, "status")
            if status["state"] == "holding":
                break
            await asyncio.sleep(0.05)
        assert status["state"] == "holding"
        held_at = robot.true_position_mm
        await asyncio.sleep(1.0)
        assert robot.true_position_mm == pytest.approx(held_at, abs=0.5)
        status = await call(path, "status")
        assert any(seg["gripping"] for seg in status["segments"])  # held by gripping


async def test_estop_turns_every_servo_off(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "e2e-estop"), robot) as (path, _task):
        await walk_for(path, 0.8)
        result = await call(path, "estop")
        assert result["state"] == "estop"
        assert all(s.torque_mode is TorqueMode.OFF for s in robot.servo_states())
        status = await call(path, "status")
        assert status["state"] == "estop" and status["torque"] == "off"
        # the estop latches: walking again needs arm first, which leaves the torque off
        reply = await request(path, "walk")
        assert reply["error"]["code"] == "estopped"
        await call(path, "arm")
        assert all(s.torque_mode is TorqueMode.OFF for s in robot.servo_states())
        await call(path, "walk")
        await asyncio.sleep(0.3)
        assert all(s.torque_mode is TorqueMode.ON for s in robot.servo_states())


# The two-motion gait needs its ends to press differently hard; 20 mm wider than the default,
# the wall is at 106 deg of the 110 the segments can open, so both ends press at the limit alike
# and it crawls at 3 mm/step (measured): the regressive wave, which needs no such difference, is
# the gait for that pipe. Neither run changes the config: the grips are found by current.
@pytest.mark.parametrize(("wall_mm", "gait"), [(230.0, "two-motion"), (270.0, "regressive-wave")])
async def test_grip_by_current_on_walls_of_other_widths(short_dir, wall_mm, gait):
    # in lockstep, so the same cycles are judged on any machine (on the real clock the odometry
    # after 4 s read 380 of 422 mm one run in two, and 420 the other)
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=wall_mm)), lockstep_s=0.03)
    name = f"e2e-wall{int(wall_mm)}"
    config = make_config(short_dir, name, loop={"clock": "lockstep"})
    async with running(config, robot) as (path, _task):
        grips = set()
        await call(path, "walk", gait=gait)
        for _ in range(4000):
            status = await call(path, "status")
            grips |= {seg["index"] for seg in status["segments"] if seg["gripping"]}
            if status["loop"]["cycles"] >= 133:  # 4 s
                break
            await asyncio.sleep(0.001)
        assert grips == set(range(6))  # every segment found the wall by its current
        assert robot.true_position_mm > 100.0, status
        assert status["loop"]["step_timeouts"] == 0
        assert status["odometry_mm"] == pytest.approx(robot.true_position_mm, rel=0.10)


async def test_bad_input_gets_errors_and_the_daemon_keeps_walking(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "e2e-bad"), robot) as (path, _task):
        await call(path, "walk")
        reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 20)
        hello = json.loads(await reader.readline())
        assert hello["event"] == "hello" and hello["version"] == 1

        async def send(raw: bytes):
            writer.write(raw + b"\n")
            await writer.drain()
            return json.loads(await reader.readline())

        assert (await send(b"{not json"))["error"]["code"] == "bad_json"
        assert (await send(b"[1, 2]"))["error"]["code"] == "bad_request"
        assert (await send(b'{"id": 1, "cmd": "fly"}'))["error"]["code"] == "unknown_command"
        bad = await send(b'{"id": 2, "cmd": "walk", "args": {"steps": "many"}}')
        assert bad["id"] == 2 and bad["error"]["code"] == "bad_args"
        bad = await send(b'{"id": 3, "cmd": "walk", "args": {"gait": "moonwalk"}}')
        assert bad["error"]["code"] == "bad_args" and "two-motion" in bad["error"]["message"]
        bad = await send(b'{"id": 4, "cmd": "status", "args": {"verbose": true}}')
        assert bad["error"]["code"] == "bad_args"
        writer.write(b'{"id": 5, "cmd": "sta')  # and leave mid-line
        writer.close()
        # an oversized line closes that connection only
        r2, w2 = await asyncio.open_unix_connection(str(path), limit=1 << 20)
        await r2.readline()
        w2.write(b"x" * (70 * 1024) + b"\n")
        with contextlib.suppress(ConnectionError):
            await w2.drain()
        rest = await asyncio.wait_for(r2.read(), 5)
        assert b"line_too_long" in rest or rest == b""
        w2.close()
        before = robot.true_position_mm
        await asyncio.sleep(1.0)
        status = await call(path, "status")
        assert status["state"] == "walking" and robot.true_position_mm > before


async def test_fifty_clients_at_once(short_dir):
    # one user here, so the per-user cap (16 by default) is raised to the whole limit
    config = make_config(short_dir, "e2e-fifty", socket={"max_clients_per_uid": 64})
    async with running(config, robot_on()) as (path, _task):
        await call(path, "walk")
        replies = await asyncio.gather(*(request(path, "status") for _ in range(50)))
        assert all(r["ok"] and r["result"]["state"] == "walking" for r in replies)


async def test_one_user_over_the_per_user_cap_is_told_busy_but_estop_gets_through(short_dir):
    robot = robot_on()
    config = make_config(short_dir, "e2e-cap", socket={"max_clients_per_uid": 2})
    async with running(config, robot) as (path, _task):
        await call(path, "walk")
        async with await Connection.open(path), await Connection.open(path):
            refused = await request(path, "status")
            assert (
                refused["error"]["code"] == "busy"
                and "limit per user is 2" in (refused["error"]["message"])
            )
            stopped = await request(path, "estop")
            assert stopped["ok"] and stopped["result"]["state"] == "estop"
        assert all(s.torque_mode is TorqueMode.OFF for s in robot.servo_states())


async def test_watch_streams_telemetry(short_dir):
    async with running(make_config(short_dir, "e2e-watch"), robot_on()) as (path, _task):
        await call(path, "walk")
        async with await Connection.open(path) as connection:
            reply = await connection.call("watch")
            assert reply["ok"]
            events = [(await connection.next_event())[0] for _ in range(5)]
        assert all(e["event"] == "telemetry" for e in events)
        assert events[-1]["t_s"] > events[0]["t_s"]
        assert {"state", "step", "odometry_mm", "true_position_mm"} <= set(events[-1])


async def test_fault_injection_through_the_socket(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "e2e-fault"), robot) as (path, _task):
        result = await call(path, "fault", action="inject", servo=7, kind="weak", factor=0.5)
        assert "weak" in result["injected"]
        assert robot.active_faults()
        bad = await request(path, "fault", {"action": "inject", "servo": 7, "kind": "melt"})
        assert bad["error"]["code"] == "bad_args"
        assert (await call(path, "fault", action="clear"))["cleared"] >= 1
        assert not robot.active_faults()


async def test_a_second_daemon_on_the_same_socket_is_refused(short_dir):
    config = make_config(short_dir, "e2e-first")
    async with running(config, robot_on()) as (path, _task):
        second = make_config(short_dir, "e2e-second")
        with pytest.raises(AlreadyRunningError, match="another wormd"):
            await daemon.run(second, Notifier(None))
        assert (await request(path, "status"))["ok"]  # the first one is untouched


async def test_sd_notify_ready_watchdog_and_no_watchdog_while_the_loop_stalls(
    short_dir, monkeypatch
):
    notify_path = short_dir / "notify"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(notify_path))
    receiver.setblocking(False)
    notifier = Notifier(str(notify_path), watchdog_usec=400_000)  # ping every 0.1 s
    loop = asyncio.get_running_loop()
    stall = asyncio.Event()
    original = Runtime._cycle

    async def cycle(self, now_s):
        if stall.is_set():  # a hung bus transaction: this cycle does not end for 1.5 s
            await asyncio.sleep(1.5)
            stall.clear()
        await original(self, now_s)

    monkeypatch.setattr(Runtime, "_cycle", cycle)

    async def messages(seconds: float) -> list[str]:
        got: list[str] = []
        end = loop.time() + seconds
        while loop.time() < end:
            try:
                got.append(receiver.recv(4096).decode())
            except BlockingIOError:
                await asyncio.sleep(0.01)
        return got

    try:
        config = make_config(short_dir, "e2e-notify")
        async with running(config, robot_on(), notifier) as (path, _task):
            first = await messages(1.0)
            assert any("READY=1" in m.split("\n") for m in first)
            assert sum(m == "WATCHDOG=1" for m in first) >= 5
            stall.set()
            await asyncio.sleep(0.2)
            during = await messages(1.0)
            assert "WATCHDOG=1" not in during
            assert (await request(path, "status"))["ok"]  # the daemon itself still answers
            after = await messages(1.0)
            assert "WATCHDOG=1" in after  # and pings again once the loop keeps time
        final = await messages(0.3)
        assert "STOPPING=1" in final
    finally:
        receiver.close()


async def wait_for_learning(path: Path, timeout_s: float = 60.0) -> Any:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        status = await call(path, "status")
        if status["learning"]["state"] != "running":
            return status
        await asyncio.sleep(0.2)
    raise AssertionError("learning did not end")


async def test_learn_runs_beside_the_loop_and_adds_a_stored_gait(short_dir):
    robot = robot_on()
    config = make_config(short_dir, "e2e-learn")
    async with running(config, robot) as (path, _task):
        await call(path, "walk")
        job = await call(path, "learn", trials=200, steps=20, budget_s=60)
        assert job["state"] == "running" and job["working_segments"] == [0, 1, 2, 3, 4, 5]
        again = await request(path, "learn", {"trials": 10})
        assert again["error"]["code"] == "refused"
        cycles_before = (await call(path, "status"))["loop"]["cycles"]
        status = await wait_for_learning(path)
        assert status["learning"]["state"] == "done", status["learning"]
        assert status["learning"]["gait"] == "learned-012345"
        assert status["learning"]["trials_done"] == 200
        assert status["state"] == "walking"  # it kept walking all along
        assert status["loop"]["cycles"] > cycles_before
        assert (short_dir / "state" / "learned-012345.npz").is_file()
        names = [g["name"] for g in (await call(path, "gaits"))["gaits"]]
        assert "learned-012345" in names
        assert (await call(path, "walk", gait="learned-012345"))["gait"] == "learned-012345"
    # a restarted daemon finds the stored gait
    async with running(make_config(short_dir, "e2e-learn2"), robot_on()) as (path, _task):
        names = [g["name"] for g in (await call(path, "gaits"))["gaits"]]
        assert "learned-012345" in names
        assert (await call(path, "status"))["gait_files_ignored"] == []


async def test_learning_over_its_budget_keeps_nothing(short_dir):
    async with running(make_config(short_dir, "e2e-budget"), robot_on()) as (path, _task):
        await call(path, "learn", budget_s=0.5)  # the paper's full budget cannot fit
        status = await wait_for_learning(path, 20.0)
        assert status["learning"]["state"] == "over_budget"
        assert "budget" in status["learning"]["message"]
        assert not list((short_dir / "state").glob("*.npz"))


async def test_a_corrupt_gait_file_is_reported_and_ignored(short_dir):
    state = short_dir / "state"
    state.mkdir()
    (state / "learned-012345.npz").write_bytes(b"PK\x03\x04 not really a zip")
    async with running(make_config(short_dir, "e2e-corrupt"), robot_on()) as (path, _task):
        status = await call(path, "status")
        (ignored,) = status["gait_files_ignored"]
        assert ignored["file"].endswith("learned-012345.npz") and ignored["error"]
        names = [g["name"] for g in (await call(path, "gaits"))["gaits"]]
        assert "learned-012345" not in names
        await call(path, "walk")  # and the daemon works as ever


@pytest.mark.parametrize(("mode", "torque"), [("hold", TorqueMode.ON), ("relax", TorqueMode.OFF)])
async def test_the_safe_stop_at_sigterm_holds_or_relaxes_per_config(short_dir, mode, torque):
    robot = robot_on()
    config = make_config(short_dir, f"e2e-stop-{mode}", safety={"on_shutdown": mode})
    async with running(config, robot) as (path, _task):
        await walk_for(path, 1.0)
    # running() sent SIGTERM and saw exit status 0
    assert all(s.torque_mode is torque for s in robot.servo_states())


async def test_a_dead_servo_fails_its_segment_until_cleared(short_dir):
    robot = robot_on()
    async with running(make_config(short_dir, "e2e-health"), robot) as (path, _task):
        await call(path, "fault", action="inject", servo=10, kind="dead")
        await asyncio.sleep(0.5)
        status = await call(path, "status")
        segments = status["segments"]
        assert segments[2]["health"] == "failed"
        assert segments[2]["reason"] == "servo 10: no reply for 3 cycles"
        assert all(seg["health"] == "ok" for k, seg in enumerate(segments) if k != 2)
        assert status["working_segments"] == [0, 1, 3, 4, 5]
        (failure,) = status["failures"]
        assert failure["kind"] == "no_reply" and failure["servos"] == [10]
        assert 0.0 < failure["at_s"] < 30.0  # since the daemon started, not the machine booted
        await call(path, "fault", action="clear")
        await asyncio.sleep(0.3)
        status = await call(path, "status")
        assert status["segments"][2]["health"] == "failed"  # latched until cleared
        cleared = await call(path, "health", action="clear", segment=2)
        assert cleared == {"cleared": [2], "working_segments": [0, 1, 2, 3, 4, 5]}
        assert (await call(path, "status"))["segments"][2]["health"] == "ok"


QUICK_RELEARN = {"relearn": {"trials": 300, "steps": 30, "budget_s": 60}}


async def wait_for_state(path: Path, wanted: str, timeout_s: float = 60.0) -> Any:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        status = await call(path, "status")
        if status["state"] == wanted:
            return status
        await asyncio.sleep(0.1)
    raise AssertionError(
        f"state {wanted!r} not reached; last: {status['state']} {status['reason']}"
    )


async def test_a_failed_segment_is_relearned_around_and_the_robot_walks_on(short_dir):
    robot = robot_on()
    # the relearning budget the daemon uses by default (warm: a few seconds)
    config = make_config(short_dir, "e2e-relearn")
    async with running(config, robot) as (path, _task):
        await walk_for(path, 1.0)
        await call(path, "fault", action="inject", segment=2, kind="dead")
        status = await wait_for_state(path, "relearning", 5.0)
        assert status["working_segments"] == [0, 1, 3, 4, 5]
        assert status["failures"][0]["segment"] == 2
        assert status["reason"].startswith("learning a gait over segments 0, 1, 3, 4, 5")
        status = await wait_for_state(path, "walking", 60.0)
        assert status["gait"]["name"] == "learned-01345"
        (resume,) = status["resumes"]
        assert status["failures"][0]["at_s"] < resume["at_s"] < 120.0  # since the start
        # the learner's own gait, not only the kept one: faster in the model than the better of
        # the reference gaits laid onto segments 0-1,3-5 (29.53 mm/step, the two-motion gait,
        # which the warm start begins from: a learner that learned nothing would stay on it), so
        # it is the one kept and walked
        references = resume["references_mm_per_step"]
        assert max(references.values()) == pytest.approx(29.53, abs=0.01)
        assert resume["learned_mm_per_step"] > max(references.values()), resume
        assert resume["kept"] == "learned" and resume["reference"] is None
        assert resume["kept_mm_per_step"] == resume["learned_mm_per_step"]
        # and walking it the simulated robot crawls forward by about what the model says a step
        # makes (0.93-0.98 of it measured; a step under way at either end blurs the count)
        steps_before = (await call(path, "status"))["gait"]["step"]
        before = robot.true_position_mm
        await asyncio.sleep(3.0)
        steps = (await call(path, "status"))["gait"]["step"] - steps_before
        moved_mm = robot.true_position_mm - before
        assert steps >= 4 and moved_mm >= 0.7 * steps * resume["learned_mm_per_step"]
        # the relearning run started from the gait walked before (warm), and the learned
        # tables keep learning from the measured steps
        assert status["learning"]["warm_start"] == "gait two-motion"
        refinement = (await call(path, "status"))["refinement"]
        assert refinement is not None and refinement["updates"] >= 3, refinement
    # the next time the same segment fails, the stored gait is used at once
    robot = robot_on()
    async with running(make_config(short_dir, "e2e-relearn2", **QUICK_RELEARN), robot) as (
        path,
        _task,
    ):
        await walk_for(path, 0.5)
        await call(path, "fault", action="inject", segment=2, kind="dead")
        status = await wait_for_state(path, "walking", 5.0)
        for _ in range(30):
            status = await call(path, "status")
            if status["resumes"]:
                break
            await asyncio.sleep(0.05)
        assert status["resumes"][0]["kept"] == "stored"
        assert status["gait"]["name"] == "learned-01345"


@pytest.mark.parametrize("refined", [False, True])
async def test_a_stored_gait_resumes_as_stored_or_as_refined(short_dir, refined):

    mdp = GaitMDP(RobotParams(), (0, 1, 3, 4, 5), dense=False)
    cycle = list(two_motion(mdp).cycle)
    result = TrainResult(
        config=TrainConfig(algorithm="actor-critic-factored"),
        arrays=gait_policy(mdp, cycle),
        trial_rewards=np.zeros(0),
        greedy_cycle=cycle,
        greedy_path=cycle,
        wall_s=0.0,
        table_bytes=0,
        extra={"refined": {"gait": "refined-01345"}} if refined else {},
    )
    (short_dir / "state").mkdir()
    save_result(short_dir / "state" / "learned-01345.npz", mdp, result)
    async with running(make_config(short_dir, f"e2e-kept-{refined}"), robot_on()) as (path, _t):
        await walk_for(path, 0.5)
        await call(path, "fault", action="inject", segment=2, kind="dead")
        for _ in range(60):
            status = await call(path, "status")
            if status["resumes"]:
                break
            await asyncio.sleep(0.05)
        (resume,) = status["resumes"]
        assert resume["kept"] == ("refined" if refined else "stored")
        assert resume["gait"] == "learned-01345" and "learned_mm_per_step" not in resume


async def test_four_failed_segments_leave_it_immobile_with_the_reason(short_dir):
    robot = robot_on()
    config = make_config(short_dir, "e2e-immobile", relearn={"enabled": False})
    async with running(config, robot) as (path, _task):
        await walk_for(path, 0.5)
        for segment in (1, 2, 3, 4):
            await call(path, "fault", action="inject", segment=segment, kind="dead")
        status = await wait_for_state(path, "immobile", 5.0)
        assert status["working_segments"] == [0, 5]
        assert "peristalsis needs 3" in status["reason"]
        refused = await request(path, "walk")
        assert refused["error"]["code"] == "refused" and "immobile" in refused["error"]["message"]
        assert {f["segment"] for f in status["failures"]} == {1, 2, 3, 4}


async def test_a_killed_writes_temporary_file_is_removed_at_start(short_dir):
    state = short_dir / "state"
    state.mkdir()
    stale = state / ".learned-01345.npz.abc123.tmp"
    stale.write_bytes(b"half a file")
    async with running(make_config(short_dir, "e2e-stale"), robot_on()) as (path, _task):
        assert not stale.exists()
        assert (await call(path, "status"))["gait_files_ignored"] == []


async def test_walking_after_a_failure_while_standing_first_learns_a_gait(short_dir):
    robot = robot_on()
    config = make_config(short_dir, "e2e-idle-fail", **QUICK_RELEARN)
    async with running(config, robot) as (path, _task):
        await call(path, "fault", action="inject", segment=3, kind="dead")
        await asyncio.sleep(0.5)
        status = await call(path, "status")
        assert status["state"] == "idle" and status["working_segments"] == [0, 1, 2, 4, 5]
        reply = await call(path, "walk")
        assert reply["state"] == "relearning"
        status = await wait_for_state(path, "walking", 60.0)
        assert status["gait"]["name"] == "learned-01245"


async def test_learning_reports_its_progress_and_stops_with_the_daemon(short_dir):
    async with running(make_config(short_dir, "e2e-progress"), robot_on()) as (path, _task):
        await call(path, "learn", budget_s=120)  # the paper's budget: ~25 s, not waited for
        loop = asyncio.get_running_loop()
        end = loop.time() + 30.0
        learning = {}
        while loop.time() < end:
            learning = (await call(path, "status"))["learning"]
            if learning["trials_done"] > 0:
                break
            await asyncio.sleep(0.2)
        assert learning["state"] == "running"
        assert 0 < learning["trials_done"] < learning["trials"]
    # the daemon stopped (exit 0, checked by running()) and took its worker with it
    assert not list((short_dir / "state").glob("*.npz"))


async def test_in_lockstep_refinement_starts_at_the_resume_however_slow_its_tables_load(
    short_dir, monkeypatch
):
    """A relearning run ends at its shared-clock time; its tables are then read in a thread
    for the refiner. In lockstep the clock waits for them, so the refiner is attached in the
    cycle of the resume however slow the file is (it used to be attached a cycle later, or
    within that cycle when the file was read fast: the speed after a relearning then depended
    on the machine's load)."""
    make_refiner = RelearnSupervisor._make_refiner

    def slow_disk(self, *args):
        time.sleep(0.5)  # the loop's cycles take a few ms here: a hundred of them meanwhile
        return make_refiner(self, *args)

    monkeypatch.setattr(RelearnSupervisor, "_make_refiner", slow_disk)
    config = make_config(
        short_dir, "e2e-refine-lockstep", loop={"clock": "lockstep"}, **QUICK_RELEARN
    )
    robot = SimRobot(RobotParams(course=Course(wall_width_mm=250.0)), lockstep_s=0.03)
    async with running(config, robot) as (path, _task):
        await call(path, "walk")
        await asyncio.sleep(0.2)
        await call(path, "fault", action="inject", segment=2, kind="dead")
        for _ in range(600):
            status = await call(path, "status")
            refinement = status["refinement"]
            if status["resumes"] and refinement is not None and refinement["steps_measured"] >= 6:
                break
            await asyncio.sleep(0.02)
        else:
            raise AssertionError(f"no refinement: {status['state']} {status['reason']}")
    (resume,) = status["resumes"]
    assert resume.get("learn_wall_s") is not None  # a relearning run's, not a stored gait's
    # attached before the cycle after the resume began: the same cycle on any machine
    assert refinement["from_cycle"] == resume["cycle"], (refinement, resume)
    ended = [c for c in status["step_end_cycles"] if c > resume["cycle"]]
    # every step since the resume measured, but the one under way when the status was taken
    assert len(ended) - refinement["steps_measured"] in (0, 1), (ended, refinement)
