"""How far the robot has crawled, estimated from what its servos report.

The simulator's physics run backward on measurements: between two readings every segment's
centre moves along the body as the measured angles change; the tail's displacement is the one
that balances the friction forces, minus the weighted median of those body-frame displacements,
each segment weighted by the friction it can hold. A gripping segment holds ``mu x N`` with the
normal force ``N`` estimated from its servos' current (torque = (current - idle) / mA per N m,
force = torque / (L cos(theta/2)), as in ``wormcore.kinematics.pressing_force_n``); any other
segment only the rolling drag. The change between two readings is integrated in sub-steps of at
most ``substep_deg`` of any segment's angle, interpolating linearly, as the simulator does.
Within a reading's interval a segment counts as gripping only where its interpolated angle is at
or beyond its contact angle (learned from the measured angle whenever it grips; the nominal
wall's at first), so a segment that touches the wall part way through a fast move anchors only
from there. Distances are in mm, positive toward the target.

What it cannot know: the true wall, slip under a weak grip, or what happened between two
readings (a fast move within one cycle is seen as one straight line).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from wormcore.kinematics import contact_angle_deg, weighted_median_scalar
from wormcore.layout import SERVOS_PER_SEGMENT
from wormcore.params import RobotParams

_HALF_RAD_PER_DEG = math.pi / 360.0


class Odometer:
    """Accumulates the tail's displacement (mm, + toward the target) from measured angles."""

    def __init__(self, params: RobotParams, substep_deg: float = 2.5) -> None:
        self.params = params
        self.substep_deg = substep_deg
        spec = params.servo
        self._idle_ma = spec.idle_current_ma
        self._ma_per_nm = spec.ma_per_nm
        self._mu = params.course.grip_friction
        self._drag_n = params.course.rolling_drag_n
        self._double_link_mm = 2.0 * params.geometry.link_length_mm
        self._joint_mm = params.geometry.joint_length_mm
        self._lever_m = params.geometry.link_length_mm / 1000.0
        self._last: list[float] | None = None
        self._last_friction: list[float] | None = None
        self._last_gripping: list[bool] | None = None
        nominal = float(contact_angle_deg(params.course.wall_width_mm, params.geometry))
        self.contact_deg = [nominal] * params.n_segments
        self.distance_mm = 0.0

    def reset(self, distance_mm: float = 0.0) -> None:
        self._last = None
        self._last_friction = None
        self._last_gripping = None
        self.distance_mm = distance_mm

    def _centres(self, angles_deg: Sequence[float]) -> list[float]:
        prefix = 0.0
        centres = []
        for angle in angles_deg:
            length = self._double_link_mm * math.cos(angle * _HALF_RAD_PER_DEG)
            centres.append(prefix + 0.5 * length)
            prefix += length + self._joint_mm
        return centres

    def friction_n(self, angle_deg: float, current_ma: float, gripping: bool) -> float:
        """The friction a segment can hold, from its grip and mean servo current."""
        if not gripping or math.isnan(current_ma):
            return self._drag_n
        torque_nm = SERVOS_PER_SEGMENT * max(current_ma - self._idle_ma, 0.0) / self._ma_per_nm
        lever_m = self._lever_m * math.cos(angle_deg * _HALF_RAD_PER_DEG)
        return self._drag_n + self._mu * torque_nm / max(lever_m, 1e-6)

    def update(
        self,
        angles_deg: Sequence[float],
        currents_ma: Sequence[float],
        gripping: Sequence[bool],
    ) -> float:
        """Take one cycle's measurements; returns the tail's displacement since the last."""
        angles = [float(a) for a in angles_deg]
        if any(math.isnan(a) for a in angles):
            return 0.0  # a segment never read yet: nothing to integrate
        friction = [
            self.friction_n(a, c, g) for a, c, g in zip(angles, currents_ma, gripping, strict=True)
        ]
        grips = [bool(g) for g in gripping]
        for k, (angle, grip) in enumerate(zip(angles, grips, strict=True)):
            if grip:
                self.contact_deg[k] = angle  # a gripping segment is stopped by the wall
        previous = self._last
        previous_friction = self._last_friction or friction
        previous_grips = self._last_gripping or grips
        self._last = angles
        self._last_friction = friction
        self._last_gripping = grips
        if previous is None:
            return 0.0
        change = max(abs(a - b) for a, b in zip(angles, previous, strict=True))
        if change == 0.0:
            return 0.0
        # the friction a segment holds where it touches the wall: the newer reading's if it
        # grips now (its current says how hard it presses by the end), else the older one's
        holding = [
            f if g else pf if pg else 0.0
            for f, g, pf, pg in zip(friction, grips, previous_friction, previous_grips, strict=True)
        ]
        steps = max(1, math.ceil(change / self.substep_deg))
        moved = 0.0
        before = self._centres(previous)
        drag = self._drag_n
        contact = self.contact_deg
        for i in range(1, steps + 1):
            f = i / steps
            middle = [
                b + (f - 0.5 / steps) * (a - b) for a, b in zip(angles, previous, strict=True)
            ]
            weights = [
                hold if hold > 0.0 and m >= c - self.substep_deg else drag
                for hold, m, c in zip(holding, middle, contact, strict=True)
            ]
            now = self._centres([b + f * (a - b) for a, b in zip(angles, previous, strict=True)])
            delta = [n - b for n, b in zip(now, before, strict=True)]
            moved -= weighted_median_scalar(delta, weights)
            before = now
        self.distance_mm += moved
        return moved
