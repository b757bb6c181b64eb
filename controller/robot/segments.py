"""The robot as the controller sees it: segments of four servos, angles from their positions, grips.

Each servo's position follows its segment's exterior angle theta (degrees) through a sign and an
offset from the config, by the formula of :class:`wormcore.layout.JointCalibration`
(``position = sign * theta / 2 + offset``; the default signs make A joints turn +theta/2 and C
joints -theta/2, mirrored on the far side). The segment's measured angle is the mean of what its
answering servos imply; a servo that did not answer this cycle keeps its last reading (stale).

Gripping is sensed as the paper does, from current: a segment grips when the mean current of its
servos has been above the grip threshold for ``confirm_cycles`` consecutive readings, and stops
gripping when it falls below the (lower) release current (mA): hysteresis, so a current
hovering at the threshold does not flicker. Current alone lies when a segment's servos fight
each other (they draw current standing in free air), so two more things must hold
(:class:`GripSensor`): the segment is held short of the goal it was sent (``goal_deg``, set by
the runtime each cycle) by more than ``GRIP_LAG_DEG`` (a wall stops it; in free air it reaches
its goal), and the threshold and release count from the segment's own free-air current
(``excess_ma``: what it draws standing in free air beyond what it should, measured by health).

The ``robot`` and ``grip`` config sections (:class:`RobotConfig`, :class:`GripConfig`) are
declared here. Nothing here touches the bus: the read schedule feeds the readings in.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Final

from wormcore import protocol as proto
from wormcore.layout import (
    DEFAULT_SIGNS,
    SERVO_SLOTS,
    SERVOS_PER_SEGMENT,
    JointCalibration,
    default_servo_ids,
)
from wormcore.params import Geometry
from wormcore.settings import KeyPathError, Section, dotted, show, spec

#: The slots of a segment as messages name them: near A, near C, far A, far C.
SLOT_NAMES: Final[tuple[str, ...]] = tuple(
    f"{side} {joint.upper()}" for side, joint in (slot.split("_") for slot in SERVO_SLOTS)
)


#: The grip current (what a press goes to) as a fraction of the servos' stall current, unless
#: the config says otherwise (``grip.current_fraction_of_stall``): far from the cap (a servo held
#: at stall heats toward its cut-out within minutes), still a firm press. A servo at 30 % of its
#: torque can give this whole press, so its current does not fall short of its siblings' and the
#: weak verdict cannot find it (at 0.5 it would; EXPERIMENTS.md, section 13).
DEFAULT_GRIP_FRACTION = 0.5


# ---------------------------------------------------------------------------------------------
# Settings: the robot and grip config sections


@dataclass(frozen=True)
class ServoCalibration(Section):
    """How one servo's goal follows its segment's angle: ``sign * theta / 2 + offset_deg``."""

    sign: int | None = field(
        default=None,
        metadata=spec(
            "+1 or -1; null: the default sign of the servo's position in its segment",
            choices=(1, -1),
            expected="+1 or -1 (or null: the default sign of its position)",
        ),
    )
    offset_deg: float = field(
        default=0.0,
        metadata=spec(
            "servo position (deg) at which the segment's angle is 0; measured per robot",
            low=-180.0,
            high=180.0,
        ),
    )


def _id_ranges(ids: Iterable[int]) -> str:
    """``1..24`` or ``1..8, 10, 12..15``."""
    ordered = sorted(set(ids))
    runs: list[list[int]] = []
    for servo_id in ordered:
        if runs and servo_id == runs[-1][-1] + 1:
            runs[-1].append(servo_id)
        else:
            runs.append([servo_id])
    return ", ".join(f"{r[0]}..{r[-1]}" if len(r) > 2 else ", ".join(map(str, r)) for r in runs)


@dataclass(frozen=True)
class RobotConfig(Section):
    """The robot: its segments, their servos, how each servo follows its segment's angle."""

    segments: int = field(
        default=6,
        metadata=spec(
            "number of segments (peristalsis needs three; 31 x 4 servos use IDs up to 124)",
            low=3,
            high=31,
        ),
    )
    servo_ids: tuple[tuple[int, ...], ...] | None = field(
        default=None,
        metadata=spec(
            "per segment (tail first) its 4 servo IDs: near A, near C, far A, far C; "
            "null: segment k uses 4k+1..4k+4"
        ),
    )
    signs: tuple[int, int, int, int] = field(
        default=DEFAULT_SIGNS,
        metadata=spec(
            "default sign per position in a segment (near A, near C, far A, far C): A joints "
            "turn +theta/2, C joints -theta/2, mirrored on the far side"
        ),
    )
    calibration: dict[int, ServoCalibration] = field(
        default_factory=dict,
        metadata=spec("per servo ID: sign (overrides the position's) and offset_deg"),
    )
    geometry: Geometry = field(
        default_factory=Geometry, metadata=spec("link geometry of a segment (see wormcore.params)")
    )

    def _check(self) -> None:
        if len(self.signs) != SERVOS_PER_SEGMENT:
            raise KeyPathError(
                ("signs",), f"expected a list of 4 signs (+1 or -1), got {show(self.signs)}"
            )
        for position, sign in enumerate(self.signs):
            if isinstance(sign, bool) or sign not in (1, -1):
                raise KeyPathError(("signs", position), f"expected +1 or -1, got {show(sign)}")
        if self.servo_ids is not None:
            self._check_ids(self.servo_ids)
        elif SERVOS_PER_SEGMENT * self.segments > proto.MAX_SERVO_ID:
            raise KeyPathError(
                ("segments",),
                f"{self.segments} segments need servo IDs up to "
                f"{SERVOS_PER_SEGMENT * self.segments} with the default numbering, but the "
                f"largest servo ID is {proto.MAX_SERVO_ID}",
            )
        configured = self._layout
        for servo_id in self.calibration:
            if servo_id not in configured:
                raise KeyPathError(
                    ("calibration", str(servo_id)),
                    f"no servo with ID {show(servo_id)} is configured "
                    f"(robot servo IDs: {_id_ranges(configured)})",
                )

    def _check_ids(self, ids: tuple[tuple[int, ...], ...]) -> None:
        if len(ids) != self.segments:
            raise KeyPathError(
                ("servo_ids",),
                f"expected {self.segments} lists of 4 servo IDs, one per segment tail first "
                f"(robot.segments is {self.segments}), got {len(ids)}",
            )
        seen: dict[int, tuple[int, int]] = {}
        for segment, group in enumerate(ids):
            if len(group) != SERVOS_PER_SEGMENT:
                raise KeyPathError(
                    ("servo_ids", segment),
                    f"expected the 4 servo IDs of segment {segment} "
                    f"({', '.join(SLOT_NAMES)}), got {len(group)}: {show(group)}",
                )
            for position, servo_id in enumerate(group):
                if (
                    isinstance(servo_id, bool)
                    or not isinstance(servo_id, int)
                    or not proto.MIN_SERVO_ID <= servo_id <= proto.MAX_SERVO_ID
                ):
                    raise KeyPathError(
                        ("servo_ids", segment, position),
                        f"expected a servo ID in {proto.MIN_SERVO_ID}..{proto.MAX_SERVO_ID}, "
                        f"got {show(servo_id)}",
                    )
                if servo_id in seen:
                    other = dotted(("robot", "servo_ids", *seen[servo_id]))
                    raise KeyPathError(
                        ("servo_ids", segment, position),
                        f"servo ID {servo_id} is already used by {other}",
                    )
                seen[servo_id] = (segment, position)

    @cached_property
    def _layout(self) -> dict[int, tuple[int, int]]:
        """Servo ID -> (segment, position in the segment)."""
        return {
            servo_id: (segment, position)
            for segment, group in enumerate(self.ids_by_segment())
            for position, servo_id in enumerate(group)
        }

    def ids_by_segment(self) -> tuple[tuple[int, int, int, int], ...]:
        """Per segment, tail first, its servo IDs: near A, near C, far A, far C."""
        groups = default_servo_ids(self.segments) if self.servo_ids is None else self.servo_ids
        return tuple((g[0], g[1], g[2], g[3]) for g in groups)

    def all_servo_ids(self) -> tuple[int, ...]:
        """Every servo ID, segment by segment from the tail."""
        return tuple(servo_id for group in self.ids_by_segment() for servo_id in group)

    def _where(self, servo_id: int) -> tuple[int, int]:
        try:
            return self._layout[servo_id]
        except KeyError:
            raise KeyError(
                f"servo ID {servo_id} is not configured (robot servo IDs: "
                f"{_id_ranges(self._layout)})"
            ) from None

    def sign_of(self, servo_id: int) -> int:
        """+1 or -1: the servo's calibrated sign, else the default of its position."""
        _, position = self._where(servo_id)
        calibration = self.calibration.get(servo_id)
        if calibration is not None and calibration.sign is not None:
            return calibration.sign
        return self.signs[position]

    def offset_of(self, servo_id: int) -> float:
        """The servo's calibrated offset in degrees (0.0 when it has none)."""
        self._where(servo_id)
        calibration = self.calibration.get(servo_id)
        return calibration.offset_deg if calibration is not None else 0.0

    def segment_of(self, servo_id: int) -> int:
        """Index of the segment (0 = tail) the servo belongs to."""
        return self._where(servo_id)[0]


