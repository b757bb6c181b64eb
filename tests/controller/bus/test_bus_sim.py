"""The bus against the simulated robot: the same bytes a real line carries.

In-process through the ``sim://`` pyserial handler (the simulator on a shared manual clock, so
the physics is deterministic), and end to end through a real tty with ``wormsim --pty`` in its
own process.
"""

from __future__ import annotations

import asyncio
import itertools
import multiprocessing
import os
import threading
from collections.abc import Iterator

import pytest

from controller.bus.bus import Bus, BusConfig, ReadPlan
from controller.bus.transport import SerialTransport
from sim.clock import ManualClock
from sim.faults import Fault, FaultKind
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from wormcore import protocol as p

ALL_IDS = tuple(range(1, 25))
SIGNS = (1.0, -1.0, -1.0, 1.0)
_names = itertools.count()


@pytest.fixture
def sim_robot() -> Iterator[tuple[SimRobot, ManualClock, str]]:
    clock = ManualClock()
    robot = SimRobot(clock=clock, seed=1)
    name = f"bus-test-{os.getpid()}-{next(_names)}"
    register_robot(name, robot)
    yield robot, clock, f"sim://{name}"
    unregister(name)


def runqueue_wait_s() -> float:
    """Time this thread has spent runnable but waiting for a CPU (Linux schedstat)."""
    with open(f"/proc/self/task/{threading.get_native_id()}/schedstat") as stat:
        return int(stat.read().split()[1]) / 1e9


def loop_gaps_ms(ticks: list[tuple[float, float]]) -> list[float]:
    """Gaps between ticks less the time the OS kept the thread off the CPU.

    Another process taking the core says nothing about the event loop; what is left is the
    process's own doing - running, or blocked in a call (a blocking read shows up here however
    loaded the machine is).
    """
    return [1000 * ((t1 - t0) - (w1 - w0)) for (t0, w0), (t1, w1) in itertools.pairwise(ticks)]


def goals_for(angles_deg: list[float]) -> dict[int, float]:
    return {
        4 * seg + k + 1: sign * theta / 2.0
        for seg, theta in enumerate(angles_deg)
        for k, sign in enumerate(SIGNS)
    }


async def torque_on(bus: Bus) -> None:
    await bus.write_register(ALL_IDS, "torque_enable", p.TorqueMode.ON)


def test_all_24_servos_read_back_their_goal(sim_robot):
    robot, clock, url = sim_robot
    angles = [0.0, 20.0, 40.0, 60.0, 30.0, 50.0]  # all below wall contact (73.7 deg)

    async def go():
        bus = Bus(SerialTransport.open(url))
        await torque_on(bus)
        await bus.write_goals(goals_for(angles))
        clock.advance(1.0)
        result = await bus.cycle(ReadPlan(ALL_IDS))
        bus.close()
        return bus, result

    bus, result = asyncio.run(go())
    assert result.failed == ()
    for servo_id, goal in goals_for(angles).items():
        reading = result.readings[servo_id]
        assert reading is not None
        assert reading["present_position"] == pytest.approx(goal, abs=0.5), servo_id
    assert bus.counters.timeouts == 0
    assert bus.counters.checksum_errors == 0
    assert robot.segment_angles_deg == pytest.approx(angles, abs=0.5)


def test_fields_plan_reads_position_and_current_only(sim_robot):
    _robot, clock, url = sim_robot

    async def go():
        bus = Bus(SerialTransport.open(url))
        await torque_on(bus)
        await bus.write_goals(goals_for([40.0] * 6))
        clock.advance(1.0)
        plan = ReadPlan(ALL_IDS, fields=("present_position", "present_current"))
        result = await bus.cycle(plan)
        bus.close()
        return bus, result

    bus, result = asyncio.run(go())
    reading = result.readings[1]
    assert reading is not None
    assert set(reading) == {"present_position", "present_time", "present_speed", "present_current"}
    assert reading["present_position"] == pytest.approx(20.0, abs=0.5)
    assert bus.servo_counters(1).rx_bytes == 16


