"""Calibration against the simulated robot, through the real codec and the sim:// port.

The robot runs in lockstep: every goal packet (the start of a procedure's cycle) advances its
clock by one period, and the procedures' waits are no-ops, so a calibration of simulated tens of
seconds costs about a second. The worlds differ from the onboard model (``sim.world``): current
per press depth, zero offsets, a wall out of reach; the procedures must find it all by
measurement.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import inspect
import itertools
import math
import random
from collections.abc import Iterator, Mapping
from typing import Any

import pytest

from bench._profiles import SimCalibrationLine
from controller.bus import requests
from controller.bus.bus import Bus
from controller.robot.commission import CommissioningError, drive
from controller.robot.commission.calibrate import (
    PressCalibration,
    ZeroCalibration,
    calibrate_press,
    press_torque_pct,
)
from controller.robot.commission.drive import (
    TorqueState,
    limited_torque,
    read_positions_torque_off,
    torque_on,
)
from controller.robot.profile import Profile, ProfileError, load_profile, save_profile
from controller.robot.segments import ServoMap
from sim.faults import Fault, FaultKind
from sim.robot import SimRobot
from wormcore import protocol as p
from wormcore.kinematics import contact_angle_deg
from wormcore.layout import DEFAULT_CALIBRATION, JointCalibration
from wormcore.params import Course, RobotParams, ServoSpec

try:
    from sim.world import ServoWorld, World

    WORLD_READY = "world" in inspect.signature(SimRobot).parameters
except ImportError:  # helper W's sim.world has not landed
    WORLD_READY = False

needs_world = pytest.mark.skipif(
    not WORLD_READY, reason="sim.world (a world unlike the onboard model) is not in the simulator"
)

PERIOD_S = 0.02
LIMITS_DEG = (0.0, 110.0)
WALL_DEG = float(contact_angle_deg(250.0))  # 73.74 deg: the paper's channel


async def no_wait(_seconds: float) -> None:
    """The procedures' sleep: lockstep time is the cycle count, nothing to wait for."""
    await asyncio.sleep(0)


class SimLine(SimCalibrationLine):
    """A lockstep simulated robot of ``n_segments`` behind ``sim://NAME``, and a bus on it
    (``robot``: other SimRobot arguments)."""

    def __init__(self, n_segments: int = 3, **robot: Any) -> None:
        params = robot.pop("params", None) or RobotParams(n_segments=n_segments)
        sim = SimRobot(params, lockstep_s=PERIOD_S, seed=5, **robot)
        super().__init__(sim, LIMITS_DEG, prefix="calibrate")

    def torque(self) -> dict[int, tuple[p.TorqueMode, int]]:
        """Each servo's torque mode and max torque (%), the simulator's ground truth."""
        return {s.servo_id: (s.torque_mode, s.max_torque_pct) for s in self.robot.servos}


@pytest.fixture
def line_factory() -> Iterator[Any]:
    made: list[SimLine] = []

    def make(n_segments: int = 3, **robot: Any) -> SimLine:
        line = SimLine(n_segments, **robot)
        made.append(line)
        return line

    yield make
    for line in made:
        line.close()


def stiffness_world(factor: float, **world: Any) -> Any:
    """A world whose servos draw ``factor`` times the model's current per degree pressed."""
    spec = dataclasses.replace(ServoSpec(), stiffness_nm_per_deg=0.15 * factor)
    return World(servo=spec, **world)


def zero_offsets(n_segments: int, spread_deg: float, seed: int = 7) -> dict[int, Any]:
    rng = random.Random(seed)
    return {
        sid: ServoWorld(zero_offset_deg=rng.uniform(-spread_deg, spread_deg))
        for sid in range(1, 4 * n_segments + 1)
    }


def all_off_at_full_torque(torque: Mapping[int, tuple[p.TorqueMode, int]]) -> bool:
    return all(mode is p.TorqueMode.OFF and pct == 100 for mode, pct in torque.values())


