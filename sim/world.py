"""The world the simulated robot lives in, apart from the onboard model the daemon uses.

The daemon judges its servos by a model (``wormcore.params.ServoSpec``: idle, moving and stall
current, stiffness, torque). Real servos differ from it, and from each other. A :class:`World`
says how the simulated ones differ, so that every procedure and detector can be tried against
servos unlike the model the daemon assumes:

- ``servo``: the world's servo physics (a ``ServoSpec``: stiffness, so the current per degree
  pressed past the wall, stall, idle and moving current, torque, speed) instead of the model's;
- ``servos``: per servo (by the ID the config gives its place, 4k+1..4k+4 by default) a
  :class:`ServoWorld`: a current gain and offset, a zero offset, its own idle current;
- the line: ``reply_latency_s`` (the adapter's latency, on every reply), ``echo`` (the adapter
  echoes the host's bytes whatever ``bus.echo`` says), ``powered`` (False: no servo answers),
  ``servo_baud`` (the baud the servos listen at; the host's line must match it);
- the servos at power-on: ``power_on_goal`` (``zero``: the goal register holds 0, so enabling
  torque jumps, as on a servo whose goal was never preset), ``servo_ids`` (the IDs the servos
  really have: duplicates collide on the line, ``null`` entries are missing servos) and
  ``extra_servo_ids`` (servos on the line that belong to no segment);
- ``course``: the wall, instead of the scenario's or the config's.

:meth:`World.default` is today's simulator exactly. :func:`world_from_mapping` reads the
``world:`` section of a scenario (or any parsed YAML) and :func:`load_world` a YAML file; every
error is a :class:`~wormcore.errors.ConfigError` naming the key path (unknown keys too, with a
did-you-mean), as the daemon's config errors do. ``docs/harness.md`` lists every key.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Final, Literal

from wormcore.errors import ConfigError
from wormcore.layout import SERVOS_PER_SEGMENT
from wormcore.params import Course, ServoSpec
from wormcore.protocol import BAUD_RATE_CODES, MAX_SERVO_ID, MIN_SERVO_ID
from wormcore.settings import (
    KeyPathError,
    Section,
    load_dataclass,
    located,
    read_yaml_file,
    show,
    spec,
)

__all__ = [
    "POWER_ON_GOALS",
    "ServoWorld",
    "World",
    "check_world",
    "load_world",
    "world_from_mapping",
]

#: What the goal register holds at power-on and after a reboot.
PowerOnGoal = Literal["present", "zero"]
POWER_ON_GOALS: Final[tuple[str, ...]] = ("present", "zero")
_BAUDS: Final[tuple[int, ...]] = tuple(sorted(BAUD_RATE_CODES.values()))
_ID_RANGE: Final = f"an ID in {MIN_SERVO_ID}..{MAX_SERVO_ID}"


@dataclass(frozen=True)
class ServoWorld(Section):
    """How one real servo differs from the world's servo physics (all 1 or 0: it does not)."""

    current_gain: float = field(
        default=1.0,
        metadata=spec(
            "multiplies the load current it reports (all of it above idle: pressing, moving)",
            low=0.0,
        ),
    )
    current_offset_ma: float = field(
        default=0.0,
        metadata=spec(
            "a constant extra current while its torque is on (e.g. servos fighting each other)"
        ),
    )
    zero_offset_deg: float = field(
        default=0.0,
        metadata=spec(
            "its shaft's zero is off by this many servo degrees: the position it reports is "
            "the mechanism's plus this",
            low=-120.0,
            high=120.0,
        ),
    )
    idle_current_ma: float | None = field(
        default=None,
        metadata=spec("its own idle current (null: the world's servo.idle_current_ma)", low=0.0),
    )


@dataclass(frozen=True)
class World(Section):
    """The simulated world (see the module docstring); ``World()`` is today's simulator."""

    servo: ServoSpec | None = field(
        default=None,
        metadata=spec("the world's servo physics (null: the onboard model's, wormcore.params)"),
    )
    servos: dict[int, ServoWorld] = field(
        default_factory=dict,
        metadata=spec("per servo, by the ID the config gives its place: how it differs"),
    )
    reply_latency_s: float = field(
        default=0.0,
        metadata=spec("extra latency of every reply (the adapter's)", low=0.0, high=1.0),
    )
    echo: bool | None = field(
        default=None,
        metadata=spec(
            "the adapter echoes the host's bytes (null: as the simulator is told, bus.echo)"
        ),
    )
    power_on_goal: PowerOnGoal = field(
        default="present",
        metadata=spec("what the goal register holds at power-on and after a reboot"),
    )
    powered: bool = field(
        default=True, metadata=spec("false: the servos have no power (nothing answers)")
    )
    servo_baud: int | None = field(
        default=None,
        metadata=spec(
            "the baud the servos listen at, their ROM setting (null: the line's)",
            choices=_BAUDS,
        ),
    )
    servo_ids: tuple[tuple[int | None, ...], ...] | None = field(
        default=None,
        metadata=spec(
            "the IDs the servos really have, per segment (null entries, or fewer: missing; "
            "duplicates collide)"
        ),
    )
    extra_servo_ids: tuple[int, ...] = field(
        default=(), metadata=spec("IDs of servos on the line that belong to no segment")
    )
    course: Course | None = field(
        default=None, metadata=spec("the wall (null: the scenario's or sim.course)")
    )

    @classmethod
    def default(cls) -> World:
        """Today's simulator: the onboard model's physics, no latency, the configured line."""
        return cls()

    @property
    def is_default(self) -> bool:
        return self == World()

    def servo_world(self, servo_id: int) -> ServoWorld:
        """How the servo in the place of configured ID ``servo_id`` differs (default: not)."""
        return self.servos.get(servo_id, _SAME)

    def _check(self) -> None:
        for sid in self.servos:
            if not MIN_SERVO_ID <= sid <= MAX_SERVO_ID:
                raise KeyPathError(("servos", str(sid)), f"expected {_ID_RANGE} as the key")
        if self.servo is not None:
            _check_servo(self.servo)
        if self.servo_ids is not None:
            for k, row in enumerate(self.servo_ids):
                if len(row) > SERVOS_PER_SEGMENT:
                    raise KeyPathError(
                        ("servo_ids", k),
                        f"a segment has {SERVOS_PER_SEGMENT} servos, got {len(row)} IDs: "
                        f"{show(list(row))} (servos in no segment: extra_servo_ids)",
                    )
                for slot, real in enumerate(row):
                    if real is not None and not MIN_SERVO_ID <= real <= MAX_SERVO_ID:
                        raise KeyPathError(
                            ("servo_ids", k, slot), f"expected {_ID_RANGE} or null, got {real}"
                        )
        for i, sid in enumerate(self.extra_servo_ids):
            if not MIN_SERVO_ID <= sid <= MAX_SERVO_ID:
                raise KeyPathError(("extra_servo_ids", i), f"expected {_ID_RANGE}, got {sid}")