def test_dead_servo_times_out_alone_and_the_others_are_read(sim_robot):
    robot, clock, url = sim_robot
    robot.inject(Fault(FaultKind.DEAD, servo=7))

    async def go():
        bus = Bus(SerialTransport.open(url), BusConfig(retries=1, timeout_margin_s=0.001))
        await torque_on(bus)
        results = []
        for _ in range(3):
            clock.advance(0.02)
            results.append(await bus.cycle(ReadPlan(ALL_IDS)))
        bus.close()
        return bus, results

    bus, results = asyncio.run(go())
    for result in results:
        assert result.failed == (7,)
        assert all(result.readings[i] is not None for i in ALL_IDS if i != 7)
    assert bus.servo_counters(7).timeouts == 6  # 3 cycles x (1 try + 1 retry)
    assert bus.servo_counters(7).failures == 3
    assert all(bus.servo_counters(i).timeouts == 0 for i in ALL_IDS if i != 7)
    assert bus.counters.timeouts == 6


def test_corrupted_line_never_yields_a_wrong_value(sim_robot):
    robot, clock, url = sim_robot
    robot.inject(Fault(FaultKind.LINE_CORRUPT, value=0.01))
    fields = ("present_position", "present_current", "present_temperature", "present_voltage")

    async def go():
        bus = Bus(SerialTransport.open(url), BusConfig(retries=3, timeout_margin_s=0.001))
        await torque_on(bus)
        await bus.write_goals(goals_for([20.0, 40.0, 60.0, 100.0, 0.0, 80.0]))
        accepted = wrong = 0
        for _ in range(25):
            clock.advance(0.05)
            result = await bus.cycle(ReadPlan(ALL_IDS))
            for servo_id, reading in result.readings.items():
                if reading is None:
                    continue
                accepted += 1
                truth = robot.servo(servo_id)
                for name in fields:
                    if reading[name] != pytest.approx(truth.register(name), abs=1e-9):
                        wrong += 1
        bus.close()
        return bus, accepted, wrong

    bus, accepted, wrong = asyncio.run(go())
    assert wrong == 0
    assert accepted >= 0.95 * 25 * 24
    # 26-byte replies at 1 % per byte: about a quarter of them arrive corrupted.
    assert bus.counters.checksum_errors > 50
    assert bus.counters.retries >= bus.counters.checksum_errors * 0.9


def _ticker_run(wire_time: int) -> tuple[list[tuple[float, float]], int, int]:
    """One second of bus cycles back to back beside a 1 ms ticker: (ticks, cycles, replies)."""
    name = f"ticker-{os.getpid()}-{wire_time}"
    url = f"sim://{name}?segments=6&wire_time={wire_time}"

    async def go() -> tuple[list[tuple[float, float]], int, int]:
        bus = Bus(SerialTransport.open(url))
        loop = asyncio.get_running_loop()
        ticks: list[tuple[float, float]] = []
        done = asyncio.Event()

        async def ticker() -> None:
            while not done.is_set():
                ticks.append((loop.time(), runqueue_wait_s()))
                await asyncio.sleep(0.001)

        task = asyncio.create_task(ticker())
        await asyncio.sleep(0.01)
        await torque_on(bus)
        plan = ReadPlan(ALL_IDS)
        cycles = 0
        started = loop.time()
        while loop.time() - started < 1.0:
            await bus.cycle(plan, goals_for([40.0 * (cycles % 2)] * 6))
            cycles += 1
        ticks.append((loop.time(), runqueue_wait_s()))  # the gap up to the end counts too
        done.set()
        await task
        bus.close()
        return ticks, cycles, bus.counters.replies

    try:
        return asyncio.run(go())
    finally:
        unregister(name)


