"""Walking a gait on the robot: one step at a time, gripping the wall by current.

A gait is a cycle of segment-angle vectors (tail first, degrees; ``wormcore.gaits.Gait``). A step
commands every segment toward its angle in the step. Two kinds of segment:

* A segment commanded to an angle at or beyond the nominal wall's contact angle is *gripping*:
  on the wall the gait was made for, it would press there. Where the wall is, the controller
  does not know (pipes narrow and widen), so it drives the segment toward the commanded angle
  and watches its current. When the current passes the grip threshold the wall has been found
  at the measured angle; the segment is then held pressing at ``contact + depth``, where
  ``depth`` is how far the gait's angle lies beyond the nominal wall's contact angle. A gait
  that presses the head at 80 deg and the tail at 100 deg on the nominal wall therefore presses
  them as differently on a narrower or a wider wall: that difference decides which end anchors
  (up to the mechanical limit: on a wall whose contact angle is near it, both press alike). A
  segment that reaches its angle without touching keeps opening at ``search_rate_deg_per_s``
  until its current says it touches, or until the mechanical limit (then it has *arrived*
  without a grip).
* Any other segment is simply driven to its angle and has arrived within ``tolerance_deg``; if
  its current shows it pressing on a wall on the way (a narrow section), it has arrived too.

The step ends when every segment has arrived or gripped, or after ``step_timeout_s`` (counted).

Presses are bounded by current once the executor has :class:`~controller.robot.press.PressLimits`
(:meth:`StepExecutor.limit_presses`; the runtime gives it the profile's, or without a profile the
measured bound): the step's press depths are scaled to the grip current (their ratios kept), a
segment approaches the wall it expects no deeper than that, and each cycle the servos' currents
(``update``'s ``currents_ma``) bound every press and back off a hold at stall (see
:mod:`controller.robot.press`); :meth:`StepExecutor.hold` does the same between steps. Without
limits the presses are the gait's, as they always were.

The executor is pure: it gets the time and the measurements, and returns goal angles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from controller.robot.press import PressEvent, PressLimits, PressRegulator
from wormcore.gaits import Gait, regressive_wave, two_motion_gait


class Phase(Enum):
    MOVING = "moving"  # driven toward the step's angle
    SEARCHING = "searching"  # at the angle, no wall yet: opening further
    GRIPPED = "gripped"  # pressing on the wall
    ARRIVED = "arrived"  # at the angle (or at the limit, or stopped by a wall)


@dataclass(frozen=True)
class StepSettings:
    """How steps are executed (the ``gait`` and ``grip`` config sections)."""

    nominal_contact_deg: float  # contact angle of the wall the gaits were made for
    max_angle_deg: float  # mechanical limit
    min_angle_deg: float = 0.0
    tolerance_deg: float = 2.0
    search_rate_deg_per_s: float = 120.0
    step_timeout_s: float = 2.0
    min_depth_deg: float = 4.0  # press at least this far beyond the contact
    stall_deg: float = 0.5  # a segment that moves less than this per cycle ...
    stall_cycles: int = 3  # ... for this many cycles has stopped (a wall, the limit, a fault)


@dataclass
class StepOutcome:
    """How the last finished step went."""

    index: int
    duration_s: float
    timed_out: bool
    gripped: tuple[bool, ...]


@dataclass
class _SegmentStep:
    target_deg: float
    goal_deg: float
    gripping_target: bool
    depth_deg: float
    phase: Phase = Phase.MOVING
    contact_deg: float = math.nan
    last_deg: float = math.nan
    still: int = 0


@dataclass
class StepExecutor:
    """Executes one step after another on the segments in ``active`` (others are left alone)."""

    settings: StepSettings
    n_segments: int
    active: tuple[int, ...] = ()
    _steps: list[_SegmentStep] = field(default_factory=list)
    _started_s: float = 0.0
    _last_s: float = 0.0
    done: bool = True
    timed_out: bool = False
    _press: PressRegulator | None = None

    def limit_presses(self, limits: PressLimits | None) -> None:
        """Bound the presses by ``limits`` from now on (None: the gait's presses, unbounded);
        what was learned under the previous limits (caps, walls, spells) is forgotten."""
        if limits is not None and limits.n_segments != self.n_segments:
            raise ValueError(
                f"press limits for {limits.n_segments} segments, the robot has {self.n_segments}"
            )
        self._press = None if limits is None else PressRegulator(limits)

    @property
    def press_limits(self) -> PressLimits | None:
        return None if self._press is None else self._press.limits

    def start(
        self,
        targets_deg: Sequence[float],
        now_s: float,
        angles_deg: Sequence[float],
        gripping: Sequence[bool],
    ) -> None:
        """Begin a step toward ``targets_deg`` from the measured ``angles_deg``."""
        s = self.settings
        if len(targets_deg) != self.n_segments:
            raise ValueError(f"a step needs {self.n_segments} angles, got {len(targets_deg)}")
        self._steps = []
        for wanted in targets_deg:
            target = min(max(float(wanted), s.min_angle_deg), s.max_angle_deg)
            grip_target = target >= s.nominal_contact_deg
            depth = max(target - s.nominal_contact_deg, s.min_depth_deg)
            self._steps.append(_SegmentStep(target, target, grip_target, depth))
        press = self._press
        if press is not None:  # the step's presses scaled to the grip current, ratios kept
            wanted_deg = {
                k: step.depth_deg
                for k, step in enumerate(self._steps)
                if step.gripping_target and k in self.active
            }
            for k, depth in press.depths(wanted_deg).items():
                step = self._steps[k]
                step.depth_deg = depth
                step.goal_deg = press.approach_goal_deg(
                    k, step.target_deg, angles_deg[k], s.nominal_contact_deg
                )
        for k, step in enumerate(self._steps):
            angle = angles_deg[k]
            if step.gripping_target and gripping[k] and not math.isnan(angle):
                # already on the wall: press to the new depth at once
                step.contact_deg = angle
                step.goal_deg = min(angle + step.depth_deg, s.max_angle_deg)
                step.phase = Phase.GRIPPED
        self._started_s = now_s
        self._last_s = now_s
        self.done = False
        self.timed_out = False

    def update(
        self,
        now_s: float,
        angles_deg: Sequence[float],
        gripping: Sequence[bool],
        currents_ma: Sequence[Sequence[float]] | None = None,
    ) -> list[float]:
        """Advance the step with this cycle's measurements; returns the goal angles.

        ``currents_ma``: per segment, its servos' currents read this cycle (in the order of the
        press limits' ``servo_ids``; nan: not read); with press limits they bound the presses.
        """
        s = self.settings
        dt = max(0.0, now_s - self._last_s)
        self._last_s = now_s
        press = self._press
        for k, step in enumerate(self._steps):
            if k not in self.active:
                continue
            angle = angles_deg[k]
            if math.isnan(angle):
                continue
            if not math.isnan(step.last_deg) and abs(angle - step.last_deg) < s.stall_deg:
                step.still += 1
            else:
                step.still = 0
            step.last_deg = angle
            stalled = step.still >= s.stall_cycles
            if step.gripping_target:
                if gripping[k]:
                    if (
                        step.phase is not Phase.GRIPPED
                        or angle < step.contact_deg - s.tolerance_deg
                    ):
                        step.contact_deg = angle  # found the wall (or it moved in)
                        if press is not None:
                            press.found_wall(k, angle)
                    step.goal_deg = min(step.contact_deg + step.depth_deg, s.max_angle_deg)
                    step.phase = Phase.GRIPPED
                elif step.phase is Phase.GRIPPED:
                    # lost the wall (it widened, or the segment slipped off): look again
                    step.phase = Phase.SEARCHING
                    step.goal_deg = max(step.goal_deg, angle)
                elif step.phase is Phase.MOVING and (
                    angle >= step.goal_deg - s.tolerance_deg or stalled
                ):
                    # there (at its angle, or where it expected the wall), or stopped short by
                    # too light a touch
                    step.phase = Phase.SEARCHING
                if step.phase is Phase.SEARCHING:
                    at_limit = step.goal_deg >= s.max_angle_deg
                    if at_limit and (angle >= s.max_angle_deg - s.tolerance_deg or stalled):
                        step.phase = Phase.ARRIVED  # no wall within reach, or too light a touch
                    else:
                        base = max(step.goal_deg, angle)
                        goal = min(base + s.search_rate_deg_per_s * dt, s.max_angle_deg)
                        if press is not None:  # a touch presses no deeper than the cap
                            goal = min(goal, max(angle + press.search_lead_deg(k), step.goal_deg))
                        step.goal_deg = goal
            elif step.phase is Phase.MOVING:
                # stopped by a wall on the way out (a narrow section), or stopped at all
                pressing = gripping[k] and step.target_deg > angle + s.tolerance_deg
                if abs(angle - step.target_deg) <= s.tolerance_deg or pressing or stalled:
                    step.phase = Phase.ARRIVED
            if press is not None and currents_ma is not None:
                gripped = step.phase is Phase.GRIPPED
                base = step.contact_deg if gripped else angle
                goal = press.bound(
                    k, now_s, angle, step.goal_deg, base, currents_ma[k], gripped=gripped
                )
                if goal != step.goal_deg:
                    step.goal_deg = goal
                    if gripped:
                        step.depth_deg = goal - step.contact_deg
        finished = all(self._steps[k].phase in (Phase.GRIPPED, Phase.ARRIVED) for k in self.active)
        if not self.done and finished:
            self.done = True
        elif not self.done and now_s - self._started_s >= s.step_timeout_s:
            self.done = True
            self.timed_out = True
        return [step.goal_deg for step in self._steps]

    def hold(
        self,
        now_s: float,
        angles_deg: Sequence[float],
        gripping: Sequence[bool],
        currents_ma: Sequence[Sequence[float]],
        goals_deg: Sequence[float],
    ) -> list[float]:
        """Between steps (holding, relearning, idle): ``goals_deg`` (the runtime's) with the
        presses of the active segments bounded by their currents as in a step (a gripping
        segment's by the grip current, from its angle on the wall; any by the stall guard).
        Without press limits, ``goals_deg`` as they are."""
        goals = list(goals_deg)
        press = self._press
        if press is None:
            return goals
        for k in self.active:
            angle = angles_deg[k]
            if math.isnan(angle) or not math.isfinite(goals[k]):
                continue
            goals[k] = press.bound(
                k, now_s, angle, goals[k], angle, currents_ma[k], gripped=gripping[k]
            )
        return goals

    def press_cap_deg(self, k: int) -> float:
        """How deep past the wall segment ``k`` presses at the grip current, as now known (inf:
        presses not bounded, or not yet known)."""
        return math.inf if self._press is None else self._press.cap_deg(k)

    def take_press_events(self) -> list[PressEvent]:
        """The holds at stall found and backed off since the last call: one per spell, for the
        log."""
        return [] if self._press is None else self._press.take_events()

    def press_status(self, started_s: float = 0.0) -> dict[str, Any] | None:
        """``status``'s ``presses`` (None without press limits); times from ``started_s``."""
        return None if self._press is None else self._press.as_dict(started_s)

    @property
    def goals_deg(self) -> list[float]:
        return [step.goal_deg for step in self._steps]

    @property
    def grip_targets(self) -> list[bool]:
        """Per segment: whether this step is to press it on the wall."""
        return [step.gripping_target for step in self._steps] or [False] * self.n_segments

    @property
    def phases(self) -> list[str]:
        return [step.phase.value for step in self._steps]

    @property
    def elapsed_s(self) -> float:
        return self._last_s - self._started_s


def builtin_gaits(n_segments: int) -> dict[str, Gait]:
    """The reference gaits every robot knows."""
    return {
        "two-motion": two_motion_gait(n_segments),
        "regressive-wave": regressive_wave(n_segments),
    }
