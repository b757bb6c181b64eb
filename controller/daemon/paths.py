"""Where wormd keeps its socket and its state, for the daemon and for wormctl alike.

The socket path, first match wins:

1. ``--socket PATH`` on the command line (handled by the callers, not here);
2. ``$WORMD_SOCKET``, for both the daemon and the client;
3. ``$RUNTIME_DIRECTORY/wormd.sock``: systemd's ``RuntimeDirectory=wormd`` (``/run/wormd`` for the
   system service, ``$XDG_RUNTIME_DIR/wormd`` for a user service); when the unit lists several
   runtime directories systemd joins them with ``:``, and the first one is used;
4. ``$XDG_RUNTIME_DIR/wormd/wormd.sock``: a daemon started by hand in a login session. The extra
   ``wormd`` directory makes it the same path a ``systemctl --user`` service gets;
5. ``/tmp/wormd-<uid>/wormd.sock`` when there is no runtime directory at all.

The socket's directory is created (mode 0700) by the daemon when it binds, never by these
functions, which only compute paths.

wormctl usually runs without the daemon's environment (a user's shell has no
``$RUNTIME_DIRECTORY``), so :func:`client_socket_path` also looks for the system service's socket
``/run/wormd/wormd.sock``: on the robot ``wormctl status`` finds the daemon with no options.

The state directory: ``$STATE_DIRECTORY`` (systemd's ``StateDirectory=``, first entry), else
``$XDG_STATE_HOME/wormd``, else ``~/.local/state/wormd``. Relative or empty ``XDG_*`` values are
ignored, as the XDG base directory specification says.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Final

SOCKET_ENV: Final = "WORMD_SOCKET"
SOCKET_NAME: Final = "wormd.sock"
#: Where the system service's socket is (``RuntimeDirectory=wormd`` in wormd.service).
SYSTEM_SOCKET_PATH: Final = Path("/run/wormd") / SOCKET_NAME


def _first_entry(value: str | None) -> Path | None:
    """The first entry of a systemd ``:``-joined directory list, or None if unset or empty."""
    if not value:
        return None
    first = value.split(":", 1)[0]
    return Path(first) if first else None


def _absolute(value: str | None) -> Path | None:
    """An XDG base directory: only an absolute path counts."""
    if not value:
        return None
    path = Path(value)
    return path if path.is_absolute() else None


def _socket_candidates(env: Mapping[str, str]) -> list[Path]:
    """Steps 3 to 5 of the module's order, the ones that apply in this environment."""
    candidates: list[Path] = []
    runtime = _first_entry(env.get("RUNTIME_DIRECTORY"))
    if runtime is not None:
        candidates.append(runtime / SOCKET_NAME)
    xdg_runtime = _absolute(env.get("XDG_RUNTIME_DIR"))
    if xdg_runtime is not None:
        candidates.append(xdg_runtime / "wormd" / SOCKET_NAME)
    candidates.append(Path(f"/tmp/wormd-{os.getuid()}") / SOCKET_NAME)
    return candidates


def default_socket_path(environ: Mapping[str, str] | None = None) -> Path:
    """The daemon's socket path when no ``--socket`` is given (see the module's order)."""
    env = os.environ if environ is None else environ
    override = env.get(SOCKET_ENV)
    if override:
        return Path(override)
    return _socket_candidates(env)[0]


def client_socket_path(environ: Mapping[str, str] | None = None) -> Path:
    """Where wormctl looks for the daemon when no ``--socket`` is given.

    ``$WORMD_SOCKET`` if set; else the first of the daemon's candidate paths and the system
    service's ``/run/wormd/wormd.sock`` that exists; else :func:`default_socket_path` (so an
    error message names the path a daemon started here would use).
    """
    env = os.environ if environ is None else environ
    override = env.get(SOCKET_ENV)
    if override:
        return Path(override)
    candidates = _socket_candidates(env)
    candidates.insert(len(candidates) - 1, SYSTEM_SOCKET_PATH)  # before the /tmp fallback
    for candidate in candidates:
        try:
            candidate.lstat()
        except PermissionError:
            return candidate  # there is something; connecting will say why it is not for us
        except OSError:
            continue
        return candidate
    return default_socket_path(env)


def default_state_dir(environ: Mapping[str, str] | None = None) -> Path:
    """Where learned gaits and other persistent state live (see the module's order)."""
    env = os.environ if environ is None else environ
    state = _first_entry(env.get("STATE_DIRECTORY"))
    if state is not None:
        return state
    xdg_state = _absolute(env.get("XDG_STATE_HOME"))
    if xdg_state is not None:
        return xdg_state / "wormd"
    return Path.home() / ".local" / "state" / "wormd"
