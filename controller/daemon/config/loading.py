"""Loading the config: from a YAML file, from parsed data, with the command line's overrides.

Every problem is one :class:`~wormcore.errors.ConfigError` line naming the key path, with the
file and line where the file is known (:func:`wormcore.settings.located`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from typing import Any

from controller.daemon.config.schema import Config, check_config
from controller.daemon.config.sections import SIM_PORT
from wormcore.errors import ConfigError
from wormcore.settings import (
    KeyPathError,
    load_dataclass,
    located,
    read_yaml_file,
    replaced,
    show,
    yaml_fields,
)

__all__ = ["config_from_mapping", "load_config", "with_overrides"]


def load_config(path: str | os.PathLike[str] | None) -> Config:
    """Read and validate a YAML config file; ``None`` gives the defaults (the simulator).

    An empty file (or one of comments only) is the defaults too. Every problem is one
    :class:`ConfigError` line starting with the file name (and line where it is known).
    """
    if path is None:
        return Config()
    data, text = read_yaml_file(path)
    return _build(data, os.fspath(path), text)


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
            sections = ", ".join(f.name for f in yaml_fields(Config))
            raise KeyPathError(
                (),
                f"expected a mapping of sections ({sections}) at the top level, got {show(data)}",
            )
        config: Config = load_dataclass(Config, data)
        if source is not None:  # sim.faults and sim.world: relative to the config file
            base = os.path.dirname(os.path.abspath(source))

            def resolved(value: str | None) -> str | None:
                if value is None or os.path.isabs(value):
                    return value
                return os.path.normpath(os.path.join(base, value))

            sim = config.sim
            config = dataclasses.replace(
                config,
                sim=dataclasses.replace(
                    sim, faults=resolved(sim.faults), world=resolved(sim.world)
                ),
            )
        config = dataclasses.replace(config, source=source)
        check_config(config)
    except KeyPathError as exc:
        raise located(exc, source, text) from None
    return config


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
            bus = replaced(bus, "bus", port=SIM_PORT if sim or port is None else os.fspath(port))
        if socket_path is not None:
            socket = replaced(socket, "socket", path=os.fspath(socket_path))
        changes: dict[str, Any] = {"bus": bus, "socket": socket}
        if state_dir is not None:
            changes["state_dir"] = os.fspath(state_dir)
        new = dataclasses.replace(config, **changes)
        check_config(new)
    except KeyPathError as exc:
        where = f"{config.source}: " if config.source else ""
        raise ConfigError(f"{where}{exc.render()} (with {' '.join(given)})") from None
    return new