def robot_of(key: str) -> dict[str, Any]:
    """The SimRobot arguments of a named world (the worlds these tests calibrate)."""
    if key == "model":
        return {}
    if key == "no wall":  # today's simulator in a channel too wide to reach
        return {"params": RobotParams(n_segments=3, course=Course(wall_width_mm=400.0))}
    offsets = zero_offsets(3, 6.0)
    if key.startswith("stiffness x"):
        return {"world": stiffness_world(float(key.split("x")[1]), servos=offsets)}
    if key.startswith("gain x"):
        gain = float(key.split("x")[1])
        return {"world": World(servos={sid: ServoWorld(current_gain=gain) for sid in offsets})}
    if key.startswith("fighting"):  # segment 1's servos draw 300 (hard: 750) mA more each
        offset_ma = 750.0 if key == "fighting hard" else 300.0
        extra = {sid: ServoWorld(current_offset_ma=offset_ma) for sid in (5, 6, 7, 8)}
        return {"world": World(servos=extra)}
    if key == "world no wall":
        return {"world": World(course=Course(wall_width_mm=420.0), servos=offsets)}
    raise KeyError(key)


@dataclasses.dataclass(frozen=True)
class Calibrated:
    """A world calibrated once (the simulator is deterministic: every test may share it)."""

    zero: ZeroCalibration
    press: PressCalibration
    torque_after: dict[int, tuple[p.TorqueMode, int]]
    servo_map: ServoMap
    clock_s: float

    @property
    def profile(self) -> Profile:
        return self.press.profile


@functools.cache
def calibrated(key: str) -> Calibrated:
    """``calibrate zero`` then ``calibrate press`` on a fresh robot of world ``key``."""
    line = SimLine(3, **robot_of(key))
    try:
        zero = asyncio.run(line.zero())
        press = asyncio.run(line.press(zero.profile))
        return Calibrated(zero, press, line.torque(), line.servo_map, line.robot.clock_s)
    finally:
        line.close()


# ---------------------------------------------------------------------------------------------
# calibrate zero


async def test_zero_finds_the_offsets_of_the_simulators_calibration(line_factory: Any) -> None:
    # the simulated servos' zero is off (SimRobot's calibration): the config says 0 everywhere
    calibration = [
        JointCalibration(c.sign, off)
        for c, off in zip(DEFAULT_CALIBRATION, (4.5, -3.2, 1.7, -5.9), strict=True)
    ]
    line = line_factory(calibration=calibration)
    result = await line.zero()
    for s in result.profile.servos:
        slot = (s.servo_id - 1) % 4
        assert s.offset_deg == pytest.approx(calibration[slot].offset_deg, abs=0.5), s.servo_id
        assert s.sign == calibration[slot].sign
    assert result.fixes == ()
    assert len(result.signs) == 12
    assert result.profile.zero_calibrated and not result.profile.press_calibrated
    assert result.profile.line.port == f"sim://{line.name}"
    assert result.profile.line.transaction_s is not None
    assert all_off_at_full_torque(line.torque())  # torque off, max torque as it was
    assert 0.0 < result.duration_s < 10.0


@needs_world
async def test_zero_finds_world_offsets_of_six_degrees(line_factory: Any) -> None:
    offsets = zero_offsets(6, 6.0)
    line = line_factory(6, world=World(servos=offsets))
    result = await line.zero()
    found = result.profile.offsets_deg
    errors = [abs(found[sid] - offsets[sid].zero_offset_deg) for sid in found]
    assert max(errors) < 0.5
    assert max(abs(o.zero_offset_deg) for o in offsets.values()) > 5.0  # the test means it
    assert result.fixes == ()
    assert all_off_at_full_torque(line.torque())


async def test_zero_reports_a_servo_whose_sign_is_wrong_with_the_fix(line_factory: Any) -> None:
    # near C turns the other way on every segment than the config's default sign (-1) says
    calibration = [
        JointCalibration(1, 2.0),
        JointCalibration(1),
        JointCalibration(-1),
        JointCalibration(1),
    ]
    line = line_factory(calibration=calibration)
    result = await line.zero()
    assert [f.servo_id for f in result.fixes] == [2, 6, 10]
    fix = result.fixes[0]
    assert fix.config_sign == -1 and fix.measured_sign == 1 and fix.moved_deg < 0
    assert "servo 2 (segment 0, near C): its position moved the other way" in fix.message
    assert "robot.calibration.2.sign: 1" in fix.message
    assert result.profile.signs[2] == 1 and result.profile.signs[1] == 1
    assert "robot.calibration.6.sign: 1" in result.text()
    assert result.as_dict()["sign_fixes"][1]["servo"] == 6
    assert all_off_at_full_torque(line.torque())


