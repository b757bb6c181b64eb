"""Fault injection for the simulator: the fault kinds, one Fault record, YAML scenarios.

A fault hits one servo (``servo``: its ID), the four servos of one segment (``segment``: its
index, 0 = tail) or the whole line (the two ``line_*`` kinds). It starts at ``at_s`` seconds of
simulated time after the robot was created, or at once when ``at_s`` is not given, and lasts
``duration_s`` seconds of simulated time from then (the robot clears it itself, on its own clock,
so a temporary fault ends at the same tick on any machine), or for good when that is not given.

===============  ==================  ============================================================
kind             parameter           effect
===============  ==================  ============================================================
dead             -                   no reply, ignores every packet, does not drive its joint
stuck            -                   frozen where it is; current rises when commanded away
broken_link      -                   the servo turns freely, its segment cannot press: no load
                                     current, no grip
weak             factor (0..1)       torque cap x factor: grips slip, less current at the wall
noisy_current    sigma_ma (>= 0)     gaussian noise on the reported current (seeded)
intermittent     fraction (0..1)     that fraction of its replies is lost (seeded)
slow             delay_s (>= 0)      every reply comes that much later
overheating      heat_w (>= 0)       that much extra heat: temperature alarm, then 0x80 and
                                     torque off
line_corrupt     probability (0..1)  each reply byte replaced by a different random value
line_drop        probability (0..1)  each reply byte lost
===============  ==================  ============================================================

A scenario file is YAML::

    faults:
      - {kind: dead, segment: 2, at_s: 5.0}
      - {kind: noisy_current, servo: 7, sigma_ma: 30}
      - {kind: line_corrupt, probability: 0.01}
      - {kind: intermittent, servo: 10, fraction: 0.3, at_s: 2.0, duration_s: 5.0}

Anything else (an unknown kind or key, a missing or ill-typed parameter, both ``servo`` and
``segment``) is a :class:`~wormcore.errors.ConfigError` naming the key path, e.g.
``faults[1].sigma_ma: expected a number >= 0, got 'x'``; a ``duration_s`` that is not a
number > 0 is ``faults[3].duration_s: expected a duration in seconds > 0, got 0``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from wormcore.errors import ConfigError
from wormcore.protocol import MAX_SERVO_ID, MIN_SERVO_ID


class FaultKind(enum.StrEnum):
    """What goes wrong."""

    DEAD = "dead"
    STUCK = "stuck"
    BROKEN_LINK = "broken_link"
    WEAK = "weak"
    NOISY_CURRENT = "noisy_current"
    INTERMITTENT = "intermittent"
    SLOW = "slow"
    OVERHEATING = "overheating"
    LINE_CORRUPT = "line_corrupt"
    LINE_DROP = "line_drop"


#: Kinds that act on the line rather than on servos.
LINE_KINDS: frozenset[FaultKind] = frozenset({FaultKind.LINE_CORRUPT, FaultKind.LINE_DROP})

#: The one parameter (if any) each kind needs.
PARAMETER_OF: Mapping[FaultKind, str | None] = {
    FaultKind.DEAD: None,
    FaultKind.STUCK: None,
    FaultKind.BROKEN_LINK: None,
    FaultKind.WEAK: "factor",
    FaultKind.NOISY_CURRENT: "sigma_ma",
    FaultKind.INTERMITTENT: "fraction",
    FaultKind.SLOW: "delay_s",
    FaultKind.OVERHEATING: "heat_w",
    FaultKind.LINE_CORRUPT: "probability",
    FaultKind.LINE_DROP: "probability",
}

#: Allowed range of each parameter: (low, high); high None = unbounded.
_PARAMETER_RANGES: Mapping[str, tuple[float, float | None]] = {
    "factor": (0.0, 1.0),
    "sigma_ma": (0.0, None),
    "fraction": (0.0, 1.0),
    "delay_s": (0.0, None),
    "heat_w": (0.0, None),
    "probability": (0.0, 1.0),
}

_COMMON_KEYS = ("kind", "servo", "segment", "at_s", "duration_s")
_LINE_KEYS = ("kind", "at_s", "duration_s")


def _expected(name: str) -> str:
    low, high = _PARAMETER_RANGES[name]
    return f"a number >= {low:g}" if high is None else f"a number in {low:g}..{high:g}"


def _number_problem(
    value: object, low: float, high: float | None, *, low_open: bool = False
) -> str | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return "not a finite number"
    if value < low or (low_open and value == low) or (high is not None and value > high):
        return "out of range"
    return None


def _check_fields(
    kind: FaultKind,
    servo: object,
    segment: object,
    at_s: object,
    parameter: object,
    duration_s: object = None,
) -> tuple[str, str] | None:
    """The first problem as (key or "", message), or None when the fault is well formed."""
    if kind in LINE_KINDS:
        for key, value in (("servo", servo), ("segment", segment)):
            if value is not None:
                return key, (
                    f"a {kind.value!r} fault affects the whole line; it takes no servo or segment"
                )
    else:
        if servo is not None and segment is not None:
            return "", "give either servo or segment, not both"
        if servo is None and segment is None:
            return "", f"a {kind.value!r} fault needs a target: servo (an ID) or segment (an index)"
        if servo is not None and (
            isinstance(servo, bool)
            or not isinstance(servo, int)
            or not MIN_SERVO_ID <= servo <= MAX_SERVO_ID
        ):
            return "servo", (
                f"expected a servo ID {MIN_SERVO_ID}..{MAX_SERVO_ID}, got {_show(servo)}"
            )
        if segment is not None and (
            isinstance(segment, bool) or not isinstance(segment, int) or segment < 0
        ):
            return "segment", f"expected a segment index >= 0, got {_show(segment)}"
    if at_s is not None and _number_problem(at_s, 0.0, None):
        return "at_s", f"expected a time in seconds >= 0, got {_show(at_s)}"
    if duration_s is not None and _number_problem(duration_s, 0.0, None, low_open=True):
        return "duration_s", f"expected a duration in seconds > 0, got {_show(duration_s)}"
    name = PARAMETER_OF[kind]
    if name is not None:
        if parameter is None:
            return name, f"missing: a {kind.value!r} fault needs {name}, {_expected(name)}"
        low, high = _PARAMETER_RANGES[name]
        if _number_problem(parameter, low, high):
            return name, f"expected {_expected(name)}, got {_show(parameter)}"
    return None


def _show(value: object) -> str:
    return repr(value) if isinstance(value, str) else str(value)


@dataclass(frozen=True)
class Fault:
    """One injected fault. Build it directly or with :func:`fault_from_dict`.

    ``value`` is the kind's parameter (see :data:`PARAMETER_OF`; None for kinds without one),
    also readable under its own name (``fault.sigma_ma`` and so on). ``duration_s``: how long it
    lasts once it has taken effect (None: for good).
    """

    kind: FaultKind
    servo: int | None = None
    segment: int | None = None
    at_s: float | None = None
    value: float | None = None
    duration_s: float | None = None

    def __post_init__(self) -> None:
        try:
            kind = FaultKind(self.kind)
        except ValueError:
            raise ValueError(
                f"kind: unknown fault kind {self.kind!r}; known: {', '.join(FaultKind)}"
            ) from None
        object.__setattr__(self, "kind", kind)
        problem = _check_fields(
            kind, self.servo, self.segment, self.at_s, self.value, self.duration_s
        )
        if problem is not None:
            key, message = problem
            raise ValueError(f"{key}: {message}" if key else message)
        if PARAMETER_OF[kind] is None and self.value is not None:
            raise ValueError(f"a {kind.value!r} fault takes no parameter, got value={self.value}")
        if self.value is not None:
            object.__setattr__(self, "value", float(self.value))
        if self.at_s is not None:
            object.__setattr__(self, "at_s", float(self.at_s))
        if self.duration_s is not None:
            object.__setattr__(self, "duration_s", float(self.duration_s))

    @property
    def is_line(self) -> bool:
        """True for the faults that act on the line, not on servos."""
        return self.kind in LINE_KINDS

    @property
    def parameter(self) -> str | None:
        """Name of this kind's parameter (None if it has none)."""
        return PARAMETER_OF[self.kind]

    def _param(self, name: str) -> float:
        if PARAMETER_OF[self.kind] != name or self.value is None:
            raise AttributeError(f"a {self.kind.value!r} fault has no {name}")
        return self.value

    @property
    def factor(self) -> float:
        return self._param("factor")

    @property
    def sigma_ma(self) -> float:
        return self._param("sigma_ma")

    @property
    def fraction(self) -> float:
        return self._param("fraction")

    @property
    def delay_s(self) -> float:
        return self._param("delay_s")

    @property
    def heat_w(self) -> float:
        return self._param("heat_w")

    @property
    def probability(self) -> float:
        return self._param("probability")

    def describe(self) -> str:
        """One line for logs and status: ``dead on segment 2 from 5 s for 3 s``."""
        where = (
            "the line"
            if self.is_line
            else (f"servo {self.servo}" if self.servo is not None else f"segment {self.segment}")
        )
        text = f"{self.kind.value} on {where}"
        if self.parameter is not None:
            text += f" ({self.parameter}={self.value:g})"
        if self.at_s is not None:
            text += f" from {self.at_s:g} s"
        if self.duration_s is not None:
            text += f" for {self.duration_s:g} s"
        return text

    def to_dict(self) -> dict[str, Any]:
        """The scenario-file form of this fault (round-trips through :func:`fault_from_dict`)."""
        out: dict[str, Any] = {"kind": self.kind.value}
        if self.servo is not None:
            out["servo"] = self.servo
        if self.segment is not None:
            out["segment"] = self.segment
        if self.at_s is not None:
            out["at_s"] = self.at_s
        if self.parameter is not None:
            out[self.parameter] = self.value
        if self.duration_s is not None:
            out["duration_s"] = self.duration_s
        return out


