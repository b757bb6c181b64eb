"""Presses bounded by current: a grip presses to the grip current (never at the stall cap), with
a profile or by measurement, on servos whose current per press depth is 0.4x to 2.5x of the
model's; a hold at stall is backed off and reported; and the robot still walks (end to end)."""

from __future__ import annotations

import asyncio
import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import pytest

from controller.robot.press import (
    AT_STALL_CYCLES,
    AT_STALL_FRACTION,
    OVER_TOLERANCE,
    PressLimits,
)
from controller.robot.profile import (
    PROFILE_VERSION,
    LineInfo,
    Profile,
    RobotIdentity,
    SegmentProfile,
    ServoProfile,
    grip_levels_ma,
)
from controller.robot.segments import GripSensor
from controller.robot.stepper import StepExecutor, StepSettings
from sim.robot import SimRobot
from sim.world import World
from tests.controller.daemon.test_daemon import call, make_config, running, short_dir
from wormcore.gaits import two_motion_gait
from wormcore.layout import default_servo_ids
from wormcore.params import Course, RobotParams, ServoSpec

__all__ = ["short_dir"]  # the fixture, shared

NOMINAL_DEG = 73.74  # the 250 mm wall's contact angle
SETTINGS = StepSettings(nominal_contact_deg=NOMINAL_DEG, max_angle_deg=110.0)
N = 6
IDS = default_servo_ids(N)
PERIOD_S = 0.03
IDLE_MA = 45.0
MOVING_MA = 150.0
STALL_MA = 1800.0
GRIP_FRACTION = 0.3
GRIP_MA = GRIP_FRACTION * STALL_MA
#: The model's load current per segment degree of press depth (ServoSpec: 0.15 N m per servo
#: degree, a segment degree is half a servo degree, 852 mA per N m).
MODEL_MA_PER_DEG = 0.15 / 2.0 * (STALL_MA - IDLE_MA) / (21.0 * 0.0980665)
SLOPES = pytest.mark.parametrize("factor", [0.4, 2.5], ids=["0.4x", "2.5x"])


# ---------------------------------------------------------------------------------------------
# A fake robot: segments that meet a rigid wall, servos whose current rises with press depth


@dataclass
class Plant:
    """Each segment's servos follow the goal sent a cycle before (a cycle's lag, as the reads
    see the goals on the line), at most ``speed_deg`` a cycle; the wall stops the links at
    ``wall_deg``; each servo draws idle + slope x press depth, capped at stall, plus any
    ``extra_ma`` of its own (a function of the press)."""

    slope_ma_per_deg: float
    wall_deg: float = NOMINAL_DEG
    speed_deg: float = 20.0
    setpoint_deg: list[float] = field(default_factory=lambda: [0.0] * N)
    sent_deg: list[float] = field(default_factory=lambda: [0.0] * N)
    extra_ma: dict[tuple[int, int], Callable[[float], float]] = field(default_factory=dict)
    sensors: list[GripSensor] = field(default_factory=list)

    def __post_init__(self) -> None:
        threshold, release = grip_levels_ma(MOVING_MA, GRIP_MA)
        self.sensors = [GripSensor(threshold, release, 2) for _ in range(N)]

    def send(self, goals_deg: Sequence[float]) -> None:
        self.sent_deg = list(goals_deg)

    def read(self) -> tuple[list[float], list[bool], list[list[float]]]:
        """Angles, grips and per-servo currents after one more cycle."""
        angles: list[float] = []
        currents: list[list[float]] = []
        for k in range(N):
            delta = self.sent_deg[k] - self.setpoint_deg[k]
            moving = abs(delta) > 1e-9
            self.setpoint_deg[k] += max(-self.speed_deg, min(self.speed_deg, delta))
            press = max(self.setpoint_deg[k] - self.wall_deg, 0.0)
            angles.append(min(self.setpoint_deg[k], self.wall_deg))
            row = []
            for slot in range(4):
                current = IDLE_MA + self.slope_ma_per_deg * press
                current += (MOVING_MA - IDLE_MA) if moving else 0.0
                extra = self.extra_ma.get((k, slot))
                current = min(current + (extra(press) if extra else 0.0), STALL_MA)
                row.append(current)
            currents.append(row)
            self.sensors[k].update(statistics.fmean(row))
        return angles, [s.gripping for s in self.sensors], currents