async def test_zero_tells_two_wrong_signs_apart_one_servo_at_a_time(line_factory: Any) -> None:
    # near C and far C both wrong: with all four the segment cannot open (the signs cancel)
    calibration = [
        JointCalibration(1),
        JointCalibration(1),
        JointCalibration(-1),
        JointCalibration(-1),
    ]
    line = line_factory(calibration=calibration)
    result = await line.zero()
    assert sorted(f.servo_id for f in result.fixes) == [2, 4, 6, 8, 10, 12]
    for sid, sign in result.profile.signs.items():
        assert sign == calibration[(sid - 1) % 4].sign, sid
    assert all_off_at_full_torque(line.torque())


async def test_zero_refuses_a_servo_whose_sign_cannot_be_told(line_factory: Any) -> None:
    line = line_factory()
    line.robot.inject(Fault(FaultKind.STUCK, servo=7))
    with pytest.raises(CommissioningError) as err:
        await line.zero()
    message = str(err.value)
    assert "servo 7 (segment 1, far A) cannot be told" in message
    assert "stuck" in message and "nothing was saved" in message
    assert all_off_at_full_torque(line.torque())


async def test_zero_names_a_segment_that_cannot_open_at_all(line_factory: Any) -> None:
    """A channel so narrow that no segment can open the check's 10 deg from straight: one line
    per segment, not four per segment."""
    width = 2.0 * (95.0 + 50.0 * math.sin(math.radians(0.2)))  # the wall at 0.4 deg
    line = line_factory(params=RobotParams(n_segments=3, course=Course(wall_width_mm=width)))
    with pytest.raises(CommissioningError) as err:
        await line.zero()
    message = str(err.value)
    for k in range(3):
        assert f"segment {k}: none of its servos moved when driven alone" in message
    assert "cannot be told" not in message and "nothing was saved" in message


async def test_zero_without_the_sign_check_moves_nothing(line_factory: Any) -> None:
    line = line_factory()
    before = line.robot.clock_s
    result = await line.zero(check_signs=False)
    assert result.signs == () and "signs not checked" in result.text()
    assert line.robot.clock_s == before  # no goal packet went out
    assert [s.sign for s in result.profile.servos[:4]] == [1, -1, -1, 1]


async def test_zero_refuses_a_pose_too_far_from_the_servos_centre(line_factory: Any) -> None:
    # 80 deg from centre leaves 40 of the 55 deg a segment's 110 deg range takes
    calibration = [JointCalibration(1, 80.0), *DEFAULT_CALIBRATION[1:]]
    line = line_factory(calibration=calibration)
    with pytest.raises(
        CommissioningError, match=r"too far .*\(servo 1 at 80\.0 deg, servo 5 at 80\.0 deg"
    ):
        await line.zero()


async def test_zero_refuses_a_servo_that_does_not_answer(line_factory: Any) -> None:
    line = line_factory()
    line.robot.inject(Fault(FaultKind.DEAD, servo=10))
    with pytest.raises(CommissioningError, match=r"no answer from servo 10 .*wormctl scan"):
        await line.zero()


# ---------------------------------------------------------------------------------------------
# calibrate press


