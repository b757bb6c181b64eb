"""A lost bus (the USB adapter unplugged, EIO on the tty): hold the last state, retry, report.

The in-process simulator's port gets an "adapter" that can be pulled out: while it is out, every
write and read of the open port raises pyserial's SerialException (as pyserial does on EIO) and
opening the port fails as for a missing device node. The same loss on a real tty (the simulator
in its own process on a pseudo-terminal, killed) is the last test.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import itertools
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import textwrap
import time
from collections.abc import AsyncIterator, Callable, MutableMapping
from pathlib import Path
from typing import Any

import pytest
import structlog
from serial.serialutil import SerialException

from controller.bus.bus import Bus, BusConfig, ReadOutcome, ReadPlan
from controller.bus.transport import SerialOptions, SerialTransport
from controller.daemon import main as daemon
from controller.daemon.config import HealthConfig, config_from_mapping, load_config
from controller.daemon.runtime import Runtime, State
from controller.daemon.sdnotify import Notifier
from controller.robot.health import HealthMonitor
from controller.robot.segments import ServoMap, make_segments
from controller.tools.statusview import format_event, format_status
from controller.tools.wormctl import (
    request,
    request_sync,
    wait_for_daemon,
)
from sim import protocol_sim
from sim.backend import LocalFaultInjector
from sim.faults import Fault, FaultKind
from sim.protocol_sim import parse_url, register_robot, unregister
from sim.robot import SimRobot
from tests.profiles import install_sim_profile
from wormcore import protocol as p
from wormcore.errors import BusLostError, ConfigError, TransportError
from wormcore.params import Course, RobotParams
from wormcore.protocol import TorqueMode
from wormcore.wire import CommandError

pytestmark = pytest.mark.timeout(60)

PERIOD_S = 0.03
EIO_TEXT = f"write failed: [Errno {errno.EIO}] Input/output error"


class Adapter:
    """The simulated robot ``name``'s USB adapter, which a test can pull out and plug back in."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, name: str) -> None:
        self.name = name
        self.plugged = True
        self.open_delay_s = 0.0  # how long an open takes while unplugged (USB enumeration)
        self.open_attempts: list[float] = []  # monotonic times of the opens of this port
        write, read = protocol_sim.Serial.write, protocol_sim.Serial.read
        open_port = protocol_sim.Serial.open
        adapter = self

        def patched_write(port: protocol_sim.Serial, data: Any) -> int:
            if not adapter.plugged and port.robot_name == name:
                raise SerialException(EIO_TEXT)
            return write(port, data)

        def patched_read(port: protocol_sim.Serial, size: int = 1) -> bytes:
            if not adapter.plugged and port.robot_name == name:
                raise SerialException(
                    "device reports readiness to read but returned no data "
                    "(device disconnected or multiple access on port?)"
                )
            return read(port, size)

        def patched_open(port: protocol_sim.Serial) -> None:
            if port.port is not None and parse_url(port.port).name == name:
                adapter.open_attempts.append(time.monotonic())
                if not adapter.plugged:
                    time.sleep(adapter.open_delay_s)
                    raise SerialException(
                        errno.ENOENT, f"could not open port {port.port}: No such file or directory"
                    )
            open_port(port)

        monkeypatch.setattr(protocol_sim.Serial, "write", patched_write)
        monkeypatch.setattr(protocol_sim.Serial, "read", patched_read)
        monkeypatch.setattr(protocol_sim.Serial, "open", patched_open)


def robot_on(wall_mm: float = 250.0) -> SimRobot:
    return SimRobot(RobotParams(course=Course(wall_width_mm=wall_mm)))


def config_for(name: str, state_dir: Path, **bus: Any) -> Any:
    return config_from_mapping(
        {
            "bus": {"port": f"sim://{name}", "baud": 460_800, **bus},  # the robots answer at once
            "loop": {"period_s": PERIOD_S},
            "logging": {"level": "warning", "format": "json"},
            "state_dir": str(state_dir),
        }
    )


