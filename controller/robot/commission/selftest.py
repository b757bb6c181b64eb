"""The self-test: every segment contracts, expands to the wall, grips and lets go, judged against
the profile.

``wormctl selftest``, one segment at a time (the others are left as they are), at a reduced
max torque: what the segment's calibrated hold needs (its servos' hold current as a fraction of
stall) with the press calibration's margin, and never more than the press calibration's (where
a wall is near the limit, or the servos are soft, the hold is light: at the press calibration's
torque a servo at 30 % could give all of it). A healthy servo gives the hold with a third to
spare; a servo that lost more than that shows below its siblings, and one below 0.4 of its
torque (``weak_ratio`` over the margin) fails:

1. torque on without a jump; the segment is driven at full speed to a free angle well inside the
   wall and held: its angle must follow the goal (within ``follow_tol_deg``), each servo's
   implied angle must agree with its siblings' (within ``sibling_tol_deg``: a stuck servo, a
   wrong offset), and standing still no servo may draw much more than its idle current in the
   profile (servos fighting each other);
2. *contract*: to ``contract_deg`` at full speed, held: it follows, the siblings agree;
3. *expand to the wall*: at full speed to ``approach_deg`` inside the profile's contact, then
   at ``search_rate_deg_per_s`` to the profile's hold depth past the contact, held: it must
   stop near the contact (``contact_tol_deg``: not past it, a broken link; not well short of it,
   an obstacle or a stuck servo), and the *grip must be felt*: the segment's mean current above
   the profile's grip threshold for ``confirm_cycles`` cycles, as the gait's grip sensor would
   see it; each servo's load (above its idle) at least ``weak_ratio`` of what the profile's curve
   expects at that depth (a weak servo). A segment the profile says has no wall within reach is
   opened to the mechanical limit instead and must get there without load (noted: its grip
   cannot be tested here);
4. *release*: back to ``contract_deg`` at full speed: the mean current must fall below the
   profile's release current within ``release_s`` (the grip lets go) and the angle follow.

Then back to where it started, torque and max torque as they were. The report
(:class:`SelftestReport`) has pass or fail per segment with the reasons, what was measured, and
``as_dict`` (JSON) and ``text`` (the table a person reads). A segment whose servo stops answering
fails with that reason; the others are still tested.
"""

from __future__ import annotations

import asyncio
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Final

import structlog

from controller.bus.bus import Bus
from controller.robot.commission import CommissioningError, Progress, Sleep
from controller.robot.commission.calibrate import press_torque_pct
from controller.robot.commission.drive import CycleReading, Driver, limited_torque, torque_on
from controller.robot.profile import Profile, ProfileError
from controller.robot.segments import ServoMap

__all__ = ["SegmentCheck", "SelftestReport", "selftest"]

log = structlog.get_logger(__name__)

#: A servo standing still in free air may draw this much more than its profile's idle current.
STILL_MARGIN_MA: Final = 150.0
#: A free angle this far inside the profile's contact (degrees), and at most FREE_MAX_DEG.
FREE_INSIDE_DEG: Final = 15.0
FREE_MAX_DEG: Final = 40.0
#: A press whose load is below this fraction of what the profile expects is no press at all.
UNLOADED_FRACTION: Final = 0.25
#: An expansion stopped this far (at least) past the profile's contact went through the wall.
PAST_MIN_DEG: Final = 1.5


@dataclass
class SegmentCheck:
    """One segment's self-test: passed or not, why, and what was measured."""

    index: int
    reasons: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    stopped_deg: float | None = None  # where the expansion stopped
    contact_deg: float | None = None  # the profile's
    felt_at_deg: float | None = None  # the angle at which the grip was felt
    grip_ma: float | None = None  # the mean current held at the wall
    threshold_ma: float | None = None
    released_ma: float | None = None  # the mean current after letting go
    release_ma: float | None = None
    max_torque_pct: int | None = None  # what it was tested at
    duration_s: float = 0.0

    @property
    def passed(self) -> bool:
        return not self.reasons

    def as_dict(self) -> dict[str, Any]:
        def num(value: float | None, digits: int = 1) -> float | None:
            return None if value is None else round(value, digits)

        return {
            "segment": self.index,
            "passed": self.passed,
            "reasons": list(self.reasons),
            "notes": list(self.notes),
            "contact_deg": num(self.contact_deg),
            "stopped_deg": num(self.stopped_deg),
            "felt_at_deg": num(self.felt_at_deg),
            "grip_ma": num(self.grip_ma, 0),
            "threshold_ma": num(self.threshold_ma, 0),
            "released_ma": num(self.released_ma, 0),
            "release_ma": num(self.release_ma, 0),
            "max_torque_pct": self.max_torque_pct,
            "duration_s": round(self.duration_s, 2),
        }