def test_press_measures_the_wall_and_the_currents(tmp_path: Any) -> None:
    run = calibrated("model")
    profile = run.profile
    assert profile.press_calibrated and profile.zero_calibrated
    pct = press_torque_pct(profile.grip_fraction)
    assert run.press.max_torque_pct == pct == 75
    for k in range(3):
        assert profile.contact_deg(k) == pytest.approx(WALL_DEG, abs=0.5)
        seg = profile.segment(k)
        servos = [profile.servo(sid) for sid in run.servo_map.ids[k]]
        moving = sum(s.moving_ma or 0.0 for s in servos) / 4
        hold = sum(s.hold_ma or 0.0 for s in servos) / 4
        assert moving < seg.release_ma < seg.grip_threshold_ma < hold
        # the press stopped at the first step to reach the grip current (half of the
        # datasheet's stall current, 900 mA: 14 degrees past the wall at 64 mA a degree), well
        # below the cap of the 75 % max torque
        assert profile.grip_current_ma <= hold < profile.grip_current_ma + 130.0
        assert seg.hold_depth_deg == 14.0
        assert hold < pct / 100 * profile.stall_current_ma
        for s in servos:
            assert s.idle_ma == pytest.approx(45.0, abs=10.0)
            assert s.idle_ma is not None and s.moving_ma is not None
            assert s.moving_ma > s.idle_ma + 50.0
            assert s.contact_deg == pytest.approx(WALL_DEG, abs=0.5)
            assert len(s.press_curve) >= 3
            loads = [load for _, load in s.press_curve]
            assert loads == sorted(loads)
            # the simulator's position loop: 0.15 N m per servo degree, a servo degree is two
            # of the segment's, (1800 - 45) mA over 2.06 N m: 64 mA per degree of press
            assert s.press_ma_per_deg == pytest.approx(63.9, rel=0.1)
    assert all_off_at_full_torque(run.torque_after)
    assert run.press.duration_s == pytest.approx(run.clock_s - run.zero.duration_s, abs=1.0)
    assert run.press.duration_s < 20.0  # three segments
    path = tmp_path / "profile.yaml"
    save_profile(path, profile)
    assert load_profile(path, run.servo_map.ids) == profile
    assert "press calibration at 75 % max torque" in run.press.text()
    assert run.press.as_dict()["segments"][0]["contact_deg"] == pytest.approx(WALL_DEG, abs=0.5)


async def test_press_needs_a_zero_calibration(line_factory: Any) -> None:
    line = line_factory()
    zero = (await line.zero(check_signs=False)).profile
    with pytest.raises(ProfileError, match="no zero calibration"):
        await line.press(dataclasses.replace(zero, zero_calibrated=False))
    with pytest.raises(CommissioningError, match="already press calibrated"):
        await line.press(zero, segments=[1])


def test_press_records_a_wall_out_of_reach_as_no_wall() -> None:
    run = calibrated("no wall")
    profile = run.profile
    assert [profile.contact_deg(k) for k in range(3)] == [None, None, None]
    for k in range(3):
        seg = profile.segment(k)
        assert seg.hold_depth_deg is None
        assert seg.release_ma < seg.grip_threshold_ma
    assert all(s.press_curve == () and s.hold_ma is None for s in profile.servos)
    assert any("no wall within reach" in note for note in profile.notes)
    assert any("datasheet" in note for note in profile.notes)
    assert profile.expected_load_ma(1, 5.0) is None
    assert all_off_at_full_torque(run.torque_after)


@pytest.mark.parametrize("period_s", [PERIOD_S, 0.0657])  # 0.0657: the harness's period
def test_press_finds_a_wall_just_inside_the_limit(period_s: float) -> None:
    # a 270 mm pipe: the wall at 106.3 deg, 3.7 deg inside the 110 deg limit; at 0.0657 s a
    # cycle the search's goal reaches the limit two cycles after the segment meets the wall
    params = RobotParams(n_segments=2, course=Course(wall_width_mm=270.0))
    wall_deg = contact_angle_deg(270.0, params.geometry)
    line = SimCalibrationLine(SimRobot(params, lockstep_s=period_s, seed=5), LIMITS_DEG, "c270")
    try:
        zero = asyncio.run(line.zero())
        press = asyncio.run(line.press(zero.profile))
    finally:
        line.close()
    for k in range(2):
        contact = press.profile.contact_deg(k)
        assert contact is not None and contact == pytest.approx(wall_deg, abs=0.5), k
    assert not any("no wall within reach" in note for note in press.profile.notes)


def test_press_again_on_one_segment_keeps_the_others() -> None:
    profile = calibrated("model").profile
    line = SimLine(3)
    try:
        again = asyncio.run(line.press(profile, segments=[1]))
    finally:
        line.close()
    assert [s.index for s in again.segments] == [1]
    assert again.profile.segment(0) == profile.segment(0)
    assert again.profile.servo(1) == profile.servo(1)
    assert again.profile.contact_deg(1) == pytest.approx(WALL_DEG, abs=0.5)


