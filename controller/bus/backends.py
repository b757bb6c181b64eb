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
Any other URL (``loop://``, ``socket://``) and a device path are opened by pyserial itself.

The implementations live above this module's reach (the simulator must not import the
controller, nor the controller the simulator), so they match these Protocols by shape; what
crosses the seam is typed here as a Protocol too (:class:`Problem`, :class:`InjectableFault`).
"""

from __future__ import annotations

import importlib
from collections.abc import Collection, Mapping, Sequence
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


class Problem(Protocol):
    """One thing wrong with a port and its options: the config key it is about, and why."""

    @property
    def key(self) -> str:
        """The dotted key path, e.g. ``"bus.port"`` or ``"sim.faults"``."""

    @property
    def message(self) -> str:
        """Why, for the person who wrote the config (the key path is not repeated)."""


@runtime_checkable
class FaultInjector(Protocol):
    """Faults of a simulated robot, as the daemon's ``fault`` command reaches them.

    ``parse`` validates a ``fault`` command's arguments (``kind``, ``servo`` or ``segment``, the
    kind's parameter, ``duration_s``; their types are checked already, the parameters' names are
    :attr:`parameters`) and returns the fault. ``inject`` makes it take effect now and returns
    the simulator's time (s) at which it did (None if the simulator does not say); ``clear``
    removes the faults on a servo or a segment (neither: all) and returns how many. An argument
    a user got wrong, or a fault the simulator refused, raises ``ValueError`` with a message
    that says why; a simulator that cannot be reached raises ``wormcore.errors.WormdError``.
    :attr:`forwards` is True when faults travel to another process (a step fault is then
    "forwarding" until the simulator acknowledges it). ``true_position_mm`` is the robot's
    true position when the injector can see it (the in-process simulator), else None.
    """

    forwards: bool
    parameters: tuple[str, ...]  # the kinds' parameter names: number arguments of ``fault``

    def parse(
        self, args: Mapping[str, Any], n_segments: int, servo_ids: Collection[int]
    ) -> InjectableFault: ...

    async def inject(self, fault: InjectableFault) -> float | None: ...

    async def clear(self, servo: int | None, segment: int | None) -> int: ...

    def true_position_mm(self) -> float | None: ...

    async def close(self) -> None: ...


class InjectableFault(Protocol):
    """A parsed fault: where it is (a servo or a segment) and what replies, logs and status say
    of it."""

    @property
    def servo(self) -> int | None: ...

    @property
    def segment(self) -> int | None: ...

    def describe(self) -> str: ...

    def to_dict(self) -> dict[str, Any]: ...


@runtime_checkable
class Backend(Protocol):
    """Opens ports of one URL scheme."""

    def check(self, url: str, context: BackendContext) -> Sequence[Problem]: ...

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
