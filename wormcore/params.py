"""Physical parameters of the robot and its course: the one place for every number.

Defaults are the paper's figures (a 6-segment peristaltic robot of symmetric planar link
mechanisms, Futaba RS601CR servos, a 250 mm wide channel with the target at x = 3000 mm). Figures
that the paper does not give are marked as assumptions where they are defined. Every field carries
its unit in its name; all dataclasses are frozen, so derive variants with
``dataclasses.replace``.

Conventions used everywhere (the model, the simulator, learning, the controller): segment 0 is
the tail (its rear end at the origin of the body frame), segment n-1 the head; the course is a
channel along +x; the controlled quantity of a segment is the exterior angle theta at its passive
joint B in degrees (0 = links straight: long and thin; 100 = short and wide).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import overload

import numpy as np
import numpy.typing as npt

#: One kilogram-force centimetre in newton metres (1 kgf = 9.80665 N, 1 cm = 0.01 m).
NM_PER_KGFCM = 0.0980665

#: The paper's discrete angle levels, in degrees.
PAPER_LEVELS_DEG: tuple[float, ...] = (0.0, 20.0, 40.0, 60.0, 80.0, 100.0)


@dataclass(frozen=True)
class Geometry:
    """Link geometry of one segment and of the joints between segments.

    The segment's axial length is ``2 L cos(theta/2)`` and the radial reach of joint B from the
    body axis is ``r0 + L sin(theta/2)``.
    """

    link_length_mm: float = 50.0
    """L: length of each of the links A-B and B-C."""
    axis_offset_mm: float = 95.0
    """r0: radial distance of joint B from the body axis when theta = 0."""
    joint_length_mm: float = 30.0
    """Ld: constant axial length of the joint between two segments."""
    min_angle_deg: float = 0.0
    """Smallest mechanically possible exterior angle."""
    max_angle_deg: float = 110.0
    """Largest mechanically possible exterior angle."""

    def __post_init__(self) -> None:
        if not self.link_length_mm > 0.0:
            raise ValueError(f"link_length_mm must be > 0, got {self.link_length_mm}")
        if not self.axis_offset_mm >= 0.0:
            raise ValueError(f"axis_offset_mm must be >= 0, got {self.axis_offset_mm}")
        if not self.joint_length_mm >= 0.0:
            raise ValueError(f"joint_length_mm must be >= 0, got {self.joint_length_mm}")
        if not 0.0 <= self.min_angle_deg < self.max_angle_deg < 180.0:
            raise ValueError(
                "need 0 <= min_angle_deg < max_angle_deg < 180, got "
                f"{self.min_angle_deg}, {self.max_angle_deg}"
            )


@dataclass(frozen=True)
class ServoSpec:
    """Futaba RS601CR servo, as the paper gives it, plus the assumptions the model needs."""

    max_torque_kgfcm: float = 21.0
    """Maximum (stall) torque, datasheet figure."""
    speed_s_per_60deg: float = 0.17
    """No-load speed: seconds per 60 degrees of servo rotation."""
    idle_current_ma: float = 45.0
    """Current with torque on and no motion."""
    moving_current_ma: float = 150.0
    """Typical current while moving without load."""
    stall_current_ma: float = 1800.0
    """Current at maximum torque. Not in the paper: an assumption."""
    supply_voltage_v: float = 9.6
    """Nominal supply voltage."""
    stiffness_nm_per_deg: float = 0.15
    """Torque per servo-degree of position error, saturating at the torque cap: the compliance
    slope of the position loop. Not in the paper: an assumption."""
    mass_g: float = 93.0
    """Mass of one servo."""

    def __post_init__(self) -> None:
        for name in ("max_torque_kgfcm", "speed_s_per_60deg", "stiffness_nm_per_deg"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")

    @property
    def max_torque_nm(self) -> float:
        """Maximum torque in newton metres (21 kgf cm = 2.0594 N m)."""
        return self.max_torque_kgfcm * NM_PER_KGFCM

    @property
    def ma_per_nm(self) -> float:
        """Current drawn per newton metre of load torque: idle to stall over zero to the maximum
        torque (what the servos' current says of their load, and back)."""
        return (self.stall_current_ma - self.idle_current_ma) / self.max_torque_nm

    @property
    def speed_deg_per_s(self) -> float:
        """Servo rotation speed limit in degrees per second (60 / 0.17 = 352.94)."""
        return 60.0 / self.speed_s_per_60deg


@dataclass(frozen=True)
class Course:
    """The running course: a channel along +x with walls on both sides.

    ``narrowings`` are sections ``(x_start_mm, x_end_mm, width_mm)`` (start inclusive, end
    exclusive) whose width overrides ``wall_width_mm``; they must not overlap.
    """

    wall_width_mm: float = 250.0
    """Distance between the two walls."""
    target_x_mm: float = 3000.0
    """x of the target the robot crawls toward."""
    grip_friction: float = 0.5
    """Friction coefficient of the retentive portion on the wall (O-ring; ABS resin is 0.3)."""
    rolling_drag_n: float = 0.25
    """Sliding resistance of a segment that does not press on the wall (ball casters)."""
    narrowings: tuple[tuple[float, float, float], ...] = field(default=())

    def __post_init__(self) -> None:
        if not self.wall_width_mm > 0.0:
            raise ValueError(f"wall_width_mm must be > 0, got {self.wall_width_mm}")
        if not self.grip_friction >= 0.0:
            raise ValueError(f"grip_friction must be >= 0, got {self.grip_friction}")
        if not self.rolling_drag_n > 0.0:
            raise ValueError(f"rolling_drag_n must be > 0, got {self.rolling_drag_n}")
        ordered = sorted(self.narrowings)
        for x_start, x_end, width in ordered:
            if not x_start < x_end:
                raise ValueError(f"narrowing ({x_start}, {x_end}, {width}): need x_start < x_end")
            if not width > 0.0:
                raise ValueError(f"narrowing ({x_start}, {x_end}, {width}): need width > 0")
        for (_, end_a, _), (start_b, _, _) in itertools.pairwise(ordered):
            if start_b < end_a:
                raise ValueError(f"narrowings overlap: {ordered}")

    @property
    def is_uniform(self) -> bool:
        """True when the wall width is the same everywhere."""
        return all(width == self.wall_width_mm for _, _, width in self.narrowings)

    @overload
    def wall_width_at_mm(self, x_mm: float) -> float: ...

    @overload
    def wall_width_at_mm(self, x_mm: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...

    def wall_width_at_mm(
        self, x_mm: float | npt.NDArray[np.float64]
    ) -> float | npt.NDArray[np.float64]:
        """Wall width at world position(s) ``x_mm`` (a float or an array of any shape)."""
        if isinstance(x_mm, np.ndarray):
            width = np.full(x_mm.shape, self.wall_width_mm, dtype=np.float64)
            for x_start, x_end, section_width in self.narrowings:
                width[(x_mm >= x_start) & (x_mm < x_end)] = section_width
            return width
        x = float(x_mm)
        for x_start, x_end, section_width in self.narrowings:
            if x_start <= x < x_end:
                return section_width
        return self.wall_width_mm


@dataclass(frozen=True)
class RobotParams:
    """Everything the kinematic model needs: the robot, its servos, the course, the integrator."""

    n_segments: int = 6
    geometry: Geometry = field(default_factory=Geometry)
    servo: ServoSpec = field(default_factory=ServoSpec)
    course: Course = field(default_factory=Course)
    substep_deg: float = 2.5
    """Largest change of any segment's free angle per integration sub-step, in degrees (the
    integration error is first order in it). ``tests/wormcore/test_batch.py`` holds the default
    within 1 % of a ten times finer one on the reference gaits and within 1.5 % on random
    transitions; EXPERIMENTS.md ("Other measurements") has the measured errors."""

    def __post_init__(self) -> None:
        if self.n_segments < 1:
            raise ValueError(f"n_segments must be >= 1, got {self.n_segments}")
        if not (self.substep_deg > 0.0 and math.isfinite(self.substep_deg)):
            raise ValueError(f"substep_deg must be finite and > 0, got {self.substep_deg}")