async def test_press_leaves_a_segment_that_was_on_on_and_the_others_off(line_factory: Any) -> None:
    line = line_factory()
    zero = (await line.zero()).profile
    await line.bus.write_register([5, 6, 7, 8], "torque_enable", int(p.TorqueMode.ON))
    await line.bus.write_register([5, 6, 7, 8], "max_torque", 80)
    await line.press(zero)
    torque = line.torque()
    assert all(torque[sid] == (p.TorqueMode.ON, 80) for sid in (5, 6, 7, 8))
    assert all(torque[sid] == (p.TorqueMode.OFF, 100) for sid in (1, 2, 3, 4, 9, 10, 11, 12))


async def test_press_stops_on_a_servo_that_stops_answering(line_factory: Any) -> None:
    line = line_factory()
    zero = (await line.zero()).profile
    # segment 0 takes about 4.5 s of simulated time: servo 6 dies in the middle of segment 1
    line.robot.inject(Fault(FaultKind.DEAD, servo=6, at_s=line.robot.clock_s + 6.5))
    with pytest.raises(CommissioningError, match="no answer from servo 6"):
        await line.press(zero)
    torque = line.torque()
    assert all(torque[sid][0] is p.TorqueMode.OFF for sid in (5, 7, 8))  # its siblings let go


@needs_world
@pytest.mark.parametrize("factor", [0.4, 2.5])
def test_press_measures_a_world_unlike_the_model(factor: float) -> None:
    run = calibrated(f"stiffness x{factor}")
    profile = run.profile
    for k in range(3):
        assert profile.contact_deg(k) == pytest.approx(WALL_DEG, abs=0.5)
        seg = profile.segment(k)
        ids = run.servo_map.ids[k]
        moving = sum(profile.servo(sid).moving_ma or 0.0 for sid in ids) / 4
        hold = sum(profile.servo(sid).hold_ma or 0.0 for sid in ids) / 4
        assert moving < seg.release_ma < seg.grip_threshold_ma < hold
        for sid in ids:
            slope = profile.servo(sid).press_ma_per_deg
            assert slope == pytest.approx(63.9 * factor, rel=0.15), (sid, slope)
    # the curve says what the world's servos draw pressing 3 degrees, not the model's figure
    assert profile.expected_load_ma(5, 3.0) == pytest.approx(3 * 63.9 * factor, rel=0.15)
    assert all_off_at_full_torque(run.torque_after)


@needs_world
@pytest.mark.parametrize("gain", [0.4, 2.5])
def test_press_measures_a_current_gain_unlike_the_model(gain: float) -> None:
    profile = calibrated(f"gain x{gain}").profile
    for k in range(3):
        seg = profile.segment(k)
        assert profile.contact_deg(k) == pytest.approx(WALL_DEG, abs=0.5)
        assert seg.release_ma < seg.grip_threshold_ma
    assert profile.servo(1).press_ma_per_deg == pytest.approx(63.9 * gain, rel=0.15)


@needs_world
def test_press_with_a_wall_out_of_reach_in_a_world() -> None:
    profile = calibrated("world no wall").profile
    assert [profile.contact_deg(k) for k in range(3)] == [None, None, None]
    assert all(math.isfinite(profile.grip_threshold_ma(k)) for k in range(3))


@needs_world
def test_press_raises_the_threshold_of_servos_fighting_each_other() -> None:
    """A segment whose servos draw 300 mA more (fighting each other) in free air: its
    threshold and release are above that, so the fight reads as no grip; and it is noted."""
    profile = calibrated("fighting").profile
    fight = profile.segment(1)
    for sid in (5, 6, 7, 8):
        servo = profile.servo(sid)
        assert servo.idle_ma == pytest.approx(345.0, abs=15.0)
        assert servo.moving_ma is not None and fight.release_ma > servo.moving_ma + 10.0
        assert servo.hold_ma is not None and servo.hold_ma >= profile.grip_current_ma
    assert fight.grip_threshold_ma > profile.segment(0).grip_threshold_ma + 100.0
    notes = "\n".join(profile.notes)
    assert "segment 1: its servos draw" in notes and "fighting each other?" in notes
    # the grip (half of stall, 900 mA) still draws well above the fight's 345 mA
    assert "its grip draws only" not in notes


