"""CPU cost of a control cycle on the bus against the wire time the cycle needs at 115200 baud.

A cycle is what the daemon's loop does: one long packet with the 24 goal positions, then a
status read (Flags 0x09, the 42..59 block) of each of the 24 servos. It runs through the whole
stack - Bus, SerialTransport (add_reader on the port's descriptor), the ``sim://`` pyserial
handler and the simulated servos behind the protocol codec - with the simulator answering at
once, so the loop runs flat out and the CPU is the limit. The robot walks the two-motion gait
meanwhile (its clock advanced by the cycle's wire time each cycle), so the physics is working.

What each key includes (CPU is ``time.process_time()``: user and system time of this process):

``cpu_s_per_cycle``
    This process's CPU time per cycle, everything included: the bus (Bus, Exchange,
    SerialTransport, the asyncio loop), the ``sim://`` port handler and the simulated servos,
    and the bench's own timing.
``sim_cpu_s_per_cycle``
    The part spent inside the simulated robot (``SimRobot.process``: decoding a request, the
    servos and the physics, encoding the reply), measured with the CPU clock around each call.
``bus_cpu_s_per_cycle``, ``bus_ratio``
    ``cpu - sim``: everything outside ``SimRobot.process``, so the ``sim://`` port handler
    (``sim.protocol_sim.Serial``: its pipe's system calls and the Python around them) is in it.
    It stands in for what a real line costs the robot's computer, where pyserial's ``Serial``
    and the tty system calls (TIOCINQ, tcflush, write, select and read) take its place.
``port_cpu_s_per_cycle``
    The CPU spent inside the ``sim://`` port handler's methods that the transport calls
    (``in_waiting``, ``reset_input_buffer``, ``read``, ``write``), without the robot's
    ``process`` that ``write`` calls. Measured, as a lower bound: the wall time
    (``perf_counter``) inside those calls, minus the time inside ``process``, minus each call's
    share of an empty call timed the same way (the timing's own cost, calibrated before the
    run), minus all the time the bench's thread was off the CPU during the run (wall minus
    ``thread_time``), floored at 0.
``bus_only_cpu_s_per_cycle``, ``bus_only_ratio``
    ``cpu - sim - port``: the bus's own code and the asyncio loop, with no port I/O at all
    (nor the bench's timing calls outside the measured intervals, which stay in it). An upper
    bound of that code's CPU (the port's share is a lower bound), but a lower bound of what the
    robot pays: a real port's handler is not in it.
``wire_s_per_cycle``
    Computed from the bytes: (8 + 26) x 24 + 80 bytes x 10 bits / 115200 plus 24 return
    delays. ``ratio`` = cpu / wire (target: at most 0.05).

The same cycle is then run at 460800 baud, the servos' fastest rate, where the wire time is about
a quarter: ``wire_s_per_cycle_460800``, ``ratio_460800``, ``bus_ratio_460800`` (the bus's CPU,
port handler included, against that wire time; target: at most 0.05) and
``bus_only_ratio_460800`` (``bus_only_cpu_s_per_cycle`` of that run against it) come from that
run; every other figure is the 115200 run's. Prints one JSON object.

The port is the ``sim://`` handler's ``Serial`` (a subclass that times the four methods above),
opened through ``SerialTransport.open`` with an opener as a transport backend would; it is what
``serial.serial_for_url("sim://...")`` would have built, timing aside.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path
from typing import Any

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.bus.bus import Bus, BusConfig, ReadPlan
from controller.bus.transport import SerialOptions, SerialTransport
from sim.clock import ManualClock
from sim.protocol_sim import Serial as SimSerial
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from wormcore import protocol as p
from wormcore.gaits import two_motion_gait
from wormcore.layout import DEFAULT_CALIBRATION

SEGMENTS = 6
SERVO_IDS = tuple(range(1, 4 * SEGMENTS + 1))
BASE_BAUD = 115200
#: The servos' fastest line rate (baud rate code 0x0A).
FAST_BAUD = 460800


def cycle_plan() -> ReadPlan:
    """The read of every servo's status block that each timed cycle makes (after the goals)."""
    return ReadPlan(SERVO_IDS)


