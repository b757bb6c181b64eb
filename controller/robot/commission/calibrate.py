"""Calibrating the robot from measurement: the zero of every servo, then how it presses the wall.

:func:`calibrate_zero` (``wormctl calibrate zero``): torque off; the person holds the links
straight; each servo's present position is its offset (the position at segment angle 0). Then,
unless told not to, each servo's sign is checked by a small move at reduced max torque: each
segment in turn is opened by ``sign_check_deg`` with all four servos, and each servo's position
must move the way its sign says (``position = sign * theta / 2 + offset``). A servo that moves
the other way has the wrong sign: the profile records the measured one and the result names the
fix for the config. A segment that does not open (two wrong signs cancel, or something blocks it)
is checked one servo at a time, its siblings limp: a servo that moves alone opened it (from
straight a segment can only open: one with the wrong sign pushes the links below straight and
stalls), and the way its limp siblings follow tells their signs. A servo whose sign cannot be
told (it neither moves alone nor follows another) is a :class:`CommissioningError`. A new zero
invalidates the press calibration (the contact angles depend on the offsets): the returned
profile has none.

:func:`calibrate_press` (``wormctl calibrate press``), automatic, at reduced max torque, one
segment at a time (the others are left as they are):

1. torque on without a jump; the segment is driven slowly to ``start_deg`` and held there: each
   servo's *idle* current (torque on, still, free air);
2. it is driven out at ``search_rate_deg_per_s`` until it meets the wall, seen as the motion
   stopping (the measured angle lags the goal by ``contact_lag_deg`` more than it did in free
   air) while its servos' current rises; or until the mechanical limit (``servo_map.limits_deg``)
   without stopping: no wall within reach, recorded as such (not a failure);
3. at the wall it is held a moment, then pressed deeper, a degree at a time up to
   FINE_PRESS_DEG, then in steps of ``press_step_deg``, each held ``settle_s``: the settled
   current of each servo against the press depth (segment degrees past the contact), until the
   segment's mean current reaches the grip current (``grip_fraction`` of the stall current),
   the press saturates (the reduced torque cap), ``max_press_deg`` or the mechanical limit; the
   last press is the *holding* current;
4. back to ``start_deg`` at full speed: each servo's *moving* current (free air, full speed, the
   speed of a gait's moves), and slowly back to where it started; torque and max torque as they
   were.

The max torque is reduced to what the grip current needs with a margin
(:func:`press_torque_pct`): the servos can then press no harder than a grip will, whatever
happens. The stall current that fraction is computed from is the one figure taken from the
datasheet (:attr:`wormcore.params.ServoSpec.stall_current_ma`, the default of
``stall_current_ma``); every other number is measured.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import statistics
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

from controller.bus.bus import Bus
from controller.robot.commission import CommissioningError, Progress, Sleep
from controller.robot.commission.drive import (
    CycleReading,
    Driver,
    limited_torque,
    read_positions_torque_off,
    torque_on,
)
from controller.robot.profile import (
    DEFAULT_GRIP_FRACTION,
    GRIP_SENSE_FRACTION,
    PROFILE_VERSION,
    RELEASE_FRACTION,
    LineInfo,
    Profile,
    RobotIdentity,
    SegmentProfile,
    ServoProfile,
    grip_levels_ma,
    now_iso,
)
from controller.robot.segments import SLOT_NAMES, ServoMap
from wormcore import protocol as proto
from wormcore.params import ServoSpec

__all__ = [
    "DATASHEET_STALL_CURRENT_MA",
    "PressCalibration",
    "SegmentPress",
    "SignFinding",
    "ZeroCalibration",
    "calibrate_press",
    "calibrate_zero",
    "line_info",
    "press_torque_pct",
]

#: The RS601CR's stall current, the datasheet's figure (the one number not measured here: what
#: a max-torque percentage lets a servo draw at most is that percentage of it).
DATASHEET_STALL_CURRENT_MA: Final = ServoSpec().stall_current_ma
#: How far a servo turns each way from its centre (the RS601CR's 240 deg movable range).
MOVABLE_RANGE_DEG: Final = 120.0
#: A servo's move counts for its sign when it implies at least this fraction of the move asked.
SIGN_MOVE_FRACTION: Final = 0.25
#: Max torque of the press calibration and the self-test: the grip current's share of the stall
#: current times this margin (the press must reach the grip current before the cap).
PRESS_TORQUE_MARGIN: Final = 1.5
#: A press step that adds less than this fraction of the load the earlier steps added per
#: step has met the torque cap: it is not a point of the curve.
SATURATION_FRACTION: Final = 0.25
#: ... and so has one whose mean current reaches this fraction of what the max torque allows.
CAP_FRACTION: Final = 0.9
#: The first degrees past the contact (where a grip is felt) are pressed a degree at a time.
FINE_PRESS_DEG: Final = 4.0
FINE_PRESS_STEP_DEG: Final = 1.0
#: Cycles in a row the lag must exceed its free-air value by ``contact_lag_deg``: the wall.
CONTACT_CYCLES: Final = 2
#: Cycles of the search after which the free-air lag is known (the first ones accelerate).
LAG_SKIP_CYCLES: Final = 3
LAG_BASELINE_CYCLES: Final = 6
#: A segment angle change per cycle at least this large counts as moving (degrees).
MOVING_DEG_PER_CYCLE: Final = 1.0
#: A segment that finds no wall is suspicious if the others met one this far inside its reach.
NO_WALL_MARGIN_DEG: Final = 12.0
#: A grip that draws less than this more than moving leaves little margin: noted.
NARROW_GRIP_MA: Final = 150.0
#: How the press calibration's notes in the profile begin.
PRESS_NOTE: Final = "calibrate press: "
#: A servo whose load at the hold is below this fraction of its siblings' median is noted.
WEAK_NOTE_RATIO: Final = 0.6


def press_torque_pct(grip_fraction: float) -> int:
    """The max torque (%) a press calibration uses: enough to reach the grip current
    (``grip_fraction`` of the stall current: a max torque of p % lets a servo draw at most p %
    of its stall current) with PRESS_TORQUE_MARGIN, 10 % at least."""
    return int(min(100, max(10, math.ceil(100.0 * grip_fraction * PRESS_TORQUE_MARGIN))))


def line_info(bus: Bus, transaction_s: float | None = None) -> LineInfo:
    """The line the bus is on, for the profile."""
    measured = None if transaction_s is None else round(transaction_s, 7)
    return LineInfo(bus.transport.name, bus.config.baud, bus.config.echo, measured)


def _r(value: float | None, digits: int = 1) -> float | None:
    """A measured figure as the profile keeps it (the registers' own resolution, or finer)."""
    return None if value is None else round(value, digits)


def _noop(_fraction: float, _message: str) -> None:
    return None


# ---------------------------------------------------------------------------------------------
# calibrate zero


@dataclass(frozen=True)
class SignFinding:
    """What the sign check found for one servo."""

    servo_id: int
    segment: int
    config_sign: int
    measured_sign: int | None  # None: could not be told
    moved_deg: float  # the segment angle its move implied by its config sign (+: as it says)
    message: str

    @property
    def wrong(self) -> bool:
        return self.measured_sign is not None and self.measured_sign != self.config_sign

    def as_dict(self) -> dict[str, Any]:
        return {
            "servo": self.servo_id,
            "segment": self.segment,
            "config_sign": self.config_sign,
            "measured_sign": self.measured_sign,
            "moved_deg": round(self.moved_deg, 2),
            "message": self.message,
        }


@dataclass(frozen=True)
class ZeroCalibration:
    """The result of :func:`calibrate_zero`: the new profile and what the sign check found."""

    profile: Profile
    signs: tuple[SignFinding, ...]
    duration_s: float  # procedure time (cycles x period)

    @property
    def fixes(self) -> tuple[SignFinding, ...]:
        """The servos whose sign was wrong in the config (the profile has the measured one)."""
        return tuple(f for f in self.signs if f.wrong)

    def as_dict(self) -> dict[str, Any]:
        return {
            "offsets_deg": {str(s.servo_id): round(s.offset_deg, 2) for s in self.profile.servos},
            "signs_checked": bool(self.signs),
            "sign_fixes": [f.as_dict() for f in self.fixes],
            "duration_s": round(self.duration_s, 2),
        }

    def text(self) -> str:
        lines = ["servo  offset deg  sign"]
        checked = {f.servo_id: f for f in self.signs}
        for s in self.profile.servos:
            finding = checked.get(s.servo_id)
            mark = "" if finding is None else (" (fixed)" if finding.wrong else " (checked)")
            lines.append(f"{s.servo_id:>5}  {s.offset_deg:>10.2f}  {s.sign:>+4d}{mark}")
        for fix in self.fixes:
            lines.append(fix.message)
        if not self.signs:
            lines.append("signs not checked")
        return "\n".join(lines)


async def calibrate_zero(
    bus: Bus,
    servo_map: ServoMap,
    *,
    period_s: float = 0.02,
    check_signs: bool = True,
    sign_check_deg: float = 10.0,
    max_torque_pct: float = 20.0,
    samples: int = 5,
    stall_current_ma: float = DATASHEET_STALL_CURRENT_MA,
    grip_fraction: float = DEFAULT_GRIP_FRACTION,
    line: LineInfo | None = None,
    before_sign_check: Callable[[], Awaitable[None]] | None = None,
    progress: Progress | None = None,
    sleep: Sleep = asyncio.sleep,
) -> ZeroCalibration:
    """Offsets from the present positions with torque off (the links held straight), then each
    servo's sign checked by opening each segment ``sign_check_deg`` at ``max_torque_pct``.

    ``servo_map``: the config's servos, signs and angle limits (its offsets are not used).
    ``before_sign_check`` is awaited after the positions are read and before anything moves (a
    prompt to let go of the links). Torque is off on every servo at the end; max torque as it
    was. The result's profile has the measured offsets and signs and no press calibration.
    """
    report = progress or _noop
    ids = servo_map.all_ids
    report(0.0, "reading every position with torque off (the links held straight)")
    positions = await read_positions_torque_off(bus, ids, samples=samples)
    offsets = {sid: round(positions[sid], 3) for sid in ids}
    # from its zero a servo must still turn the half of the segment's range each way
    low, high = servo_map.limits_deg
    reach = max(abs(low), abs(high)) / 2.0 if math.isfinite(low) and math.isfinite(high) else 0.0
    far = {sid: p for sid, p in offsets.items() if abs(p) + reach > MOVABLE_RANGE_DEG}
    if far:
        detail = ", ".join(f"servo {sid} at {p:.1f} deg" for sid, p in far.items())
        raise CommissioningError(
            f"positions too far from the servos' centre for a straight pose ({detail}: a "
            f"segment needs {reach:.0f} deg more of a range that ends at "
            f"+-{MOVABLE_RANGE_DEG:.0f} deg): are the links straight and the servo horns "
            "mounted as they should be? Run `wormctl calibrate zero` again"
        )
    zeroed = ServoMap(servo_map.ids, dict(servo_map.signs), offsets, servo_map.limits_deg)
    driver = Driver(bus, zeroed, period_s=period_s, sleep=sleep, progress=progress)
    findings: list[SignFinding] = []
    if check_signs:
        if before_sign_check is not None:
            await before_sign_check()
        for k in range(zeroed.n_segments):
            report(0.1 + 0.85 * k / zeroed.n_segments, f"checking the signs of segment {k}")
            findings.extend(await _check_signs(driver, k, sign_check_deg, max_torque_pct))
        unknown = [f for f in findings if f.measured_sign is None]
        if unknown:
            raise CommissioningError(_unknown_signs(unknown, zeroed))
    measured = {f.servo_id: f.measured_sign for f in findings if f.measured_sign is not None}
    servos = tuple(
        ServoProfile(sid, int(measured.get(sid, servo_map.signs[sid])), offsets[sid]) for sid in ids
    )
    notes = tuple(f.message for f in findings if f.wrong)
    profile = Profile(
        version=PROFILE_VERSION,
        created_at=now_iso(),
        robot=RobotIdentity(servo_map.n_segments, tuple(tuple(g) for g in servo_map.ids)),
        line=line or line_info(bus, driver.median_transaction_s()),
        servos=servos,
        stall_current_ma=stall_current_ma,
        grip_fraction=grip_fraction,
        zero_calibrated=True,
        press_calibrated=False,
        notes=notes,
    )
    report(1.0, "zero calibrated")
    return ZeroCalibration(profile, tuple(findings), driver.now_s)


def _sign_fix(sid: int, k: int, slot: str, config: int, moved: float, how: str) -> str:
    return (
        f"servo {sid} (segment {k}, {slot}): its position moved the other way than its sign "
        f"{config:+d} says ({how}, {moved:+.1f} deg of segment angle): the profile records "
        f"{-config:+d}; fix the config too: robot.calibration.{sid}.sign: {-config}"
    )


async def _check_signs(
    driver: Driver, k: int, open_deg: float, max_torque_pct: float
) -> list[SignFinding]:
    """Open segment k by ``open_deg`` with its four servos, then (if that told nothing about
    some) each of those alone; back to straight, torque off."""
    smap = driver.servo_map
    ids = smap.ids[k]
    bus = driver.bus
    threshold = SIGN_MOVE_FRACTION * open_deg
    found: dict[int, SignFinding] = {}
    async with limited_torque(bus, ids, max_torque_pct):
        start = await torque_on(bus, ids)
        await driver.ramp(k, 0.0, open_deg, open_deg / 0.25)
        opened = (await driver.hold({k: open_deg}, 0.2))[-1]
        moved = {
            sid: 2.0 * smap.signs[sid] * (opened.positions_deg[sid] - start[sid]) for sid in ids
        }
        await driver.ramp(k, open_deg, 0.0, open_deg / 0.25)
        await driver.hold({k: 0.0}, 0.1)
        for slot, sid in enumerate(ids):
            sign = smap.signs[sid]
            if moved[sid] >= threshold:
                found[sid] = SignFinding(sid, k, sign, sign, moved[sid], f"servo {sid}: sign ok")
            elif moved[sid] <= -threshold:
                message = _sign_fix(sid, k, SLOT_NAMES[slot], sign, moved[sid], "with its segment")
                found[sid] = SignFinding(sid, k, sign, -sign, moved[sid], message)
        unknown = [sid for sid in ids if sid not in found]
        if unknown:
            await bus.write_register(ids, "torque_enable", int(proto.TorqueMode.OFF))
            await _check_alone(driver, k, unknown, open_deg, found)
        await bus.write_register(ids, "torque_enable", int(proto.TorqueMode.OFF))
    return [found[sid] for sid in ids]


async def _check_alone(
    driver: Driver, k: int, unknown: Sequence[int], open_deg: float, found: dict[int, SignFinding]
) -> None:
    """Each servo of ``unknown`` in turn alone (its siblings limp) asked to open segment k by
    ``open_deg``: if it moves and its limp siblings follow, the way they follow tells its sign
    (theirs too, for those still unknown: a follower whose position moved the other way than
    its sign says while the segment opened has the wrong sign). Fills ``found``."""
    smap = driver.servo_map
    ids = smap.ids[k]
    threshold = SIGN_MOVE_FRACTION * open_deg
    stalled: dict[int, float] = {}
    for sid in unknown:
        if sid in found:
            continue  # told by following another
        sign = smap.signs[sid]
        delta = await _drive_alone(driver, k, sid, sign * open_deg / 2.0)
        own = 2.0 * sign * delta[sid]
        if own < threshold:
            stalled[sid] = own
            continue
        # its position moved as asked: which way did the segment go? The siblings whose sign is
        # known say; without any, the straight stop does: from straight a segment can only
        # open, so a servo that moves at all opened it (one with the wrong sign pushes the
        # links below straight and stalls). Not the unknown siblings' majority: with two wrong
        # signs in four (what keeps a segment from opening with all four) it is wrong.
        known = [
            2.0 * sign_of * delta[o]
            for o in ids
            if o != sid and (sign_of := _measured(found, o)) is not None
        ]
        segment_moved = statistics.median(known) if known else own
        slot = SLOT_NAMES[ids.index(sid)]
        if abs(segment_moved) < threshold:
            found[sid] = SignFinding(
                sid,
                k,
                sign,
                None,
                own,
                f"servo {sid} (segment {k}, {slot}) cannot be told: driven alone it moved but "
                f"its segment did not follow ({segment_moved:+.1f} deg): is its link broken or "
                "loose?",
            )
            continue
        measured = sign if segment_moved > 0 else -sign
        how = "driven alone"
        message = (
            f"servo {sid}: sign ok (alone)"
            if measured == sign
            else _sign_fix(sid, k, slot, sign, -own, how)
        )
        found[sid] = SignFinding(sid, k, sign, measured, own if measured == sign else -own, message)
        # the true segment angle change, and each unknown follower's sign from its move
        change = 2.0 * measured * delta[sid]
        for other in ids:
            if other == sid or other in found or abs(2.0 * delta[other]) < threshold:
                continue
            theirs = 1 if delta[other] * change > 0 else -1
            config = smap.signs[other]
            moved = 2.0 * config * delta[other]
            other_slot = SLOT_NAMES[ids.index(other)]
            found[other] = SignFinding(
                other,
                k,
                config,
                theirs,
                moved,
                f"servo {other}: sign ok (following servo {sid})"
                if theirs == config
                else _sign_fix(other, k, other_slot, config, moved, f"following servo {sid}"),
            )
    for sid, own in stalled.items():
        if sid in found:
            continue
        sign = smap.signs[sid]
        found[sid] = SignFinding(
            sid,
            k,
            sign,
            None,
            own,
            f"servo {sid} (segment {k}, {SLOT_NAMES[ids.index(sid)]}) cannot be told: driven "
            f"alone to open its segment by {open_deg:g} deg it moved {own:+.1f} deg (stuck or "
            "blocked, or its sign is wrong and it pushes the links below straight: try "
            f"robot.calibration.{sid}.sign: {-sign})",
        )


def _unknown_signs(unknown: Sequence[SignFinding], servo_map: ServoMap) -> str:
    """The refusal of a sign check that could not tell some signs: a segment none of whose
    servos moved is one finding (it was blocked: not straight, or against something), the
    others servo by servo."""
    by_segment: dict[int, list[SignFinding]] = {}
    for finding in unknown:
        by_segment.setdefault(finding.segment, []).append(finding)
    parts: list[str] = []
    for k, found in sorted(by_segment.items()):
        still = all(abs(f.moved_deg) < 0.5 for f in found)
        if len(found) == len(servo_map.ids[k]) and still:
            parts.append(
                f"segment {k}: none of its servos moved when driven alone (is the segment "
                "blocked: not straight, pressing on something, or its links jammed?)"
            )
        else:
            parts.extend(f.message for f in found)
    return (
        "the signs could not be told: "
        + "; ".join(parts)
        + ": nothing was saved; fix it and run `wormctl calibrate zero` again (the links "
        "held straight)"
    )


def _measured(found: Mapping[int, SignFinding], servo_id: int) -> int | None:
    finding = found.get(servo_id)
    return None if finding is None else finding.measured_sign


async def _drive_alone(driver: Driver, k: int, sid: int, move_deg: float) -> dict[int, float]:
    """Servo ``sid`` alone (torque on; its siblings limp) moved by ``move_deg`` servo degrees
    and back; how far each servo of segment k had moved (register degrees) at the far end."""
    ids = driver.servo_map.ids[k]
    start = (await torque_on(driver.bus, [sid]))[sid]
    before = dict((await driver.cycle_servos({sid: start}, ids)).positions_deg)
    steps = max(1, round(0.25 / driver.period_s))
    for i in range(1, steps + 1):
        await driver.cycle_servos({sid: start + move_deg * i / steps}, ids)
    for _ in range(max(1, round(0.2 / driver.period_s))):
        await driver.cycle_servos({sid: start + move_deg}, ids)
    after = dict(driver.reading.positions_deg)
    for i in range(steps - 1, -1, -1):
        await driver.cycle_servos({sid: start + move_deg * i / steps}, ids)
    await driver.bus.write_register([sid], "torque_enable", int(proto.TorqueMode.OFF))
    return {o: after[o] - before[o] for o in ids}


# ---------------------------------------------------------------------------------------------
# calibrate press


@dataclass
class SegmentPress:
    """What the press calibration measured on one segment."""

    index: int
    contact_deg: float | None = None
    hold_depth_deg: float | None = None
    idle_ma: dict[int, float] = field(default_factory=dict)
    moving_ma: dict[int, float] = field(default_factory=dict)
    hold_ma: dict[int, float] = field(default_factory=dict)
    contact_by_servo_deg: dict[int, float] = field(default_factory=dict)
    curve: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    duration_s: float = 0.0

    def mean(self, values: Mapping[int, float]) -> float:
        return sum(values.values()) / len(values) if values else math.nan

    def as_dict(self) -> dict[str, Any]:
        return {
            "segment": self.index,
            "contact_deg": None if self.contact_deg is None else round(self.contact_deg, 2),
            "hold_depth_deg": self.hold_depth_deg,
            "idle_ma": round(self.mean(self.idle_ma)),
            "moving_ma": round(self.mean(self.moving_ma)),
            "hold_ma": None if not self.hold_ma else round(self.mean(self.hold_ma)),
            "duration_s": round(self.duration_s, 2),
            "notes": list(self.notes),
        }


@dataclass(frozen=True)
class PressCalibration:
    """The result of :func:`calibrate_press`: the updated profile and per-segment findings."""

    profile: Profile
    segments: tuple[SegmentPress, ...]
    duration_s: float  # procedure time (cycles x period)
    max_torque_pct: int

    def as_dict(self) -> dict[str, Any]:
        return {
            "segments": [s.as_dict() for s in self.segments],
            "notes": list(self.profile.notes),
            "duration_s": round(self.duration_s, 2),
            "max_torque_pct": self.max_torque_pct,
        }

    def text(self) -> str:
        lines = [
            f"press calibration at {self.max_torque_pct} % max torque, {self.duration_s:.1f} s",
            "segment  contact deg  idle mA  moving mA  hold mA  at depth deg  grip above mA",
        ]
        by_index = {s.index: s for s in self.profile.segments}
        for seg in self.segments:
            contact = "no wall" if seg.contact_deg is None else f"{seg.contact_deg:.1f}"
            hold = "-" if not seg.hold_ma else f"{seg.mean(seg.hold_ma):.0f}"
            depth = "-" if seg.hold_depth_deg is None else f"{seg.hold_depth_deg:.1f}"
            threshold = by_index[seg.index].grip_threshold_ma
            lines.append(
                f"{seg.index:>7}  {contact:>11}  {seg.mean(seg.idle_ma):>7.0f}  "
                f"{seg.mean(seg.moving_ma):>9.0f}  {hold:>7}  {depth:>12}  {threshold:>13.0f}"
            )
        lines.extend(f"note: {note}" for note in self.profile.notes)
        return "\n".join(lines)


def _median_tail(readings: Sequence[CycleReading], sid: int) -> float:
    """The median current of servo ``sid`` over the second half of ``readings``."""
    tail = readings[len(readings) // 2 :] or readings
    return statistics.median(r.currents_ma[sid] for r in tail)


async def calibrate_press(
    bus: Bus,
    servo_map: ServoMap,
    profile: Profile,
    *,
    period_s: float = 0.02,
    segments: Sequence[int] | None = None,
    grip_fraction: float | None = None,
    max_torque_pct: float | None = None,
    start_deg: float = 5.0,
    search_rate_deg_per_s: float = 30.0,
    contact_lag_deg: float = 2.0,
    press_step_deg: float = 2.0,
    max_press_deg: float = 24.0,
    settle_s: float = 0.2,
    idle_s: float = 0.3,
    line: LineInfo | None = None,
    progress: Progress | None = None,
    sleep: Sleep = asyncio.sleep,
) -> PressCalibration:
    """Measure each segment's press on the wall (see the module docstring); the profile with the
    currents, contacts and curves of ``segments`` (default: all) replaced.

    ``servo_map``: the config's servos and angle limits; the profile's signs and offsets are
    used (it must be zero calibrated and of this robot). ``segments`` other than all needs a
    profile already press calibrated (the others keep theirs). ``grip_fraction``: the grip
    current as a fraction of the stall current (default the profile's). ``max_torque_pct``:
    default :func:`press_torque_pct`.
    """
    report = progress or _noop
    smap = profile.servo_map(servo_map)  # ProfileError: not zero calibrated, another robot
    chosen = list(range(smap.n_segments)) if segments is None else sorted(set(segments))
    for k in chosen:
        if not 0 <= k < smap.n_segments:
            raise ValueError(f"no segment {k} (the robot has {smap.n_segments})")
    if len(chosen) < smap.n_segments and not profile.press_calibrated:
        raise CommissioningError(
            "a press calibration of some segments needs a profile already press calibrated: "
            "run `wormctl calibrate press` for all of them first"
        )
    fraction = profile.grip_fraction if grip_fraction is None else grip_fraction
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"grip_fraction must be in (0, 1], got {fraction}")
    pct = press_torque_pct(fraction) if max_torque_pct is None else round(max_torque_pct)
    cap_ma = pct / 100.0 * profile.stall_current_ma
    grip_ma = fraction * profile.stall_current_ma
    low, high = smap.limits_deg
    start = min(max(start_deg, low), high)
    driver = Driver(bus, smap, period_s=period_s, sleep=sleep, progress=progress)
    measured: list[SegmentPress] = []
    settings = _PressSettings(
        start,
        high,
        search_rate_deg_per_s,
        contact_lag_deg,
        press_step_deg,
        max_press_deg,
        settle_s,
        idle_s,
        grip_ma,
        cap_ma,
        pct,
    )
    for i, k in enumerate(chosen):
        report(i / len(chosen), f"segment {k}: looking for the wall")
        began = driver.now_s
        result = await _press_segment(driver, k, settings)
        result.duration_s = driver.now_s - began
        measured.append(result)
    report(1.0, "press calibrated")
    notes = _robot_notes(measured, high)
    updated = _updated_profile(
        profile,
        smap,
        measured,
        fraction,
        notes,
        line or line_info(bus, driver.median_transaction_s()),
    )
    return PressCalibration(updated, tuple(measured), driver.now_s, pct)


@dataclass(frozen=True)
class _PressSettings:
    start_deg: float
    limit_deg: float
    rate_deg_per_s: float
    contact_lag_deg: float
    step_deg: float
    max_press_deg: float
    settle_s: float
    idle_s: float
    grip_ma: float
    cap_ma: float
    max_torque_pct: int


async def _press_segment(driver: Driver, k: int, s: _PressSettings) -> SegmentPress:
    smap = driver.servo_map
    ids = smap.ids[k]
    out = SegmentPress(k)
    async with limited_torque(driver.bus, ids, s.max_torque_pct):
        start = await torque_on(driver.bus, ids)
        initial = sum(smap.servo_angle_deg(sid, start[sid]) for sid in ids) / len(ids)
        slow = s.rate_deg_per_s
        await driver.ramp(k, initial, s.start_deg, slow)
        still = await driver.hold({k: s.start_deg}, s.idle_s)
        out.idle_ma = {sid: _median_tail(still, sid) for sid in ids}
        last_goal, contact = await _search(driver, k, s)
        if contact is None:
            out.notes.append(
                f"segment {k}: no wall within reach (opened to {driver.angle_deg(k):.0f} deg, "
                "the mechanical limit, without stopping)"
            )
            await driver.hold({k: last_goal}, s.settle_s)
            out.hold_ma = {}
            deepest = last_goal
        else:
            out.contact_deg = contact
            out.contact_by_servo_deg = {sid: driver.implied_deg(sid) for sid in ids}
            deepest = await _press_steps(driver, k, s, contact, out)
        back = await driver.ramp(k, deepest, s.start_deg, None)
        back += await driver.hold({k: s.start_deg}, 0.3)
        out.moving_ma = _moving(driver, k, back, out, s)
        await driver.ramp(k, s.start_deg, initial, slow)
        await driver.hold({k: initial}, 0.1)
    _servo_notes(out, ids)
    return out


async def _search(driver: Driver, k: int, s: _PressSettings) -> tuple[float, float | None]:
    """Open segment k from the start at the search rate until the wall stops it (its angle)
    or the limit is reached (None); returns the last goal and the contact angle."""
    step = s.rate_deg_per_s * driver.period_s
    goal = s.start_deg
    lags: list[float] = []
    over = 0
    stopped: list[float] = []
    while goal < s.limit_deg:
        goal = min(goal + step, s.limit_deg)
        await driver.cycle({k: goal})
        angle = driver.angle_deg(k)
        lags.append(goal - angle)
        if len(lags) <= LAG_SKIP_CYCLES + LAG_BASELINE_CYCLES:
            continue
        baseline = min(
            statistics.median(lags[LAG_SKIP_CYCLES : LAG_SKIP_CYCLES + LAG_BASELINE_CYCLES]),
            s.contact_lag_deg,
        )
        if lags[-1] > baseline + s.contact_lag_deg:
            over += 1
            stopped.append(angle)
            if over >= CONTACT_CYCLES:
                return goal, statistics.median(stopped)
        else:
            over = 0
            stopped.clear()
    # at the limit: does it get there? Held, a free segment stands at its goal (the moving lag
    # of the search is gone), so a settled lag over contact_lag_deg is a wall just inside the
    # limit, met in the last cycles before it (too few to tell while moving)
    settled = await driver.hold({k: goal}, s.settle_s)
    angle = driver.angle_deg(k, settled[-1])
    if goal - angle > s.contact_lag_deg:
        return goal, angle
    return goal, None


async def _press_steps(
    driver: Driver, k: int, s: _PressSettings, contact: float, out: SegmentPress
) -> float:
    """Press deeper in steps, recording each servo's settled load; returns the last goal."""
    ids = driver.servo_map.ids[k]
    depth = min(FINE_PRESS_STEP_DEG, s.step_deg)
    goal = contact
    points: list[tuple[float, dict[int, float]]] = []
    last_currents: dict[int, float] = {}
    while True:
        target = contact + depth
        if target > s.limit_deg:
            if not points:
                out.notes.append(
                    f"segment {k}: the wall at {contact:.1f} deg leaves no room to press before "
                    f"the mechanical limit at {s.limit_deg:.0f} deg"
                )
            break
        goal = target
        held = await driver.hold({k: goal}, s.settle_s)
        currents = {sid: _median_tail(held, sid) for sid in ids}
        mean_ma = sum(currents.values()) / len(currents)
        loads = {sid: currents[sid] - out.idle_ma[sid] for sid in ids}
        mean_load = sum(loads.values()) / len(loads)
        if points:
            prev_depth, prev_loads = points[-1]
            prev_load = sum(prev_loads.values()) / len(prev_loads)
            per_deg = prev_load / prev_depth  # what the earlier steps added per degree
            gained = mean_load - prev_load
            if gained < SATURATION_FRACTION * per_deg * (depth - prev_depth):
                out.notes.append(
                    f"segment {k}: the press stopped drawing more current at {depth:g} deg "
                    f"past the wall ({mean_ma:.0f} mA: the {s.max_torque_pct} % torque cap)"
                )
                break
        if mean_ma >= CAP_FRACTION * s.cap_ma:
            out.notes.append(
                f"segment {k}: the press reached the {s.max_torque_pct} % torque cap at "
                f"{depth:g} deg past the wall ({mean_ma:.0f} mA)"
            )
            if not points:
                points.append((depth, loads))
                last_currents = currents
            break
        points.append((depth, loads))
        last_currents = currents
        if mean_ma >= s.grip_ma or depth + s.step_deg > s.max_press_deg + 1e-9:
            break
        depth += FINE_PRESS_STEP_DEG if depth < FINE_PRESS_DEG else s.step_deg
    if points:
        out.hold_depth_deg = points[-1][0]
        out.hold_ma = dict(last_currents)
        for sid in ids:
            out.curve[sid] = [(d, loads[sid]) for d, loads in points]
    return goal


def _moving(
    driver: Driver, k: int, back: Sequence[CycleReading], out: SegmentPress, s: _PressSettings
) -> dict[int, float]:
    """Each servo's median current over the cycles of the fast move back in which the segment
    moved (in free air: inside the contact); the idle current where it never did."""
    ids = driver.servo_map.ids[k]
    inside = (out.contact_deg if out.contact_deg is not None else s.limit_deg) - 2.0
    samples: dict[int, list[float]] = {sid: [] for sid in ids}
    previous: float | None = None
    for reading in back:
        angle = driver.angle_deg(k, reading)
        if (
            previous is not None
            and abs(angle - previous) >= MOVING_DEG_PER_CYCLE
            and angle < inside
        ):
            for sid in ids:
                samples[sid].append(reading.currents_ma[sid])
        previous = angle
    moving = {
        sid: max(statistics.median(v), out.idle_ma[sid]) if v else out.idle_ma[sid]
        for sid, v in samples.items()
    }
    if not any(samples.values()):
        out.notes.append(f"segment {k}: its moving current could not be measured (taken as idle)")
    return moving


def _servo_notes(out: SegmentPress, ids: Sequence[int]) -> None:
    """Notes on servos unlike their siblings (a weak servo, two servos fighting)."""
    k = out.index
    if out.hold_ma:
        loads = {sid: out.hold_ma[sid] - out.idle_ma[sid] for sid in ids}
        for sid in ids:
            others = statistics.median(v for o, v in loads.items() if o != sid)
            if others > 0 and loads[sid] < WEAK_NOTE_RATIO * others:
                out.notes.append(
                    f"servo {sid} (segment {k}): presses with {loads[sid]:.0f} mA of load where "
                    f"its siblings press with {others:.0f} mA (weak, or its link loose?): the "
                    "profile records it as measured; check it and calibrate again"
                )
    idle_median = statistics.median(out.idle_ma.values())
    for sid in ids:
        if out.idle_ma[sid] > 2.0 * idle_median + 50.0:
            out.notes.append(
                f"servo {sid} (segment {k}): draws {out.idle_ma[sid]:.0f} mA standing still in "
                f"free air where its siblings draw about {idle_median:.0f} mA (fighting its "
                "siblings? check its offset and sign)"
            )


def _robot_notes(measured: Sequence[SegmentPress], limit_deg: float) -> list[str]:
    notes = [note for seg in measured for note in seg.notes]
    idle = {seg.index: seg.mean(seg.idle_ma) for seg in measured}
    if len(idle) >= 3:
        typical = statistics.median(idle.values())
        for k, value in idle.items():
            if value > 2.0 * typical + 50.0:
                notes.append(
                    f"segment {k}: its servos draw {value:.0f} mA each standing still in free "
                    f"air where the other segments' draw about {typical:.0f} mA (fighting each "
                    "other? check their offsets and signs)"
                )
    walls = [seg.contact_deg for seg in measured if seg.contact_deg is not None]
    if walls:
        wall = statistics.median(walls)
        for seg in measured:
            if seg.contact_deg is None and wall < limit_deg - NO_WALL_MARGIN_DEG:
                notes.append(
                    f"segment {seg.index}: found no wall while the others met it at about "
                    f"{wall:.0f} deg: a wider section there, or a broken link (`wormctl selftest`)"
                )
    return notes


def _slope(curve: Sequence[tuple[float, float]]) -> float | None:
    """Least-squares slope through zero of a curve's points (None without points)."""
    if not curve:
        return None
    sxx = sum(d * d for d, _ in curve)
    return max(sum(d * load for d, load in curve) / sxx, 0.0)


def _updated_profile(
    profile: Profile,
    smap: ServoMap,
    measured: Sequence[SegmentPress],
    grip_fraction: float,
    notes: Sequence[str],
    line: LineInfo,
) -> Profile:
    by_segment = {seg.index: seg for seg in measured}
    servos: list[ServoProfile] = []
    for servo in profile.servos:
        seg = by_segment.get(smap.segment_of(servo.servo_id))
        if seg is None:
            servos.append(servo)
            continue
        sid = servo.servo_id
        curve = tuple((round(d, 3), round(load, 1)) for d, load in seg.curve.get(sid, []))
        servos.append(
            dataclasses.replace(
                servo,
                idle_ma=_r(seg.idle_ma[sid]),
                moving_ma=_r(seg.moving_ma[sid]),
                hold_ma=_r(seg.hold_ma.get(sid)),
                contact_deg=_r(seg.contact_by_servo_deg.get(sid), 2),
                press_ma_per_deg=_r(_slope(curve), 2),
                press_curve=curve,
            )
        )
    # the grip span (hold - moving) of each segment that met the wall, for those that did not
    spans: dict[int, float] = {}
    for seg in measured:
        if seg.hold_ma:
            spans[seg.index] = seg.mean(seg.hold_ma) - seg.mean(seg.moving_ma)
    for old in profile.segments:
        if old.index not in by_segment and old.contact_deg is not None:
            band = old.grip_threshold_ma - old.release_ma
            spans.setdefault(old.index, band / (GRIP_SENSE_FRACTION - RELEASE_FRACTION))
    positive = [v for v in spans.values() if v > 0.0]
    fallback = statistics.median(positive) if positive else None
    extra_notes = list(notes)
    datasheet: list[int] = []  # segments whose threshold comes from the datasheet's stall
    segments: list[SegmentProfile] = []
    for k in range(smap.n_segments):
        seg = by_segment.get(k)
        if seg is None:
            segments.append(profile.segments[k])
            continue
        moving = seg.mean(seg.moving_ma)
        span = spans.get(k)
        if span is None or span <= 0.0:
            if fallback is not None:
                span = fallback
            else:
                span = grip_fraction * profile.stall_current_ma - moving
                datasheet.append(k)
            if seg.hold_ma and span is not None:
                extra_notes.append(
                    f"segment {k}: its press draws no more than it does moving: its grip cannot "
                    "be felt by current (threshold from the other segments)"
                )
        if 0.0 < span < NARROW_GRIP_MA and seg.hold_ma:
            extra_notes.append(
                f"segment {k}: its grip draws only {span:.0f} mA more than it does moving: "
                "little margin to tell a grip by current (servos fighting each other?)"
            )
        threshold, release = grip_levels_ma(moving, moving + max(span, 1.0))
        segments.append(
            SegmentProfile(
                k,
                _r(seg.contact_deg, 2),
                round(threshold, 1),
                round(release, 1),
                _r(seg.hold_depth_deg, 3),
            )
        )
    if datasheet:
        extra_notes.append(
            f"segments {', '.join(map(str, datasheet))}: no press was measured on this robot: "
            "their grip threshold comes from the datasheet's stall current (calibrate press "
            "again where the robot meets a wall)"
        )
    return dataclasses.replace(
        profile,
        created_at=now_iso(),
        line=line,
        servos=tuple(servos),
        segments=tuple(segments),
        grip_fraction=grip_fraction,
        press_calibrated=True,
        notes=_merged_notes(profile.notes, extra_notes, [seg.index for seg in measured]),
    )


def _merged_notes(
    old: Sequence[str], new: Sequence[str], remeasured: Sequence[int]
) -> tuple[str, ...]:
    """The zero calibration's notes, the old press notes of segments not measured again, and
    the new ones (each note of the press calibration starts by naming its segment or servo)."""
    press_old = [n for n in old if n.startswith(PRESS_NOTE)]
    kept = [n for n in old if not n.startswith(PRESS_NOTE)]
    redone = {f"segment {k}" for k in remeasured}
    kept += [n for n in press_old if not any(r in n for r in redone)]
    return tuple(dict.fromkeys([*kept, *(f"{PRESS_NOTE}{n}" for n in new)]))
