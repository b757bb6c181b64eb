"""The whole configuration (:class:`Config`), what is derived from it, the cross-section checks.

:class:`Config` has one field per YAML section, in the order the deploy files list them. What
spans sections is checked by :func:`check_config` (from loading and from the command line's
overrides): the loop period against the line's wire time, the simulator's own section, and the
port's URL against the config, which the port's transport backend checks
(:mod:`controller.bus.backends`: no config module imports what implements a scheme). Derived
from it: the line's wire time per cycle (s), the control period (s), the fields a whole read
covers, the in-process simulator's URL, and what a backend is told of the config.
"""

from __future__ import annotations

import functools
import math
import re
import urllib.parse
from dataclasses import dataclass, field
from typing import Any

from controller.bus.backends import BACKENDS, BackendContext, backend_for, scheme_of
from controller.bus.bus import ReadPlan
from controller.daemon.config.sections import (
    HEALTH_FIELDS,
    BusSection,
    GaitConfig,
    LoggingConfig,
    LoopConfig,
    ModelConfig,
    RefineConfig,
    RelearnConfig,
    SafetyConfig,
    SimConfig,
    SocketConfig,
)
from controller.robot.health import HealthConfig
from controller.robot.segments import GripConfig, RobotConfig
from wormcore import settings
from wormcore.errors import ConfigError
from wormcore.params import RobotParams
from wormcore.settings import KeyPathError, Parts, Section, spec

__all__ = [
    "Config",
    "backend_context",
    "check_config",
    "config_as_dict",
    "control_period_s",
    "cycle_wire_time_s",
    "health_read_fields",
    "known_keys",
    "sim_url",
]


@dataclass(frozen=True)
class Config(Section):
    """The whole configuration: one field per YAML section."""

    robot: RobotConfig = field(default_factory=RobotConfig, metadata=spec("the robot"))
    bus: BusSection = field(default_factory=BusSection, metadata=spec("the RS485 line"))
    loop: LoopConfig = field(default_factory=LoopConfig, metadata=spec("the control loop"))
    grip: GripConfig = field(default_factory=GripConfig, metadata=spec("grip sensing"))
    gait: GaitConfig = field(default_factory=GaitConfig, metadata=spec("gait execution"))
    safety: SafetyConfig = field(default_factory=SafetyConfig, metadata=spec("safe states"))
    health: HealthConfig = field(default_factory=HealthConfig, metadata=spec("failure detection"))
    relearn: RelearnConfig = field(
        default_factory=RelearnConfig, metadata=spec("relearning after a failure")
    )
    refine: RefineConfig = field(
        default_factory=RefineConfig, metadata=spec("online refinement of a learned gait")
    )
    socket: SocketConfig = field(default_factory=SocketConfig, metadata=spec("the socket API"))
    logging: LoggingConfig = field(default_factory=LoggingConfig, metadata=spec("logging"))
    model: ModelConfig = field(
        default_factory=ModelConfig, metadata=spec("the onboard kinematic model")
    )
    sim: SimConfig = field(default_factory=SimConfig, metadata=spec("the simulator"))
    state_dir: str | None = field(
        default=None,
        metadata=spec("learned gaits and other state; null: the daemon's default", nonempty=True),
    )
    source: str | None = field(
        default=None, compare=False, metadata={"internal": True, "help": "the file it came from"}
    )


@functools.cache
def known_keys() -> tuple[str, ...]:
    """Every key path the config knows, e.g. ``grip.current_threshold_ma``, in schema order.

    Mappings keyed by the user (``robot.calibration``) appear as one key.
    """
    return settings.known_keys(Config)


def config_as_dict(config: Config) -> dict[str, Any]:
    """The config as plain JSON-able data (string keys, lists, the socket mode as "0660").

    It round-trips: ``config_from_mapping(config_as_dict(c)) == c``. ``source`` is left out
    (it is not a key).
    """
    plain: dict[str, Any] = settings.as_plain(config, {})
    return plain


# ---------------------------------------------------------------------------------------------
# Derived from the whole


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