@dataclass
class Run:
    """What a walk of the executor on a plant drew."""

    peak_ma: list[float] = field(default_factory=list)  # per cycle, the highest servo current
    step_end_ma: list[list[float]] = field(default_factory=list)  # per step, segments' means
    step_targets: list[tuple[float, ...]] = field(default_factory=list)
    cycles: int = 0


def walk(ex: StepExecutor, plant: Plant, steps: int, *, currents: bool = True) -> Run:
    """``steps`` steps of the two-motion gait; each step ends held for a few cycles (as the
    next one begins with the press on the wall, the plant's currents then show its depth)."""
    gait = two_motion_gait(N)
    run = Run()
    now = 0.0
    angles, grips, amps = plant.read()
    for i in range(steps):
        targets = gait.steps[i % len(gait.steps)]
        ex.start(targets, now, angles, grips)
        cycles = 0
        while not ex.done or cycles < ex.settings.stall_cycles + 6:
            now += PERIOD_S
            goals = ex.update(now, angles, grips, amps if currents else None)
            plant.send(goals)
            angles, grips, amps = plant.read()
            run.peak_ma.append(max(max(row) for row in amps))
            cycles += 1
            assert cycles < 200, "a step that never ends"
        run.step_end_ma.append([statistics.fmean(row) for row in amps])
        run.step_targets.append(targets)
        run.cycles += cycles
    return run


def deepest_presses_ma(run: Run, skip_steps: int = 0) -> list[float]:
    """The mean current at the end of each step of every segment pressed to 100 deg."""
    return [
        means[k]
        for targets, means in list(zip(run.step_targets, run.step_end_ma, strict=True))[skip_steps:]
        for k, target in enumerate(targets)
        if target >= 100.0
    ]


def linear_profile(slope_ma_per_deg: float, wall_deg: float = NOMINAL_DEG) -> Profile:
    """A press-calibrated profile of servos whose load rises ``slope_ma_per_deg`` per degree."""
    depths = (2.0, 4.0, 8.0, 12.0, 16.0, 20.0)
    hold = IDLE_MA + min(slope_ma_per_deg * 20.0, GRIP_MA - IDLE_MA)
    servos = [
        ServoProfile(
            servo_id=sid,
            sign=(1, -1, -1, 1)[slot],
            offset_deg=0.0,
            idle_ma=IDLE_MA,
            moving_ma=MOVING_MA,
            hold_ma=hold,
            contact_deg=wall_deg,
            press_ma_per_deg=slope_ma_per_deg,
            press_curve=tuple((d, slope_ma_per_deg * d) for d in depths),
        )
        for group in IDS
        for slot, sid in enumerate(group)
    ]
    segments = tuple(
        SegmentProfile(k, wall_deg, *grip_levels_ma(MOVING_MA, hold)) for k in range(N)
    )
    return Profile(
        version=PROFILE_VERSION,
        created_at="2024-05-01T12:00:00Z",
        robot=RobotIdentity(N, IDS),
        line=LineInfo("sim://press", 115200, False),
        servos=tuple(servos),
        stall_current_ma=STALL_MA,
        grip_fraction=GRIP_FRACTION,
        zero_calibrated=True,
        press_calibrated=True,
        segments=segments,
    )


def executor(limits: PressLimits | None) -> StepExecutor:
    ex = StepExecutor(SETTINGS, N, active=tuple(range(N)))
    ex.limit_presses(limits)
    return ex