@dataclass(frozen=True)
class GripConfig(Section):
    """Sensing a grip from motor current (the paper's method): the settings of GripSensor."""

    # Between a servo moving freely (~150 mA with the simulator's RS601CR model) and one pressing
    # a few degrees into the wall (~280 mA at 4 deg of segment angle beyond contact): the widest
    # wall the segments can reach is then still gripped. Measure it on the real robot.
    current_threshold_ma: float = field(
        default=250.0,
        metadata=spec(
            "a segment grips when the mean current of its servos passes this",
            low=0.0,
            low_open=True,
        ),
    )
    release_current_ma: float = field(
        default=180.0,
        metadata=spec("hysteresis: a gripping segment stops gripping below this", low=0.0),
    )
    search_rate_deg_per_s: float = field(
        default=120.0,
        metadata=spec(
            "how fast an expanding segment is driven outward while looking for the wall",
            low=0.0,
            low_open=True,
        ),
    )
    confirm_cycles: int = field(
        default=2,
        metadata=spec("consecutive cycles over the threshold before a grip counts", low=1),
    )
    current_fraction_of_stall: float = field(
        default=DEFAULT_GRIP_FRACTION,
        metadata=spec(
            "the grip current (what a press goes to) as a fraction of the servos' datasheet "
            "stall current: without a profile the presses are bounded by it, measured; "
            "`calibrate press` measures the grip there",
            low=0.0,
            low_open=True,
            high=1.0,
        ),
    )

    def _check(self) -> None:
        if not self.release_current_ma < self.current_threshold_ma:
            raise KeyPathError(
                ("release_current_ma",),
                f"must be below grip.current_threshold_ma ({self.current_threshold_ma:g} mA) "
                f"for the grip's hysteresis, got {self.release_current_ma:g}",
            )


