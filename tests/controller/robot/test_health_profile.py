"""The detectors with a calibration profile, on simulated worlds unlike the onboard model.

Three kinds of test: the health monitor fed by hand with a real profile (made by the real
calibration procedures on a lockstep in-process simulator whose world differs from the model);
the read schedule on a scripted bus (the temperatures of pressing servos, the confirming read of
an overheat flag); and the daemon end to end, in-process and in lockstep as
tests/controller/daemon/test_commissioning.py runs it: commissioned and calibrated through its
commands, then walking for a simulated minute in each world (no verdict may come), or until a
fault injected into the simulator is found in its segment.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import itertools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

import pytest

from bench._profiles import profile_of
from controller.bus.bus import Bus, BusConfig, ReadOutcome, Request, Transaction
from controller.daemon.config import Config, HealthConfig, LoopConfig, health_read_fields
from controller.daemon.schedule import ReadSchedule
from controller.robot.health import WEAK_SUSPECT_STEPS, Failure, HealthMonitor
from controller.robot.profile import Profile
from controller.robot.segments import ServoMap, make_segments
from sim.faults import Fault, FaultKind
from sim.robot import SimRobot
from sim.world import ServoWorld, World
from tests.controller.daemon.test_daemon import call, make_config, running, short_dir
from wormcore import protocol as proto
from wormcore.params import Course, RobotParams, ServoSpec

__all__ = ["short_dir"]  # the fixture, shared

pytestmark = pytest.mark.timeout(60)

PERIOD_S = 0.05
MODEL = ServoSpec()
#: The worlds: how the simulated servos differ from the onboard model.
WORLDS: Mapping[str, World] = {
    "model": World(),
    "soft": World(servo=dataclasses.replace(MODEL, stiffness_nm_per_deg=0.15 * 0.4)),
    "stiff": World(servo=dataclasses.replace(MODEL, stiffness_nm_per_deg=0.15 * 2.5)),
    "offsets": World(
        servos={
            sid: ServoWorld(zero_offset_deg=off)
            for sid, off in {1: 6.0, 2: -5.0, 6: 4.0, 11: -6.0, 17: 3.0, 24: -4.5}.items()
        }
    ),
    "fight": World(servos={sid: ServoWorld(current_offset_ma=300.0) for sid in (9, 10, 11, 12)}),
    "gain": World(servos={5: ServoWorld(current_gain=0.6), 14: ServoWorld(current_gain=1.8)}),
}
#: The channel's width (mm): 250 (the model's), or out of every segment's reach.
WALL_MM = {"wide": 400.0}


@functools.cache
def calibrated(world: str, wall_mm: float = 250.0) -> Profile:
    """The profile ``calibrate zero`` and ``calibrate press`` make of a robot in ``world``."""
    robot = SimRobot(
        RobotParams(course=Course(wall_width_mm=wall_mm)), lockstep_s=PERIOD_S, world=WORLDS[world]
    )
    return profile_of(robot, straighten=True)


# ---------------------------------------------------------------------------------------------
# The monitor fed by hand, with a real profile


class Robot:
    """Six segments fed by hand (every servo at its segment's angle) and their monitor."""

    def __init__(self, profile: Profile | None) -> None:
        self.profile = profile
        self.map = ServoMap.default(6)
        self.segments = make_segments(self.map, 250.0, 180.0, 1)
        self.monitor = HealthMonitor(self.map, HealthConfig(), 110.0, profile=profile)
        self.angles = [40.0] * 6
        self.currents = {sid: self.idle_ma(sid) for sid in self.map.all_ids}

    def idle_ma(self, sid: int) -> float:
        if self.profile is None:
            return 45.0
        idle = self.profile.servo(sid).idle_ma
        assert idle is not None
        return idle

    def press(self, k: int, depth_deg: float, share: Mapping[int, float] | None = None) -> None:
        """Segment k held by the wall ``depth_deg`` short of its goal, each servo drawing what
        its calibrated curve says (times ``share``)."""
        assert self.profile is not None
        for sid in self.map.ids[k]:
            load = self.profile.expected_load_ma(sid, depth_deg)
            assert load is not None
            self.currents[sid] = self.idle_ma(sid) + load * (share or {}).get(sid, 1.0)

    def cycle(self, goals: list[float], pressing: list[bool], targets: list[bool] | None = None):
        for k, segment in enumerate(self.segments):
            segment.grip.aim(goals[k])
            for reading in segment.servos:
                sid = reading.servo_id
                position = self.map.servo_goal_deg(sid, self.angles[k])
                reading.update(
                    {"present_position": position, "present_current": self.currents[sid]}
                )
                self.monitor.observe_read(sid, ReadOutcome.OK)
            segment.refresh(self.map)
        return self.monitor.end_cycle(self.segments, goals, pressing, 0.0, targets)


def test_with_a_profile_a_segment_is_judged_by_its_calibrated_curve():
    profile = calibrated("model")
    robot = Robot(profile)
    robot.angles[2] = 74.0
    goals = [40.0, 40.0, 100.0, 40.0, 40.0, 40.0]  # 26 deg past the wall
    pressing = [False, False, True, False, False, False]
    robot.press(2, 26.0)
    for _ in range(5):
        assert robot.cycle(goals, pressing) == []
    robot.monitor.end_step(robot.segments, pressing, pressing)
    weaker = dict.fromkeys(robot.map.ids[2], 0.4)  # all four at 40 %: the siblings agree
    robot.press(2, 26.0, weaker)
    found = robot.cycle(goals, pressing) + robot.cycle(goals, pressing)
    (failure,) = found
    assert failure.kind == "weak" and failure.servos == robot.map.ids[2]
    assert "its calibration says" in failure.reason
    # without a profile the same currents are no fault: nothing says what they should be
    blind = Robot(None)
    blind.angles[2] = 74.0
    blind.currents.update({sid: robot.currents[sid] for sid in robot.map.ids[2]})
    assert all(blind.cycle(goals, pressing) == [] for _ in range(5))


def test_a_servo_whose_current_reads_low_as_calibrated_is_not_weak():
    profile = calibrated("gain")  # servo 5 reports 0.6 of its load current, servo 14 1.8
    robot = Robot(profile)
    robot.angles[1] = robot.angles[3] = 74.0
    goals = [40.0, 100.0, 40.0, 100.0, 40.0, 40.0]
    pressing = [False, True, False, True, False, False]
    robot.press(1, 26.0)
    robot.press(3, 26.0)
    assert all(robot.cycle(goals, pressing) == [] for _ in range(5))
    # without the profile servo 5's low current reads as a weak servo
    blind = Robot(None)
    blind.angles = list(robot.angles)
    blind.currents = dict(robot.currents)
    found = [f for _ in range(3) for f in blind.cycle(goals, pressing)]
    assert [(f.kind, f.servos) for f in found] == [("weak", (5,))]


def test_a_weak_servo_is_judged_by_its_own_curve_against_its_siblings():
    profile = calibrated("gain")
    robot = Robot(profile)
    robot.angles[3] = 74.0
    goals = [40.0, 40.0, 40.0, 100.0, 40.0, 40.0]
    pressing = [False, False, False, True, False, False]
    robot.press(3, 26.0, {14: 0.3})  # servo 14 (its current reads 1.8x) at 30 % of its press
    found = robot.cycle(goals, pressing) + robot.cycle(goals, pressing)
    (failure,) = found
    assert failure.kind == "weak" and failure.servos == (14,)


def test_a_weak_servo_whose_current_reads_low_is_found_on_a_light_press():
    robot = Robot(calibrated("gain"))  # servo 5 reports 0.6 of its load current
    robot.angles[1] = 74.0
    goals = [40.0, 83.0, 40.0, 40.0, 40.0, 40.0]  # 9 deg past the wall: servo 5 348 mA
    pressing = [False, True, False, False, False, False]
    robot.press(1, 9.0, {5: 0.5})  # 174 mA short, over three readings' spread of 40 mA
    found = robot.cycle(goals, pressing) + robot.cycle(goals, pressing)
    (failure,) = found
    assert failure.kind == "weak" and failure.servos == (5,)


def test_the_cycle_after_a_new_press_goal_is_not_judged():
    robot = Robot(calibrated("model"))
    robot.angles[2] = 74.0
    pressing = [False, False, True, False, False, False]
    deep = [40.0, 40.0, 86.0, 40.0, 40.0, 40.0]
    light = [40.0, 40.0, 81.0, 40.0, 40.0, 40.0]
    robot.press(2, 12.0)
    assert all(robot.cycle(deep, pressing) == [] for _ in range(3))
    assert robot.monitor.end_step(robot.segments, pressing, pressing) == []
    # the goal backs off; in the cycle after, servo 10's reading is still far below its
    # siblings' (the readings fall one after another), as steady as theirs
    robot.press(2, 7.0, {10: 0.65})
    assert robot.cycle(light, pressing) == []  # the goal changed this cycle
    assert robot.cycle(light, pressing) == []  # one cycle after: not settled, not judged
    assert robot.monitor.end_step(robot.segments, pressing, pressing) == []
    # the same reading with the goal settled is a weak servo
    (failure,) = robot.cycle(light, pressing)
    assert failure.kind == "weak" and failure.servos == (10,)


def test_a_servo_short_of_its_press_step_after_step_is_suspect_not_failed():
    robot = Robot(calibrated("gain"))
    robot.angles[3] = 74.0
    goals = [40.0, 40.0, 40.0, 100.0, 40.0, 40.0]
    pressing = [False, False, False, True, False, False]

    def pressing_step(share: float) -> list[Failure]:
        robot.press(3, 26.0, {14: share})
        found = [f for _ in range(3) for f in robot.cycle(goals, pressing)]
        robot.monitor.end_step(robot.segments, pressing, pressing)
        return found

    for step in range(1, WEAK_SUSPECT_STEPS):  # 80 %: short, not weak
        assert pressing_step(0.8) == []
        assert robot.monitor.health(3) == ("ok", None), step
    assert pressing_step(0.8) == []
    robot.cycle(goals, pressing)
    health, reason = robot.monitor.health(3)
    assert health == "suspect" and reason is not None
    assert reason.startswith("servo 14: presses with") and "wormctl selftest" in reason
    assert f"{WEAK_SUSPECT_STEPS} pressing steps in a row" in reason
    assert pressing_step(1.0) == []  # a whole press ends the count
    robot.cycle(goals, pressing)
    assert robot.monitor._segment[3].short_note is None
    for _ in range(2 * WEAK_SUSPECT_STEPS):  # 95 % is within a reading's spread
        assert pressing_step(0.95) == []
    assert robot.monitor._segment[3].short_steps == 0


def test_fighting_is_judged_against_the_profiles_idle_current():
    profile = calibrated("model")
    robot = Robot(profile)
    for sid in robot.map.ids[4]:
        robot.currents[sid] += 300.0  # they fight each other since the calibration
    goals = list(robot.angles)
    for _ in range(5):
        assert robot.cycle(goals, [False] * 6) == []
    health, reason = robot.monitor.health(4)
    assert health == "suspect" and reason is not None and "the profile measured" in reason
    assert robot.monitor.fighting()[4]["servos"] == list(robot.map.ids[4])
    assert robot.segments[4].grip.excess_ma == pytest.approx(300.0, abs=1.0)
    assert [robot.monitor.health(k)[0] for k in (0, 1, 2, 3, 5)] == ["ok"] * 5


def _others_press(robot: Robot) -> tuple[list[float], list[bool]]:
    """Segments 1-5 pressed on the wall at 74 deg; segment 0 opened to the limit, unloaded."""
    robot.angles = [110.0] + [74.0] * 5
    for k in range(1, 6):
        robot.press(k, 26.0)
    return [110.0] + [100.0] * 5, [False] + [True] * 5


def test_a_segment_that_met_the_wall_when_calibrated_cannot_press_without_a_link():
    robot = Robot(calibrated("model"))
    goals, pressing = _others_press(robot)
    found = [f for _ in range(3) for f in robot.cycle(goals, pressing, [True] * 6)]
    assert [(f.kind, f.segment) for f in found] == [("cannot_press", 0)]


def test_a_wall_out_of_reach_when_calibrated_is_no_grip_here_not_a_failure():
    wide = calibrated("model", WALL_MM["wide"])
    assert all(wide.contact_deg(k) is None for k in range(6))
    robot = Robot(dataclasses.replace(wide, servos=calibrated("model").servos))
    goals, pressing = _others_press(robot)
    assert all(robot.cycle(goals, pressing, [True] * 6) == [] for _ in range(5))


# ---------------------------------------------------------------------------------------------
# The read schedule: temperatures, and the confirming read of an overheat flag


class MemoryBus:
    """What the read schedule uses of a bus: each servo a memory image it reads from (any span,
    as a servo answers Flags 0x0F), the reply flags of each servo, the requests made."""

    def __init__(self, servo_map: ServoMap) -> None:
        self.config = BusConfig()
        self.values: dict[int, dict[str, float]] = {
            sid: {
                "present_position": 0.0,
                "present_current": 45.0,
                "present_temperature": 30.0,
                "present_voltage": 9.6,
                "torque_enable": 1,
                "temperature_limit": 80,
            }
            for sid in servo_map.all_ids
        }
        self.flags: dict[int, int] = dict.fromkeys(servo_map.all_ids, 0)
        self.reads: list[tuple[int, int, int]] = []  # (servo, address, length)

    async def transact(self, request: Request, retries: int | None = None) -> Transaction:
        command = proto.decode_command(request.packet)
        assert isinstance(command, proto.CommandPacket)
        sid, address, length = command.servo_id, command.address, command.length
        self.reads.append((sid, address, length))
        memory = bytearray(0x40)
        for name, value in self.values[sid].items():
            reg = proto.REGISTER[name]
            memory[reg.address : reg.end] = reg.encode(value)
        reply = proto.ReplyPacket(sid, self.flags[sid], address, bytes(memory[address:][:length]))
        return Transaction(sid, ReadOutcome.OK, reply, 1, values=reply.fields())


def schedule_on(bus: MemoryBus, servo_map: ServoMap, health: HealthMonitor) -> ReadSchedule:
    segments = make_segments(servo_map, 250.0, 180.0, 1)
    return ReadSchedule(
        cast(Bus, bus),
        servo_map,
        segments,
        health,
        LoopConfig(),
        health_read_fields(Config()),
        period_s=0.0657,
    )


async def test_the_temperatures_of_pressing_servos_come_round_often():
    servo_map = ServoMap.default(6)
    bus = MemoryBus(servo_map)
    pressing = set(servo_map.ids[2]) | set(servo_map.ids[4])
    for sid in pressing:
        bus.values[sid]["present_current"] = 1700.0
    schedule = schedule_on(bus, servo_map, HealthMonitor(servo_map, HealthConfig(), 110.0))
    every, temperature = LoopConfig().full_read_every, proto.REGISTER["present_temperature"]
    whole: dict[int, list[int]] = {sid: [] for sid in servo_map.all_ids}
    cycles = 2 * every * len(servo_map.all_ids)
    for cycle in range(cycles):
        bus.reads.clear()
        assert await schedule.read(cycle)
        covering = [s for s, a, n in bus.reads if a <= temperature.address < a + n]
        assert len(covering) <= 1  # one whole read a cycle, at most: the longest cycle as before
        for sid in covering:
            whole[sid].append(cycle)

    def longest_gap(cycles_read: list[int]) -> int:
        return max(b - a for a, b in itertools.pairwise([0, *cycles_read, cycles]))

    # 8 servos pressing: each within max(E, 8 E / (E - 1)) cycles (the module docstring)
    bound = max(every, math.ceil(len(pressing) * every / (every - 1)))
    assert max(longest_gap(whole[sid]) for sid in pressing) <= bound + 1
    assert max(longest_gap(v) for sid, v in whole.items() if sid not in pressing) <= (
        every * len(servo_map.all_ids) + 1
    )


async def test_an_overheat_flag_is_confirmed_by_a_read_of_torque_and_temperature():
    servo_map = ServoMap.default(6)
    bus = MemoryBus(servo_map)
    health = HealthMonitor(servo_map, HealthConfig(), 110.0)
    schedule = schedule_on(bus, servo_map, health)
    segments = schedule._segments  # the readings the schedule fills

    async def cycle(n: int) -> list[Any]:
        assert await schedule.read(n)
        return health.end_cycle(segments, [0.0] * 6, [False] * 6, 0.0)

    assert await cycle(0) == []
    bus.flags[10] = int(proto.ReplyFlag.TEMPERATURE_ERROR)  # the flag, while it reads 55 C
    bus.values[10]["present_temperature"] = 55.0
    bus.reads.clear()
    assert await cycle(1) == []
    limit = proto.REGISTER["temperature_limit"].address
    torque = proto.REGISTER["torque_enable"].address
    assert [(a, n) for s, a, n in bus.reads if s == 10] == [(0x2A, 8), (limit, 2), (torque, 16)]
    assert health.health(2)[0] == "suspect" and "55 C" in str(health.health(2)[1])
    bus.reads.clear()
    assert await cycle(2) == []  # confirmed a cycle ago: not read again at once
    assert [(a, n) for s, a, n in bus.reads if s == 10] == [(0x2A, 8)]
    bus.values[10].update(present_temperature=80.0, torque_enable=0)  # the cut-out
    for n in range(3, 20):
        found = await cycle(n)
        if found:
            break
    (failure,) = found
    assert failure.kind == "overheated" and failure.servos == (10,)
    assert "torque is off" in failure.reason and "limit 80 C" in failure.reason


# ---------------------------------------------------------------------------------------------
# End to end: commissioned through the daemon's commands, then walking


def sim_robot(world: str, wall_mm: float = 250.0, **world_fields: Any) -> SimRobot:
    return SimRobot(
        RobotParams(course=Course(wall_width_mm=wall_mm)),
        lockstep_s=PERIOD_S,
        world=dataclasses.replace(WORLDS[world], **world_fields),
    )


async def commission(path: Path, robot: SimRobot) -> None:
    await call(path, "commission", action="enter")
    await call(path, "calibrate", what="zero", stage="limp")
    robot.straighten()  # the person's hands
    await call(path, "calibrate", what="zero")
    await call(path, "calibrate", what="press")
    assert (await call(path, "commission", action="done"))["state"] == "idle"


async def walk_until(
    path: Path, robot: SimRobot, seconds: float, *, stop_at_failure: bool, poll_s: float = 0.01
):
    """Walk ``seconds`` of simulated time (or until a segment fails); the statuses seen, one
    every ``poll_s`` of the test's time."""
    started = robot.elapsed_s
    await call(path, "walk")
    seen = []
    while robot.elapsed_s < started + seconds:
        status = await call(path, "status")
        seen.append(status)
        if stop_at_failure and status["failures"]:
            break
        await asyncio.sleep(poll_s)
    return seen


def daemon_config(short_dir: Path, name: str, **sections: Any):
    return make_config(
        short_dir,
        name,
        loop={"clock": "lockstep", "period_s": PERIOD_S},
        relearn={"enabled": False},
        **sections,
    )


@pytest.mark.parametrize("world", ["soft", "stiff", "offsets", "fight", "wide"])
async def test_a_minute_of_walking_in_a_world_unlike_the_model_gives_no_verdict(short_dir, world):
    wall = WALL_MM.get(world, 250.0)
    robot = sim_robot("model" if world == "wide" else world, wall)
    async with running(daemon_config(short_dir, f"hp-{world}"), robot) as (path, _task):
        await commission(path, robot)
        before = robot.true_position_mm
        seen = await walk_until(path, robot, 60.0, stop_at_failure=True, poll_s=0.1)
    final = seen[-1]
    assert final["failures"] == [] and final["state"] == "walking", final["failures"]
    assert all(s["health"] == "ok" for s in final["segments"]), final["segments"]
    if world != "wide":
        assert robot.true_position_mm - before > 3000.0  # it walks (~180 mm/s)


async def test_servos_fighting_since_the_calibration_are_reported_and_grip_only_at_the_wall(
    short_dir,
):
    clean = sim_robot("model")
    config = daemon_config(short_dir, "hp-fight-later")
    async with running(config, clean) as (path, _task):
        await commission(path, clean)
    robot = sim_robot("fight")  # the same robot, its segment 2 fighting itself since then
    async with running(config, robot) as (path, _task):
        before = robot.true_position_mm
        seen = await walk_until(path, robot, 20.0, stop_at_failure=True)
    final = seen[-1]
    assert final["failures"] == [] and robot.true_position_mm - before > 1000.0
    segment = final["segments"][2]
    assert segment["health"] == "suspect" and "the profile measured" in segment["reason"]
    assert "servos 9, 10, 11, 12 draw" in segment["reason"]
    assert list(final["fighting"]) == ["2"] and final["fighting"]["2"]["servos"] == [9, 10, 11, 12]
    contact = 73.7  # the channel's wall, for these links
    grips = [s["segments"][2] for s in seen if s["segments"][2]["gripping"]]
    assert grips and all(g["angle_deg"] >= contact - 2.0 for g in grips), grips


async def test_without_a_profile_fighting_servos_give_no_false_grip(short_dir):
    robot = sim_robot("fight")
    async with running(daemon_config(short_dir, "hp-fight-blind"), robot) as (path, _task):
        seen = await walk_until(path, robot, 20.0, stop_at_failure=True)
    final = seen[-1]
    assert final["failures"] == []
    assert "the other segments' draw" in str(final["segments"][2]["reason"])
    grips = [s["segments"][2] for s in seen if s["segments"][2]["gripping"]]
    assert grips and all(g["angle_deg"] >= 73.7 - 2.0 for g in grips), grips


async def test_servos_all_fighting_alike_never_grip_standing_in_free_air(short_dir):
    # without a profile nothing says what they should draw (every segment draws 300 mA more):
    # what keeps a contracted segment standing at its goal from reading as a grip is that no
    # wall holds it short of that goal
    fighting = World(servos={sid: ServoWorld(current_offset_ma=300.0) for sid in range(1, 25)})
    robot = SimRobot(
        RobotParams(course=Course(wall_width_mm=250.0)), lockstep_s=PERIOD_S, world=fighting
    )
    async with running(daemon_config(short_dir, "hp-all-fight"), robot) as (path, _task):
        seen = await walk_until(path, robot, 20.0, stop_at_failure=True)
    assert seen[-1]["failures"] == []
    at_rest = [g for s in seen for g in s["segments"] if g["angle_deg"] < 10.0]
    assert at_rest and not any(g["gripping"] for g in at_rest)


FAULTS = {
    "weak-30%": (Fault(kind=FaultKind.WEAK, servo=14, value=0.3), 3, "weak"),
    "dead": (Fault(kind=FaultKind.DEAD, servo=7), 1, "no_reply"),
    "broken-link": (Fault(kind=FaultKind.BROKEN_LINK, servo=10), 2, "cannot_press"),
    "overheating": (Fault(kind=FaultKind.OVERHEATING, servo=22, value=400.0), 5, "overheated"),
}


@pytest.mark.parametrize("world", ["stiff", "offsets"])
@pytest.mark.parametrize("fault", sorted(FAULTS))
async def test_a_fault_is_found_in_its_segment(short_dir, world, fault):
    injected, segment, kind = FAULTS[fault]
    robot = sim_robot(world)
    # at the default grip current (half of stall) a servo at 30 % of its torque falls short of
    # its siblings (at 0.3 of stall it gives the whole press: EXPERIMENTS.md section 13)
    config = daemon_config(short_dir, f"hp-{fault}-{world}")
    async with running(config, robot) as (path, _task):
        await commission(path, robot)
        robot.inject(dataclasses.replace(injected, at_s=robot.elapsed_s + 2.0))
        seen = await walk_until(path, robot, 20.0, stop_at_failure=True)
    (failure,) = seen[-1]["failures"]
    assert (failure["segment"], failure["kind"]) == (segment, kind), failure
    if fault == "broken-link":  # judged within the step, not at its end
        assert failure["cycle"] not in seen[-1]["step_end_cycles"], failure
