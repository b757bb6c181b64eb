"""The simulator as the daemon's ``sim://`` transport backend, and its fault injectors.

``controller.bus.backends.BACKENDS`` names :class:`SimBackend` for the ``sim`` scheme; the daemon
imports this module through that registry, never directly. This module imports nothing of the
controller (the layering: the simulated device stands on ``wormcore``), so the classes here are
a ``Backend`` and ``FaultInjector``\\ s of ``controller.bus.backends`` by their shape alone
(``typing.Protocol``), and what they are given or return is typed by the shapes they need.

- :class:`SimBackend` checks a ``sim://NAME`` port against the config, builds the simulated
  robot the config describes, in the world ``sim.world`` names (a YAML file, :mod:`sim.world`;
  none: today's simulator) (unless a test or a harness registered one under NAME already),
  opens it through the pyserial URL handler (:mod:`sim.protocol_sim`; again after a loss: the
  same robot) and lets go of the robot it made.
- :class:`LocalFaultInjector`: faults into the in-process robot, at once.
- :class:`RemoteFaultInjector`: faults through the control socket of a separate simulator
  (``wormsim --pty --control PATH``, :mod:`sim.control`).

Both injectors read a ``fault`` command's arguments with :func:`parse_fault`; an argument a user
got wrong, or a fault the simulator refused, raises ``ValueError`` with the reason; a simulator
that cannot be reached raises :class:`~sim.control.SimControlError` (a ``WormdError``).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Any, Final, Protocol

import serial

from sim import protocol_sim
from sim.control import SimControlClient, SimControlRefusedError
from sim.faults import PARAMETER_OF, Fault, FaultKind, check_targets, load_scenario
from sim.robot import SimRobot
from sim.world import World, check_world, load_world
from wormcore.errors import ConfigError
from wormcore.layout import default_servo_ids
from wormcore.params import RobotParams
from wormcore.settings import show

#: The names of the fault kinds' parameters, each a number argument of the ``fault`` command.
PARAMETERS: Final[tuple[str, ...]] = tuple(
    sorted({name for name in PARAMETER_OF.values() if name is not None})
)


class Context(Protocol):
    """What the backend is told besides the URL (``controller.bus.backends.BackendContext``)."""

    @property
    def baud(self) -> int: ...

    @property
    def echo(self) -> bool: ...

    @property
    def world(self) -> RobotParams: ...

    @property
    def servo_ids(self) -> tuple[tuple[int, ...], ...]: ...

    @property
    def options(self) -> Mapping[str, Any]: ...


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a ``sim://`` port and the config: the key it is about, and why."""

    key: str
    message: str


def parse_fault(args: Mapping[str, Any], n_segments: int, servo_ids: Collection[int]) -> Fault:
    """The fault a ``fault`` command's ``kind``, ``servo``/``segment``, parameter and
    ``duration_s`` describe, its targets checked against the daemon's robot; ValueError says
    what is wrong (the argument types have been checked already)."""
    try:
        kind = FaultKind(str(args.get("kind")))
    except ValueError:
        known = ", ".join(k.value for k in FaultKind)
        raise ValueError(f"unknown fault kind {args.get('kind')!r} (kinds: {known})") from None
    wanted = PARAMETER_OF[kind]
    given = [name for name in PARAMETERS if name in args]
    if [name for name in given if name != wanted]:
        raise ValueError(
            f"a {kind.value} fault takes {wanted or 'no parameter'}, got {', '.join(given)}"
        )
    try:
        fault = Fault(
            kind=kind,
            servo=args.get("servo"),
            segment=args.get("segment"),
            value=None if wanted is None else args.get(wanted),
            duration_s=args.get("duration_s"),
        )
        check_targets([fault], n_segments, servo_ids, path="fault")
    except (ValueError, ConfigError) as exc:
        raise ValueError(str(exc).removeprefix("fault[0].")) from None
    return fault


def _fault(fault: object) -> Fault:
    if not isinstance(fault, Fault):
        raise TypeError(f"expected a sim.faults.Fault (from parse), got {fault!r}")
    return fault


class LocalFaultInjector:
    """Faults into a simulated robot in this process: they take effect at once."""

    forwards = False
    parameters = PARAMETERS

    def __init__(self, robot: SimRobot) -> None:
        self.robot = robot

    def parse(self, args: Mapping[str, Any], n_segments: int, servo_ids: Collection[int]) -> Fault:
        return parse_fault(args, n_segments, servo_ids)

    async def inject(self, fault: object) -> float:
        return self.robot.inject(_fault(fault))

    async def clear(self, servo: int | None, segment: int | None) -> int:
        return self.robot.clear(servo_id=servo, segment=segment)

    def true_position_mm(self) -> float:
        return self.robot.true_position_mm

    async def close(self) -> None:
        """Nothing to let go of: the robot belongs to whoever made it."""