#: The robot a ``sim://`` URL without a name opens (``sim.protocol_sim.DEFAULT_NAME``; a test
#: holds the two equal).
_SIM_DEFAULT_NAME = "default"


def sim_url(config: Config) -> str:
    """The ``sim://`` URL that opens the simulator this config describes (bus.port + sim)."""
    if not config.bus.is_sim:
        raise ValueError(f"bus.port {config.bus.port!r} is not a sim:// URL")
    parts = urllib.parse.urlsplit(config.bus.port)
    given = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
    options = {
        "segments": str(config.robot.segments),
        "seed": str(config.sim.seed),
        "wire_time": "1" if config.sim.wire_time else "0",
        "baud": str(config.bus.baud),
        "echo": "1" if config.bus.echo else "0",
    }
    faults = config.sim.faults or next(iter(given.get("faults", ())), None)
    if faults:
        options["faults"] = str(faults)
    return f"sim://{parts.netloc or _SIM_DEFAULT_NAME}?{urllib.parse.urlencode(options)}"


def backend_context(config: Config, scheme: str) -> BackendContext:
    """What the transport backend of ``bus.port``'s scheme is told besides the URL.

    The robot and the line from the config, the world the simulated robot lives in (the robot
    on ``sim.course``), and as ``options`` the section named after the scheme as plain data.
    """
    section = config_as_dict(config).get(scheme)
    return BackendContext(
        baud=config.bus.baud,
        echo=config.bus.echo,
        world=RobotParams(
            n_segments=config.robot.segments,
            geometry=config.robot.geometry,
            course=config.sim.course,
        ),
        servo_ids=config.robot.ids_by_segment(),
        options=section if isinstance(section, dict) else {},
    )


# ---------------------------------------------------------------------------------------------
# Checks that span sections


def check_config(config: Config) -> None:
    """The checks that span sections (the port's backend may read files, e.g. a fault scenario).

    Raises :class:`~wormcore.settings.KeyPathError` with the key path from the top.
    """
    robot, loop, bus = config.robot, config.loop, config.bus
    scheme = scheme_of(bus.port)
    if scheme is not None and scheme in BACKENDS:
        _check_port(config, scheme)
    if bus.is_sim and config.sim.control_socket is not None:
        raise KeyPathError(
            ("sim", "control_socket"),
            f"is for a separate simulator (wormsim --pty --control PATH on bus.port's "
            f"terminal); with bus.port {bus.port} faults go to the in-process simulator: "
            "leave it null",
        )
    if loop.period_s is not None and not (bus.is_sim and not config.sim.wire_time):
        wire_s = cycle_wire_time_s(config)
        minimum_s = wire_s * (1.0 + loop.period_margin)
        if loop.period_s < minimum_s:
            # a period with no headroom over the line's own time overruns every cycle (any
            # adapter or scheduling latency pushes it over): the loop would run late for good
            raise KeyPathError(
                ("loop", "period_s"),
                f"{loop.period_s:g} s leaves no headroom over one control cycle on the line "
                f"({wire_s * 1000:.1f} ms: {len(robot.all_servo_ids())} servos reading "
                f"{', '.join(loop.read_fields)} at {bus.baud} baud); the minimum is "
                f"{math.ceil(minimum_s * 10000) / 10000:g} s (the wire time x (1 + "
                f"loop.period_margin {loop.period_margin:g})); make it at least that, raise "
                "bus.baud, or leave it null to compute it",
            )


def _check_port(config: Config, scheme: str) -> None:
    """The port's URL and options against the config, as its transport backend judges them."""
    port = config.bus.port
    try:
        problems = backend_for(scheme).check(port, backend_context(config, scheme))
    except ConfigError as exc:  # the backend cannot be had
        raise KeyPathError(("bus", "port"), str(exc)) from None
    if problems:
        first = problems[0]
        raise KeyPathError(_parts_of(first.key), first.message)


def _parts_of(key: str) -> Parts:
    """``robot.servo_ids[2][3]`` -> ``("robot", "servo_ids", 2, 3)``."""
    return tuple(
        int(index) if index else name for name, index in re.findall(r"([^.\[\]]+)|\[(\d+)\]", key)
    )
