"""The daemon's configuration: a YAML file, validated at start, every error naming its key path.

No file at all is a valid configuration: the defaults drive the in-process simulated six-segment
robot (``bus.port: sim://wormd``), so ``wormd`` with no options runs anywhere. The defaults live
in one place, the field defaults of the frozen dataclasses below; ``deploy/wormd-sim.yaml`` spells
every key out with its default, ``deploy/wormd.yaml`` is the real robot.

A small generic loader walks the dataclasses' type hints (int, float, bool, str, ``Literal``,
``X | None``, tuples, ``dict[int, ...]``, nested dataclasses), so a section is declared once and
checked everywhere the same way:

- every error is a :class:`~wormcore.errors.ConfigError` of one line naming the key path and
  what was expected, with the file and line where the file is known:
  ``wormd.yaml:12: config key loop.period_s: expected a positive number of seconds, got 'fast'``;
- unknown keys are errors with the closest known key:
  ``unknown key grip.treshold_ma (did you mean grip.current_threshold_ma?)``;
- ints are accepted for floats, bools never for numbers, non-finite numbers never;
- duplicate keys in one mapping are errors (plain YAML silently keeps the last one), and
  ``1e-4`` is a number, as in YAML 1.2 (YAML 1.1 reads it as a string).

Each section checks its own ranges on construction, from the ``metadata`` of its fields (``min``,
``max``, ``exclusive_min``, ``exclusive_max``, ``choices``, ``unit``, ``help``) and its own
cross-field rules, raising a ``ValueError`` that names the key. What spans sections (the loop
period against the line's wire time, the simulator URL against the robot, the fault scenario
file) is checked by :func:`load_config`, :func:`config_from_mapping` and :func:`with_overrides`.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import os
import re
import types
import typing
import urllib.parse
from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Final, Literal

import yaml
from serial.serialutil import SerialException

from controller.bus.bus import BusConfig, ReadPlan
from sim.faults import check_targets, load_scenario
from sim.protocol_sim import parse_url
from wormcore import protocol as proto
from wormcore.errors import ConfigError
from wormcore.layout import SERVOS_PER_SEGMENT
from wormcore.params import Course, Geometry

__all__ = [
    "HEALTH_FIELDS",
    "SIM_PORT",
    "BusSection",
    "Config",
    "GaitConfig",
    "GripConfig",
    "HealthConfig",
    "LoggingConfig",
    "LoopConfig",
    "ModelConfig",
    "RefineConfig",
    "RelearnConfig",
    "RobotConfig",
    "SafetyConfig",
    "ServoCalibration",
    "SimConfig",
    "SocketConfig",
    "config_as_dict",
    "config_from_mapping",
    "control_period_s",
    "cycle_wire_time_s",
    "health_read_fields",
    "known_keys",
    "load_config",
    "sim_url",
    "with_overrides",
]

#: The port ``--sim`` selects: the in-process simulator.
SIM_PORT: Final = "sim://wormd"
#: The simulator's servo order within a segment (and the calibration's): near A, near C, far A,
#: far C.
SERVO_POSITIONS: Final = ("near A", "near C", "far A", "far C")
#: Registers of the present block (Flags 0x09, addresses 42..59): what a control cycle can read.
PRESENT_FIELDS: Final[tuple[str, ...]] = tuple(
    reg.name
    for reg in proto.REGISTERS
    if proto.REPLY_BLOCKS[proto.ReplySelect.PRESENT][0] <= reg.address
    and reg.end <= sum(proto.REPLY_BLOCKS[proto.ReplySelect.PRESENT])
)
#: What the loop cannot do without: health needs the position, grip sensing the current.
REQUIRED_READ_FIELDS: Final = ("present_position", "present_current")
#: What the loop reads from one servo every ``loop.full_read_every`` cycles, in place of its
#: read_fields: temperature and voltage too (one contiguous span, Flags 0x0F).
HEALTH_FIELDS: Final = ("present_temperature", "present_voltage")
#: sun_path of a Unix socket address holds 108 bytes, one of them the terminating NUL.
MAX_SOCKET_PATH_BYTES: Final = 107

_Part = str | int
_Parts = tuple[_Part, ...]


# ---------------------------------------------------------------------------------------------
# Errors with a key path


class _KeyPathError(ValueError):
    """A value a section cannot take, with its key path relative to where it was raised."""

    def __init__(self, parts: _Parts, message: str, *, unknown: bool = False) -> None:
        self.parts = parts
        self.message = message
        self.unknown = unknown
        super().__init__(self.render())

    def under(self, *prefix: _Part) -> _KeyPathError:
        return _KeyPathError((*prefix, *self.parts), self.message, unknown=self.unknown)

    def render(self) -> str:
        if not self.parts:
            return self.message
        key = _dotted(self.parts)
        if self.unknown:
            return f"unknown key {key} ({self.message})"
        return f"config key {key}: {self.message}"


def _dotted(parts: Iterable[_Part]) -> str:
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else part
    return out


def _show(value: object, limit: int = 60) -> str:
    """A value as a user wrote it (YAML spelling for null and booleans), kept short."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"
    if isinstance(value, list | tuple):
        items = ", ".join(_show(v, 20) for v in value[:6])
        text = f"[{items}{', ...' if len(value) > 6 else ''}]"
    elif isinstance(value, Mapping):
        keys = ", ".join(_show(k, 20) for k in list(value)[:6])
        text = f"a mapping ({keys}{', ...' if len(value) > 6 else ''})"
    else:
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------
# Field metadata: ranges, units and help, the one description of each key


def _spec(
    help_text: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    unit: str | None = None,
    choices: tuple[object, ...] | None = None,
    expected: str | None = None,
    octal: bool = False,
    nonempty: bool = False,
) -> dict[str, Any]:
    """The ``metadata`` of a config field (see the module docstring)."""
    meta: dict[str, Any] = {"help": help_text}
    if low is not None:
        meta["min"] = low
        meta["exclusive_min"] = low_open
    if high is not None:
        meta["max"] = high
        meta["exclusive_max"] = high_open
    for key, value in (("unit", unit), ("choices", choices), ("expected", expected)):
        if value is not None:
            meta[key] = value
    if octal:
        meta["octal"] = True
    if nonempty:
        meta["nonempty"] = True
    return meta