class RemoteFaultInjector:
    """Faults through a separate simulator's control socket (``wormsim --pty --control PATH``),
    each request waiting for the simulator's acknowledgement. It cannot see the robot's true
    position."""

    forwards = True
    parameters = PARAMETERS

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.client = SimControlClient(path)

    def parse(self, args: Mapping[str, Any], n_segments: int, servo_ids: Collection[int]) -> Fault:
        return parse_fault(args, n_segments, servo_ids)

    async def inject(self, fault: object) -> float | None:
        result = await self._request("inject", fault=_fault(fault).to_dict())
        at_s = result.get("at_s")
        return float(at_s) if isinstance(at_s, int | float) else None

    async def clear(self, servo: int | None, segment: int | None) -> int:
        targets = {k: v for k, v in (("servo", servo), ("segment", segment)) if v is not None}
        return int((await self._request("clear", **targets))["cleared"])

    def true_position_mm(self) -> float | None:
        return None  # the control socket does not report it

    async def close(self) -> None:
        await self.client.close()

    async def _request(self, cmd: str, **fields: Any) -> dict[str, Any]:
        try:
            return await self.client.request(cmd, **fields)
        except SimControlRefusedError as exc:
            raise ValueError(f"the simulator refused: {exc.message}") from None


class SimBackend:
    """``sim://NAME?...`` ports: the in-process simulated robot behind pyserial's URL handler.

    One instance serves one daemon: it remembers which robots it made, for :meth:`release`.
    """

    def __init__(self) -> None:
        self._made: set[str] = set()

    def check(self, url: str, context: Context) -> list[Problem]:
        """What is wrong with ``url`` and the config it comes with (nothing: an empty list).

        The URL's options must agree with the config (each is given in one place), the servos
        must have the simulator's IDs, a fault scenario (``sim.faults``) must load and name
        servos and segments the robot has, and a world (``sim.world``) must load and fit the
        robot."""
        try:
            parsed = protocol_sim.parse_url(url)
        except (serial.SerialException, ValueError) as exc:
            return [Problem("bus.port", str(exc))]
        options = context.options
        n_segments = context.world.n_segments
        faults = options.get("faults")
        world = options.get("world")
        implied: dict[str, tuple[str, object]] = {
            "segments": ("robot.segments", n_segments),
            "seed": ("sim.seed", options.get("seed")),
            "wire_time": ("sim.wire_time", options.get("wire_time")),
            "baud": ("bus.baud", context.baud),
            "echo": ("bus.echo", context.echo),
            "faults": ("sim.faults", faults),
        }
        problems: list[Problem] = []
        for option, value in parsed.options.items():
            key, configured = implied[option]
            if option == "faults" and configured is None:
                continue
            if value != configured:
                problems.append(
                    Problem(
                        "bus.port",
                        f"{url} asks for {option}={show(value)}, but {key} is "
                        f"{show(configured)}; give it in one place",
                    )
                )
        if tuple(map(tuple, context.servo_ids)) != default_servo_ids(n_segments):
            problems.append(
                Problem(
                    "robot.servo_ids",
                    f"the simulator's servos have IDs 4k+1..4k+4 (1..{4 * n_segments}); "
                    f"with bus.port {url} leave robot.servo_ids null",
                )
            )
        if faults is not None:
            try:
                loaded = load_scenario(faults)
                check_targets(loaded, n_segments, {i for ids in context.servo_ids for i in ids})
            except ConfigError as exc:
                problems.append(Problem("sim.faults", str(exc)))
        if world is not None:
            try:
                ids = {i for segment in context.servo_ids for i in segment}
                check_world(load_world(world), n_segments, ids, source=world)
            except ConfigError as exc:
                problems.append(Problem("sim.world", str(exc)))
        return problems

    def open(self, url: str, context: Context) -> serial.SerialBase:
        """Open ``url`` in non-blocking mode, on the robot registered under its name, else on a
        new one built from ``context`` (and registered, so a reopened port finds it)."""
        name = protocol_sim.parse_url(url).name
        if not protocol_sim.is_registered(name):  # else: a test's or a harness's own robot
            protocol_sim.register_robot(name, self.build_robot(context))
            self._made.add(name)
        protocol_sim.install()
        return serial.serial_for_url(url, baudrate=context.baud, timeout=0)

    @staticmethod
    def build_robot(context: Context) -> SimRobot:
        """The simulated robot the config describes: its model (``context.world``), IDs, line,
        seed, faults, and the world it lives in (``sim.world``, a YAML file: how the servos
        differ from the model)."""
        options = context.options
        world_path = options.get("world")
        world = load_world(world_path) if world_path else World()
        if world.servo_baud is None:  # the servos listen at the baud the config opens the line at
            world = dataclasses.replace(world, servo_baud=context.baud)
        robot = SimRobot(
            context.world,
            servo_ids=[list(ids) for ids in context.servo_ids],
            seed=int(options.get("seed", 0)),
            wire_time=bool(options.get("wire_time", False)),
            baud=context.baud,
            echo=context.echo,
            world=world,
        )
        faults = options.get("faults")
        if faults:
            for fault in load_scenario(faults):
                robot.inject(fault)
        return robot

    def injector(self, url: str) -> LocalFaultInjector | None:
        """The faults of the robot ``url`` opens (None before it has one)."""
        name = protocol_sim.parse_url(url).name
        if not protocol_sim.is_registered(name):
            return None
        return LocalFaultInjector(protocol_sim.get_robot(name))

    def release(self, url: str) -> None:
        """Unregister the robot this backend made for ``url`` (open ports keep it)."""
        try:
            name = protocol_sim.parse_url(url).name
        except (serial.SerialException, ValueError):
            return
        if name in self._made:
            self._made.discard(name)
            protocol_sim.unregister(name)

    def remote_injector(self, address: str) -> RemoteFaultInjector:
        """The faults of a separate simulator serving its control socket at ``address``."""
        return RemoteFaultInjector(address)