# ---------------------------------------------------------------------------------------------
# The servo map and the measured state


@dataclass(frozen=True)
class ServoMap:
    """Which servos make each segment and how their positions follow the segment's angle."""

    ids: tuple[tuple[int, ...], ...]
    signs: Mapping[int, int]
    offsets_deg: Mapping[int, float]
    #: The segment angles a goal may ask for (segment degrees, the robot's geometry's
    #: ``min_angle_deg``, ``max_angle_deg``): every goal is clamped into them before it becomes a
    #: servo position, whatever computed it (a gait file, a search for the wall, a hold).
    limits_deg: tuple[float, float] = (-math.inf, math.inf)
    #: Each servo's calibration (``wormcore.layout.JointCalibration``), from signs and offsets.
    calibration: Mapping[int, JointCalibration] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        flat = [servo_id for segment in self.ids for servo_id in segment]
        if len(set(flat)) != len(flat):
            raise ValueError(f"servo IDs repeat: {self.ids}")
        for servo_id in flat:
            if self.signs.get(servo_id) not in (1, -1):
                raise ValueError(f"servo {servo_id} needs a sign of +1 or -1")
        calibration = {
            sid: JointCalibration(self.signs[sid], float(self.offsets_deg.get(sid, 0.0)))
            for sid in flat
        }
        object.__setattr__(self, "calibration", calibration)
        low, high = self.limits_deg
        if math.isnan(low) or math.isnan(high) or not low < high:
            raise ValueError(f"angle limits must be low < high, got {self.limits_deg}")

    @classmethod
    def default(cls, n_segments: int) -> ServoMap:
        ids = default_servo_ids(n_segments)
        signs = {sid: DEFAULT_SIGNS[slot] for seg in ids for slot, sid in enumerate(seg)}
        return cls(ids, signs, dict.fromkeys(signs, 0.0))

    @classmethod
    def build(
        cls,
        ids: Sequence[Sequence[int]],
        slot_signs: Sequence[int] = DEFAULT_SIGNS,
        sign_overrides: Mapping[int, int] | None = None,
        offsets_deg: Mapping[int, float] | None = None,
        limits_deg: tuple[float, float] = (-math.inf, math.inf),
    ) -> ServoMap:
        """A map from per-segment IDs, the default sign per slot and per-servo overrides."""
        overrides = dict(sign_overrides or {})
        offsets = dict(offsets_deg or {})
        segments = tuple(tuple(int(sid) for sid in segment) for segment in ids)
        signs = {
            sid: int(overrides.get(sid, slot_signs[slot]))
            for segment in segments
            for slot, sid in enumerate(segment)
        }
        offsets_by_id = {sid: float(offsets.get(sid, 0.0)) for sid in signs}
        return cls(segments, signs, offsets_by_id, limits_deg)

    def recalibrate(self, signs: Mapping[int, int], offsets_deg: Mapping[int, float]) -> None:
        """Take new signs and offsets (a calibration profile's), in place.

        The map is shared by everything that turns positions into angles and back (the
        segments, health, the read schedule, the goals), so a calibration must reach all of them
        at once: the daemon calls this between cycles, at the end of commissioning, and it is the
        one change a map ever sees."""
        ids = self.all_ids
        missing = [sid for sid in ids if sid not in signs or sid not in offsets_deg]
        if missing:
            raise ValueError(f"a calibration needs every servo of the map; missing {missing}")
        new_signs = {sid: int(signs[sid]) for sid in ids}
        for sid, sign in new_signs.items():
            if sign not in (1, -1):
                raise ValueError(f"servo {sid} needs a sign of +1 or -1, got {sign}")
        new_offsets = {sid: float(offsets_deg[sid]) for sid in ids}
        object.__setattr__(self, "signs", new_signs)
        object.__setattr__(self, "offsets_deg", new_offsets)
        object.__setattr__(
            self,
            "calibration",
            {sid: JointCalibration(new_signs[sid], new_offsets[sid]) for sid in ids},
        )

    @property
    def n_segments(self) -> int:
        return len(self.ids)

    @property
    def all_ids(self) -> tuple[int, ...]:
        return tuple(sid for segment in self.ids for sid in segment)

    def segment_of(self, servo_id: int) -> int:
        for k, segment in enumerate(self.ids):
            if servo_id in segment:
                return k
        raise KeyError(f"servo {servo_id} is not in any segment")

    def servo_goal_deg(self, servo_id: int, angle_deg: float) -> float:
        """The goal position of a servo for its segment's angle."""
        return self.calibration[servo_id].servo_deg(angle_deg)

    def servo_angle_deg(self, servo_id: int, position_deg: float) -> float:
        """The segment angle that a servo's position implies."""
        return self.calibration[servo_id].segment_deg(position_deg)

    def goals_deg(
        self, angles_deg: Sequence[float], segments: Sequence[int] | None = None
    ) -> dict[int, float]:
        """Goal positions of the servos of ``segments`` (default all) for segment angles, each
        angle clamped into ``limits_deg``; a segment whose angle is not finite gets no goal (its
        servos keep the one they have: see :meth:`unusable`)."""
        chosen = range(self.n_segments) if segments is None else segments
        low, high = self.limits_deg
        goals: dict[int, float] = {}
        for k in chosen:
            angle = angles_deg[k]
            if not math.isfinite(angle):
                continue
            angle = min(max(angle, low), high)
            for sid in self.ids[k]:
                goals[sid] = self.calibration[sid].servo_deg(angle)
        return goals

    @staticmethod
    def unusable(angles_deg: Sequence[float], segments: Sequence[int]) -> list[int]:
        """The segments of ``segments`` whose goal angle is not finite (goals_deg skips them)."""
        return [k for k in segments if not math.isfinite(angles_deg[k])]


