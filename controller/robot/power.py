"""Safe power: torque on without a jump.

A Futaba servo holds its goal register across a torque-off, and what it holds at power-on is
not documented for the RS601CR: a goal of 0 with the shaft at +-20 deg would drive it toward 0
at full torque the moment its torque goes on, before the first goal packet. So torque never goes
on blind. :func:`safe_torque_on`, for the servos it is given:

1. reads each servo's goal, torque mode and present position (one address-specified read of
   0x1E..0x2B: goal position, goal time, max torque, torque enable, present position);
2. writes goal = present and goal time 0 on each (one long packet), and reads every goal back:
   a goal the servo clamped (its shaft stands outside its angle-limit registers) or that did
   not land is refused, with the numbers;
3. turns torque on (one long packet) only on the servos whose goal read back equal to their
   position; a servo that did not answer, or whose goal was refused, is left as it was (its torque
   off), and named in the report.

Servos already on (``torque_enable`` not 0 when read) are left alone: their goal is what they
hold, and rewriting it with the present position would let a loaded servo sag by its press.

:func:`write_angle_limits` writes each servo's angle-limit registers (0x08 CW, 0x0A CCW) from the
segment angles the robot's geometry allows (``ServoMap.limits_deg``) through the servo's sign
and offset, ``ANGLE_LIMIT_MARGIN_DEG`` wider on each side: the servo itself then clamps any goal
beyond the mechanism, whatever sent it. The registers are written to RAM only (no flash): a
power cycle brings the factory limits back, and the daemon writes them again at every take-over.
As on the RS30x, the CW limit is never below 0 and the CCW limit never above 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from controller.bus import requests
from controller.bus.bus import Bus
from controller.robot.segments import ServoMap
from wormcore import protocol as proto
from wormcore.errors import WormdError

#: A goal read back within this of the position written is taken as landed (the register is in
#: 0.1 deg units: one count, and rounding).
GOAL_READBACK_TOLERANCE_DEG = 0.15
#: Reads of one servo before it is called silent (each with the bus's own retries).
READ_ATTEMPTS = 3

#: How much wider than the geometry's range the angle-limit registers are (servo degrees): a
#: segment resting a little beyond its range (links bent by hand) can still be taken over.
ANGLE_LIMIT_MARGIN_DEG = 5.0

_GOAL = proto.REGISTER["goal_position"]
_CW = proto.REGISTER["cw_angle_limit"]
_CCW = proto.REGISTER["ccw_angle_limit"]
_SPAN_START = _GOAL.address
_SPAN_END = proto.REGISTER["present_position"].end


class PowerError(WormdError):
    """Torque could not go on safely (no servo answered, or none took its goal)."""


@dataclass
class PowerReport:
    """What :func:`safe_torque_on` found and did, per servo."""

    positions_deg: dict[int, float] = field(default_factory=dict)  # register degrees, as read
    goals_before_deg: dict[int, float] = field(default_factory=dict)  # what the goal held
    already_on: list[int] = field(default_factory=list)  # torque was on: left alone
    torque_on: list[int] = field(default_factory=list)  # turned on now, goal = present
    silent: list[int] = field(default_factory=list)  # no answer: left as they were
    refused: dict[int, str] = field(default_factory=dict)  # goal did not read back: left off

    @property
    def left_off(self) -> list[int]:
        """The servos that were to be turned on and were not (silent or refused)."""
        return sorted([*self.silent, *self.refused])

    def jump_risk_deg(self) -> dict[int, float]:
        """Per servo turned on now: how far its goal was from its shaft before (what torque-on
        would have moved it by without the preset)."""
        return {
            sid: abs(self.goals_before_deg[sid] - self.positions_deg[sid])
            for sid in self.torque_on
            if sid in self.goals_before_deg
        }

    def as_dict(self) -> dict[str, object]:
        return {
            "torque_on": sorted(self.torque_on),
            "already_on": sorted(self.already_on),
            "silent": sorted(self.silent),
            "refused": {str(k): v for k, v in sorted(self.refused.items())},
        }


async def _read_span(bus: Bus, servo_id: int) -> dict[str, float] | None:
    request = requests.read_memory(servo_id, _SPAN_START, _SPAN_END - _SPAN_START)
    for _ in range(READ_ATTEMPTS):
        result = await bus.transact(request)
        if result.ok and result.values is not None:
            return result.values
    return None


async def _read_goal(bus: Bus, servo_id: int) -> float | None:
    request = requests.read_memory(servo_id, _GOAL.address, _GOAL.size)
    for _ in range(READ_ATTEMPTS):
        result = await bus.transact(request)
        if result.ok and result.values is not None and "goal_position" in result.values:
            return result.values["goal_position"]
    return None


async def safe_torque_on(
    bus: Bus,
    servo_ids: Sequence[int],
    *,
    mode: proto.TorqueMode = proto.TorqueMode.ON,
    before_torque: Callable[[], None] | None = None,
) -> PowerReport:
    """Turn ``mode`` (ON or BRAKE) on ``servo_ids``, each holding where its shaft is.

    ``before_torque`` is called just before the torque write (after the goals landed): it may
    raise to stop it (the daemon's estop latch check), and then nothing is turned on.

    Raises :class:`PowerError` when servos were given and not one of them could be turned on
    (or found on already): the line is silent, or every goal was refused.
    """
    if mode is proto.TorqueMode.OFF:
        raise ValueError("safe_torque_on turns torque on (ON or BRAKE), not off")
    report = PowerReport()
    to_preset: dict[int, float] = {}
    for sid in servo_ids:
        values = await _read_span(bus, sid)
        if values is None:
            report.silent.append(sid)
            continue
        position = values["present_position"]
        report.positions_deg[sid] = position
        report.goals_before_deg[sid] = values["goal_position"]
        if int(values["torque_enable"]) == int(mode):
            report.already_on.append(sid)
        elif not math.isfinite(position):
            report.refused[sid] = f"servo {sid}: its position read {position}"
        else:
            to_preset[sid] = position
    if to_preset:
        await bus.write_goals(to_preset, goal_time_s=0.0)
        landed: list[int] = []
        for sid, position in to_preset.items():
            goal = await _read_goal(bus, sid)
            if goal is None:
                report.silent.append(sid)
            elif abs(goal - position) > GOAL_READBACK_TOLERANCE_DEG:
                report.refused[sid] = (
                    f"servo {sid}: its goal reads {goal:.1f} deg after goal = {position:.1f} deg "
                    "was written (is its shaft outside its angle-limit registers?)"
                )
            else:
                landed.append(sid)
        if landed:
            if before_torque is not None:
                before_torque()
            await bus.write_register(landed, "torque_enable", int(mode))
            report.torque_on = landed
    if servo_ids and not report.torque_on and not report.already_on:
        detail = []
        if report.silent:
            detail.append(f"no answer from servos {', '.join(map(str, sorted(report.silent)))}")
        detail.extend(report.refused.values())
        raise PowerError(
            "torque stays off: no servo could be set to hold where it stands ("
            + "; ".join(detail)
            + ")"
        )
    return report


def angle_limits_deg(
    servo_map: ServoMap, margin_deg: float = ANGLE_LIMIT_MARGIN_DEG
) -> dict[int, tuple[float, float]]:
    """Per servo: (CCW limit, CW limit) in register degrees for the geometry's segment range."""
    low, high = servo_map.limits_deg
    limits: dict[int, tuple[float, float]] = {}
    for sid in servo_map.all_ids:
        calibration = servo_map.calibration[sid]
        ends = (calibration.servo_deg(low), calibration.servo_deg(high))
        ccw = min(min(ends) - margin_deg, 0.0)
        cw = max(max(ends) + margin_deg, 0.0)
        limits[sid] = (ccw, cw)
    return limits


async def write_angle_limits(
    bus: Bus, servo_map: ServoMap, margin_deg: float = ANGLE_LIMIT_MARGIN_DEG
) -> dict[int, tuple[float, float]]:
    """Write every servo's angle-limit registers (RAM only) in one long packet; returns them."""
    if not all(map(math.isfinite, servo_map.limits_deg)):
        raise ValueError(f"the servo map's limits must be finite, got {servo_map.limits_deg}")
    limits = angle_limits_deg(servo_map, margin_deg)
    records = {sid: _CW.encode(cw) + _CCW.encode(ccw) for sid, (ccw, cw) in limits.items()}
    await bus.send(requests.long_write(_CW.address, records))
    return limits
