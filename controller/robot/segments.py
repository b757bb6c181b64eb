"""The robot as the controller sees it: segments of four servos, angles from servo positions,
grip from motor currents.

Each servo's position follows its segment's exterior angle theta through a sign and an offset
from the config: ``position = sign * theta / 2 + offset`` (A joints +theta/2, C joints -theta/2,
mirrored on the far side). The segment's measured angle is the mean of what its answering servos
imply; a servo that did not answer this cycle keeps its last reading, marked stale.

Gripping is sensed as the paper does, from current: a segment grips when the mean current of its
servos has been above the grip threshold for ``confirm_cycles`` consecutive readings, and stops
gripping when it falls below the (lower) release current: hysteresis, so a current hovering at
the threshold does not flicker.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from wormcore.layout import DEFAULT_SIGNS, default_servo_ids


@dataclass(frozen=True)
class ServoMap:
    """Which servos make each segment and how their positions follow the segment's angle."""

    ids: tuple[tuple[int, ...], ...]
    signs: Mapping[int, int]
    offsets_deg: Mapping[int, float]

    def __post_init__(self) -> None:
        flat = [servo_id for segment in self.ids for servo_id in segment]
        if len(set(flat)) != len(flat):
            raise ValueError(f"servo IDs repeat: {self.ids}")
        for servo_id in flat:
            if self.signs.get(servo_id) not in (1, -1):
                raise ValueError(f"servo {servo_id} needs a sign of +1 or -1")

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
        return cls(segments, signs, {sid: float(offsets.get(sid, 0.0)) for sid in signs})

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
        return self.signs[servo_id] * angle_deg * 0.5 + self.offsets_deg[servo_id]

    def servo_angle_deg(self, servo_id: int, position_deg: float) -> float:
        """The segment angle that a servo's position implies."""
        return 2.0 * self.signs[servo_id] * (position_deg - self.offsets_deg[servo_id])

    def goals_deg(
        self, angles_deg: Sequence[float], segments: Sequence[int] | None = None
    ) -> dict[int, float]:
        """Goal positions of the servos of ``segments`` (default all) for segment angles."""
        chosen = range(self.n_segments) if segments is None else segments
        return {sid: self.servo_goal_deg(sid, angles_deg[k]) for k in chosen for sid in self.ids[k]}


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


@dataclass
class GripSensor:
    """Hysteresis on a segment's mean current: gripping or not."""

    threshold_ma: float
    release_ma: float
    confirm_cycles: int = 2
    gripping: bool = False
    _over: int = field(default=0, repr=False)

    def __post_init__(self) -> None:
        if not self.release_ma < self.threshold_ma:
            raise ValueError(
                f"the release current ({self.release_ma} mA) must be below the grip threshold "
                f"({self.threshold_ma} mA)"
            )
        if self.confirm_cycles < 1:
            raise ValueError(f"confirm_cycles must be at least 1, got {self.confirm_cycles}")

    def update(self, current_ma: float) -> bool:
        if math.isnan(current_ma):
            return self.gripping  # nothing new: keep the last judgement
        if self.gripping:
            if current_ma < self.release_ma:
                self.gripping = False
                self._over = 0
        elif current_ma > self.threshold_ma:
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
        self.grip.update(self.current_ma)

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