@dataclass
class ServoReading:
    """The last known state of one servo."""

    servo_id: int
    position_deg: float = math.nan
    current_ma: float = math.nan
    temperature_c: float = math.nan
    voltage_v: float = math.nan
    flags: int = 0
    ok: bool = False  # answered in the latest cycle
    missed: int = 0  # consecutive cycles without a reply
    replies: int = 0

    def update(self, values: Mapping[str, float] | None, flags: int = 0) -> None:
        if values is None:
            self.ok = False
            self.missed += 1
            return
        self.ok = True
        self.missed = 0
        self.replies += 1
        self.flags = int(flags)
        self.position_deg = float(values.get("present_position", self.position_deg))
        self.current_ma = float(values.get("present_current", self.current_ma))
        self.temperature_c = float(values.get("present_temperature", self.temperature_c))
        self.voltage_v = float(values.get("present_voltage", self.voltage_v))

    def as_dict(self) -> dict[str, object]:
        def number(value: float, digits: int) -> float | None:
            return None if math.isnan(value) else round(value, digits)

        return {
            "id": self.servo_id,
            "ok": self.ok,
            "position_deg": number(self.position_deg, 2),
            "current_ma": number(self.current_ma, 0),
            "temperature_c": number(self.temperature_c, 1),
            "voltage_v": number(self.voltage_v, 2),
            "missed": self.missed,
            "flags": self.flags,
        }