@needs_world
def test_press_notes_a_fight_that_leaves_little_margin_for_the_grip() -> None:
    """Servos fighting with 750 mA each: the grip current bounds the whole current, the fight's
    included, so the grip is shallow and hard to tell by current; that is noted."""
    profile = calibrated("fighting hard").profile
    fight = profile.segment(1)
    assert fight.grip_threshold_ma > profile.segment(0).grip_threshold_ma + 300.0
    notes = "\n".join(profile.notes)
    assert "segment 1: its grip draws only" in notes, notes
    assert "segment 0: its grip" not in notes


async def test_press_of_a_full_robot_takes_seconds_of_simulated_time(line_factory: Any) -> None:
    line = line_factory(6)
    zero = await line.zero()
    result = await line.press(zero.profile)
    assert zero.duration_s < 10.0
    assert result.duration_s < 45.0
    assert [s.index for s in result.segments] == list(range(6))


async def test_torque_limit_register_is_what_the_press_ran_at(line_factory: Any) -> None:
    """While a segment presses its servos' max torque reads the reduced limit (a sampled read
    during the calibration, between two cycles)."""
    line = line_factory()
    zero = (await line.zero()).profile
    seen: list[float] = []

    def progress(_fraction: float, message: str) -> None:
        del message

    async def watching(_seconds: float) -> None:
        if line.robot.servo(2).torque_mode is p.TorqueMode.ON:
            seen.append(line.robot.servo(2).max_torque_pct)
        await asyncio.sleep(0)

    await calibrate_press(
        line.bus, line.servo_map, zero, period_s=PERIOD_S, sleep=watching, progress=progress
    )
    assert seen and set(seen) == {75}
    read = await line.bus.transact(requests.read_memory(2, 0x23, 1))
    assert read.values == {"max_torque": 100.0}


# ---------------------------------------------------------------------------------------------
# the drive helpers


async def test_limited_torque_puts_every_servo_back_even_on_an_error(line_factory: Any) -> None:
    line = line_factory()
    bus = line.bus
    await bus.write_register([1, 2, 3, 4], "max_torque", 70)
    await torque_on(bus, [1, 2])
    await bus.write_register([1, 2], "torque_enable", int(p.TorqueMode.BRAKE))

    async def interrupted() -> None:
        async with limited_torque(bus, [1, 2, 3, 4], 30) as saved:
            assert saved[1] == TorqueState(70, p.TorqueMode.BRAKE)
            assert saved[3] == TorqueState(70, p.TorqueMode.OFF)
            await torque_on(bus, [1, 2, 3, 4])
            assert {line.robot.servo(sid).max_torque_pct for sid in (1, 2, 3, 4)} == {30}
            assert all(line.robot.servo(s).torque_mode is p.TorqueMode.ON for s in (1, 2, 3, 4))
            raise RuntimeError("in the middle")

    with pytest.raises(RuntimeError, match="in the middle"):
        await interrupted()
    torque = line.torque()
    assert torque[1] == torque[2] == (p.TorqueMode.BRAKE, 70)  # no more than it was
    assert torque[3] == torque[4] == (p.TorqueMode.OFF, 70)
    # never above what a servo had: a limit of 80 on servos at 70 stays at 70
    async with limited_torque(bus, [3], 80):
        assert line.robot.servo(3).max_torque_pct == 70


async def test_positions_read_while_the_links_move_are_refused(
    line_factory: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    line = line_factory()
    moving = itertools.count()
    real = drive._read

    async def read(bus: Bus, request: requests.Request) -> dict[str, float] | None:
        values = await real(bus, request)
        if values is not None and request.servo_id == 7:
            values["present_position"] += 0.5 * next(moving)  # someone moves the link
        return values

    monkeypatch.setattr(drive, "_read", read)
    with pytest.raises(CommissioningError, match=r"the links moved .*servo 7 by 2\.0 deg"):
        await read_positions_torque_off(line.bus, line.servo_map.all_ids, samples=5)