class TimedRobot(SimRobot):
    """The simulated robot, counting the CPU time spent inside it (and the wall time, read
    outside the CPU clock's readings, so that the port's share can leave all of it out)."""

    sim_cpu_s = 0.0
    wall_s = 0.0

    def process(self, data: bytes) -> list[tuple[float, bytes]]:
        entered = time.perf_counter()
        started = time.process_time()
        try:
            return super().process(data)
        finally:
            self.sim_cpu_s += time.process_time() - started
            self.wall_s += time.perf_counter() - entered


class TimedPort(SimSerial):
    """The ``sim://`` handler's port, adding up the wall time inside the methods the transport
    calls each transaction (a call that raises is not counted: the port's share only shrinks)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.wall_s = 0.0
        self.calls = 0
        super().__init__(*args, **kwargs)

    @property
    def in_waiting(self) -> int:
        entered = time.perf_counter()
        waiting = super().in_waiting
        self.wall_s += time.perf_counter() - entered
        self.calls += 1
        return waiting

    def reset_input_buffer(self) -> None:
        entered = time.perf_counter()
        super().reset_input_buffer()
        self.wall_s += time.perf_counter() - entered
        self.calls += 1

    def read(self, size: int = 1) -> bytes:
        entered = time.perf_counter()
        data = super().read(size)
        self.wall_s += time.perf_counter() - entered
        self.calls += 1
        return data

    def write(self, data: Any) -> int:
        entered = time.perf_counter()
        sent = super().write(data)
        self.wall_s += time.perf_counter() - entered
        self.calls += 1
        return sent


class _EmptyCall:
    """What :class:`TimedPort`'s timing costs inside its intervals: the same pattern around a
    method that does nothing."""

    def __init__(self) -> None:
        self.wall_s = 0.0
        self.calls = 0

    def nothing(self) -> None:
        pass

    def timed(self) -> None:
        entered = time.perf_counter()
        self.nothing()
        self.wall_s += time.perf_counter() - entered
        self.calls += 1


def empty_call_s(samples: int = 20000) -> float:
    """The mean wall time an empty timed call adds up (the least of 5 rounds)."""
    rounds = []
    for _ in range(5):
        probe = _EmptyCall()
        for _ in range(samples):
            probe.timed()
        rounds.append(probe.wall_s / probe.calls)
    return min(rounds)


def port_cpu_s(
    port_wall_s: float, calls: int, empty_s: float, robot_wall_s: float, off_cpu_s: float
) -> float:
    """A lower bound of the CPU time inside the port's methods, robot left out (see above)."""
    return max(0.0, port_wall_s - calls * empty_s - robot_wall_s - max(0.0, off_cpu_s))


def goals_for(angles_deg: tuple[float, ...]) -> dict[int, float]:
    return {
        4 * seg + k + 1: cal.servo_deg(theta)
        for seg, theta in enumerate(angles_deg)
        for k, cal in enumerate(DEFAULT_CALIBRATION)
    }