@pytest.mark.parametrize("wire_time", [1, 0], ids=["wire-time", "instant-replies"])
def test_event_loop_keeps_ticking_while_the_bus_runs_flat_out(wire_time):
    """A 1 ms ticker never sees a gap over 5 ms while the bus runs cycles back to back.

    With wire time the reads wait on the port's descriptor as on a real line; with instant
    replies the simulator answers at once, the worst case for starving the loop. Each run is in
    a fresh interpreter: in one that earlier tests have run in, the gaps grow by a few ms
    whatever the bus does (the code of before this test existed fails there alike).
    """
    # Up to three runs: a machine whose cores other processes saturate can still stretch a gap
    # (hypervisor steal is not in the run-queue figure); one clean run shows the loop is free.
    # A blocking read fails every run by a wide margin (~1000 ms gaps).
    largest: list[float] = []
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        for _ in range(3):
            ticks, cycles, replies = pool.apply(_ticker_run, (wire_time,))
            assert cycles >= 5
            assert replies >= 5 * 24
            assert len(ticks) >= 200  # a 1 ms ticker over a 1 s run, even with interruptions
            largest.append(max(loop_gaps_ms(ticks)))
            if largest[-1] <= 5.0:
                break
    assert min(largest) <= 5.0, f"largest gap per run {[round(g, 2) for g in largest]} ms"


def test_echoing_adapter_through_the_simulator():
    name = f"echo-{os.getpid()}"

    async def go():
        bus = Bus(SerialTransport.open(f"sim://{name}?segments=2&echo=1"), BusConfig(echo=True))
        await bus.write_register(tuple(range(1, 9)), "torque_enable", p.TorqueMode.ON)
        result = await bus.cycle(ReadPlan(tuple(range(1, 9))))
        bus.close()
        return bus, result

    try:
        bus, result = asyncio.run(go())
    finally:
        unregister(name)
    assert result.failed == ()
    assert bus.counters.echo_errors == 0
    # Every byte came back through the bus: the long packet's echo and each read's echo + reply.
    torque_packet = 7 + 8 * 2 + 1
    assert bus.counters.rx_bytes == torque_packet + 8 * (8 + 26)
    assert bus.counters.junk_bytes == 0


@pytest.mark.timeout(30)
def test_bus_through_a_real_tty_to_wormsim_in_its_own_process(processes):
    proc, path = processes.wormsim("--pty", "--segments", "6")
    assert path.startswith("/dev/pts/"), path

    async def go():
        transport = SerialTransport.open(path)
        assert transport.uses_fd
        bus = Bus(transport, BusConfig(timeout_margin_s=0.02))
        await torque_on(bus)
        await bus.write_goals(goals_for([40.0] * 6))
        await asyncio.sleep(0.5)
        result = await bus.cycle(ReadPlan(ALL_IDS))
        bus.close()
        return bus, result

    bus, result = asyncio.run(go())
    assert result.failed == ()
    for servo_id, goal in goals_for([40.0] * 6).items():
        reading = result.readings[servo_id]
        assert reading is not None
        assert reading["present_position"] == pytest.approx(goal, abs=0.5)
    assert bus.counters.checksum_errors == 0
    proc.terminate()
    proc.wait(timeout=10)
    assert proc.returncode == 0


def test_ping_and_rom_read_through_the_simulator(sim_robot):
    _robot, _clock, url = sim_robot

    async def go():
        bus = Bus(SerialTransport.open(url), BusConfig(retries=0, timeout_margin_s=0.002))
        answers = {i: await bus.ping(i) for i in (1, 24, 25, 99)}
        rom = await bus.read_rom(7)
        torque = await bus.read_registers(7, "max_torque")
        bus.close()
        return answers, rom, torque

    answers, rom, torque = asyncio.run(go())
    assert answers == {1: True, 24: True, 25: False, 99: False}
    assert rom is not None
    assert (rom["servo_id"], rom["baud_rate_code"], rom["reverse"]) == (7, 0x07, 0)
    assert rom["model_number"] == 0x3010  # the simulator's stand-in (RS301CR) value
    assert rom["cw_angle_limit"] == pytest.approx(120.0)
    assert torque == {"max_torque": 100}


def test_set_baud_reconfigures_the_sim_port(sim_robot):
    _robot, _clock, url = sim_robot

    async def go():
        transport = SerialTransport.open(url)
        bus = Bus(transport)
        assert bus.baud_settable
        await bus.set_baud(460800)
        rate = transport.port.baudrate
        bus.close()
        return bus, transport, rate

    bus, transport, rate = asyncio.run(go())
    assert rate == 460800 and transport.baud == 460800
    assert bus.config.baud == 460800
    assert bus.config.byte_time_s == pytest.approx(10 / 460800)