def fault_from_dict(obj: object, path: str = "fault") -> Fault:
    """Validate one scenario entry; raises ConfigError naming ``path`` and the bad key."""
    if not isinstance(obj, Mapping):
        raise ConfigError(
            f"{path}: expected a mapping like {{kind: dead, servo: 3}}, got {_show(obj)}"
        )
    for key in obj:
        if not isinstance(key, str):
            raise ConfigError(f"{path}: keys must be strings, got {_show(key)}")
    if "kind" not in obj:
        raise ConfigError(f"{path}.kind: missing; one of {', '.join(FaultKind)}")
    raw_kind = obj["kind"]
    try:
        kind = FaultKind(raw_kind)
    except ValueError:
        raise ConfigError(
            f"{path}.kind: unknown fault kind {_show(raw_kind)}; known: {', '.join(FaultKind)}"
        ) from None
    parameter = PARAMETER_OF[kind]
    allowed: tuple[str, ...] = _COMMON_KEYS if kind not in LINE_KINDS else _LINE_KEYS
    allowed = (*allowed, parameter) if parameter is not None else allowed
    for key in obj:
        if key not in allowed:
            raise ConfigError(
                f"{path}.{key}: unknown key for a {kind.value!r} fault "
                f"(allowed: {', '.join(allowed)})"
            )
    servo, segment, at_s = obj.get("servo"), obj.get("segment"), obj.get("at_s")
    value = obj.get(parameter) if parameter is not None else None
    duration_s = obj.get("duration_s")
    problem = _check_fields(kind, servo, segment, at_s, value, duration_s)
    if problem is not None:
        key, message = problem
        raise ConfigError(f"{path}.{key}: {message}" if key else f"{path}: {message}")
    return Fault(kind, servo, segment, at_s, value, duration_s)


