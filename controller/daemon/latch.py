"""The estop latch: an estop holds until ``arm``, in memory and across restarts.

An estop sets the latch at once, in memory (synchronously, before anything is awaited), then
writes the latch file ``estop`` in the runtime directory (the socket's directory:
``/run/wormd`` under systemd) atomically: a temporary file, mode 0640, renamed over it. A
daemon that starts and finds the file there takes the servos over with torque off and stays
``estop`` until ``wormctl arm``, which removes the file.

A latch file that cannot be written is an error in the log, never a failed estop: the latch
holds in memory all the same (``status`` ``estop.persisted`` says it would not survive a
restart). While latched, the commands that can turn torque on are refused with
:attr:`~wormcore.wire.ErrorCode.ESTOPPED` (:meth:`EstopLatch.refusal`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
from pathlib import Path
from typing import Any, Final

import structlog

from controller.daemon.state import LOGGER
from wormcore.wire import CommandError, ErrorCode

log = structlog.get_logger(LOGGER)

#: The latch file's name, in the runtime directory.
LATCH_NAME: Final = "estop"
#: The latch file's mode: the daemon writes it, its group may read it.
LATCH_MODE: Final = 0o640
#: What a refused command is to do after ``arm``.
_THEN: Final = {"walk": "walk", "relax": "relax", "learn": "learn", "health": "health clear"}


def latch_path(runtime_dir: Path) -> Path:
    """The latch file of a daemon whose socket is in ``runtime_dir``."""
    return runtime_dir / LATCH_NAME


def _now() -> dt.datetime:
    return dt.datetime.now().astimezone()


class EstopLatch:
    """The estop latch: ``latched`` until :meth:`clear`; its file at ``path`` (None: memory
    only)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.latched = False
        self.since: dt.datetime | None = None
        self.reason: str | None = None
        self.restored = False  # latched by a file found at start (an estop before a restart)
        self.persisted = False  # the file says so too (a restart would find it)
        if path is not None:
            self._load(path)

    def _load(self, path: Path) -> None:
        if not os.path.lexists(path):
            return
        self.latched = self.restored = self.persisted = True
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
            self.since = dt.datetime.fromisoformat(str(record["since"]))
            self.reason = str(record["reason"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            # a latch file is a latch, whatever it holds
            self.reason = f"latch file {path} found at start (unreadable: {exc})"
            with contextlib.suppress(OSError):
                self.since = dt.datetime.fromtimestamp(path.lstat().st_mtime).astimezone()

    # ------------------------------------------------------------------------- set and clear

    def set(self, reason: str) -> None:
        """Latch now (in memory, at once), then write the file; a write that fails is logged.

        A latch already set keeps its first time and reason.
        """
        if not self.latched:
            self.latched = True
            self.since = _now()
            self.reason = reason
            self.restored = False
        if self.path is not None and not self.persisted:
            self.persisted = self._write(self.path)

    def _write(self, path: Path) -> bool:
        since = self.since or _now()
        record = {"since": since.isoformat(timespec="seconds"), "reason": self.reason}
        tmp = path.with_name(f"{path.name}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, LATCH_MODE)
            try:
                os.fchmod(fd, LATCH_MODE)  # whatever the umask
                os.write(fd, (json.dumps(record) + "\n").encode("utf-8"))
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            log.error(
                "estop_latch_not_written",
                path=str(path),
                error=str(exc),
                hint="the estop holds in memory, but a restart would not find it",
            )
            return False
        return True

    def clear(self) -> bool:
        """Unlatch (``arm``): the file removed. True if it was latched."""
        was = self.latched
        self.latched = self.restored = self.persisted = False
        self.since = self.reason = None
        if self.path is not None:
            try:
                self.path.unlink(missing_ok=True)
            except OSError as exc:
                log.error(
                    "estop_latch_not_removed",
                    path=str(self.path),
                    error=str(exc),
                    hint="armed now, but a restart would find the robot estopped",
                )
        return was

    # ------------------------------------------------------------------------- reports

    def since_text(self) -> str:
        return "an unknown time" if self.since is None else self.since.strftime("%H:%M:%S")

    def refusal(self, cmd: str) -> CommandError:
        """The refusal of a command that could turn torque on while latched."""
        restarted = ", latched across restarts" if self.restored else ""
        return CommandError(
            ErrorCode.ESTOPPED,
            f"the robot is estopped (since {self.since_text()}{restarted}); send `wormctl arm` "
            f"when it is safe, then {_THEN.get(cmd, cmd)}",
        )

    def check(self, cmd: str) -> None:
        """Raise :meth:`refusal` if latched."""
        if self.latched:
            raise self.refusal(cmd)

    def status_text(self) -> str:
        """systemd's STATUS= while latched."""
        return "estopped (latched): wormctl arm to re-arm"

    def as_dict(self) -> dict[str, Any]:
        return {
            "latched": self.latched,
            "since": None if self.since is None else self.since.isoformat(timespec="seconds"),
            "reason": self.reason,
            "restored": self.restored,
            "persisted": self.persisted,
            "file": None if self.path is None else str(self.path),
        }