@dataclass(frozen=True)
class SelftestReport:
    """Pass or fail per segment, with the reasons."""

    segments: tuple[SegmentCheck, ...]
    duration_s: float  # procedure time (cycles x period)
    max_torque_pct: int

    @property
    def passed(self) -> bool:
        return all(s.passed for s in self.segments)

    @property
    def failed(self) -> list[int]:
        return [s.index for s in self.segments if not s.passed]

    def as_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "failed": self.failed,
            "segments": [s.as_dict() for s in self.segments],
            "duration_s": round(self.duration_s, 2),
            "max_torque_pct": self.max_torque_pct,
        }

    def text(self) -> str:
        def num(value: float | None, digits: int = 0) -> str:
            return "-" if value is None else f"{value:.{digits}f}"

        lines = [
            "segment  result  contact deg  stopped deg  grip mA  above mA  released mA  below mA"
        ]
        for s in self.segments:
            contact = "no wall" if s.contact_deg is None else f"{s.contact_deg:.1f}"
            lines.append(
                f"{s.index:>7}  {'pass' if s.passed else 'FAIL':>6}  {contact:>11}  "
                f"{num(s.stopped_deg, 1):>11}  {num(s.grip_ma):>7}  {num(s.threshold_ma):>8}  "
                f"{num(s.released_ma):>11}  {num(s.release_ma):>8}"
            )
        for s in self.segments:
            for reason in s.reasons:
                lines.append(f"segment {s.index} FAIL: {reason}")
            for note in s.notes:
                lines.append(f"segment {s.index} note: {note}")
        verdict = (
            "passed" if self.passed else f"FAILED (segments {', '.join(map(str, self.failed))})"
        )
        lines.append(f"selftest {verdict} in {self.duration_s:.1f} s")
        return "\n".join(lines)


@dataclass(frozen=True)
class _Settings:
    contract_deg: float
    limit_deg: float
    approach_deg: float
    search_rate_deg_per_s: float
    follow_tol_deg: float
    sibling_tol_deg: float
    contact_tol_deg: float
    weak_ratio: float
    confirm_cycles: int
    hold_s: float
    release_s: float
    max_torque_pct: int


def segment_torque_pct(profile: Profile, servo_ids: Sequence[int], most_pct: int) -> int:
    """The max torque (%) segment ``servo_ids`` is self-tested at: its calibrated hold current
    as a fraction of stall, with the press calibration's margin, at most ``most_pct`` (a
    segment without a hold measured: ``most_pct``)."""
    holds = [h for sid in servo_ids if (h := profile.servo(sid).hold_ma) is not None]
    if not holds or profile.stall_current_ma <= 0.0:
        return most_pct
    return min(most_pct, press_torque_pct(max(holds) / profile.stall_current_ma))


async def selftest(
    bus: Bus,
    servo_map: ServoMap,
    profile: Profile,
    *,
    period_s: float = 0.02,
    segments: Sequence[int] | None = None,
    max_torque_pct: float | None = None,
    contract_deg: float = 5.0,
    approach_deg: float = 8.0,
    search_rate_deg_per_s: float = 60.0,
    follow_tol_deg: float = 3.0,
    sibling_tol_deg: float = 4.0,
    contact_tol_deg: float = 6.0,
    weak_ratio: float = 0.6,
    confirm_cycles: int = 2,
    hold_s: float = 0.3,
    release_s: float = 0.2,
    progress: Progress | None = None,
    sleep: Sleep = asyncio.sleep,
) -> SelftestReport:
    """Test ``segments`` (default all) against ``profile`` (see the module docstring).

    ``servo_map``: the config's servos and limits (the profile's signs and offsets are used; it
    must be zero and press calibrated, of this robot: ProfileError otherwise). ``max_torque_pct``:
    every segment's (default: each segment's own, :func:`segment_torque_pct`, at most the press
    calibration's, :func:`~.calibrate.press_torque_pct`)."""
    smap = profile.servo_map(servo_map)
    if not profile.press_calibrated:
        raise ProfileError("the profile has no press calibration: run `wormctl calibrate press`")
    chosen = list(range(smap.n_segments)) if segments is None else sorted(set(segments))
    for k in chosen:
        if not 0 <= k < smap.n_segments:
            raise ValueError(f"no segment {k} (the robot has {smap.n_segments})")
    pct = (
        press_torque_pct(profile.grip_fraction) if max_torque_pct is None else round(max_torque_pct)
    )
    low, high = smap.limits_deg
    settings = _Settings(
        contract_deg=min(max(contract_deg, low), high),
        limit_deg=high,
        approach_deg=approach_deg,
        search_rate_deg_per_s=search_rate_deg_per_s,
        follow_tol_deg=follow_tol_deg,
        sibling_tol_deg=sibling_tol_deg,
        contact_tol_deg=contact_tol_deg,
        weak_ratio=weak_ratio,
        confirm_cycles=confirm_cycles,
        hold_s=hold_s,
        release_s=release_s,
        max_torque_pct=pct,
    )
    driver = Driver(bus, smap, period_s=period_s, sleep=sleep, progress=progress)
    checks: list[SegmentCheck] = []
    for i, k in enumerate(chosen):
        driver.progress(
            i / len(chosen), f"segment {k}: contract, expand to the wall, grip, release"
        )
        check = SegmentCheck(k, contact_deg=profile.contact_deg(k))
        began = driver.now_s
        check.max_torque_pct = (
            pct if max_torque_pct is not None else segment_torque_pct(profile, smap.ids[k], pct)
        )
        try:
            await _test_segment(
                driver, profile, k, replace(settings, max_torque_pct=check.max_torque_pct), check
            )
        except CommissioningError as exc:
            check.reasons.append(str(exc))
            log.warning("selftest_segment_aborted", segment=k, error=str(exc))
        check.duration_s = driver.now_s - began
        checks.append(check)
    driver.progress(1.0, "selftest done")
    return SelftestReport(tuple(checks), driver.now_s, pct)


