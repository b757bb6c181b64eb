"""``make demo``: walk the simulated six-segment robot through the real bus and say what it did.

Everything goes over the wire as it would on the robot: torque on for all 24 servos in one long
packet, then for each step of the paper's two-motion gait one long packet of goal positions and
status reads of every servo until each has arrived or has stopped against the wall (gripping).
The in-process simulator answers with the same bytes a servo would. This is the one module of
``controller`` that looks into the simulator, for the true position to print beside the result;
the daemon (a later issue) replaces it.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time

from controller.bus import Bus, BusConfig, ReadPlan
from controller.transport import SerialTransport
from sim.gaits import two_motion_gait
from sim.protocol_sim import get_robot

#: Servo sign per position within a segment: near A, near C, far A, far C (A +theta/2, C -theta/2,
#: mirrored on the far side). The daemon's config will own this; the demo uses the default.
DEFAULT_SIGNS = (1.0, -1.0, -1.0, 1.0)
ARRIVED_DEG = 1.0
STALL_READS = 3


def servo_goals(angles_deg: tuple[float, ...]) -> dict[int, float]:
    goals: dict[int, float] = {}
    for segment, theta in enumerate(angles_deg):
        for k, sign in enumerate(DEFAULT_SIGNS):
            goals[4 * segment + k + 1] = sign * theta / 2.0
    return goals


async def walk(cycles: int, url: str) -> dict[str, float]:
    transport = SerialTransport.open(url)
    bus = Bus(transport, BusConfig())
    ids = tuple(range(1, 25))
    plan = ReadPlan(ids, fields=("present_position",))
    await bus.write_register(ids, "torque_enable", 1)
    robot = get_robot(url.removeprefix("sim://").split("?")[0])
    gait = two_motion_gait(6)
    start_mm = robot.true_position_mm
    started = time.monotonic()
    steps = 0
    for cycle in range(cycles):
        for angles in gait.steps:
            goals = servo_goals(tuple(angles))
            await bus.write_goals(goals)
            last: dict[int, float] = {}
            still = 0
            while True:
                result = await bus.cycle(plan)
                positions = {
                    i: r["present_position"] for i, r in result.readings.items() if r is not None
                }
                arrived = all(
                    abs(positions.get(i, 1e9) - g) <= ARRIVED_DEG for i, g in goals.items()
                )
                moved = any(abs(positions[i] - last.get(i, 1e9)) > 0.05 for i in positions)
                still = 0 if moved else still + 1
                last = positions
                if arrived or still >= STALL_READS:
                    break
            steps += 1
        print(
            f"cycle {cycle + 1:2d}/{cycles}: tail at {robot.true_position_mm:7.1f} mm", flush=True
        )
    elapsed = time.monotonic() - started
    await bus.write_register(ids, "torque_enable", 0)
    distance = robot.true_position_mm - start_mm
    transport.close()
    return {
        "steps": steps,
        "distance_mm": distance,
        "mm_per_step": distance / steps,
        "seconds": elapsed,
        "tx_bytes": bus.counters.tx_bytes,
        "rx_bytes": bus.counters.rx_bytes,
        "timeouts": bus.counters.timeouts,
        "checksum_errors": bus.counters.checksum_errors,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=10, help="gait cycles to walk (default 10)")
    parser.add_argument(
        "--url", default="sim://demo?segments=6&wire_time=1", help="in-process simulator URL"
    )
    args = parser.parse_args(argv)
    if args.cycles < 1:
        parser.error("--cycles must be at least 1")
    print("wormd demo: six-segment robot on the simulated 250 mm course, two-motion gait")
    summary = asyncio.run(walk(args.cycles, args.url))
    print(
        f"walked {summary['steps']:.0f} steps in {summary['seconds']:.1f} s: "
        f"{summary['distance_mm']:.1f} mm ({summary['mm_per_step']:.1f} mm per step) toward "
        f"the target; bus {summary['tx_bytes']:.0f} bytes out, {summary['rx_bytes']:.0f} in, "
        f"{summary['timeouts']:.0f} timeouts, {summary['checksum_errors']:.0f} checksum errors"
    )
    return 0 if summary["distance_mm"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
