"""Where a port's bytes go: transport backends by URL scheme, and the fault-injector seam.

``bus.port`` is a device path (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a ``/dev/pts/N``
pseudo-terminal), opened with pyserial, or a URL whose scheme names a backend. :data:`BACKENDS`
maps each scheme to ``"module:attribute"``, imported the first time a port of that scheme is
checked or opened (as python-can's ``interfaces.BACKENDS``): the daemon has no import-time
dependency on what implements a scheme. The simulator implements ``sim``.

A backend checks its URL and options against the config before anything is opened
(:meth:`Backend.check`, for the config's errors), opens the port (again after a loss: the same
simulated robot), and hands out the :class:`FaultInjector` of what it simulates. A separate
simulator (``wormsim --pty --control PATH``) is reached through :meth:`Backend.remote_injector`.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import serial

from wormcore.errors import ConfigError
from wormcore.params import RobotParams

#: URL scheme -> "module:attribute" of the backend that opens ports of that scheme.
BACKENDS: dict[str, str] = {"sim": "sim.backend:SimBackend"}


@dataclass(frozen=True)
class BackendContext:
    """What a backend is told besides its URL: the config's robot and bus, and its own section.

    ``options`` is the config section named after the scheme (``sim:`` for ``sim://``) as plain
    data (``controller.daemon.config.config_as_dict``); its keys are the config's, validated
    there, and a relative file named in it has been made absolute already.
    """

    baud: int
    echo: bool
    world: RobotParams
    servo_ids: tuple[tuple[int, ...], ...]
    options: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a port and its options: the config key it is about, and why."""

    key: str  # dotted key path, e.g. "bus.port" or "sim.faults"
    message: str


@runtime_checkable
class FaultInjector(Protocol):
    """Faults of a simulated robot, as the daemon's ``fault`` command reaches them.

    ``parse`` validates a ``fault`` command's arguments (kind, target, parameter, duration) and
    returns the fault; its ``describe()`` and ``to_dict()`` go to replies and status. ``inject``
    makes it take effect now and returns the simulator's time (s) at which it did; ``clear``
    removes matching faults and returns how many. Arguments a user got wrong raise
    ``ValueError`` with a message that names them; an unreachable simulator raises
    ``wormcore.errors.WormdError``.
    """

    def parse(
        self, args: Mapping[str, Any], n_segments: int, servo_ids: frozenset[int]
    ) -> InjectableFault: ...

    async def inject(self, fault: InjectableFault) -> float: ...

    async def clear(self, servo: int | None, segment: int | None) -> int: ...

    def true_position_mm(self) -> float | None: ...

    async def close(self) -> None: ...


class InjectableFault(Protocol):
    """A parsed fault: what replies, logs and status say of it."""

    def describe(self) -> str: ...

    def to_dict(self) -> dict[str, Any]: ...


@runtime_checkable
class Backend(Protocol):
    """Opens ports of one URL scheme."""

    def check(self, url: str, context: BackendContext) -> list[Problem]: ...

    def open(self, url: str, context: BackendContext) -> serial.SerialBase: ...

    def injector(self, url: str) -> FaultInjector | None: ...

    def release(self, url: str) -> None: ...

    def remote_injector(self, address: str) -> FaultInjector: ...


def scheme_of(port: str) -> str | None:
    """The URL scheme of ``port`` (``"sim"`` for ``sim://robot``), or None for a device path."""
    head, sep, _ = port.partition("://")
    return head if sep and head.isidentifier() else None


def backend_for(scheme: str) -> Backend:
    """The backend registered for ``scheme``, imported now; a ConfigError names the known ones."""
    try:
        target = BACKENDS[scheme]
    except KeyError:
        known = ", ".join(f"{name}://" for name in sorted(BACKENDS))
        raise ConfigError(
            f"no transport backend for {scheme}:// ports (known: {known}; "
            "a serial device is a path such as /dev/ttyUSB0)"
        ) from None
    module_name, _, attribute = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            f"the {scheme}:// backend ({module_name}) cannot be imported: {exc}; "
            "is wormd installed with its simulator?"
        ) from exc
    backend = getattr(module, attribute)()
    if not isinstance(backend, Backend):
        raise ConfigError(f"{target} is not a transport backend")
    return backend
