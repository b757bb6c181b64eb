"""Presses bounded by current: how deep a gripping segment presses, and the guard against stall.

A segment grips by pressing its retentive portion on the wall; the press costs current, and a
servo held at its stall current heats up within minutes. How much current a degree of press
depth costs differs from robot to robot (the servos' stiffness varied 0.4x to 2.5x of the model
on the emulators of issue 14), so a press is bounded by current, not by angle:

* **The grip current.** A press goes no further than the depth at which its segment's servos
  draw, on average, the grip current: ``grip_fraction`` of the datasheet's stall current (the
  profile's ``grip_fraction``, what its grip thresholds were measured at; without a profile the
  ``grip.current_fraction_of_stall`` config key). With a press-calibrated profile that depth is
  known beforehand per segment (:meth:`Profile.grip_depth_deg
  <controller.robot.profile.Profile.grip_depth_deg>`, the *cap*); without one it is found by
  measurement: a settled press whose mean current exceeds the grip current backs off toward the
  contact, to the depth the current says (``depth x grip / measured``, which lands at the grip
  current or a little beyond it, never short: the servos' idle current, and a reading that
  saturates at stall, both make the estimate deep), and that depth becomes the segment's cap for
  the steps after. A cap that binds while the current stays well below the grip current (a
  softer wall, a warmer servo) grows back, never beyond the profile's.
* **The gait's relative depths.** A gait presses some segments deeper than others (the
  two-motion gait presses one end at 100 deg, the other at 80): which end anchors depends on it.
  So the presses of one step are scaled by one factor, the largest at which none exceeds its
  segment's cap: their ratios are kept exactly. No press is made lighter than its segment's
  *floor*, the depth at which its mean current reaches its grip threshold (a lighter press would
  read as letting go); the profile's curve gives it, and without a profile it is estimated from
  the cap (``cap x threshold / grip current``, deep for the same reasons).
* **The approach.** A segment driven out toward a gripping angle is driven no further than the
  wall it expects (where it last met the wall, else the profile's contact, else the nominal
  wall's) plus its cap; it then searches outward with its goal at most a cap ahead of its
  angle. So it touches the wall at the grip current, not at the stall current it would draw
  with its goal far beyond the wall until the grip sensor confirms the touch.
* **A hold at stall.** Any servo of a segment pressing outward (in a step, or held between
  steps) at or above ``AT_STALL_FRACTION`` of the stall current for ``AT_STALL_CYCLES`` cycles
  in a row: the press backs off (``x grip / current``, at least ``1 - MAX_BACK_OFF_FACTOR``),
  and again each time it has settled while that servo still draws the grip current or more.
  One :class:`PressEvent` per such spell says which servo, what it drew and what was done; the
  runtime logs it and ``status`` shows the spells under way.

Everything here is pure: times, angles and currents in, goals out.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

from controller.robot.profile import Profile

__all__ = [
    "AT_STALL_CYCLES",
    "AT_STALL_FRACTION",
    "PressEvent",
    "PressLimits",
    "PressRegulator",
]

#: A servo drawing this fraction of the stall current or more is holding at stall ...
AT_STALL_FRACTION: Final = 0.9
#: ... once it has for this many cycles in a row (a touch at speed lasts a cycle or two).
AT_STALL_CYCLES: Final = 3
#: A press is judged by its current once its goal and angle have stood still this many cycles
#: (a goal written in one cycle shows in the currents read two cycles later).
SETTLE_CYCLES: Final = 2
#: A settled press backs off when its mean current exceeds the grip current by this fraction
#: (the readings' noise must not whittle a calibrated press away).
OVER_TOLERANCE: Final = 0.05
#: A binding cap grows back when the press's mean current is below this fraction of the grip
#: current ...
UNDER_FRACTION: Final = 0.9
#: ... by at most this factor at a time.
MAX_GROWTH: Final = 1.25
#: A back-off keeps at most this fraction of the press (at least this much of it goes) ...
MAX_BACK_OFF_FACTOR: Final = 0.8
#: ... and at least this fraction.
MIN_BACK_OFF_FACTOR: Final = 0.1
#: A press shallower than this (segment degrees) is no press: nothing to bound.
_NO_PRESS_DEG: Final = 0.05
#: Goal and angle changes below these (deg) leave a press settled.
_STILL_GOAL_DEG: Final = 0.2
_STILL_ANGLE_DEG: Final = 0.5


@dataclass(frozen=True)
class PressLimits:
    """What bounds the presses of a robot (see the module docstring).

    Per segment (tail first): ``depth_cap_deg``, the press depth past the contact at which its
    servos draw the grip current (inf: not known, found by measurement); ``floor_deg``, the
    depth at which they draw its grip threshold (nan: estimated from the cap by
    ``floor_ratio``); ``contact_deg``, where it met the wall when calibrated (None: unknown).
    """

    servo_ids: tuple[tuple[int, ...], ...]
    grip_current_ma: float
    stall_current_ma: float
    depth_cap_deg: tuple[float, ...]
    floor_deg: tuple[float, ...]
    floor_ratio: tuple[float, ...]
    contact_deg: tuple[float | None, ...]
    source: Literal["profile", "measured"]

    def __post_init__(self) -> None:
        n = len(self.servo_ids)
        for name in ("depth_cap_deg", "floor_deg", "floor_ratio", "contact_deg"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} needs one value per segment ({n})")
        if not 0.0 < self.grip_current_ma <= self.stall_current_ma:
            raise ValueError(
                f"the grip current ({self.grip_current_ma:g} mA) must be above 0 and at most "
                f"the stall current ({self.stall_current_ma:g} mA)"
            )

    @property
    def n_segments(self) -> int:
        return len(self.servo_ids)

    @classmethod
    def measured(
        cls,
        servo_ids: Sequence[Sequence[int]],
        stall_current_ma: float,
        grip_fraction: float,
        grip_threshold_ma: float | Sequence[float],
    ) -> PressLimits:
        """Without a profile: the grip current is ``grip_fraction`` of the datasheet's stall
        current; every depth is found by measurement; ``grip_threshold_ma`` (the grip sensors',
        one or per segment) sets the floor."""
        if not 0.0 < grip_fraction <= 1.0:
            raise ValueError(f"the grip fraction must lie in (0, 1], got {grip_fraction:g}")
        ids = tuple(tuple(int(sid) for sid in group) for group in servo_ids)
        n = len(ids)
        thresholds = (
            [float(grip_threshold_ma)] * n
            if isinstance(grip_threshold_ma, int | float)
            else [float(t) for t in grip_threshold_ma]
        )
        grip = grip_fraction * stall_current_ma
        return cls(
            servo_ids=ids,
            grip_current_ma=grip,
            stall_current_ma=float(stall_current_ma),
            depth_cap_deg=(math.inf,) * n,
            floor_deg=(math.nan,) * n,
            floor_ratio=tuple(min(t / grip, 1.0) for t in thresholds),
            contact_deg=(None,) * n,
            source="measured",
        )

    @classmethod
    def from_profile(cls, profile: Profile, servo_ids: Sequence[Sequence[int]]) -> PressLimits:
        """From a press-calibrated profile (ProfileError without a press calibration): per
        segment the depth of the grip current and of its grip threshold on its servos' curves,
        and where it met the wall."""
        ids = tuple(tuple(int(sid) for sid in group) for group in servo_ids)
        grip = profile.grip_current_ma
        caps: list[float] = []
        floors: list[float] = []
        ratios: list[float] = []
        contacts: list[float | None] = []
        for k, group in enumerate(ids):
            cap = profile.grip_depth_deg(k, group)
            threshold = profile.grip_threshold_ma(k)
            ratio = min(threshold / grip, 1.0)
            caps.append(math.inf if cap is None else cap)
            floor = _depth_of_current(profile, group, threshold)
            floors.append(math.nan if floor is None else min(floor, caps[-1]))
            ratios.append(ratio)
            contacts.append(profile.contact_deg(k))
        return cls(
            servo_ids=ids,
            grip_current_ma=grip,
            stall_current_ma=profile.stall_current_ma,
            depth_cap_deg=tuple(caps),
            floor_deg=tuple(floors),
            floor_ratio=tuple(ratios),
            contact_deg=tuple(contacts),
            source="profile",
        )


def _depth_of_current(
    profile: Profile, servo_ids: Sequence[int], current_ma: float
) -> float | None:
    """The press depth at which the mean expected current of ``servo_ids`` reaches
    ``current_ma`` (0 if it draws that at the contact already); None without a curve or if no
    press reaches it."""

    def mean_ma(depth: float) -> float | None:
        values = [profile.expected_current_ma(sid, depth) for sid in servo_ids]
        known = [v for v in values if v is not None]
        return sum(known) / len(known) if known else None

    at_contact = mean_ma(0.0)
    top = mean_ma(180.0)
    if at_contact is None or top is None or top < current_ma:
        return None
    if at_contact >= current_ma:
        return 0.0
    low, high = 0.0, 180.0
    for _ in range(40):
        mid = (low + high) / 2.0
        value = mean_ma(mid)
        if value is not None and value >= current_ma:
            high = mid
        else:
            low = mid
    return high


@dataclass(frozen=True)
class PressEvent:
    """A hold at stall found and backed off: the first back-off of a spell."""

    segment: int
    servo: int
    current_ma: float
    stall_current_ma: float
    cycles: int  # cycles at stall before the back-off
    press_deg: float  # how far the goal lay beyond the wall (or the angle), before ...
    backed_off_to_deg: float  # ... and after
    at_s: float  # the executor's time

    def as_dict(self, started_s: float = 0.0) -> dict[str, Any]:
        """JSON-able, with ``at_s`` counted from ``started_s`` (the daemon's start)."""
        return {
            "segment": self.segment,
            "servo": self.servo,
            "current_ma": round(self.current_ma),
            "stall_current_ma": round(self.stall_current_ma),
            "cycles": self.cycles,
            "press_deg": round(self.press_deg, 2),
            "backed_off_to_deg": round(self.backed_off_to_deg, 2),
            "at_s": round(self.at_s - started_s, 3),
            "done": (
                f"press backed off from {self.press_deg:.1f} to {self.backed_off_to_deg:.1f} deg "
                "past the wall, and on until the servo draws less than the grip current"
            ),
        }


@dataclass
class _Spell:
    slot: int
    servo: int
    since_s: float
    peak_ma: float
    back_offs: int = 1


@dataclass
class _SegmentPress:
    """One segment's regulation state, kept from step to step."""

    own_cap_deg: float  # the profile's, or learned from its own presses (inf: not yet)
    last_contact_deg: float = math.nan
    at_stall: list[int] = field(default_factory=list)  # per servo slot, cycles in a row
    settled: int = 0
    last_goal_deg: float = math.nan
    last_angle_deg: float = math.nan
    spell: _Spell | None = None


class PressRegulator:
    """The presses of every segment bounded by their limits and measured currents."""

    def __init__(self, limits: PressLimits) -> None:
        self.limits = limits
        self._segments = [
            _SegmentPress(cap, at_stall=[0] * len(ids))
            for cap, ids in zip(limits.depth_cap_deg, limits.servo_ids, strict=True)
        ]
        self._events: list[PressEvent] = []
        self.stall_spells = 0
        self.backed_off = 0
        self.last_event: PressEvent | None = None

    # ------------------------------------------------------------------------- depths

    def cap_deg(self, k: int) -> float:
        """Segment ``k``'s press depth at the grip current as now known: its own (the profile's,
        or learned from its presses), else the median of the other segments' (the servos of a
        robot are alike; a segment that grips only briefly in each step may never settle a
        press of its own), else inf."""
        own = self._segments[k].own_cap_deg
        if math.isfinite(own):
            return own
        others = [s.own_cap_deg for s in self._segments if math.isfinite(s.own_cap_deg)]
        return statistics.median(others) if others else math.inf

    def floor_deg(self, k: int) -> float:
        """The lightest press of segment ``k`` that still reads as a grip (0: not known)."""
        floor = self.limits.floor_deg[k]
        cap = self.cap_deg(k)
        if math.isnan(floor):
            floor = cap * self.limits.floor_ratio[k] if math.isfinite(cap) else 0.0
        return min(floor, cap)

    def depths(self, wanted_deg: Mapping[int, float]) -> dict[int, float]:
        """The press depths of one step's gripping segments (``wanted_deg``: the gait's): all
        scaled by the largest common factor at which none exceeds its cap, none below its floor
        nor above its cap."""
        scale = 1.0
        for k, depth in wanted_deg.items():
            cap = self.cap_deg(k)
            if depth > cap:
                scale = min(scale, cap / depth)
        return {
            k: min(max(depth * scale, self.floor_deg(k)), self.cap_deg(k))
            for k, depth in wanted_deg.items()
        }

    def expected_contact_deg(self, k: int, nominal_deg: float) -> float:
        """Where segment ``k`` expects the wall: where it last met it, else the profile's
        contact, else ``nominal_deg``."""
        last = self._segments[k].last_contact_deg
        if not math.isnan(last):
            return last
        calibrated = self.limits.contact_deg[k]
        return nominal_deg if calibrated is None else calibrated

    def approach_goal_deg(
        self, k: int, target_deg: float, angle_deg: float, nominal_deg: float
    ) -> float:
        """The goal of segment ``k`` driven out toward ``target_deg`` (a gripping angle): no
        further than the wall it expects plus its cap (never short of where it stands)."""
        cap = self.cap_deg(k)
        if not math.isfinite(cap):
            return target_deg
        bound = self.expected_contact_deg(k, nominal_deg) + cap
        if not math.isnan(angle_deg):
            bound = max(bound, angle_deg)
        return min(target_deg, bound)

    def search_lead_deg(self, k: int) -> float:
        """How far a searching segment's goal may lead its angle: its cap."""
        return self.cap_deg(k)

    def found_wall(self, k: int, contact_deg: float) -> None:
        """Segment ``k`` met the wall at ``contact_deg`` (its next approach expects it there)."""
        self._segments[k].last_contact_deg = contact_deg

    # ------------------------------------------------------------------------- measurements

    def bound(
        self,
        k: int,
        now_s: float,
        angle_deg: float,
        goal_deg: float,
        base_deg: float,
        currents_ma: Sequence[float],
        *,
        gripped: bool,
    ) -> float:
        """This cycle's goal of segment ``k`` bounded by its servos' ``currents_ma`` (nan: not
        read this cycle): ``base_deg`` is where its press starts (the contact while it grips,
        else its angle); ``gripped``: it presses on the wall as a grip (the grip current
        bounds it, and its cap learns), else only the stall guard acts."""
        state = self._segments[k]
        steady = (
            abs(goal_deg - state.last_goal_deg) < _STILL_GOAL_DEG
            and abs(angle_deg - state.last_angle_deg) < _STILL_ANGLE_DEG
        )
        state.settled = state.settled + 1 if steady else 0
        if goal_deg < state.last_goal_deg - _STILL_GOAL_DEG:
            # a lighter press is on its way: the next two readings are the deeper one's
            state.at_stall = [0] * len(state.at_stall)
        state.last_angle_deg = angle_deg
        goal = self._bounded(k, state, now_s, goal_deg, base_deg, currents_ma, gripped)
        state.last_goal_deg = goal
        return goal

    def _bounded(
        self,
        k: int,
        state: _SegmentPress,
        now_s: float,
        goal_deg: float,
        base_deg: float,
        currents_ma: Sequence[float],
        gripped: bool,
    ) -> float:
        limits = self.limits
        press = goal_deg - base_deg
        if press <= _NO_PRESS_DEG or math.isnan(press):
            state.at_stall = [0] * len(state.at_stall)
            state.spell = None  # released: a spell ends with its press
            return goal_deg
        grip = limits.grip_current_ma
        stall_at = AT_STALL_FRACTION * limits.stall_current_ma
        for slot, current in enumerate(currents_ma):
            if math.isnan(current):
                continue  # not read: the count stands
            state.at_stall[slot] = state.at_stall[slot] + 1 if current >= stall_at else 0
        hot = [slot for slot, n in enumerate(state.at_stall) if n >= AT_STALL_CYCLES]
        if hot:
            slot = max(hot, key=lambda i: currents_ma[i] if not math.isnan(currents_ma[i]) else 0)
            current = currents_ma[slot]
            cycles = state.at_stall[slot]
            new_press = press * _factor(grip, current, MAX_BACK_OFF_FACTOR)
            state.at_stall = [0] * len(state.at_stall)  # its effect shows in two cycles
            servo = limits.servo_ids[k][slot]
            if state.spell is None:
                state.spell = _Spell(slot, servo, now_s, current)
                self.stall_spells += 1
                event = PressEvent(
                    k, servo, current, limits.stall_current_ma, cycles, press, new_press, now_s
                )
                self._events.append(event)
                self.last_event = event
            else:
                state.spell.back_offs += 1
                state.spell.peak_ma = max(state.spell.peak_ma, current)
            return self._back_off(state, base_deg, new_press, gripped)
        spell = state.spell
        if spell is not None and state.settled >= SETTLE_CYCLES:
            current = currents_ma[spell.slot]
            if math.isnan(current):
                return goal_deg
            if current >= grip:
                spell.back_offs += 1
                return self._back_off(
                    state, base_deg, press * _factor(grip, current, MAX_BACK_OFF_FACTOR), gripped
                )
            state.spell = None  # below the grip current: the spell is over
        if not gripped or state.settled < SETTLE_CYCLES:
            return goal_deg
        known = [c for c in currents_ma if not math.isnan(c)]
        if not known:
            return goal_deg
        mean = statistics.fmean(known)
        if mean > grip * (1.0 + OVER_TOLERANCE):
            return self._back_off(state, base_deg, press * _factor(grip, mean, 1.0), gripped)
        cap = self.cap_deg(k)
        if mean < UNDER_FRACTION * grip and press >= cap - _NO_PRESS_DEG:
            grown = press * min(grip / max(mean, 1.0), MAX_GROWTH)
            state.own_cap_deg = min(max(cap, grown), limits.depth_cap_deg[k])
        return goal_deg

    def _back_off(
        self, state: _SegmentPress, base_deg: float, press_deg: float, gripped: bool
    ) -> float:
        """The goal for a press of ``press_deg``; a grip's teaches the segment its cap (the
        currents behind it are its press's own: the mean is judged only once settled, and a
        lighter goal restarts the count of cycles at stall)."""
        self.backed_off += 1
        if gripped:
            state.own_cap_deg = min(state.own_cap_deg, press_deg)
        state.settled = 0
        return base_deg + press_deg

    # ------------------------------------------------------------------------- reports

    def take_events(self) -> list[PressEvent]:
        """The holds at stall found since the last call (one per spell), oldest first."""
        events, self._events = self._events, []
        return events

    def as_dict(self, started_s: float = 0.0) -> dict[str, Any]:
        """For ``status``: the grip current, each segment's cap, the spells under way, counts."""
        return {
            "grip_current_ma": round(self.limits.grip_current_ma),
            "source": self.limits.source,
            "depth_cap_deg": [
                round(cap, 2) if math.isfinite(cap) else None
                for cap in (self.cap_deg(k) for k in range(len(self._segments)))
            ],
            "at_stall": [
                {
                    "segment": k,
                    "servo": s.spell.servo,
                    "peak_ma": round(s.spell.peak_ma),
                    "since_s": round(s.spell.since_s - started_s, 3),
                    "back_offs": s.spell.back_offs,
                }
                for k, s in enumerate(self._segments)
                if s.spell is not None
            ],
            "stall_spells": self.stall_spells,
            "backed_off": self.backed_off,
            "last_at_stall": None
            if self.last_event is None
            else self.last_event.as_dict(started_s),
        }


def _factor(grip_ma: float, current_ma: float, most: float) -> float:
    """What a back-off keeps of a press drawing ``current_ma``: grip / current, at least
    MIN_BACK_OFF_FACTOR and at most ``most``."""
    if not current_ma > 0.0:
        return most
    return min(max(grip_ma / current_ma, MIN_BACK_OFF_FACTOR), most)