async def measure(cycles: int, baud: int = BASE_BAUD) -> dict[str, float | int]:
    clock = ManualClock()
    robot = TimedRobot(clock=clock, baud=baud)
    register_robot("bench-bus", robot)
    config = BusConfig(baud=baud)
    url = "sim://bench-bus"
    ports: list[TimedPort] = []

    def opener() -> TimedPort:
        ports.append(TimedPort(url, baudrate=baud, timeout=0))
        return ports[-1]

    bus = Bus(SerialTransport.open(url, SerialOptions(baud=baud), opener), config)
    ids = SERVO_IDS
    plan = cycle_plan()
    wire_s = plan.wire_time_s(config)
    steps = [goals_for(tuple(step)) for step in two_motion_gait(SEGMENTS).steps]
    await bus.write_register(ids, "torque_enable", p.TorqueMode.ON)
    cycles_per_step = max(1, round(0.15 / wire_s))  # a step of the gait lasts about 0.15 s
    for i in range(20):  # warm-up
        await bus.cycle(plan, steps[i % 2])
    empty_s = empty_call_s()
    (port,) = ports
    robot.sim_cpu_s = robot.wall_s = port.wall_s = 0.0
    port.calls = 0
    start_mm = robot.true_position_mm
    failed = 0
    cpu0, thread0, wall0 = time.process_time(), time.thread_time(), time.perf_counter()
    for i in range(cycles):
        clock.advance(wire_s)
        result = await bus.cycle(plan, steps[(i // cycles_per_step) % len(steps)])
        failed += len(result.failed)
    cpu = time.process_time() - cpu0
    wall = time.perf_counter() - wall0
    off_cpu = wall - (time.thread_time() - thread0)
    bus.close()
    unregister("bench-bus")
    return summarise(
        cpu_s=cpu,
        sim_cpu_s=robot.sim_cpu_s,
        port_cpu_s=port_cpu_s(port.wall_s, port.calls, empty_s, robot.wall_s, off_cpu),
        wall_s=wall,
        cycles=cycles,
        wire_s=wire_s,
        servos=len(ids),
        failed_reads=failed,
        walked_mm=robot.true_position_mm - start_mm,
        baud=config.baud,
    )


def summarise(
    *,
    cpu_s: float,
    sim_cpu_s: float,
    wall_s: float,
    cycles: int,
    wire_s: float,
    servos: int,
    failed_reads: int,
    walked_mm: float,
    baud: int,
    port_cpu_s: float = 0.0,
) -> dict[str, float | int]:
    """The reported figures of ``cycles`` timed cycles: this process's CPU seconds ``cpu_s``, of
    them ``sim_cpu_s`` inside the simulated robot and ``port_cpu_s`` inside the ``sim://`` port
    handler (0 if not measured), ``wall_s`` on the clock, and one cycle's wire time."""
    if cycles <= 0 or wire_s <= 0:
        raise ValueError(f"need cycles and a wire time, got {cycles}, {wire_s}")
    if not 0 <= sim_cpu_s <= cpu_s:
        raise ValueError(f"the simulator's CPU time {sim_cpu_s} is not part of {cpu_s}")
    if not 0 <= port_cpu_s <= cpu_s - sim_cpu_s:
        raise ValueError(
            f"the port's CPU time {port_cpu_s} is not part of {cpu_s} beside the robot's"
        )
    cpu_per_cycle = cpu_s / cycles
    sim_per_cycle = sim_cpu_s / cycles
    port_per_cycle = port_cpu_s / cycles
    bus_only_per_cycle = cpu_per_cycle - sim_per_cycle - port_per_cycle
    return {
        "cpu_s_per_cycle": cpu_per_cycle,
        "wire_s_per_cycle": wire_s,
        "ratio": cpu_per_cycle / wire_s,
        "sim_cpu_s_per_cycle": sim_per_cycle,
        "bus_cpu_s_per_cycle": cpu_per_cycle - sim_per_cycle,
        "bus_ratio": (cpu_per_cycle - sim_per_cycle) / wire_s,
        "port_cpu_s_per_cycle": port_per_cycle,
        "bus_only_cpu_s_per_cycle": bus_only_per_cycle,
        "bus_only_ratio": bus_only_per_cycle / wire_s,
        "wall_s_per_cycle": wall_s / cycles,
        "cycles": cycles,
        "servos": servos,
        "failed_reads": failed_reads,
        "walked_mm": walked_mm,
        "baud": baud,
    }


def with_fast_line(
    base: dict[str, float | int], fast: dict[str, float | int]
) -> dict[str, float | int]:
    """The 115200 run's figures, and beside them the 460800 run's wire time and ratios."""
    if base["baud"] != BASE_BAUD or fast["baud"] != FAST_BAUD:
        raise ValueError(f"expected runs at {BASE_BAUD} and {FAST_BAUD} baud")
    if not fast["wire_s_per_cycle"] < base["wire_s_per_cycle"]:
        raise ValueError("the faster line must take less wire time per cycle")
    return base | {
        "wire_s_per_cycle_460800": fast["wire_s_per_cycle"],
        "ratio_460800": fast["ratio"],
        "bus_ratio_460800": fast["bus_ratio"],
        "bus_only_ratio_460800": fast["bus_only_ratio"],
    }


async def measure_both(cycles: int) -> dict[str, float | int]:
    base = await measure(cycles, BASE_BAUD)
    return with_fast_line(base, await measure(cycles, FAST_BAUD))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=2000)
    args = parser.parse_args()
    print(json.dumps(asyncio.run(measure_both(args.cycles))))


if __name__ == "__main__":
    main()