#: A grip needs the segment held this far short of its goal (segment degrees): a wall stops it
#: there, while in free air a still segment stands at its goal (within the position loop's
#: compliance, a fraction of a degree); a press the grip threshold feels is several degrees deep.
GRIP_LAG_DEG: Final = 1.0


@dataclass
class GripSensor:
    """Hysteresis on a segment's mean current, with the goal it was sent: gripping or not.

    ``goal_deg``: the goal angle the segment was sent this cycle (:meth:`aim`; NaN: not known,
    and then the current alone decides). The readings of a cycle show the servos as the goal
    before it left them (the new one has only just gone out), so a grip begins only held short
    of both, and lasts while held short of either (a goal pulled back inside the wall lets go
    once it has acted). ``excess_ma``: how much more than it should the segment draws standing
    in free air (its servos fighting each other), added to the threshold and the release
    (health measures it, :class:`~controller.robot.health.HealthMonitor`).
    """

    threshold_ma: float
    release_ma: float
    confirm_cycles: int = 2
    gripping: bool = False
    goal_deg: float = math.nan
    excess_ma: float = 0.0
    _goal_before_deg: float = field(default=math.nan, repr=False)
    _over: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        if not self.release_ma < self.threshold_ma:
            raise ValueError(
                f"the release current ({self.release_ma} mA) must be below the grip threshold "
                f"({self.threshold_ma} mA)"
            )
        if self.confirm_cycles < 1:
            raise ValueError(f"confirm_cycles must be at least 1, got {self.confirm_cycles}")

    def aim(self, goal_deg: float) -> None:
        """The goal sent to the segment this cycle (NaN: none)."""
        self._goal_before_deg = self.goal_deg
        self.goal_deg = goal_deg

    def held_short(self, angle_deg: float, *, of_both: bool = True) -> bool | None:
        """Is the segment at ``angle_deg`` held short (by a wall) of this cycle's goal and the
        one before (``of_both``), or of either? None: no goal or angle is known."""
        goals = [g for g in (self.goal_deg, self._goal_before_deg) if not math.isnan(g)]
        if not goals or math.isnan(angle_deg):
            return None
        goal = min(goals) if of_both else max(goals)
        return goal - angle_deg > GRIP_LAG_DEG

    def update(self, current_ma: float, angle_deg: float = math.nan) -> bool:
        """Take a cycle's mean current (and the segment's angle); returns whether it grips."""
        if math.isnan(current_ma):
            return self.gripping  # nothing new: keep the last judgement
        excess = max(self.excess_ma, 0.0)
        if self.gripping:
            held = self.held_short(angle_deg, of_both=False)
            if current_ma < self.release_ma + excess or held is False:
                self.gripping = False
                self._over = 0
        elif current_ma > self.threshold_ma + excess and self.held_short(angle_deg) is not False:
            self._over += 1
            if self._over >= self.confirm_cycles:
                self.gripping = True
        else:
            self._over = 0
        return self.gripping

    def reset(self) -> None:
        self.gripping = False
        self._over = 0


@dataclass
class Segment:
    """One segment's measured state."""

    index: int
    servos: list[ServoReading]
    grip: GripSensor
    angle_deg: float = math.nan
    current_ma: float = math.nan

    def refresh(self, servo_map: ServoMap) -> None:
        """Angle and mean current from the servos' latest readings."""
        angles = [
            servo_map.servo_angle_deg(s.servo_id, s.position_deg)
            for s in self.servos
            if not math.isnan(s.position_deg)
        ]
        if angles:
            self.angle_deg = sum(angles) / len(angles)
        currents = [s.current_ma for s in self.servos if s.ok and not math.isnan(s.current_ma)]
        self.current_ma = sum(currents) / len(currents) if currents else math.nan
        self.grip.update(self.current_ma, self.angle_deg)

    @property
    def gripping(self) -> bool:
        return self.grip.gripping


def make_segments(
    servo_map: ServoMap, threshold_ma: float, release_ma: float, confirm_cycles: int
) -> list[Segment]:
    return [
        Segment(
            index=k,
            servos=[ServoReading(sid) for sid in ids],
            grip=GripSensor(threshold_ma, release_ma, confirm_cycles),
        )
        for k, ids in enumerate(servo_map.ids)
    ]
