"""wormsim and wormd as processes of their own, for the tests that run them as on the robot.

The ``processes`` fixture (``tests/conftest.py``) hands a test a :class:`Processes`; whatever
the test started and did not end is killed after it, and its pipes are closed.
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
from pathlib import Path

#: The installed console script, when the package is installed (else ``python -m sim.cli``).
WORMSIM = Path(sys.executable).with_name("wormsim")


def wormsim_command(*args: str) -> list[str]:
    if WORMSIM.exists():
        return [str(WORMSIM), *args]
    return [sys.executable, "-m", "sim.cli", *args]


def first_line(proc: subprocess.Popen[str], timeout_s: float = 5.0) -> str:
    """The first line ``proc`` prints (``wormsim --pty``: its tty's path), within ``timeout_s``."""
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, "wormsim printed no tty path in time"
    return proc.stdout.readline().strip()


class Processes:
    """The processes one test started."""

    def __init__(self) -> None:
        self.started: list[subprocess.Popen[str]] = []
        self._must_live: list[subprocess.Popen[str]] = []

    def wormsim(self, *args: str, must_live: bool = False) -> tuple[subprocess.Popen[str], str]:
        """``wormsim ARGS``, and its first line (with ``--pty``, the tty's path). ``must_live``:
        the test fails if it has ended by the test's end (a simulator that crashed)."""
        proc = subprocess.Popen(
            wormsim_command(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.started.append(proc)
        if must_live:
            self._must_live.append(proc)
        return proc, first_line(proc)

    def wormd(self, *args: str) -> subprocess.Popen[str]:
        """``wormd ARGS`` with stdout and stderr in one pipe, unbuffered (its log lines)."""
        proc = subprocess.Popen(
            [sys.executable, "-m", "controller.daemon.main", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        self.started.append(proc)
        return proc

    def close(self) -> list[str]:
        """Kill what still runs; returns what each ``must_live`` process that had ended said."""
        ended = []
        for proc in reversed(self.started):  # the daemon before the simulator it talks to
            alive = proc.poll() is None
            if alive:
                proc.kill()
            try:
                _out, err = proc.communicate(timeout=5)  # and close its pipes
            except ValueError:  # the test read its pipes to the end already
                proc.wait(5)
                err = ""
            if proc in self._must_live and not alive:
                ended.append(f"{proc.args!r} ended during the test ({proc.returncode}): {err}")
        return ended