def measured_limits() -> PressLimits:
    threshold, _ = grip_levels_ma(MOVING_MA, GRIP_MA)
    return PressLimits.measured(IDS, STALL_MA, GRIP_FRACTION, threshold)


# ---------------------------------------------------------------------------------------------
# The grip current


@SLOPES
def test_unbounded_the_gaits_presses_reach_the_stall_cap_on_stiff_servos(factor):
    # what the issue saw: the gait's depth (100 deg is 26 deg past the wall) whatever it costs
    run = walk(executor(None), Plant(MODEL_MA_PER_DEG * factor), 6)
    deepest = deepest_presses_ma(run)
    wanted = IDLE_MA + MODEL_MA_PER_DEG * factor * (100.0 - NOMINAL_DEG)
    assert min(deepest) == pytest.approx(min(wanted, STALL_MA))
    assert min(deepest) > 1.2 * GRIP_MA


@SLOPES
def test_with_a_profile_a_press_stops_at_the_grip_current(factor):
    slope = MODEL_MA_PER_DEG * factor
    limits = PressLimits.from_profile(linear_profile(slope), IDS)
    assert limits.depth_cap_deg[0] == pytest.approx((GRIP_MA - IDLE_MA) / slope, rel=1e-3)
    plant = Plant(slope)
    run = walk(executor(limits), plant, 8)
    # every press, the approach to the wall too, at most the grip current (and the moving
    # current a servo still slewing draws on top of it)
    assert max(run.peak_ma) <= GRIP_MA + (MOVING_MA - IDLE_MA) + 1e-6
    deepest = deepest_presses_ma(run)
    assert deepest and all(d == pytest.approx(GRIP_MA, rel=0.01) for d in deepest), deepest