def parse_scenario(document: object) -> list[Fault]:
    """The faults of a parsed scenario document (``{"faults": [...]}``)."""
    if not isinstance(document, Mapping):
        raise ConfigError(
            f"expected a mapping with a 'faults' list at the top, got {_show(document)}"
        )
    for key in document:
        if key != "faults":
            raise ConfigError(f"{key}: unknown key (a scenario has only 'faults')")
    if "faults" not in document:
        raise ConfigError("faults: missing (a scenario is a mapping with a 'faults' list)")
    entries = document["faults"]
    if entries is None:
        return []
    if not isinstance(entries, list):
        raise ConfigError(f"faults: expected a list of faults, got {_show(entries)}")
    return [fault_from_dict(entry, f"faults[{i}]") for i, entry in enumerate(entries)]


def load_scenario(path: str | Path) -> list[Fault]:
    """Read and validate a YAML scenario file; errors start with the file name."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the fault scenario: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text: {exc.reason}") from None
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {' '.join(str(exc).split())}") from None
    try:
        return parse_scenario(document)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def check_targets(
    faults: Sequence[Fault],
    n_segments: int,
    servo_ids: Collection[int],
    path: str = "faults",
) -> None:
    """Every fault's servo or segment must exist on this robot (ConfigError naming the entry)."""
    for i, fault in enumerate(faults):
        if fault.servo is not None and fault.servo not in servo_ids:
            known = ", ".join(str(s) for s in sorted(servo_ids))
            raise ConfigError(
                f"{path}[{i}].servo: no servo with ID {fault.servo} on this robot (IDs: {known})"
            )
        if fault.segment is not None and fault.segment >= n_segments:
            raise ConfigError(
                f"{path}[{i}].segment: no segment {fault.segment} on this robot "
                f"(segments 0..{n_segments - 1})"
            )
