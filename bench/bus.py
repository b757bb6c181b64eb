"""CPU cost of a control cycle on the bus against the wire time the cycle needs at 115200 baud.

A cycle is what the daemon's loop does: one long packet with the 24 goal positions, then a
status read (Flags 0x09, the 42..59 block) of each of the 24 servos. It runs through the whole
stack - Bus, SerialTransport (add_reader on the port's descriptor), the ``sim://`` pyserial
handler and the simulated servos behind the protocol codec - with the simulator answering at
once, so the loop runs flat out and the CPU is the limit. The robot walks the two-motion gait
meanwhile (its clock advanced by the cycle's wire time each cycle), so the physics is working.

``cpu_s_per_cycle`` is this process's CPU time per cycle, everything included (bus and simulated
servos); ``sim_cpu_s_per_cycle`` is the part spent inside the simulator, and
``bus_cpu_s_per_cycle`` the rest (what the robot's computer pays with a real line).
``wire_s_per_cycle`` is computed from the bytes: (8 + 26) x 24 + 80 bytes x 10 bits / 115200 plus
24 return delays. ``ratio`` = cpu / wire (target: at most 0.05).

The same cycle is then run at 460800 baud, the servos' fastest rate, where the wire time is about
a quarter: ``wire_s_per_cycle_460800``, ``ratio_460800`` and ``bus_ratio_460800`` (the bus's CPU
against that wire time; target: at most 0.05) come from that run; every other figure is the
115200 run's. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.bus.bus import Bus, BusConfig, ReadPlan
from controller.bus.transport import SerialOptions, SerialTransport
from sim.clock import ManualClock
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
    """The simulated robot, counting the CPU time spent inside it."""

    sim_cpu_s = 0.0

    def process(self, data: bytes) -> list[tuple[float, bytes]]:
        started = time.process_time()
        try:
            return super().process(data)
        finally:
            self.sim_cpu_s += time.process_time() - started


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
    bus = Bus(SerialTransport.open("sim://bench-bus", SerialOptions(baud=baud)), config)
    ids = SERVO_IDS
    plan = cycle_plan()
    wire_s = plan.wire_time_s(config)
    steps = [goals_for(tuple(step)) for step in two_motion_gait(SEGMENTS).steps]
    await bus.write_register(ids, "torque_enable", p.TorqueMode.ON)
    cycles_per_step = max(1, round(0.15 / wire_s))  # a step of the gait lasts about 0.15 s
    for i in range(20):  # warm-up
        await bus.cycle(plan, steps[i % 2])
    robot.sim_cpu_s = 0.0
    start_mm = robot.true_position_mm
    failed = 0
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for i in range(cycles):
        clock.advance(wire_s)
        result = await bus.cycle(plan, steps[(i // cycles_per_step) % len(steps)])
        failed += len(result.failed)
    cpu = time.process_time() - cpu0
    wall = time.perf_counter() - wall0
    bus.close()
    unregister("bench-bus")
    return summarise(
        cpu_s=cpu,
        sim_cpu_s=robot.sim_cpu_s,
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
) -> dict[str, float | int]:
    """The reported figures of ``cycles`` timed cycles: this process's CPU seconds ``cpu_s``, of
    them ``sim_cpu_s`` inside the simulator, ``wall_s`` on the clock, and one cycle's wire time."""
    if cycles <= 0 or wire_s <= 0:
        raise ValueError(f"need cycles and a wire time, got {cycles}, {wire_s}")
    if not 0 <= sim_cpu_s <= cpu_s:
        raise ValueError(f"the simulator's CPU time {sim_cpu_s} is not part of {cpu_s}")
    cpu_per_cycle = cpu_s / cycles
    sim_per_cycle = sim_cpu_s / cycles
    return {
        "cpu_s_per_cycle": cpu_per_cycle,
        "wire_s_per_cycle": wire_s,
        "ratio": cpu_per_cycle / wire_s,
        "sim_cpu_s_per_cycle": sim_per_cycle,
        "bus_cpu_s_per_cycle": cpu_per_cycle - sim_per_cycle,
        "bus_ratio": (cpu_per_cycle - sim_per_cycle) / wire_s,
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