@contextlib.asynccontextmanager
async def runtime_on(
    name: str, state_dir: Path, robot: SimRobot, **bus: Any
) -> AsyncIterator[tuple[Runtime, asyncio.Task[None]]]:
    """The runtime as the daemon builds it (a bus that can reopen its port), its loop a task."""
    config = config_for(name, state_dir, **bus)
    register_robot(name, robot)
    options = SerialOptions(baud=config.bus.baud)
    bus_ = Bus(
        SerialTransport.open(config.bus.port, options),
        config.bus.bus_config(),
        reopen=lambda: SerialTransport.open(config.bus.port, options),
    )
    runtime = Runtime(config, bus_, injector=LocalFaultInjector(robot))
    await runtime.start()
    task = asyncio.create_task(runtime.run())
    try:
        yield runtime, task
    finally:
        runtime.request_shutdown()
        with contextlib.suppress(BusLostError):
            await asyncio.wait_for(task, 5)
        await runtime.shutdown()
        bus_.close()
        unregister(name)


async def until(condition: Callable[[], bool], timeout_s: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not condition():
        if loop.time() > end:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


def events(logs: list[MutableMapping[str, Any]], name: str) -> list[MutableMapping[str, Any]]:
    return [entry for entry in logs if entry["event"] == name]


@pytest.fixture
def short_dir():
    path = Path(tempfile.mkdtemp(prefix="wl", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# The bus: a failing port is BusLostError, a silent servo is not


class FailingLine:
    """A Transport that answers nothing, or fails with ``error`` once ``broken`` is set."""

    def __init__(self, error: Exception) -> None:
        self.name = "/dev/ttyUSB7"
        self.baud = 115200
        self.error = error
        self.broken = False
        self.calls = 0
        self.closed = False

    async def write(self, data: bytes) -> None:
        self.calls += 1
        if self.broken:
            raise self.error

    async def read(self, max_bytes: int, deadline: float) -> bytes:
        self.calls += 1
        if self.broken:
            raise self.error
        await asyncio.sleep(max(0.0, deadline - asyncio.get_running_loop().time()))
        return b""

    def discard_input(self) -> int:
        return 0

    def close(self) -> None:
        self.closed = True


READ = p.read_block(3, p.ReplySelect.PRESENT)


@pytest.mark.parametrize(
    "error",
    [
        TransportError("write to /dev/ttyUSB7 failed: write failed: [Errno 5] Input/output error"),
        SerialException(EIO_TEXT),
        OSError(errno.EIO, "Input/output error"),
    ],
)
def test_a_failing_port_is_a_lost_bus_and_a_silent_servo_is_not(error: Exception) -> None:
    async def go() -> None:
        line = FailingLine(error)
        bus = Bus(line, BusConfig(retries=0, timeout_margin_s=0.001))
        silent = await bus.transact(READ)  # a servo that does not answer: a result, no raise
        assert not silent.ok and silent.error == "timeout" and bus.lost_error is None
        line.broken = True
        with pytest.raises(BusLostError, match=r"the bus on /dev/ttyUSB7 is lost: .*Input/output"):
            await bus.transact(READ)
        assert bus.lost and line.closed  # the device node is let go of at once
        calls = line.calls
        with pytest.raises(BusLostError):
            await bus.write_goals({1: 10.0})
        with pytest.raises(BusLostError):
            await bus.cycle(ReadPlan((1, 2)))
        assert line.calls == calls  # while lost, nothing goes to the dead port
        assert isinstance(BusLostError("x"), TransportError)  # callers of old still catch it

    asyncio.run(go())


def test_reopen_uses_the_new_port_and_a_failed_reopen_stays_lost() -> None:
    async def go() -> None:
        old = FailingLine(OSError(errno.EIO, "Input/output error"))
        new = FailingLine(OSError(errno.EIO, "Input/output error"))
        attempts: list[str] = []

        def reopen() -> FailingLine:
            attempts.append("open")
            if len(attempts) == 1:
                raise TransportError("cannot open serial port '/dev/ttyUSB7': No such file")
            return new

        bus = Bus(old, BusConfig(retries=0, timeout_margin_s=0.001), reopen=reopen)
        old.broken = True
        with pytest.raises(BusLostError):
            await bus.send(p.goal_positions({1: 0.0}))
        with pytest.raises(BusLostError, match=r"cannot reopen /dev/ttyUSB7: .*No such file"):
            await bus.reopen()
        assert bus.lost_error is not None and bus.transport is old
        await bus.reopen()
        assert not bus.lost and bus.transport is new
        result = await bus.transact(READ)
        assert result.error == "timeout" and new.calls > 0  # the new port carries the requests
        with pytest.raises(BusLostError, match="no way to reopen"):
            await Bus(FailingLine(OSError())).reopen()

    asyncio.run(go())


def test_a_real_tty_whose_other_end_is_gone_is_a_lost_bus() -> None:
    """EIO as a real tty gives it: the pseudo-terminal's master closed under the bus."""

    async def go() -> None:
        master, slave = os.openpty()
        path = os.ttyname(slave)
        bus = Bus(SerialTransport.open(path), BusConfig(retries=0, timeout_margin_s=0.001))
        assert (await bus.transact(READ)).error == "timeout"  # nobody answers: a servo matter
        os.close(master)
        os.close(slave)
        with pytest.raises(BusLostError, match=r"Input/output error|returned no data"):
            await bus.transact(READ)
        bus.close()

    asyncio.run(go())


# ---------------------------------------------------------------------------------------------
# Health: a cycle the loss cut short is not evidence


def test_reads_of_a_cycle_cut_short_by_the_loss_are_not_counted() -> None:
    servo_map = ServoMap.default(3)
    segments = make_segments(servo_map, 250.0, 180.0, 1)
    monitor = HealthMonitor(servo_map, HealthConfig(dead_missed_cycles=4), 110.0)

    def cycle(outcome: ReadOutcome, judge: bool = True) -> list[Any]:
        for sid in servo_map.all_ids:
            monitor.observe_read(sid, outcome if sid == 1 else ReadOutcome.OK)
        if not judge:
            return []
        return monitor.end_cycle(segments, [0.0] * 3, [False] * 3, 0.0)

    assert cycle(ReadOutcome.TIMEOUT) == [] and cycle(ReadOutcome.TIMEOUT) == []
    cycle(ReadOutcome.TIMEOUT, judge=False)  # the bus was lost part way through this cycle
    monitor.discard_cycle()
    assert cycle(ReadOutcome.TIMEOUT) == []  # the third real miss, not the fourth
    (failure,) = cycle(ReadOutcome.TIMEOUT)  # and the fourth fails it
    assert failure.kind == "no_reply" and failure.segment == 0


# ---------------------------------------------------------------------------------------------
# The runtime: hold, retry at the interval, report, reconnect


async def test_walking_robot_holds_while_the_bus_is_lost_and_walks_again_after(
    monkeypatch, short_dir
):
    adapter = Adapter(monkeypatch, "lost-walk")
    robot = robot_on()
    with structlog.testing.capture_logs() as logs:
        async with runtime_on("lost-walk", short_dir, robot, reconnect_interval_s=0.2) as (
            runtime,
            task,
        ):
            await runtime.handle("walk", {})
            await asyncio.sleep(1.0)
            assert runtime.state is State.WALKING
            adapter.plugged = False
            await until(lambda: runtime.bus_lost)
            lost_at = time.monotonic()
            cycles_at = runtime.stats.cycles
            status = runtime.status()
            assert status["state"] == "holding"  # walking pauses
            bus = status["bus"]
            assert bus["lost"] is True and bus["lost_since_s"] > 0.9 and bus["reconnects"] == 0
            assert "Input/output error" in bus["lost_error"]
            assert (
                "bus lost" in status["reason"] and "reopening sim://lost-walk" in status["reason"]
            )
            assert runtime.telemetry()["bus_lost"] is True
            with pytest.raises(CommandError, match=r"bus lost.*walk waits") as refused:
                await runtime.handle("walk", {})
            assert refused.value.code == "refused"
            held_mm = robot.true_position_mm
            await asyncio.sleep(1.5)
            # the loop lives and keeps its period: no busy loop, no stall
            elapsed = time.monotonic() - lost_at
            cycles = runtime.stats.cycles - cycles_at
            assert 0.6 * elapsed / PERIOD_S < cycles < 1.2 * elapsed / PERIOD_S + 2
            assert not task.done()
            # it retries at the configured interval
            attempts = [t for t in adapter.open_attempts if t > lost_at]
            assert 5 <= len(attempts) <= 9, attempts
            gaps = [b - a for a, b in itertools.pairwise(attempts)]
            assert all(0.17 <= gap < 0.2 + 3 * PERIOD_S + 0.1 for gap in gaps), gaps
            status = runtime.status()
            assert status["bus"]["reconnect_attempts"] == len(attempts)
            assert "No such file" in status["bus"]["reconnect_error"]
            # nothing is held against the servos: every segment is ok and driven
            assert [seg["health"] for seg in status["segments"]] == ["ok"] * 6
            assert status["failures"] == [] and status["working_segments"] == list(range(6))
            # hold last state: torque on, the robot where it stopped
            assert all(s.torque_mode is TorqueMode.ON for s in robot.servo_states())
            assert robot.true_position_mm == pytest.approx(held_mm, abs=1.0)

            adapter.plugged = True
            await until(lambda: not runtime.bus_lost, 2.0)
            status = runtime.status()
            assert status["bus"]["lost"] is False and status["bus"]["lost_since_s"] is None
            assert status["bus"]["reconnects"] == 1 and status["bus"]["losses"] == 1
            assert status["state"] == "holding" and status["reason"] is None  # the user walks
            assert runtime.torque_on
            await asyncio.sleep(0.5)  # the cycles after the outage hold nothing against them
            status = runtime.status()
            assert [seg["health"] for seg in status["segments"]] == ["ok"] * 6
            assert status["failures"] == []
            before_mm = robot.true_position_mm
            await runtime.handle("walk", {})
            await asyncio.sleep(2.0)
            assert runtime.state is State.WALKING
            assert robot.true_position_mm > before_mm + 30.0
    assert len(events(logs, "bus_lost")) == 1  # one event for the loss, not one per cycle
    (lost,) = events(logs, "bus_lost")
    assert lost["log_level"] == "error" and "Input/output error" in lost["error"]
    assert lost["state"] == "walking"
    assert len(events(logs, "bus_restored")) == 1
    assert not events(logs, "segment_failed")


async def test_the_grip_is_kept_through_a_loss_and_an_estop_meanwhile_is_carried_out(
    monkeypatch, short_dir
):
    adapter = Adapter(monkeypatch, "lost-grip")
    robot = robot_on()
    async with runtime_on("lost-grip", short_dir, robot, reconnect_interval_s=0.1) as (
        runtime,
        _task,
    ):
        await runtime.handle("walk", {})
        await asyncio.sleep(1.5)
        await runtime.handle("stop", {})
        await until(lambda: runtime.state is State.HOLDING)
        await asyncio.sleep(0.3)
        gripping = [seg.index for seg in runtime.segments if seg.gripping]
        assert gripping
        adapter.plugged = False
        await until(lambda: runtime.bus_lost)
        await asyncio.sleep(0.3)
        adapter.plugged = True
        await until(lambda: not runtime.bus_lost, 2.0)
        # goals are the angles read, but a segment that grips keeps pressing on the wall
        goals = runtime.goal_angles
        assert goals is not None
        for k in gripping:
            assert goals[k] > runtime.segments[k].angle_deg + 1.0
        await asyncio.sleep(0.5)
        assert [seg.index for seg in runtime.segments if seg.gripping] == gripping

        adapter.plugged = False
        await until(lambda: runtime.bus_lost)
        with pytest.raises(CommandError, match="sent the moment the bus is back"):
            await runtime.handle("estop", {})
        assert runtime.state is State.ESTOP
        assert all(s.torque_mode is TorqueMode.ON for s in robot.servo_states())  # unreachable
        adapter.plugged = True
        await until(lambda: not runtime.bus_lost, 2.0)
        assert all(s.torque_mode is TorqueMode.OFF for s in robot.servo_states())
        status = runtime.status()
        assert status["state"] == "estop" and status["torque"] == "off"
        assert status["bus"]["reconnects"] == 2


async def test_an_estop_that_the_port_fails_under_is_carried_out_once_it_is_back(
    monkeypatch, short_dir
):
    adapter = Adapter(monkeypatch, "lost-estop")
    robot = robot_on()
    async with runtime_on("lost-estop", short_dir, robot, reconnect_interval_s=0.1) as (
        runtime,
        _task,
    ):
        await runtime.handle("walk", {})
        await asyncio.sleep(0.3)
        adapter.plugged = False  # and at once, before the loop has seen it: the estop fails
        with pytest.raises(CommandError, match="sent the moment the bus is back") as refused:
            await runtime.handle("estop", {})
        assert isinstance(refused.value.__cause__, BusLostError)
        await until(lambda: runtime.bus_lost)
        assert runtime.state is State.ESTOP
        adapter.plugged = True
        await until(lambda: not runtime.bus_lost, 2.0)
        assert all(s.torque_mode is TorqueMode.OFF for s in robot.servo_states())
        assert runtime.status()["torque"] == "off"


async def test_a_slow_reopen_runs_beside_the_loop(monkeypatch, short_dir):
    adapter = Adapter(monkeypatch, "lost-slow")
    adapter.open_delay_s = 0.6  # each attempt blocks its thread this long
    async with runtime_on("lost-slow", short_dir, robot_on(), reconnect_interval_s=0.1) as (
        runtime,
        task,
    ):
        adapter.plugged = False
        await until(lambda: runtime.bus_lost)
        durations_before = len(runtime.stats.durations_s)
        started = time.monotonic()
        await asyncio.sleep(1.5)
        elapsed = time.monotonic() - started
        durations = list(runtime.stats.durations_s)[durations_before:]
        assert len(durations) > 0.5 * elapsed / PERIOD_S  # cycles keep coming
        assert max(durations) < 0.5 * adapter.open_delay_s  # none of them waited for an open
        attempts = [t for t in adapter.open_attempts if t >= started - 0.7]
        assert 2 <= len(attempts) <= 4  # one open at a time, not one per interval piling up
        assert not task.done()


async def test_a_port_back_without_servos_answering_on_it_is_still_lost(monkeypatch, short_dir):
    adapter = Adapter(monkeypatch, "lost-silent")
    robot = robot_on()
    async with runtime_on("lost-silent", short_dir, robot, reconnect_interval_s=0.1) as (
        runtime,
        _task,
    ):
        adapter.plugged = False
        await until(lambda: runtime.bus_lost)
        for k in range(6):  # the servos' power went with the adapter
            robot.inject(Fault(kind=FaultKind.DEAD, segment=k))
        adapter.plugged = True
        plugged_at = time.monotonic()
        await asyncio.sleep(1.0)
        status = runtime.status()
        bus = status["bus"]
        assert bus["lost"] is True and bus["reconnects"] == 0 and bus["reconnect_attempts"] >= 5
        assert "is open again but no servo answers on it" in bus["reconnect_error"]
        assert "Input/output error" in bus["lost_error"] and "Input/output" in status["reason"]
        # the port is opened once, then the servos are asked again each interval
        assert len([t for t in adapter.open_attempts if t > plugged_at]) == 1
        assert [seg["health"] for seg in status["segments"]] == ["ok"] * 6
        assert status["failures"] == []
        assert all(s.torque_mode is TorqueMode.ON for s in robot.servo_states())
        robot.clear()  # the power is back
        await until(lambda: not runtime.bus_lost, 2.0)
        assert runtime.status()["bus"]["reconnects"] == 1
        await asyncio.sleep(0.3)
        status = runtime.status()
        assert [seg["health"] for seg in status["segments"]] == ["ok"] * 6
        assert status["failures"] == []


async def test_a_line_on_which_no_servo_answers_is_a_lost_bus_not_six_failures(short_dir):
    # the port is fine; the line past it is cut (or the servos lost their power): every reply
    # is gone at once
    robot = robot_on()
    async with runtime_on("line-cut", short_dir, robot, reconnect_interval_s=0.1) as (
        runtime,
        _task,
    ):
        await runtime.handle("walk", {})
        await asyncio.sleep(0.8)
        cycles = runtime.stats.cycles
        robot.inject(Fault(kind=FaultKind.LINE_DROP, value=1.0))
        await until(lambda: runtime.bus_lost, 2.0)
        # lost after dead_missed_cycles silent cycles (a cycle or two more on a busy machine)
        assert runtime.stats.cycles - cycles <= runtime.config.health.dead_missed_cycles + 2
        status = runtime.status()
        assert "no servo has answered for 3 cycles" in status["bus"]["lost_error"]
        assert "line is cut" in status["reason"]
        assert status["state"] == "holding" and status["failures"] == []
        assert [seg["health"] for seg in status["segments"]] == ["ok"] * 6
        await asyncio.sleep(0.5)  # it stays lost, and nobody's misses count meanwhile
        assert runtime.bus_lost and runtime.status()["failures"] == []
        assert runtime.bus.lost_error is None  # the port itself never failed
        with pytest.raises(CommandError, match="walk waits until the bus is back"):
            await runtime.handle("walk", {})
        robot.clear()  # the line is mended
        await until(lambda: not runtime.bus_lost, 2.0)
        assert runtime.status()["bus"]["reconnects"] == 1
        before_mm = robot.true_position_mm
        await runtime.handle("walk", {})
        await asyncio.sleep(1.0)
        assert robot.true_position_mm > before_mm + 30.0
        assert [seg["health"] for seg in runtime.status()["segments"]] == ["ok"] * 6


async def test_with_lost_exit_s_the_loop_gives_up_after_that_long(monkeypatch, short_dir):
    adapter = Adapter(monkeypatch, "lost-exit")
    async with runtime_on(
        "lost-exit", short_dir, robot_on(), reconnect_interval_s=0.2, lost_exit_s=0.6
    ) as (runtime, task):
        adapter.plugged = False
        await until(lambda: runtime.bus_lost)
        lost_at = time.monotonic()
        with pytest.raises(BusLostError, match=r"lost for 0\.\d s \(bus.lost_exit_s is 0.6 s"):
            await asyncio.wait_for(task, 3.0)
        assert 0.55 <= time.monotonic() - lost_at < 1.5
        assert runtime.status()["bus"]["lost"] is True


# ---------------------------------------------------------------------------------------------
# The daemon: status over the socket, sd_notify, the exit


@contextlib.asynccontextmanager
async def daemon_on(config: Any, robot: SimRobot, notifier: Notifier) -> AsyncIterator[Any]:
    name = config.bus.port.removeprefix("sim://")
    register_robot(name, robot)
    task = asyncio.create_task(daemon.run(config, notifier))
    path = Path(config.socket.path)
    try:
        for _ in range(200):
            if task.done():
                task.result()
            exists = os.path.exists(path)  # noqa: ASYNC240 - a stat
            if exists and (await request(path, "status"))["ok"]:
                break
            await asyncio.sleep(0.05)
        yield path, task
    finally:
        if not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, BusLostError):
                await task
        unregister(name)


async def test_the_daemon_reports_the_loss_keeps_the_watchdog_and_exits_after_lost_exit_s(
    monkeypatch, short_dir
):
    adapter = Adapter(monkeypatch, "lost-daemon")
    notify_path = short_dir / "notify"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(notify_path))
    receiver.setblocking(False)
    notifier = Notifier(str(notify_path), watchdog_usec=400_000)  # a ping every 0.1 s
    loop = asyncio.get_running_loop()
    received: list[tuple[float, str]] = []  # (loop time, message), as they arrive

    async def collect() -> None:
        while True:
            try:
                received.append((loop.time(), receiver.recv(4096).decode()))
            except BlockingIOError:
                await asyncio.sleep(0.005)

    def between(start_s: float, end_s: float) -> list[str]:
        return [m for t, m in received if start_s <= t < end_s]

    config = config_from_mapping(
        {
            "bus": {
                "port": "sim://lost-daemon",
                "baud": 460_800,
                "reconnect_interval_s": 0.2,
                "lost_exit_s": 2.0,
            },
            "socket": {"path": str(short_dir / "wormd.sock")},
            "loop": {"period_s": PERIOD_S, "summary_interval_s": 0.3},
            "logging": {"level": "warning", "format": "json"},
            "state_dir": str(short_dir / "state"),
        }
    )
    collector = asyncio.create_task(collect())
    try:
        async with daemon_on(config, robot_on(), notifier) as (path, task):
            reply = await request(path, "walk")
            assert reply["ok"], reply
            await asyncio.sleep(0.5)
            adapter.plugged = False
            unplugged_s = loop.time()
            await asyncio.sleep(1.0)
            during = between(unplugged_s + 0.1, loop.time())
            assert sum(m == "WATCHDOG=1" for m in during) >= 5  # the loop is alive: pings go on
            statuses = [m for m in during if m.startswith("STATUS=")]
            assert statuses and all("bus lost" in m for m in statuses), statuses
            reply = await request(path, "status")
            status = reply["result"]
            assert status["state"] == "holding" and status["bus"]["lost"] is True
            text = format_status(status)
            assert "BUS LOST: sim://lost-daemon for" in text
            assert "reopening every 0.2 s" in text and "Input/output error" in text
            refused = (await request(path, "walk"))["error"]
            assert refused["code"] == "refused" and "bus lost" in refused["message"]
            with pytest.raises(BusLostError, match=r"bus.lost_exit_s is 2 s"):
                await asyncio.wait_for(task, 3.0)
            ended_s = loop.time()
            assert ended_s - unplugged_s >= 2.0 - PERIOD_S  # lost since its cycle began
            assert not os.path.exists(path)  # noqa: ASYNC240 - the socket went with it
            await asyncio.sleep(0.4)
            after = between(ended_s + 0.05, loop.time())
            assert "WATCHDOG=1" not in after and "STOPPING=1" not in after
    finally:
        collector.cancel()
        receiver.close()


def test_format_status_shows_the_bus_line_only_while_lost() -> None:
    up = {
        "state": "holding",
        "bus": {"tx_bytes": 10, "timeouts": 0, "lost": False, "port": "/dev/x", "reconnects": 2},
    }
    text = format_status(up)
    assert "BUS LOST" not in text
    assert "reconnects 2" in text and "port" not in text  # the link fields stay off the counters
    lost = {
        "state": "holding",
        "bus": {
            "lost": True,
            "port": "/dev/wormd-rs485",
            "lost_for_s": 12.34,
            "lost_error": "write failed: [Errno 5] Input/output error",
            "reconnect_interval_s": 1.0,
            "reconnect_attempts": 12,
            "reconnect_error": "cannot reopen /dev/wormd-rs485: No such file",
            "reconnects": 0,
        },
    }
    telemetry = {"event": "telemetry", "t_s": 3.0, "state": "holding", "bus_lost": True}
    assert "holding  BUS LOST" in format_event(telemetry)
    assert "BUS LOST" not in format_event(telemetry | {"bus_lost": False})
    line = next(line for line in format_status(lost).splitlines() if "BUS LOST" in line)
    assert line == (
        "BUS LOST: /dev/wormd-rs485 for 12.3 s (write failed: [Errno 5] Input/output error); "
        "the servos hold their last goals, walking waits; reopening every 1.0 s, 12 attempts "
        "so far (last: cannot reopen /dev/wormd-rs485: No such file)"
    )


# ---------------------------------------------------------------------------------------------
# The config keys


def test_the_new_keys_have_sane_defaults_and_take_valid_values() -> None:
    default = config_from_mapping({})
    assert default.bus.reconnect_interval_s == 1.0 and default.bus.lost_exit_s == 0.0
    config = config_from_mapping({"bus": {"reconnect_interval_s": 0.5, "lost_exit_s": 30}})
    assert (config.bus.reconnect_interval_s, config.bus.lost_exit_s) == (0.5, 30.0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "reconnect_interval_s: 0",
            ":3: config key bus.reconnect_interval_s: expected a number of seconds in 0.05..60, "
            "got 0",
        ),
        (
            "reconnect_interval_s: soon",
            ":3: config key bus.reconnect_interval_s: expected a number of seconds in 0.05..60, "
            "got 'soon'",
        ),
        (
            "reconnect_interval_s: 600",
            "config key bus.reconnect_interval_s: expected a number of seconds in 0.05..60",
        ),
        (
            "lost_exit_s: -1",
            ":3: config key bus.lost_exit_s: expected a number of seconds >= 0, got -1",
        ),
        ("lost_exit_s: true", "config key bus.lost_exit_s: expected a number of seconds >= 0"),
        (
            "lost_exit_s: 0.5",
            "config key bus.lost_exit_s: 0.5 s gives up before the first reconnection attempt "
            "(bus.reconnect_interval_s is 1 s); make it 0 (retry for ever) or at least 1",
        ),
        ("lost_exit_secs: 5", "unknown key bus.lost_exit_secs (did you mean bus.lost_exit_s?)"),
    ],
)
def test_bad_values_of_the_new_keys_name_the_key(tmp_path, text, message) -> None:
    path = tmp_path / "wormd.yaml"
    path.write_text(f"bus:\n  port: sim://wormd\n  {text}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as excinfo:
        load_config(path)
    assert "\n" not in str(excinfo.value)
    assert message in str(excinfo.value), str(excinfo.value)


# ---------------------------------------------------------------------------------------------
# The product on a real tty: the simulator's process dies, the tty answers EIO


@pytest.mark.timeout(90)
def test_wormd_on_a_tty_whose_far_end_dies_holds_reports_and_exits_1(short_dir, processes):
    sim, tty = processes.wormsim("--pty", "--segments", "6")
    assert tty.startswith("/dev/pts/"), tty
    socket_path = short_dir / "wormd.sock"
    port = short_dir / "wormd-rs485"  # the adapter's link, as the udev rule makes it
    port.symlink_to(tty)
    config = short_dir / "wormd.yaml"
    config.write_text(
        textwrap.dedent(
            f"""\
            bus:
              port: {port}
              reconnect_interval_s: 0.2
              lost_exit_s: 2.0
            logging:
              format: json
            """
        )
    )
    install_sim_profile(short_dir / "state")  # a real tty: walk needs the robot's profile
    wormd = processes.wormd(
        "--config",
        str(config),
        "--socket",
        str(socket_path),
        "--state-dir",
        str(short_dir / "state"),
    )
    wait_for_daemon(socket_path, wormd, 20.0)
    assert request_sync(socket_path, "walk")["ok"]
    time.sleep(0.5)
    port.unlink()  # unplugged: udev removes the link (a new pty may get the old number)
    sim.send_signal(signal.SIGKILL)  # the far end of the tty is gone: EIO from now on
    sim.wait()
    killed_at = time.monotonic()
    status: dict[str, Any] = {}
    while time.monotonic() < killed_at + 1.5:
        status = request_sync(socket_path, "status")["result"]
        if status["bus"]["lost"]:
            break
        time.sleep(0.05)
    assert status["bus"]["lost"] is True and status["state"] == "holding", status["bus"]
    assert all(seg["health"] == "ok" for seg in status["segments"])
    try:
        out, _ = wormd.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        wormd.kill()
        pytest.fail(f"wormd did not exit: {wormd.communicate()[0][-4000:]}")
    assert wormd.returncode == 1, out
    assert time.monotonic() - killed_at >= 2.0 - 0.1  # lost since its cycle began
    records = [json.loads(line.split(">", 1)[1]) for line in out.splitlines() if line[:1] == "<"]
    names = [record["event"] for record in records]
    assert names.count("bus_lost") == 1, names
    assert "bus_lost_giving_up" in names and "segment_failed" not in names
    assert "bus.lost_exit_s" in out.splitlines()[-1]  # the one line on stderr