def _follows(
    driver: Driver, k: int, reading: CycleReading, goal: float, s: _Settings, what: str
) -> list[str]:
    """Reasons the segment did not follow ``goal`` or its servos disagree (empty: fine)."""
    reasons: list[str] = []
    ids = driver.servo_map.ids[k]
    implied = {sid: driver.implied_deg(sid, reading) for sid in ids}
    angle = sum(implied.values()) / len(implied)
    for sid, value in implied.items():
        others = statistics.median(v for o, v in implied.items() if o != sid)
        if abs(value - others) > s.sibling_tol_deg:
            reasons.append(
                f"{what}: servo {sid} is at {value:.1f} deg of segment angle where its siblings "
                f"are at {others:.1f} deg (stuck, or its offset wrong?)"
            )
    if abs(angle - goal) > s.follow_tol_deg and not reasons:
        reasons.append(f"{what}: commanded to {goal:.1f} deg, it stays at {angle:.1f} deg")
    return reasons


async def _test_segment(
    driver: Driver, profile: Profile, k: int, s: _Settings, check: SegmentCheck
) -> None:
    smap = driver.servo_map
    ids = smap.ids[k]
    segment = profile.segment(k)
    check.threshold_ma = segment.grip_threshold_ma
    check.release_ma = segment.release_ma
    contact = segment.contact_deg
    async with limited_torque(driver.bus, ids, s.max_torque_pct):
        start = await torque_on(driver.bus, ids)
        initial = sum(smap.servo_angle_deg(sid, start[sid]) for sid in ids) / len(ids)
        # a free angle, well inside the wall
        free = min(
            FREE_MAX_DEG, (contact if contact is not None else s.limit_deg) - FREE_INSIDE_DEG
        )
        free = max(free, s.contract_deg + 10.0)
        held = await _jump_and_hold(driver, k, free, s.hold_s)
        moving_out = _follows(driver, k, held[-1], free, s, "moving out")
        check.reasons += moving_out
        for sid in ids if not moving_out else ():  # servos out of place draw current anyway
            idle = profile.servo(sid).idle_ma
            still = statistics.median(r.currents_ma[sid] for r in held[len(held) // 2 :])
            if idle is not None and still > idle + STILL_MARGIN_MA:
                check.reasons.append(
                    f"servo {sid} draws {still:.0f} mA standing still in free air where the "
                    f"profile has {idle:.0f} mA (fighting its siblings? its offset or sign?)"
                )
        # contract
        held = await _jump_and_hold(driver, k, s.contract_deg, s.hold_s)
        check.reasons += _follows(driver, k, held[-1], s.contract_deg, s, "contracting")
        # expand to the wall
        if contact is None:
            await _expand_no_wall(driver, k, s, check)
        else:
            await _expand_to_wall(driver, profile, k, contact, s, check)
        # release
        cycles = max(1, round(s.release_s / driver.period_s))
        after = await _jump_and_hold(driver, k, s.contract_deg, cycles * driver.period_s)
        check.released_ma = driver.mean_current_ma(k, after[-1])
        felt = contact is not None and check.felt_at_deg is not None
        if felt and check.released_ma >= segment.release_ma:
            check.reasons.append(
                f"the grip did not let go: {check.released_ma:.0f} mA "
                f"{s.release_s:g} s after contracting, the release current is "
                f"{segment.release_ma:.0f} mA"
            )
        rest = await driver.hold({k: s.contract_deg}, s.hold_s)
        check.reasons += _follows(driver, k, rest[-1], s.contract_deg, s, "letting go")
        await driver.ramp(k, s.contract_deg, initial, s.search_rate_deg_per_s)
        await driver.hold({k: initial}, 0.1)


async def _jump_and_hold(
    driver: Driver, k: int, goal: float, duration_s: float
) -> list[CycleReading]:
    readings = await driver.ramp(k, goal, goal, None)
    return readings + await driver.hold({k: goal}, duration_s)


async def _expand_no_wall(driver: Driver, k: int, s: _Settings, check: SegmentCheck) -> None:
    angle = driver.angle_deg(k)
    readings = await driver.ramp(k, angle, s.limit_deg, s.search_rate_deg_per_s)
    readings += await driver.hold({k: s.limit_deg}, s.hold_s)
    check.stopped_deg = driver.angle_deg(k, readings[-1])
    check.grip_ma = driver.mean_current_ma(k, readings[-1])
    check.notes.append(
        "the profile has no wall within its reach: opened to the limit, its grip not tested"
    )
    if check.stopped_deg < s.limit_deg - s.contact_tol_deg:
        check.notes.append(
            f"it stopped at {check.stopped_deg:.1f} deg, short of the limit at "
            f"{s.limit_deg:.0f} deg: a wall where the calibration found none? (calibrate press "
            "again where the robot is now)"
        )
    else:
        check.reasons += _follows(driver, k, readings[-1], s.limit_deg, s, "opening to the limit")


async def _expand_to_wall(
    driver: Driver, profile: Profile, k: int, contact: float, s: _Settings, check: SegmentCheck
) -> None:
    ids = driver.servo_map.ids[k]
    segment = profile.segment(k)
    depth = segment.hold_depth_deg if segment.hold_depth_deg is not None else s.approach_deg
    target = min(contact + depth, s.limit_deg)
    near = max(contact - s.approach_deg, s.contract_deg)
    await _jump_and_hold(driver, k, near, 2 * driver.period_s)
    readings = await driver.ramp(k, near, target, s.search_rate_deg_per_s)
    held = await driver.hold({k: target}, s.hold_s)
    over = 0
    for reading in readings + held:
        if driver.mean_current_ma(k, reading) > segment.grip_threshold_ma:
            over += 1
            if over >= s.confirm_cycles and check.felt_at_deg is None:
                check.felt_at_deg = driver.angle_deg(k, reading)
        else:
            over = 0
    last = held[-1]
    stopped = driver.angle_deg(k, last)
    check.stopped_deg = stopped
    tail = held[len(held) // 2 :]
    currents = {sid: statistics.median(r.currents_ma[sid] for r in tail) for sid in ids}
    check.grip_ma = sum(currents.values()) / len(currents)
    expected: dict[int, float] = {}
    loads: dict[int, float] = {}
    for sid in ids:
        servo = profile.servo(sid)
        load = profile.expected_load_ma(sid, target - contact, max_torque_pct=s.max_torque_pct)
        if load is not None and servo.idle_ma is not None:
            expected[sid] = load
            loads[sid] = currents[sid] - servo.idle_ma
    unloaded = bool(expected) and sum(loads.values()) < UNLOADED_FRACTION * sum(expected.values())
    # past the wall: by the contact tolerance, or by half the press when that is less
    past = max(PAST_MIN_DEG, min(s.contact_tol_deg, 0.5 * (target - contact)))
    if stopped > contact + past and (unloaded or not expected):
        check.reasons.append(
            f"opened to {stopped:.1f} deg, past the wall at {contact:.1f} deg, with "
            f"{check.grip_ma:.0f} mA: it cannot press (a broken link?)"
        )
        return
    if stopped < contact - s.contact_tol_deg:
        check.reasons.append(
            f"stopped at {stopped:.1f} deg, {contact - stopped:.1f} deg short of the wall the "
            f"profile has at {contact:.1f} deg (an obstacle, a stuck servo, or the robot moved: "
            "calibrate press again)"
        )
    if check.felt_at_deg is None:
        check.reasons.append(
            f"the grip was not felt: {check.grip_ma:.0f} mA pressing {target - contact:.1f} deg "
            f"past the wall, the grip threshold is {segment.grip_threshold_ma:.0f} mA"
        )
    if unloaded:
        check.reasons.append(
            f"its servos press with {sum(loads.values()) / len(loads):.0f} mA of load each where "
            f"the profile expects {sum(expected.values()) / len(expected):.0f} mA at "
            f"{target - contact:.1f} deg past the wall (a loose link? its power?)"
        )
        return
    for sid, load in loads.items():
        if load < s.weak_ratio * expected[sid]:
            check.reasons.append(
                f"servo {sid} presses with {load:.0f} mA of load where the profile expects "
                f"{expected[sid]:.0f} mA at {target - contact:.1f} deg past the wall (weak?)"
            )