@SLOPES
def test_without_a_profile_the_measured_current_bounds_the_press(factor):
    slope = MODEL_MA_PER_DEG * factor
    ex = executor(measured_limits())
    run = walk(ex, Plant(slope), 10)
    # the first presses find it out (the deepest current back off within a few cycles) ...
    late = deepest_presses_ma(run, skip_steps=4)
    assert late and all(GRIP_MA * 0.9 <= d <= GRIP_MA * (1 + OVER_TOLERANCE) for d in late)
    # ... and the depth found is the grip current's, for every segment
    true_depth = (GRIP_MA - IDLE_MA) / slope
    for k in range(N):
        assert ex.press_cap_deg(k) == pytest.approx(true_depth, rel=0.1), k
    later = run.peak_ma[len(run.peak_ma) // 2 :]
    assert max(later) <= GRIP_MA * (1 + OVER_TOLERANCE) + (MOVING_MA - IDLE_MA)


def test_the_presses_of_a_step_keep_their_ratio_and_their_floor():
    slope = MODEL_MA_PER_DEG * 2.5
    limits = PressLimits.from_profile(linear_profile(slope), IDS)
    cap = limits.depth_cap_deg[0]
    floor = limits.floor_deg[0]
    threshold, _ = grip_levels_ma(MOVING_MA, GRIP_MA)
    assert IDLE_MA + slope * floor == pytest.approx(threshold, abs=1.0)
    ex = executor(limits)
    on_wall = [NOMINAL_DEG] * N
    # tail 100 and head 80, both on the wall: the deep one at the cap, the light one scaled
    ex.start([100.0, 0.0, 0.0, 0.0, 0.0, 80.0], 0.0, on_wall, [True] * N)
    goals = ex.goals_deg
    assert goals[0] - NOMINAL_DEG == pytest.approx(cap)
    light = cap * (80.0 - NOMINAL_DEG) / (100.0 - NOMINAL_DEG)
    assert goals[5] - NOMINAL_DEG == pytest.approx(max(light, floor))
    assert goals[5] < goals[0]
    # presses that fit their caps are the gait's (a light one no lighter than a grip)
    soft_limits = PressLimits.from_profile(linear_profile(MODEL_MA_PER_DEG * 0.2), IDS)
    soft = executor(soft_limits)
    soft.start([100.0, 0.0, 0.0, 0.0, 0.0, 80.0], 0.0, on_wall, [True] * N)
    assert soft.goals_deg[0] == pytest.approx(100.0)
    assert soft.goals_deg[5] == pytest.approx(max(80.0, NOMINAL_DEG + soft_limits.floor_deg[5]))


def test_a_segment_approaches_the_wall_it_expects_no_deeper_than_its_cap():
    limits = PressLimits.from_profile(linear_profile(MODEL_MA_PER_DEG * 2.5, wall_deg=70.0), IDS)
    ex = executor(limits)
    ex.start([100.0] * N, 0.0, [0.0] * N, [False] * N)
    cap = limits.depth_cap_deg[0]
    assert ex.goals_deg == pytest.approx([70.0 + cap] * N)  # the profile's wall
    # no wall there (it is wider here): it searches on, its goal at most a cap ahead
    goals = ex.update(0.03, [70.0 + cap] * N, [False] * N)
    goals = ex.update(0.06, [70.0 + cap] * N, [False] * N)
    assert ex.phases == ["searching"] * N
    assert all(g <= 70.0 + 2 * cap + 1e-9 for g in goals)


# ---------------------------------------------------------------------------------------------
# Holds at stall


def test_a_hold_at_stall_on_a_narrower_wall_is_backed_off_and_reported_once():
    # a segment sent to 60 deg (no grip) meets a narrowing at 47: the gait's angle would press
    # it 13 deg into the wall, at stall on stiff servos, for as long as the step lasts
    plant = Plant(MODEL_MA_PER_DEG * 2.5, wall_deg=47.0)
    ex = executor(measured_limits())
    angles, grips, amps = plant.read()
    ex.start([60.0] * N, 0.0, angles, grips)
    now = 0.0
    stall_cycles = 0
    peaks: list[float] = []
    statuses = []
    events = []
    for _ in range(40):
        now += PERIOD_S
        goals = ex.update(now, angles, grips, amps)
        plant.send(goals)
        angles, grips, amps = plant.read()
        peaks.append(max(amps[0]))
        stall_cycles = stall_cycles + 1 if peaks[-1] >= AT_STALL_FRACTION * STALL_MA else 0
        # the guard waits AT_STALL_CYCLES readings; its back-off shows in the next one
        assert stall_cycles <= AT_STALL_CYCLES + 1
        events += ex.take_press_events()
        status = ex.press_status()
        assert status is not None
        statuses.append(status)
    assert max(peaks) >= AT_STALL_FRACTION * STALL_MA  # it was held at stall ...
    assert peaks[-1] < GRIP_MA  # ... and backed off until below the grip current
    assert ex.phases == ["arrived"] * N and angles == [47.0] * N  # still on the wall
    assert sorted(e.segment for e in events) == list(range(N))  # one event a spell
    event = next(e for e in events if e.segment == 2).as_dict()
    assert event["servo"] in IDS[2] and event["cycles"] == AT_STALL_CYCLES
    assert event["current_ma"] >= AT_STALL_FRACTION * STALL_MA
    assert event["press_deg"] == pytest.approx(13.0) and event["backed_off_to_deg"] < 13.0 * 0.8
    assert "backed off" in event["done"]
    during = [s for s in statuses if s["at_stall"]]
    assert during and {a["segment"] for a in during[0]["at_stall"]} == set(range(N))
    final = statuses[-1]
    assert final["at_stall"] == [] and final["stall_spells"] == N
    assert final["last_at_stall"]["segment"] in range(N)


def test_one_servo_at_stall_in_a_grip_is_backed_off_until_below_the_grip_current():
    # its siblings' mean hides it from the grip current's bound: the stall guard sees it
    ex = executor(measured_limits())
    on_wall = [NOMINAL_DEG] * N
    ex.start([100.0] * N, 0.0, on_wall, [True] * N)
    press = ex.goals_deg[3] - NOMINAL_DEG
    calm = [[GRIP_MA] * 4 for _ in range(N)]
    hot = [row[:] for row in calm]
    hot[3] = [1750.0, 130.0, 130.0, 130.0]  # mean 535 mA: at the grip current
    now = 0.0
    for _ in range(AT_STALL_CYCLES - 1):
        now += PERIOD_S
        ex.update(now, on_wall, [True] * N, hot)
    assert ex.take_press_events() == []
    now += PERIOD_S
    goals = ex.update(now, on_wall, [True] * N, hot)
    (event,) = ex.take_press_events()
    assert (event.segment, event.servo, event.current_ma) == (3, IDS[3][0], 1750.0)
    assert goals[3] - NOMINAL_DEG == pytest.approx(event.backed_off_to_deg)
    assert event.backed_off_to_deg <= 0.8 * press
    for _ in range(AT_STALL_CYCLES):  # still at stall: backed off again, in the same spell
        now += PERIOD_S
        goals = ex.update(now, on_wall, [True] * N, hot)
    assert goals[3] - NOMINAL_DEG < event.backed_off_to_deg
    assert ex.take_press_events() == []
    backed_to = goals[3] - NOMINAL_DEG
    still_hot = [row[:] for row in calm]
    still_hot[3] = [900.0, 130.0, 130.0, 130.0]  # below stall, over the grip current: on
    for _ in range(3):
        now += PERIOD_S
        goals = ex.update(now, on_wall, [True] * N, still_hot)
    assert goals[3] - NOMINAL_DEG < backed_to
    status = ex.press_status()
    assert status is not None and status["at_stall"][0]["servo"] == IDS[3][0]
    assert status["at_stall"][0]["back_offs"] >= 3
    cool = [row[:] for row in calm]
    cool[3] = [500.0, 130.0, 130.0, 130.0]
    for _ in range(3):
        now += PERIOD_S
        ex.update(now, on_wall, [True] * N, cool)
    status = ex.press_status()
    assert status is not None and status["at_stall"] == [] and status["stall_spells"] == 1
    assert ex.take_press_events() == []  # the spell was logged once


def test_a_touch_at_stall_for_a_cycle_or_two_is_not_a_hold():
    ex = executor(measured_limits())
    ex.start([100.0] * N, 0.0, [NOMINAL_DEG] * N, [True] * N)
    goal = ex.goals_deg[0]
    stalled = [[STALL_MA] * 4 for _ in range(N)]
    calm = [[GRIP_MA * 0.9] * 4 for _ in range(N)]
    for i, amps in enumerate([stalled, stalled, calm, stalled, stalled, calm], start=1):
        goals = ex.update(0.03 * i, [NOMINAL_DEG] * N, [True] * N, amps)
    assert ex.take_press_events() == []
    status = ex.press_status()
    assert status is not None and status["stall_spells"] == 0 and status["at_stall"] == []
    assert goals[0] <= goal  # the settled readings over the grip current back it off, though


def test_readings_of_a_deeper_press_before_a_lighter_goal_are_no_hold_at_stall():
    # the currents read in the two cycles after a lighter goal are still the deeper one's
    ex = executor(measured_limits())
    on_wall = [NOMINAL_DEG] * N
    stalled = [[STALL_MA] * 4 for _ in range(N)]
    ex.start([100.0] * N, 0.0, on_wall, [True] * N)
    for i in range(1, AT_STALL_CYCLES):
        ex.update(0.03 * i, on_wall, [True] * N, stalled)
    ex.start([80.0] * N, 0.1, on_wall, [True] * N)  # the next step: a light press
    light = ex.goals_deg
    for i in range(1, 3):
        goals = ex.update(0.1 + 0.03 * i, on_wall, [True] * N, stalled)
    assert ex.take_press_events() == []
    assert goals == pytest.approx(light)


def test_a_segment_without_a_press_of_its_own_takes_the_others_cap():
    # the middle segments of the two-motion gait grip for a moment each step: they may never
    # settle a press of their own, while the ends hold theirs for a whole step
    ex = executor(measured_limits())
    assert ex.press_cap_deg(3) == math.inf
    on_wall = [NOMINAL_DEG] * N
    ex.start([100.0, 0.0, 0.0, 0.0, 0.0, 100.0], 0.0, on_wall, [True] + [False] * 4 + [True])
    over = [[2 * GRIP_MA] * 4 for _ in range(N)]
    for i in range(1, 4):
        ex.update(0.03 * i, on_wall, [True] * N, over)
    learned = ex.press_cap_deg(0)
    assert learned == pytest.approx((100.0 - NOMINAL_DEG) / 2)
    assert ex.press_cap_deg(3) == pytest.approx(learned)
    ex.start([100.0] * N, 0.2, [0.0] * N, [False] * N)
    assert ex.goals_deg[3] == pytest.approx(NOMINAL_DEG + learned)  # its approach too


def test_a_cap_that_binds_a_light_press_grows_back_to_the_grip_current():
    slope = MODEL_MA_PER_DEG * 2.5
    limits = PressLimits.from_profile(linear_profile(slope), IDS)
    cap = limits.depth_cap_deg[0]
    ex = executor(limits)
    on_wall = [NOMINAL_DEG] * N
    ex.start([100.0] * N, 0.0, on_wall, [True] * N)
    now = 0.0
    over = [[1.3 * GRIP_MA] * 4 for _ in range(N)]
    for _ in range(3):  # the wall is stiffer here: the cap shrinks
        now += PERIOD_S
        ex.update(now, on_wall, [True] * N, over)
    shrunk = ex.press_cap_deg(0)
    assert shrunk < cap / 1.25
    light = [[0.6 * GRIP_MA] * 4 for _ in range(N)]
    depths = []
    for _ in range(30):  # and softer again: it grows back, never beyond the profile's
        now += PERIOD_S
        ex.update(now, on_wall, [True] * N, light)
        ex.start([100.0] * N, now, on_wall, [True] * N)
        depths.append(ex.press_cap_deg(0))
    assert depths[0] <= shrunk * 1.25 + 1e-9
    assert depths[-1] == pytest.approx(cap)


def test_held_presses_are_bounded_too():
    slope = MODEL_MA_PER_DEG * 2.5
    limits = PressLimits.from_profile(linear_profile(slope), IDS)
    ex = executor(limits)
    plant = Plant(slope, setpoint_deg=[NOMINAL_DEG] * N, sent_deg=[NOMINAL_DEG] * N)
    # the runtime's light hold: 8 deg past the wall, whatever that costs
    goals = [NOMINAL_DEG + 8.0] * N
    now = 0.0
    for _ in range(20):
        plant.send(goals)
        angles, grips, amps = plant.read()
        now += PERIOD_S
        goals = ex.hold(now, angles, grips, amps, goals)
    assert all(statistics.fmean(row) <= GRIP_MA * (1 + OVER_TOLERANCE) for row in amps)
    assert ex.press_cap_deg(0) == pytest.approx(limits.depth_cap_deg[0])
    # without limits a hold is the runtime's
    assert executor(None).hold(now, angles, grips, amps, [80.0] * N) == [80.0] * N
    assert executor(None).press_cap_deg(0) == math.inf


def test_press_limits_check_what_they_are_given():
    with pytest.raises(ValueError, match="segments"):
        StepExecutor(SETTINGS, 3).limit_presses(measured_limits())
    with pytest.raises(ValueError, match="grip fraction"):
        PressLimits.measured(IDS, STALL_MA, 1.2, 250.0)
    assert executor(None).press_status() is None and executor(None).take_press_events() == []


# ---------------------------------------------------------------------------------------------
# End to end: the daemon in-process, lockstep, on a robot whose servos are 2.5x stiffer than the
# model's, commissioned through its commands, then walking for a simulated minute

#: The world's servos: 2.5x the model's current per press depth (issue 14's stiffest emulator).
STIFF = ServoSpec(stiffness_nm_per_deg=0.15 * 2.5)
#: A servo whose setpoint still slews as it presses draws its moving current on top of the
#: load: what a servo may draw above the grip current.
MARGIN_MA = STIFF.moving_current_ma - STIFF.idle_current_ma + 20.0


class CurrentProbe(SimRobot):
    """The simulated robot, keeping the highest servo current of every physics tick."""

    recording = False
    peaks_ma: list[float]

    def _settle_servos(self, dt: float) -> bool:
        tripped = super()._settle_servos(dt)
        if self.recording:
            self.peaks_ma.append(max(s.current_ma for s in self.servos))
        return tripped


async def _simulated(robot: SimRobot, until_s: float) -> None:
    """Wait until the simulated clock (lockstep: a period per cycle) has reached ``until_s``."""
    for _ in range(20000):
        if robot.elapsed_s >= until_s:
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"the simulated clock stood at {robot.elapsed_s:.1f} s")