_UNIT_WORDS: Final[Mapping[str, str]] = {
    "s": "seconds",
    "mA": "mA",
    "mm": "mm",
    "deg": "degrees",
    "deg/s": "degrees per second",
    "Hz": "Hz",
    "N": "newtons",
}
#: Units read off a field name's suffix when its metadata gives none (names carry their units).
_UNIT_SUFFIXES: Final = (
    ("_deg_per_s", "deg/s"),
    ("_s", "s"),
    ("_ma", "mA"),
    ("_mm", "mm"),
    ("_deg", "deg"),
    ("_hz", "Hz"),
    ("_n", "N"),
)


def _unit_of(name: str, meta: Mapping[str, Any]) -> str | None:
    unit = meta.get("unit")
    if unit is None:
        unit = next((u for suffix, u in _UNIT_SUFFIXES if name.endswith(suffix)), None)
    return None if unit is None else _UNIT_WORDS.get(unit, unit)


def _strip_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) == 1:
            return inner[0]
    return tp


def _describe(tp: Any, meta: Mapping[str, Any], name: str) -> str:
    """What a key expects, e.g. "a positive number of seconds" or "one of 'hold', 'relax'"."""
    if "expected" in meta:
        return str(meta["expected"])
    tp = _strip_optional(tp)
    if "choices" in meta:
        return "one of " + ", ".join(_show(c) for c in meta["choices"])
    if tp is bool:
        return "true or false"
    if tp is int or tp is float:
        return _describe_number(tp, meta, name)
    if tp is str:
        return "a non-empty string" if meta.get("nonempty") else "a string"
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(_show(c) for c in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return "a list"
        return f"a list of {len(args)} values"
    if origin is dict or (isinstance(tp, type) and dataclasses.is_dataclass(tp)):
        return "a mapping"
    return repr(tp)


def _describe_number(tp: type, meta: Mapping[str, Any], name: str) -> str:
    unit = _unit_of(name, meta) if tp is float else None
    low, high = meta.get("min"), meta.get("max")
    low_open, high_open = meta.get("exclusive_min", False), meta.get("exclusive_max", False)
    noun = "integer" if tp is int else "number"
    positive = high is None and (
        (low == 0 and low_open) or (tp is int and low == 1 and not low_open)
    )
    text = f"a positive {noun}" if positive else ("an integer" if tp is int else "a number")
    if unit:
        text += f" of {unit}"
    if positive:
        return text
    if low is not None and high is not None:
        if not low_open and not high_open:
            return f"{text} in {low:g}..{high:g}"
        return (
            f"{text} {'>' if low_open else '>='} {low:g} and {'<' if high_open else '<='} {high:g}"
        )
    if low is not None:
        return f"{text} {'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f"{text} {'<' if high_open else '<='} {high:g}"
    return text


def _acceptable(value: object, meta: Mapping[str, Any]) -> bool:
    """Whether a value of the right type is within its field's range (``metadata``)."""
    if "choices" in meta and not any(
        type(value) is type(c) and value == c for c in meta["choices"]
    ):
        return False
    if "min" in meta or "max" in meta:
        if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
            return False
        if "min" in meta and not (
            value > meta["min"] if meta["exclusive_min"] else value >= meta["min"]
        ):
            return False
        if "max" in meta and not (
            value < meta["max"] if meta["exclusive_max"] else value <= meta["max"]
        ):
            return False
    nonempty = isinstance(value, str) and value and "\0" not in value
    return bool(nonempty) or not meta.get("nonempty")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    hints = _HINTS.get(cls)
    if hints is None:
        hints = _HINTS[cls] = typing.get_type_hints(cls)
    return hints


def _yaml_fields(cls: type) -> tuple[dataclasses.Field[Any], ...]:
    """The fields of a section that are YAML keys (not ``Config.source``)."""
    return tuple(
        f for f in dataclasses.fields(cls) if f.init and not f.metadata.get("internal", False)
    )


class _Section:
    """Base of the config sections: range checks from the metadata, then the section's own."""

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in _yaml_fields(type(self)):
            value = getattr(self, f.name)
            if value is not None and not _acceptable(value, f.metadata):
                expected = _describe(hints[f.name], f.metadata, f.name)
                raise _KeyPathError((f.name,), f"expected {expected}, got {_show(value)}")
        self._check()

    def _check(self) -> None:
        """Cross-field rules of the section; raise :class:`_KeyPathError` naming the key."""


# ---------------------------------------------------------------------------------------------
# The sections


@dataclass(frozen=True)
class ServoCalibration(_Section):
    """How one servo's goal follows its segment's angle: ``sign * theta / 2 + offset_deg``."""

    sign: int | None = field(
        default=None,
        metadata=_spec(
            "+1 or -1; null: the default sign of the servo's position in its segment",
            choices=(1, -1),
            expected="+1 or -1 (or null: the default sign of its position)",
        ),
    )
    offset_deg: float = field(
        default=0.0,
        metadata=_spec(
            "servo position (deg) at which the segment's angle is 0; measured per robot",
            low=-180.0,
            high=180.0,
        ),
    )


def _default_ids(segments: int) -> tuple[tuple[int, int, int, int], ...]:
    n = SERVOS_PER_SEGMENT
    return tuple((n * k + 1, n * k + 2, n * k + 3, n * k + 4) for k in range(segments))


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
class RobotConfig(_Section):
    """The robot: its segments, their servos, how each servo follows its segment's angle."""

    segments: int = field(
        default=6,
        metadata=_spec(
            "number of segments (peristalsis needs three; 31 x 4 servos use IDs up to 124)",
            low=3,
            high=31,
        ),
    )
    servo_ids: tuple[tuple[int, ...], ...] | None = field(
        default=None,
        metadata=_spec(
            "per segment (tail first) its 4 servo IDs: near A, near C, far A, far C; "
            "null: segment k uses 4k+1..4k+4"
        ),
    )
    signs: tuple[int, int, int, int] = field(
        default=(1, -1, -1, 1),
        metadata=_spec(
            "default sign per position in a segment (near A, near C, far A, far C): A joints "
            "turn +theta/2, C joints -theta/2, mirrored on the far side"
        ),
    )
    calibration: dict[int, ServoCalibration] = field(
        default_factory=dict,
        metadata=_spec("per servo ID: sign (overrides the position's) and offset_deg"),
    )
    geometry: Geometry = field(
        default_factory=Geometry, metadata=_spec("link geometry of a segment (see wormcore.params)")
    )

    def _check(self) -> None:
        if len(self.signs) != SERVOS_PER_SEGMENT:
            raise _KeyPathError(
                ("signs",), f"expected a list of 4 signs (+1 or -1), got {_show(self.signs)}"
            )
        for position, sign in enumerate(self.signs):
            if isinstance(sign, bool) or sign not in (1, -1):
                raise _KeyPathError(("signs", position), f"expected +1 or -1, got {_show(sign)}")
        if self.servo_ids is not None:
            self._check_ids(self.servo_ids)
        elif SERVOS_PER_SEGMENT * self.segments > proto.MAX_SERVO_ID:
            raise _KeyPathError(
                ("segments",),
                f"{self.segments} segments need servo IDs up to {4 * self.segments} with the "
                f"default numbering, but the largest servo ID is {proto.MAX_SERVO_ID}",
            )
        configured = self._layout
        for servo_id in self.calibration:
            if servo_id not in configured:
                raise _KeyPathError(
                    ("calibration", str(servo_id)),
                    f"no servo with ID {_show(servo_id)} is configured "
                    f"(robot servo IDs: {_id_ranges(configured)})",
                )

    def _check_ids(self, ids: tuple[tuple[int, ...], ...]) -> None:
        if len(ids) != self.segments:
            raise _KeyPathError(
                ("servo_ids",),
                f"expected {self.segments} lists of 4 servo IDs, one per segment tail first "
                f"(robot.segments is {self.segments}), got {len(ids)}",
            )
        seen: dict[int, tuple[int, int]] = {}
        for segment, group in enumerate(ids):
            if len(group) != SERVOS_PER_SEGMENT:
                raise _KeyPathError(
                    ("servo_ids", segment),
                    f"expected the 4 servo IDs of segment {segment} "
                    f"({', '.join(SERVO_POSITIONS)}), got {len(group)}: {_show(group)}",
                )
            for position, servo_id in enumerate(group):
                if (
                    isinstance(servo_id, bool)
                    or not isinstance(servo_id, int)
                    or not proto.MIN_SERVO_ID <= servo_id <= proto.MAX_SERVO_ID
                ):
                    raise _KeyPathError(
                        ("servo_ids", segment, position),
                        f"expected a servo ID in {proto.MIN_SERVO_ID}..{proto.MAX_SERVO_ID}, "
                        f"got {_show(servo_id)}",
                    )
                if servo_id in seen:
                    other = _dotted(("robot", "servo_ids", *seen[servo_id]))
                    raise _KeyPathError(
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
        if self.servo_ids is None:
            return _default_ids(self.segments)
        return tuple((g[0], g[1], g[2], g[3]) for g in self.servo_ids)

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
class BusSection(_Section):
    """The RS485 line (the ``bus`` section); :meth:`bus_config` is what the bus takes.

    A lost port (the USB adapter unplugged, the tty answering EIO: an error of the port itself,
    not a servo that does not answer) does not end the daemon: the loop stops sending, the servos
    hold their last goals with torque on, walking pauses (``holding``) and the port is reopened
    every ``reconnect_interval_s``, in a worker thread, while the loop keeps its period and the
    watchdog is pinged. Once it opens, the servos are taken over as at start (torque on, read
    whole, goals = the angles read). ``lost_exit_s`` > 0 gives up after that long lost: exit
    status 1, and systemd restarts wormd.
    """

    port: str = field(
        default=SIM_PORT,
        metadata=_spec(
            "a device path (/dev/ttyUSB0) or a pyserial URL; sim://NAME is the in-process "
            "simulator",
            nonempty=True,
            expected="a device path such as /dev/ttyUSB0 or a URL such as sim://wormd",
        ),
    )
    baud: int = field(
        default=115200,
        metadata=_spec(
            "line speed; the servos' baud rate register must agree",
            choices=tuple(sorted(proto.BAUD_RATE_CODES.values())),
        ),
    )
    return_delay_s: float = field(
        default=100e-6, metadata=_spec("the servos' reply delay (register 0x07)", low=0.0)
    )
    timeout_margin_s: float = field(
        default=0.005,
        metadata=_spec("adapter and scheduling latency on top of the wire time", low=0.0),
    )
    retries: int = field(
        default=2, metadata=_spec("extra attempts after a failed transaction", low=0, high=10)
    )
    echo: bool = field(
        default=False, metadata=_spec("the adapter hears its own transmission (one-wire)")
    )
    plausibility_check: bool = field(
        default=True, metadata=_spec("treat impossible register values as a corrupted reply")
    )
    rs485: bool = field(
        default=False,
        metadata=_spec("kernel RS485 mode (TIOCSRS485) for adapters that need it"),
    )
    low_latency: bool = field(
        default=True, metadata=_spec("ASYNC_LOW_LATENCY on the tty (no 16 ms FTDI latency)")
    )
    reconnect_interval_s: float = field(
        default=1.0,
        metadata=_spec(
            "while the port is lost (adapter unplugged, EIO) the robot holds its last goals and "
            "the port is reopened this often",
            low=0.05,
            high=60.0,
        ),
    )
    lost_exit_s: float = field(
        default=0.0,
        metadata=_spec(
            "after the port has been lost this long, wormd exits with status 1 (so that "
            "systemd restarts it); 0: retry for ever",
            low=0.0,
        ),
    )

    def _check(self) -> None:
        try:
            self.bus_config()
        except ValueError as exc:
            raise _KeyPathError((), str(exc)) from None
        if 0 < self.lost_exit_s < self.reconnect_interval_s:
            raise _KeyPathError(
                ("lost_exit_s",),
                f"{self.lost_exit_s:g} s gives up before the first reconnection attempt "
                f"(bus.reconnect_interval_s is {self.reconnect_interval_s:g} s); make it 0 "
                f"(retry for ever) or at least {self.reconnect_interval_s:g}",
            )

    def bus_config(self) -> BusConfig:
        """The line parameters :class:`~controller.bus.bus.Bus` takes."""
        return BusConfig(
            baud=self.baud,
            return_delay_s=self.return_delay_s,
            timeout_margin_s=self.timeout_margin_s,
            retries=self.retries,
            echo=self.echo,
            plausibility_check=self.plausibility_check,
        )

    @property
    def is_sim(self) -> bool:
        """True when the port is the in-process simulator (``sim://NAME``)."""
        return self.port.startswith("sim://")


@dataclass(frozen=True)
class LoopConfig(_Section):
    """The fixed-rate control loop."""

    period_s: float | None = field(
        default=None,
        metadata=_spec(
            "control period; null: the read plan's wire time x (1 + period_margin), at least "
            "min_period_s",
            low=0.0,
            low_open=True,
        ),
    )
    period_margin: float = field(
        default=0.1, metadata=_spec("slack on the wire time of a cycle", low=0.0)
    )
    min_period_s: float = field(
        default=0.01,
        metadata=_spec("shortest computed period", low=0.0, low_open=True),
    )
    read_fields: tuple[str, ...] = field(
        default=REQUIRED_READ_FIELDS,
        metadata=_spec("registers of the present block read from every servo each cycle"),
    )
    full_read_every: int = field(
        default=10,
        metadata=_spec(
            "every Nth cycle one servo (round robin) gets the whole present block; 0 disables",
            low=0,
        ),
    )
    summary_interval_s: float = field(
        default=1.0,
        metadata=_spec("one log summary line per this many seconds", low=0.0, low_open=True),
    )
    clock: Literal["real", "lockstep"] = field(
        default="real",
        metadata=_spec(
            "real: a cycle every period_s of wall time; lockstep: cycles back to back, time is "
            "cycles x period_s, shared with a simulator run with wormsim --lockstep (tests); "
            "in lockstep the clock stands after the first cycle until a command other than "
            "status, gaits or fault"
        ),
    )

    def _check(self) -> None:
        if not self.read_fields:
            raise _KeyPathError(
                ("read_fields",),
                f"expected a list of present-block registers, at least "
                f"{', '.join(REQUIRED_READ_FIELDS)}; got an empty list",
            )
        for index, name in enumerate(self.read_fields):
            if name not in PRESENT_FIELDS:
                close = difflib.get_close_matches(str(name), PRESENT_FIELDS, n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise _KeyPathError(
                    ("read_fields", index),
                    f"{_show(name)} is not a register of the present block{hint}; "
                    f"known: {', '.join(PRESENT_FIELDS)}",
                )
            if name in self.read_fields[:index]:
                raise _KeyPathError(("read_fields", index), f"{name} is listed twice")
        missing = [name for name in REQUIRED_READ_FIELDS if name not in self.read_fields]
        if missing:
            raise _KeyPathError(
                ("read_fields",),
                f"must include {', '.join(missing)} (health needs the position, grip sensing "
                f"the current), got {_show(self.read_fields)}",
            )

    def period_for(self, wire_time_s: float) -> float:
        """The control period for a cycle whose line time is ``wire_time_s``."""
        if self.period_s is not None:
            return self.period_s
        return max(self.min_period_s, wire_time_s * (1.0 + self.period_margin))


@dataclass(frozen=True)
class GripConfig(_Section):
    """Sensing a grip from motor current (the paper's method)."""

    # Between a servo moving freely (~150 mA with the simulator's RS601CR model) and one pressing
    # a few degrees into the wall (~280 mA at 4 deg of segment angle beyond contact): the widest
    # wall the segments can reach is then still gripped. Measure it on the real robot.
    current_threshold_ma: float = field(
        default=250.0,
        metadata=_spec(
            "a segment grips when the mean current of its servos passes this",
            low=0.0,
            low_open=True,
        ),
    )
    release_current_ma: float = field(
        default=180.0,
        metadata=_spec("hysteresis: a gripping segment stops gripping below this", low=0.0),
    )
    search_rate_deg_per_s: float = field(
        default=120.0,
        metadata=_spec(
            "how fast an expanding segment is driven outward while looking for the wall",
            low=0.0,
            low_open=True,
        ),
    )
    confirm_cycles: int = field(
        default=2,
        metadata=_spec("consecutive cycles over the threshold before a grip counts", low=1),
    )

    def _check(self) -> None:
        if not self.release_current_ma < self.current_threshold_ma:
            raise _KeyPathError(
                ("release_current_ma",),
                f"must be below grip.current_threshold_ma ({self.current_threshold_ma:g} mA) "
                f"for the grip's hysteresis, got {self.release_current_ma:g}",
            )


@dataclass(frozen=True)
class GaitConfig(_Section):
    """Gait execution."""

    default: str = field(
        default="two-motion", metadata=_spec("the gait walk uses unless told", nonempty=True)
    )
    step_timeout_s: float = field(
        default=2.0,
        metadata=_spec(
            "longest a step may take before it counts as failed", low=0.0, low_open=True
        ),
    )
    arrive_tolerance_deg: float = field(
        default=2.0,
        metadata=_spec(
            "a segment has arrived within this of its goal angle",
            low=0.0,
            low_open=True,
            high=90.0,
        ),
    )


@dataclass(frozen=True)
class SafetyConfig(_Section):
    """What the robot is left doing when things stop."""

    on_shutdown: Literal["hold", "relax"] = field(
        default="hold", metadata=_spec("what SIGTERM leaves the robot doing")
    )
    failed_segment: Literal["torque_off", "brake"] = field(
        default="torque_off", metadata=_spec("the passive state of a failed segment's servos")
    )


@dataclass(frozen=True)
class HealthConfig(_Section):
    """When a servo or segment counts as failed (see ``controller.robot.health``)."""

    dead_missed_cycles: int = field(
        default=3, metadata=_spec("replies missed in a row that fail a servo", low=1)
    )
    window_cycles: int = field(
        default=50, metadata=_spec("cycles over which lost replies are counted", low=2)
    )
    intermittent_fail_fraction: float = field(
        default=0.2,
        metadata=_spec(
            "fraction of lost replies in the window that fails a servo",
            low=0.0,
            low_open=True,
            high=1.0,
        ),
    )
    stuck_deg: float = field(
        default=10.0,
        metadata=_spec(
            "a servo this far from its siblings' angle (or a segment from its "
            "goal while contracting) is not moving",
            low=0.0,
            low_open=True,
        ),
    )
    stuck_cycles: int = field(default=2, metadata=_spec("cycles of that before the verdict", low=1))
    weak_ratio: float = field(
        default=0.7,
        metadata=_spec(
            "a pressing servo's load current below this fraction of its siblings' is weak",
            low=0.0,
            low_open=True,
            high=1.0,
        ),
    )
    press_min_load_ma: float = field(
        default=300.0,
        metadata=_spec("siblings' load current above which a weak verdict is possible", low=0.0),
    )
    limit_margin_deg: float = field(
        default=12.0,
        metadata=_spec(
            "a segment opening to the limit without load fails only if the others "
            "find the wall this far inside its reach",
            low=0.0,
        ),
    )
    step_evidence: int = field(
        default=1, metadata=_spec("steps of grip evidence that fail a segment", low=1)
    )


@dataclass(frozen=True)
class RelearnConfig(_Section):
    """Relearning a gait when a segment fails (``controller.daemon.learn``)."""

    enabled: bool = field(default=True, metadata=_spec("relearn and walk on after a failure"))
    budget_s: float = field(
        default=60.0,
        metadata=_spec("longest a relearning run may take", low=0.0, low_open=True),
    )
    trials: int | None = field(
        default=None,
        metadata=_spec(
            "trials of a relearning run; null: by the number of working segments", low=1
        ),
    )
    steps: int | None = field(
        default=None,
        metadata=_spec("steps per trial; null: by the number of working segments", low=1),
    )
    warm_start: bool = field(
        default=True,
        metadata=_spec(
            "start from the policy or gait walked before the failure (else from nothing)"
        ),
    )


#: The online refinement's exploring deviation never falls below this many angle levels.
REFINE_SIGMA_MIN_LEVELS = 0.3


@dataclass(frozen=True)
class RefineConfig(_Section):
    """Online refinement of a learned gait from measured steps (``controller.daemon.refine``)."""

    enabled: bool = field(
        default=True, metadata=_spec("keep learning from measured progress while walking")
    )
    explore_every_steps: int = field(
        default=12, metadata=_spec("gait steps between two exploring excursions", low=1)
    )
    explore_steps: int = field(
        default=2, metadata=_spec("exploring steps per excursion; 0: never explore", low=0)
    )
    sigma_levels: float = field(
        default=0.6,
        metadata=_spec(
            "deviation of the exploring samples, in angle levels", low=REFINE_SIGMA_MIN_LEVELS
        ),
    )
    trial_steps: int = field(
        default=8,
        metadata=_spec("steps a candidate gait is walked (and the walking gait measured)", low=2),
    )
    switch_margin: float = field(
        default=0.05,
        metadata=_spec("a candidate must be this fraction faster (mm/s) to be kept", low=0.0),
    )
    save: bool = field(
        default=True, metadata=_spec("save a gait switched to in the state directory")
    )


@dataclass(frozen=True)
class SocketConfig(_Section):
    """The Unix socket of the JSON-lines API."""

    path: str | None = field(
        default=None,
        metadata=_spec("socket path; null: the daemon's default", nonempty=True),
    )
    mode: int = field(
        default=0o660,
        metadata=_spec(
            "permissions of the socket file (octal)",
            low=0,
            high=0o777,
            octal=True,
            expected="a file mode such as 0660 (octal, at most 0777)",
        ),
    )
    max_clients: int = field(default=64, metadata=_spec("connections served at once", low=1))
    watch_queue_lines: int = field(
        default=256,
        metadata=_spec("a watcher that falls this many lines behind is dropped", low=1),
    )
    telemetry_hz: float = field(
        default=10.0,
        metadata=_spec("telemetry lines per second to watchers", low=0.0, low_open=True),
    )

    def _check(self) -> None:
        if self.path is None:
            return
        size = len(self.path.encode("utf-8", "surrogateescape"))
        if size > MAX_SOCKET_PATH_BYTES:
            raise _KeyPathError(
                ("path",),
                f"a Unix socket path has at most {MAX_SOCKET_PATH_BYTES} bytes, "
                f"got {size}: {_show(self.path)}",
            )


@dataclass(frozen=True)
class LoggingConfig(_Section):
    """Logging (structlog)."""

    level: Literal["debug", "info", "warning", "error"] = field(
        default="info", metadata=_spec("least severe level logged")
    )
    format: Literal["auto", "json", "console"] = field(
        default="auto",
        metadata=_spec("auto: console on a terminal, JSON otherwise (e.g. under systemd)"),
    )


@dataclass(frozen=True)
class ModelConfig(_Section):
    """The onboard kinematic model: the course the gaits are made for and learned in.

    The gait executor presses a gripping segment as far beyond the wall it finds as the gait's
    angle lies beyond this course's contact angle; odometry starts from it too.
    """

    course: Course = field(
        default_factory=Course,
        metadata=_spec("the nominal running course (see wormcore.params.Course)"),
    )


@dataclass(frozen=True)
class SimConfig(_Section):
    """The simulator: the in-process one (``course``, ``seed``, ``wire_time``, ``faults``: used
    only when ``bus.port`` is ``sim://...``), or the control socket of a separate one
    (``control_socket``: a ``wormsim --pty --control PATH`` on ``bus.port``'s terminal), through
    which the ``fault`` command injects, at a time or at a gait step (see ``sim.control``)."""

    course: Course = field(
        default_factory=Course, metadata=_spec("the simulated running course (see wormcore.params)")
    )
    seed: int = field(default=0, metadata=_spec("seed of every random fault effect", low=0))
    wire_time: bool = field(
        default=True,
        metadata=_spec("replies take their real wire time (bytes x 10 / baud + return delay)"),
    )
    faults: str | None = field(
        default=None,
        metadata=_spec(
            "a YAML fault scenario (sim.faults); a relative path is relative to the config file",
            nonempty=True,
        ),
    )
    control_socket: str | None = field(
        default=None,
        metadata=_spec(
            "the control socket of a wormsim --pty --control PATH on bus.port (fault injection)",
            nonempty=True,
        ),
    )


@dataclass(frozen=True)
class Config(_Section):
    """The whole configuration: one field per YAML section."""

    robot: RobotConfig = field(default_factory=RobotConfig, metadata=_spec("the robot"))
    bus: BusSection = field(default_factory=BusSection, metadata=_spec("the RS485 line"))
    loop: LoopConfig = field(default_factory=LoopConfig, metadata=_spec("the control loop"))
    grip: GripConfig = field(default_factory=GripConfig, metadata=_spec("grip sensing"))
    gait: GaitConfig = field(default_factory=GaitConfig, metadata=_spec("gait execution"))
    safety: SafetyConfig = field(default_factory=SafetyConfig, metadata=_spec("safe states"))
    health: HealthConfig = field(default_factory=HealthConfig, metadata=_spec("failure detection"))
    relearn: RelearnConfig = field(
        default_factory=RelearnConfig, metadata=_spec("relearning after a failure")
    )
    refine: RefineConfig = field(
        default_factory=RefineConfig, metadata=_spec("online refinement of a learned gait")
    )
    socket: SocketConfig = field(default_factory=SocketConfig, metadata=_spec("the socket API"))
    logging: LoggingConfig = field(default_factory=LoggingConfig, metadata=_spec("logging"))
    model: ModelConfig = field(
        default_factory=ModelConfig, metadata=_spec("the onboard kinematic model")
    )
    sim: SimConfig = field(default_factory=SimConfig, metadata=_spec("the simulator"))
    state_dir: str | None = field(
        default=None,
        metadata=_spec("learned gaits and other state; null: the daemon's default", nonempty=True),
    )
    source: str | None = field(
        default=None, compare=False, metadata={"internal": True, "help": "the file it came from"}
    )


# ---------------------------------------------------------------------------------------------
# The generic loader


def _load(tp: Any, value: object, parts: _Parts, meta: Mapping[str, Any]) -> Any:
    """``value`` (parsed YAML) as type ``tp``, or a :class:`_KeyPathError` naming ``parts``."""
    name = next((p for p in reversed(parts) if isinstance(p, str)), "")
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def wrong() -> _KeyPathError:
        return _KeyPathError(parts, f"expected {_describe(tp, meta, name)}, got {_show(value)}")

    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        inner = _strip_optional(tp)
        if inner is tp:
            raise TypeError(f"config schema: unsupported union {tp!r} at {_dotted(parts)}")
        return _load(inner, value, parts, meta)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return _load_dataclass(tp, value, parts)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise wrong()
    if tp is int:
        if meta.get("octal") and isinstance(value, str):
            digits = value.strip().lower().removeprefix("0o")
            if digits and all(c in "01234567" for c in digits):
                return int(digits, 8)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise wrong()
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                raise wrong() from None
            if math.isfinite(number):
                return number
        raise wrong()
    if tp is str:
        if isinstance(value, str):
            return value
        raise wrong()
    if origin is Literal:
        for choice in args:
            if type(value) is type(choice) and value == choice:
                return choice
        problem = wrong()
        if isinstance(value, str):
            words = {str(c).lower(): str(c) for c in args}
            close = difflib.get_close_matches(value.lower(), list(words), n=1)
            if close:
                problem = _KeyPathError(
                    parts, f"{problem.message} (did you mean {words[close[0]]!r}?)"
                )
        raise problem
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise wrong()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_load(args[0], item, (*parts, i), {}) for i, item in enumerate(value))
        if len(value) != len(args):
            raise _KeyPathError(
                parts, f"expected a list of {len(args)} values, got {len(value)}: {_show(value)}"
            )
        return tuple(
            _load(a, item, (*parts, i), {})
            for i, (a, item) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        return _load_dict(args[0], args[1], value, parts)
    raise TypeError(f"config schema: unsupported type {tp!r} at {_dotted(parts)}")


def _load_dict(key_tp: Any, value_tp: Any, value: object, parts: _Parts) -> dict[Any, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise _KeyPathError(parts, f"expected a mapping, got {_show(value)}")
    if key_tp is not int:
        raise TypeError(f"config schema: unsupported key type {key_tp!r} at {_dotted(parts)}")
    out: dict[Any, Any] = {}
    for raw_key, item in value.items():
        key_parts = (*parts, raw_key if isinstance(raw_key, str) else _show(raw_key))
        if isinstance(raw_key, str) and re.fullmatch(r"\s*[+-]?[0-9]{1,18}\s*", raw_key):
            key = int(raw_key)  # JSON (and config_as_dict) spell integer keys as strings
        elif isinstance(raw_key, int) and not isinstance(raw_key, bool):
            key = raw_key
        else:
            raise _KeyPathError(key_parts, f"expected an integer key, got {_show(raw_key)}")
        key_parts = (*parts, str(key))
        if key in out:
            raise _KeyPathError(key_parts, f"given twice (once as {_show(raw_key)})")
        out[key] = _load(value_tp, item, key_parts, {})
    return out


def _load_dataclass(cls: type, value: object, parts: _Parts) -> Any:
    if value is None:
        value = {}  # a section with every key commented out
    if not isinstance(value, Mapping):
        keys = ", ".join(f.name for f in _yaml_fields(cls))
        raise _KeyPathError(
            parts, f"expected a mapping with keys such as {keys}, got {_show(value)}"
        )
    by_name = {f.name: f for f in _yaml_fields(cls)}
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for key, item in value.items():
        known = by_name.get(key) if isinstance(key, str) else None
        if known is None:
            raise _unknown_key(cls, parts, key)
        kwargs[known.name] = _load(hints[known.name], item, (*parts, known.name), known.metadata)
    try:
        return cls(**kwargs)
    except _KeyPathError as exc:
        raise exc.under(*parts) from None
    except ValueError as exc:  # wormcore.params dataclasses check themselves
        raise _KeyPathError(parts, str(exc)) from None


def _unknown_key(cls: type, parts: _Parts, key: object) -> _KeyPathError:
    name = key if isinstance(key, str) else _show(key)
    siblings = [f.name for f in _yaml_fields(cls)]
    close = difflib.get_close_matches(name, siblings, n=1, cutoff=0.6)
    if close:
        hint = f"did you mean {_dotted((*parts, close[0]))}?"
    else:
        elsewhere = [k for k in known_keys() if k.rsplit(".", 1)[-1] == name]
        if elsewhere:
            hint = f"did you mean {elsewhere[0]}?"
        else:
            where = f" of {_dotted(parts)}" if parts else ""
            hint = f"known keys{where}: {', '.join(siblings)}"
    return _KeyPathError((*parts, name), hint, unknown=True)


@functools.cache
def known_keys() -> tuple[str, ...]:
    """Every key path the config knows, e.g. ``grip.current_threshold_ma``, in schema order.

    Mappings keyed by the user (``robot.calibration``) appear as one key.
    """

    def walk(cls: type, parts: _Parts) -> Iterable[str]:
        hints = _hints(cls)
        for f in _yaml_fields(cls):
            tp = _strip_optional(hints[f.name])
            if isinstance(tp, type) and dataclasses.is_dataclass(tp):
                yield from walk(tp, (*parts, f.name))
            else:
                yield _dotted((*parts, f.name))

    return tuple(walk(Config, ()))


# ---------------------------------------------------------------------------------------------
# Whole-config checks


def health_read_fields(config: Config) -> tuple[str, ...]:
    """The registers of the round-robin health read: ``loop.read_fields`` and HEALTH_FIELDS."""
    return tuple(dict.fromkeys((*config.loop.read_fields, *HEALTH_FIELDS)))


def cycle_wire_time_s(config: Config, *, mean: bool = False) -> float:
    """Line time of one control cycle: every goal in one packet, then the read of every servo.

    Every ``loop.full_read_every`` cycles one servo's read covers ``health_read_fields`` instead
    (its temperature and voltage too): by default the time of such a cycle, the longest, which
    the period must fit; with ``mean=True`` the average over the cycles.
    """
    bus = config.bus.bus_config()
    ids = config.robot.all_servo_ids()
    plan = ReadPlan(ids, config.loop.read_fields)
    wire_s = plan.wire_time_s(bus)
    every = config.loop.full_read_every
    if every > 0:
        health = ReadPlan(ids[:1], health_read_fields(config))
        extra_s = bus.wire_time_s(health.request_bytes, health.reply_bytes) - bus.wire_time_s(
            plan.request_bytes, plan.reply_bytes
        )
        wire_s += extra_s / every if mean else extra_s
    return wire_s


def control_period_s(config: Config) -> float:
    """The loop's period: ``loop.period_s``, else computed from the wire time of a cycle.

    The in-process simulator without wire time answers at once, so its computed period is
    ``loop.min_period_s``.
    """
    instant = config.bus.is_sim and not config.sim.wire_time
    return config.loop.period_for(0.0 if instant else cycle_wire_time_s(config))


def sim_url(config: Config) -> str:
    """The ``sim://`` URL that opens the simulator this config describes (bus.port + sim)."""
    if not config.bus.is_sim:
        raise ValueError(f"bus.port {config.bus.port!r} is not a sim:// URL")
    parsed = parse_url(config.bus.port)
    options = {
        "segments": str(config.robot.segments),
        "seed": str(config.sim.seed),
        "wire_time": "1" if config.sim.wire_time else "0",
        "baud": str(config.bus.baud),
        "echo": "1" if config.bus.echo else "0",
    }
    faults = config.sim.faults or parsed.options.get("faults")
    if faults:
        options["faults"] = str(faults)
    return f"sim://{parsed.name}?{urllib.parse.urlencode(options)}"


def _check_config(config: Config) -> None:
    """The checks that span sections (and read the fault scenario file)."""
    robot, loop, bus = config.robot, config.loop, config.bus
    if bus.is_sim:
        _check_sim(config)
        if config.sim.control_socket is not None:
            raise _KeyPathError(
                ("sim", "control_socket"),
                f"is for a separate simulator (wormsim --pty --control PATH on bus.port's "
                f"terminal); with bus.port {bus.port} faults go to the in-process simulator: "
                "leave it null",
            )
    if loop.period_s is not None and not (bus.is_sim and not config.sim.wire_time):
        wire_s = cycle_wire_time_s(config)
        if loop.period_s < wire_s:
            raise _KeyPathError(
                ("loop", "period_s"),
                f"{loop.period_s:g} s is shorter than one control cycle on the line "
                f"({wire_s:.4f} s: {len(robot.all_servo_ids())} servos reading "
                f"{', '.join(loop.read_fields)} at {bus.baud} baud); make it longer, raise "
                "bus.baud, or leave it null to compute it",
            )


def _check_sim(config: Config) -> None:
    robot, bus, sim = config.robot, config.bus, config.sim
    try:
        url = parse_url(bus.port)
    except (SerialException, ValueError) as exc:
        raise _KeyPathError(("bus", "port"), str(exc)) from None
    implied: dict[str, tuple[str, object]] = {
        "segments": ("robot.segments", robot.segments),
        "seed": ("sim.seed", sim.seed),
        "wire_time": ("sim.wire_time", sim.wire_time),
        "baud": ("bus.baud", bus.baud),
        "echo": ("bus.echo", bus.echo),
        "faults": ("sim.faults", sim.faults),
    }
    for option, value in url.options.items():
        key, configured = implied[option]
        if option == "faults" and configured is None:
            continue
        if value != configured:
            raise _KeyPathError(
                ("bus", "port"),
                f"{bus.port} asks for {option}={_show(value)}, but {key} is "
                f"{_show(configured)}; give it in one place",
            )
    if robot.ids_by_segment() != _default_ids(robot.segments):
        raise _KeyPathError(
            ("robot", "servo_ids"),
            f"the simulator's servos have IDs 4k+1..4k+4 (1..{4 * robot.segments}); "
            f"with bus.port {bus.port} leave robot.servo_ids null",
        )
    if sim.faults is not None:
        try:
            faults = load_scenario(sim.faults)
            check_targets(faults, robot.segments, set(robot.all_servo_ids()))
        except ConfigError as exc:
            raise _KeyPathError(("sim", "faults"), str(exc)) from None


# ---------------------------------------------------------------------------------------------
# Reading files


class _Loader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys and reads ``1e-4`` as a number (as YAML 1.2)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Hashable, Any]:
        seen: set[tuple[str, str]] = set()
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag.endswith(":merge"):
                continue
            ident = (key_node.tag, key_node.value)
            if ident in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"found duplicate key {key_node.value!r}",
                    key_node.start_mark,
                )
            seen.add(ident)
        return super().construct_mapping(node, deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _line_of(text: str, parts: _Parts) -> int | None:
    """Line (1-based) of the deepest key of ``parts`` found in the YAML text."""
    try:
        node = yaml.compose(text, Loader=_Loader)
    except (yaml.YAMLError, ValueError, RecursionError):
        return None
    line: int | None = None
    for part in parts:
        if isinstance(node, yaml.MappingNode):
            for key_node, value_node in node.value:
                if isinstance(key_node, yaml.ScalarNode) and key_node.value == str(part):
                    line, node = key_node.start_mark.line + 1, value_node
                    break
            else:
                break
        elif isinstance(node, yaml.SequenceNode) and isinstance(part, int):
            if part >= len(node.value):
                break
            node = node.value[part]
            line = node.start_mark.line + 1
        else:
            break
    return line


def _yaml_error(name: str, exc: yaml.YAMLError) -> ConfigError:
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f"{name}:{mark.line + 1}:{mark.column + 1}" if mark is not None else name
        problem = exc.problem or exc.context or "unreadable"
        context = ""
        if exc.context and exc.problem and exc.context_mark is not None:
            context = f" ({exc.context} at line {exc.context_mark.line + 1})"
        return ConfigError(f"{where}: invalid YAML: {problem}{context}")
    return ConfigError(f"{name}: invalid YAML: {' '.join(str(exc).split())}")


def load_config(path: str | os.PathLike[str] | None) -> Config:
    """Read and validate a YAML config file; ``None`` gives the defaults (the simulator).

    An empty file (or one of comments only) is the defaults too. Every problem is one
    :class:`ConfigError` line starting with the file name (and line where it is known).
    """
    if path is None:
        return Config()
    name = os.fspath(path)
    try:
        raw = Path(name).read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"config file {name} not found") from None
    except IsADirectoryError:
        raise ConfigError(f"config file {name} is a directory, not a file") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {name}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{name}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as exc:
        raise _yaml_error(name, exc) from None
    except RecursionError:
        raise ConfigError(f"{name}: invalid YAML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer beyond Python's digit limit
        raise ConfigError(f"{name}: invalid YAML: {exc}") from None
    return _build(data, name, text)


def config_from_mapping(data: object, source: str | None = None) -> Config:
    """Validate an already parsed config (``None`` is the defaults).

    ``source`` names the file it came from: it prefixes the errors, relative ``sim.faults``
    paths are resolved against its directory, and it is kept as ``Config.source``.
    """
    return _build(data, source, None)


def _build(data: object, source: str | None, text: str | None) -> Config:
    try:
        if data is None:
            data = {}
        if not isinstance(data, Mapping):
            sections = ", ".join(f.name for f in _yaml_fields(Config))
            raise _KeyPathError(
                (),
                f"expected a mapping of sections ({sections}) at the top level, got {_show(data)}",
            )
        config: Config = _load_dataclass(Config, data, ())
        faults = config.sim.faults
        if source is not None and faults is not None and not os.path.isabs(faults):
            base = os.path.dirname(os.path.abspath(source))
            resolved = os.path.normpath(os.path.join(base, faults))
            config = dataclasses.replace(
                config, sim=dataclasses.replace(config.sim, faults=resolved)
            )
        config = dataclasses.replace(config, source=source)
        _check_config(config)
    except _KeyPathError as exc:
        line = _line_of(text, exc.parts) if text is not None and exc.parts else None
        where = f"{source}:{line}: " if line is not None else (f"{source}: " if source else "")
        raise ConfigError(f"{where}{exc.render()}") from None
    return config


# ---------------------------------------------------------------------------------------------
# Command-line overrides and export


def _replaced(section: Any, name: str, **changes: Any) -> Any:
    try:
        return dataclasses.replace(section, **changes)
    except _KeyPathError as exc:
        raise exc.under(name) from None


def with_overrides(
    config: Config,
    *,
    port: str | os.PathLike[str] | None = None,
    sim: bool = False,
    socket_path: str | os.PathLike[str] | None = None,
    state_dir: str | os.PathLike[str] | None = None,
) -> Config:
    """The config with the command line's choices (which win over the file's), re-validated.

    ``sim=True`` (``--sim``) sets the port to :data:`SIM_PORT`; it excludes ``port``.
    """
    if sim and port is not None:
        raise ConfigError("give either a port (--port) or the simulator (--sim), not both")
    given = [
        flag
        for flag, value in (
            ("--port", port),
            ("--sim", sim or None),
            ("--socket", socket_path),
            ("--state-dir", state_dir),
        )
        if value is not None
    ]
    if not given:
        return config
    try:
        bus, socket = config.bus, config.socket
        if sim or port is not None:
            bus = _replaced(bus, "bus", port=SIM_PORT if sim or port is None else os.fspath(port))
        if socket_path is not None:
            socket = _replaced(socket, "socket", path=os.fspath(socket_path))
        changes: dict[str, Any] = {"bus": bus, "socket": socket}
        if state_dir is not None:
            changes["state_dir"] = os.fspath(state_dir)
        new = dataclasses.replace(config, **changes)
        _check_config(new)
    except _KeyPathError as exc:
        where = f"{config.source}: " if config.source else ""
        raise ConfigError(f"{where}{exc.render()} (with {' '.join(given)})") from None
    return new


def _plain(value: object, meta: Mapping[str, Any]) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: _plain(getattr(value, f.name), f.metadata) for f in _yaml_fields(type(value))
        }
    if isinstance(value, tuple | list):
        return [_plain(item, {}) for item in value]
    if isinstance(value, Mapping):
        return {str(key): _plain(item, {}) for key, item in value.items()}
    if meta.get("octal") and isinstance(value, int):
        return f"{value:04o}"
    return value


def config_as_dict(config: Config) -> dict[str, Any]:
    """The config as plain JSON-able data (string keys, lists, the socket mode as "0660").

    It round-trips: ``config_from_mapping(config_as_dict(c)) == c``. ``source`` is left out
    (it is not a key).
    """
    plain: dict[str, Any] = _plain(config, {})
    return plain
