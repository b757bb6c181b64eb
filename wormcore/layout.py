"""The servo layout of a segment and the angle <-> position formula: one place for both.

Segment k (0-based, segment 0 the tail) is driven by four servos, in slot order near A, near C,
far A, far C; by default they have IDs 4k+1 .. 4k+4. A servo's position (degrees) follows its
segment's exterior angle theta as ``position = sign * theta / 2 + offset``: A joints turn
by +theta/2, C joints by -theta/2, mirrored on the far side, so the default signs per slot are
(+1, -1, -1, +1). :class:`JointCalibration` is that formula, used by both the controller's
calibration (signs and offsets from the config) and the simulator's servos. Also here: the
fewest working segments that can still crawl (:data:`MIN_WORKING_SEGMENTS`). Pure: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Servos that drive one segment.
SERVOS_PER_SEGMENT = 4
#: Servo order within a segment.
SERVO_SLOTS: tuple[str, str, str, str] = ("near_a", "near_c", "far_a", "far_c")
#: The default sign per slot (near A, near C, far A, far C).
DEFAULT_SIGNS: tuple[int, int, int, int] = (1, -1, -1, 1)
#: Peristalsis needs at least this many working segments (two to grip, one to stretch).
MIN_WORKING_SEGMENTS = 3


def default_servo_ids(n_segments: int) -> tuple[tuple[int, ...], ...]:
    """Segment k uses IDs 4k+1 .. 4k+4."""
    return tuple(
        tuple(SERVOS_PER_SEGMENT * k + i + 1 for i in range(SERVOS_PER_SEGMENT))
        for k in range(n_segments)
    )


@dataclass(frozen=True)
class JointCalibration:
    """How one servo's position follows its segment's angle: ``sign * theta / 2 + offset``."""

    sign: int
    offset_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {self.sign}")

    def servo_deg(self, segment_angle_deg: float) -> float:
        """Servo position for a segment angle."""
        return self.sign * segment_angle_deg * 0.5 + self.offset_deg

    def segment_deg(self, servo_deg: float) -> float:
        """Segment angle implied by a servo position."""
        return 2.0 * self.sign * (servo_deg - self.offset_deg)


#: The default calibration per slot: the default signs, offsets 0.
DEFAULT_CALIBRATION: tuple[JointCalibration, ...] = tuple(
    JointCalibration(s) for s in DEFAULT_SIGNS
)