async def _until(path, predicate, what: str, tries: int = 2000):
    for _ in range(tries):
        status = await call(path, "status")
        if predicate(status):
            return status
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.timeout(120)
async def test_walking_a_minute_on_stiff_servos_presses_at_the_grip_current(short_dir):
    robot = CurrentProbe(
        RobotParams(course=Course(wall_width_mm=250.0)), lockstep_s=0.03, world=World(servo=STIFF)
    )
    robot.peaks_ma = []
    config = make_config(short_dir, "press-e2e", loop={"clock": "lockstep"})
    async with running(config, robot) as (path, _task):
        await call(path, "commission", action="enter")
        await call(path, "calibrate", what="zero", stage="limp")
        robot.straighten()
        await call(path, "calibrate", what="zero")
        await call(path, "calibrate", what="press")
        profile = (await call(path, "profile"))["profile"]
        grip_ma = profile["grip_fraction"] * profile["stall_current_ma"]
        await call(path, "commission", action="done")

        started_s, started_mm = robot.elapsed_s, robot.true_position_mm
        robot.recording = True
        await call(path, "walk")
        await _simulated(robot, started_s + 60.0)
        walked_s = robot.elapsed_s - started_s
        speed = (robot.true_position_mm - started_mm) / walked_s
        walking_peak = max(robot.peaks_ma)
        status = await call(path, "status")
        await call(path, "stop")
        await _until(path, lambda s: s["state"] == "holding", "holding")
        robot.peaks_ma = []
        held_from = robot.elapsed_s
        await _simulated(robot, held_from + 5.0)  # the light hold, for a while
        # (a robot at rest skips its ticks: what its servos draw now counts too)
        holding_peak = max([*robot.peaks_ma, *(s.current_ma for s in robot.servos)])
        held = await call(path, "status")

    assert walked_s >= 60.0
    assert walking_peak <= grip_ma + MARGIN_MA, (walking_peak, grip_ma)
    assert holding_peak <= grip_ma + MARGIN_MA, (holding_peak, grip_ma)
    # today's executor walked this world at 186 mm/s, every deep press at the stall cap
    assert speed >= 150.0, speed
    assert all(s["health"] == "ok" for s in status["segments"]), status["segments"]
    presses = held["presses"]
    assert presses["source"] == "profile" and presses["at_stall"] == []
    assert presses["stall_spells"] == 0
    # the grip current (half of stall, 900 mA) is about 5.3 segment deg past the wall here, at
    # 160 mA a degree (the gait's own presses go 6 to 26 deg past it)
    assert all(cap is not None and cap < 6.0 for cap in presses["depth_cap_deg"]), presses