_SAME: Final = ServoWorld()


def _check_servo(servo: ServoSpec) -> None:
    """The currents a ServoSpec does not check itself (its own ValueErrors come first)."""
    if not servo.idle_current_ma >= 0.0:
        raise KeyPathError(
            ("servo", "idle_current_ma"),
            f"expected a number of mA >= 0, got {show(servo.idle_current_ma)}",
        )
    if not servo.moving_current_ma >= servo.idle_current_ma:
        raise KeyPathError(
            ("servo", "moving_current_ma"),
            f"expected at least idle_current_ma ({servo.idle_current_ma:g}), "
            f"got {show(servo.moving_current_ma)}",
        )
    if not servo.stall_current_ma > servo.idle_current_ma:
        raise KeyPathError(
            ("servo", "stall_current_ma"),
            f"expected more than idle_current_ma ({servo.idle_current_ma:g}), "
            f"got {show(servo.stall_current_ma)}",
        )
    if not servo.supply_voltage_v > 0.0:
        raise KeyPathError(
            ("servo", "supply_voltage_v"),
            f"expected a positive number of volts, got {show(servo.supply_voltage_v)}",
        )


def _parts(path: str) -> tuple[str, ...]:
    return tuple(part for part in path.split(".") if part)


def world_from_mapping(data: object, path: str = "world") -> World:
    """The world a parsed YAML mapping describes (``None``: the default world).

    ``path`` is the key path of the mapping (``world`` in a scenario, ``sim.world`` ...): every
    error is a ConfigError naming the key below it, e.g. ``config key world.servos.5.current_gain:
    expected a number >= 0, got -1``."""
    try:
        return _load(data, _parts(path))
    except KeyPathError as exc:
        raise ConfigError(exc.render()) from None


def _load(data: object, parts: tuple[str, ...]) -> World:
    world: World = load_dataclass(World, data, parts)
    return world


def load_world(path: str | os.PathLike[str]) -> World:
    """The world of a YAML file: a mapping under a top-level ``world:`` key, or the mapping
    itself. Errors are one ConfigError line starting with the file name (and line)."""
    name = os.fspath(path)
    try:
        data, text = read_yaml_file(name)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("config file", "world file", 1)) from None
    parts: tuple[str, ...] = ()
    if isinstance(data, Mapping) and set(data) == {"world"}:
        data, parts = data["world"], ("world",)
    try:
        return _load(data, parts)
    except KeyPathError as exc:
        raise located(exc, name, text) from None


def check_world(
    world: World,
    n_segments: int,
    servo_ids: Collection[int],
    path: str = "world",
    source: str | os.PathLike[str] | None = None,
) -> None:
    """The world must fit the robot: ``servo_ids`` rows for its segments at most, ``servos``
    keys among the configured IDs (``servo_ids``); a ConfigError names the key (under ``path``),
    after the file it came from (``source``) if given."""
    prefix = _parts(path)
    where = f"{os.fspath(source)}: " if source is not None else ""
    try:
        if world.servo_ids is not None and len(world.servo_ids) > n_segments:
            raise KeyPathError(
                ("servo_ids",),
                f"{len(world.servo_ids)} segments given, the robot has {n_segments} "
                "(servos in no segment: extra_servo_ids)",
            )
        for sid in world.servos:
            if sid not in servo_ids:
                known = _id_list(servo_ids)
                raise KeyPathError(
                    ("servos", str(sid)), f"no servo in the place of ID {sid} (IDs: {known})"
                )
    except KeyPathError as exc:
        raise ConfigError(where + exc.under(*prefix).render()) from None


def _id_list(ids: Collection[int]) -> str:
    """``1..24`` for a run of IDs, else the IDs one by one."""
    ordered = sorted(ids)
    if len(ordered) > 2 and ordered == list(range(ordered[0], ordered[-1] + 1)):
        return f"{ordered[0]}..{ordered[-1]}"
    return ", ".join(str(sid) for sid in ordered)
