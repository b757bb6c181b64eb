"""``wormd-safe-stop``: torque off on every servo once wormd is gone, however it went.

    wormd-safe-stop [--config FILE] [--port DEVICE] [--socket PATH] [--mode {off,config}]
                    [--timeout-s S] [--version]

systemd runs it as the service's ``ExecStopPost=`` (``systemd/wormd.service``), after the main
process has ended, in every case: a clean stop, SIGKILL (TimeoutStopSec expired, the OOM killer,
an operator's ``kill -9``), the watchdog's SIGABRT, a crash, a failed start. The daemon's own
safe stop at SIGTERM (``safety.on_shutdown``) covers only the first; in all the others the
servos stay as the daemon left them: torque on, possibly pressing a segment against the wall at
stall current, with nothing reading its current or its temperature any more.

What it does: opens the port as the daemon does (exclusively: a port that another process holds
means the daemon, or something else, still drives the bus, and the helper must not fight it: one
line naming the holder, exit status 1), sends torque off (``torque_enable`` = ``TorqueMode.OFF``)
to every configured servo in one long packet and to every servo on the line in one broadcast
(which also reaches servos a wrong config does not name), then reads each configured servo's
``torque_enable`` back, sending the write again to each one that did not read back off, a few
rounds within ``--timeout-s``. One line on stderr per outcome (``torque off on 24 of 24 servos
(read back)``; the servos that did not answer, or still read on, by ID). Exit status: 0 when
every configured servo read back off (or the servos were rightly left alone, below), 1
otherwise (a servo silent or still on, the port in use or not to be opened), 2 for a bad
command line.

``--mode config`` (the default) leaves the servos as they are in exactly one case: the daemon
stopped cleanly (systemd's ``$SERVICE_RESULT`` is ``success``, ``$EXIT_CODE`` ``exited`` and
``$EXIT_STATUS`` ``0``), the config says ``safety.on_shutdown: hold``, and there is no estop latch
file (``estop`` in the runtime directory, the socket's: see :mod:`controller.daemon.latch`). That
hold is one the daemon chose and made itself on its way out: the grip it had, with the goals it
had reached, light enough to leave for the next start (``systemctl restart``) to take over. In
every other case it switches torque off: ``relax`` configured, an estop latched, the daemon killed,
aborted or crashed, a non-zero exit status, the variables absent (run by hand), or a config that
cannot be loaded. The reasoning: without a control loop nothing watches a press's current or a
servo's temperature, and a daemon that died did not choose the state the servos are in (it may
have been mid-step, pressing at stall current), so torque off is the only state known to be safe
once nobody runs the robot. All three variables are checked, not ``$SERVICE_RESULT`` alone:
systemd counts a death by SIGTERM as a success too (``EXIT_CODE=killed``, ``EXIT_STATUS=TERM``:
a daemon stopped while it was still starting, before its handler was set), and that daemon made
no safe stop. A start that fails runs it too (wormd exits 2 for a bad config, 1 for a port it
cannot open): a hold that the previous daemon's clean stop left is then let go, since no daemon
is coming to take it over. ``--mode off``: torque off whatever happened.

A config that cannot be loaded is never a reason not to stop: the helper says why in one line,
falls back to the built-in defaults with the ``--port`` given (the shipped unit always gives
one) and switches torque off; the broadcast reaches servos whose IDs the defaults do not name,
though only the defaults' IDs are read back. Without ``--port`` the port is the config's; a
``sim://`` port is the daemon's in-process simulator, which ended with it: one line, exit 0.
The socket path (for the runtime directory and so the latch file) is found as wormd finds it:
``--socket``, else the config's ``socket.path``, else
:func:`controller.daemon.paths.default_socket_path` (``$RUNTIME_DIRECTORY/wormd.sock`` under
systemd).

Under systemd, stderr goes to the journal (``$JOURNAL_STREAM``): each line then carries its
sd-daemon(3) priority prefix (``<3>`` for a failure, ``<4>`` for a warning, ``<6>`` otherwise),
which journald stores as the entry's priority (``SyslogLevelPrefix=yes``, the default).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal

from controller.bus import requests
from controller.bus.backends import BACKENDS, scheme_of
from controller.bus.bus import Bus
from controller.bus.transport import SerialOptions, SerialTransport
from controller.daemon.config import Config, load_config, with_overrides
from controller.daemon.latch import EstopLatch, latch_path
from controller.daemon.logs import configure_logging
from controller.daemon.paths import default_socket_path
from wormcore import protocol as proto
from wormcore.cliutil import OneLineParser
from wormcore.errors import ConfigError, WormdError

PROG: Final = "wormd-safe-stop"
EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1

#: Default of ``--timeout-s``: well inside the unit's TimeoutStopSec (15 s), which also bounds
#: each ExecStopPost= command.
DEFAULT_TIMEOUT_S: Final = 5.0
#: Rounds of "read back, write again to whoever is not off".
ROUNDS: Final = 4
#: Pause between two rounds (a servo busy with something else gets a moment).
ROUND_PAUSE_S: Final = 0.05

_REGISTER: Final = proto.REGISTER["torque_enable"]
_OFF: Final = int(proto.TorqueMode.OFF)
#: systemd's variables for ExecStop=/ExecStopPost= (systemd.exec(5), "Environment Variables").
SYSTEMD_VARIABLES: Final = ("SERVICE_RESULT", "EXIT_CODE", "EXIT_STATUS")
#: Their values after a clean exit of the main process with status 0.
CLEAN_EXIT: Final[Mapping[str, str]] = {
    "SERVICE_RESULT": "success",
    "EXIT_CODE": "exited",
    "EXIT_STATUS": "0",
}

Priority = Literal[3, 4, 6]
ERROR: Final[Priority] = 3
WARNING: Final[Priority] = 4
INFO: Final[Priority] = 6


def _to_journal(environ: Mapping[str, str]) -> bool:
    """True when stderr is the journal's stream (systemd sets ``$JOURNAL_STREAM`` to its
    ``device:inode``), so that a priority prefix is understood rather than shown."""
    stream = environ.get("JOURNAL_STREAM")
    if not stream:
        return False
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return stream == f"{st.st_dev}:{st.st_ino}"


class Say:
    """One ``wormd-safe-stop: ...`` line on stderr per outcome."""

    def __init__(self, environ: Mapping[str, str]) -> None:
        self._prefix = _to_journal(environ)

    def __call__(self, priority: Priority, text: str) -> None:
        prefix = f"<{priority}>" if self._prefix else ""
        print(f"{prefix}{PROG}: {text}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------- the command line


def _timeout(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not math.isfinite(value) or not 0.0 < value <= 600.0:
        raise argparse.ArgumentTypeError(f"expected seconds in (0, 600], got {text}")
    return value


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = OneLineParser(
        prog=PROG,
        description="Switch the servos' torque off after wormd has stopped, however it stopped "
        "(systemd's ExecStopPost=).",
    )
    parser.add_argument("--config", metavar="FILE", help="wormd's YAML config (default: built-in)")
    parser.add_argument(
        "--port", metavar="DEVICE", help="serial device (or pyserial URL) of the RS485 adapter"
    )
    parser.add_argument(
        "--socket", metavar="PATH", help="wormd's socket: its directory holds the estop latch"
    )
    parser.add_argument(
        "--mode",
        choices=("off", "config"),
        default="config",
        help="off: torque off always; config (default): leave a hold the daemon made on a clean "
        "exit (safety.on_shutdown: hold, no estop latched), else torque off",
    )
    parser.add_argument(
        "--timeout-s",
        type=_timeout,
        default=DEFAULT_TIMEOUT_S,
        metavar="S",
        help=f"give up after this long (default {DEFAULT_TIMEOUT_S:g})",
    )
    parser.add_version()
    return parser.parse_args(argv)


# ------------------------------------------------------------------------- what to stop


@dataclass(frozen=True)
class Target:
    """The bus to stop and what the helper knows of it."""

    config: Config
    port: str
    socket: Path
    #: Why the config could not be used (the defaults stand in), or None.
    config_error: str | None = None


def find_target(config_file: str | None, port: str | None, socket: str | None) -> Target:
    """The config as wormd would load it, with the command line's port and socket; a config
    that cannot be loaded: the defaults, with ``config_error`` saying why."""
    try:
        config = with_overrides(load_config(config_file), port=port, socket_path=socket)
    except ConfigError as exc:
        error = str(exc)
    else:
        path = Path(config.socket.path) if config.socket.path else default_socket_path()
        return Target(config, config.bus.port, path)
    # The defaults, without re-validating the overrides (the port may be what failed above).
    config = Config()
    path = Path(socket) if socket else default_socket_path()
    return Target(config, port if port is not None else config.bus.port, path, error)


@dataclass(frozen=True)
class Verdict:
    torque_off: bool
    reason: str


def decide(
    mode: str,
    on_shutdown: str,
    environ: Mapping[str, str],
    latch: EstopLatch,
    config_error: str | None = None,
) -> Verdict:
    """Torque off, or leave the servos alone (see the module's docstring for why)."""
    if mode == "off":
        return Verdict(True, "--mode off")
    if config_error is not None:
        return Verdict(True, "the config could not be loaded, so its safe state is unknown")
    if latch.latched:
        where = f" (latch file {latch.path})" if latch.path is not None else ""
        return Verdict(True, f"the estop is latched since {latch.since_text()}{where}")
    if on_shutdown != "hold":
        return Verdict(True, f"safety.on_shutdown is {on_shutdown}")
    got = {name: environ.get(name) for name in SYSTEMD_VARIABLES}
    if all(value is None for value in got.values()):
        return Verdict(True, "not run by systemd after a clean stop ($SERVICE_RESULT is unset)")
    if got != CLEAN_EXIT:
        said = " ".join(
            f"{name}={value if value is not None else '-'}" for name, value in got.items()
        )
        return Verdict(True, f"wormd did not stop cleanly ({said})")
    return Verdict(
        False,
        "wormd stopped cleanly and safety.on_shutdown is hold: leaving the servos as it left "
        "them (gripping)",
    )


# ------------------------------------------------------------------------- torque off


@dataclass
class Outcome:
    """What the servos read back (kept up to date, so a timeout reports what was known)."""

    servo_ids: tuple[int, ...]
    off: set[int] = field(default_factory=set)
    #: Servos that answered with torque not off, and what they read.
    still_on: dict[int, int] = field(default_factory=dict)

    @property
    def silent(self) -> list[int]:
        """Servos that have not answered (yet)."""
        return [i for i in self.servo_ids if i not in self.off and i not in self.still_on]

    @property
    def all_off(self) -> bool:
        return len(self.off) == len(self.servo_ids)

    def summary(self) -> str:
        text = f"torque off on {len(self.off)} of {len(self.servo_ids)} servos (read back)"
        if self.silent:
            text += f"; no answer from {_servos(self.silent)}"
        if self.still_on:
            on = ", ".join(f"{i} (reads {v})" for i, v in sorted(self.still_on.items()))
            text += f"; torque not off on servo{'s' if len(self.still_on) > 1 else ''} {on}"
        return text


def _servos(ids: Sequence[int]) -> str:
    return f"servo{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))}"


async def _write_off(bus: Bus, servo_ids: Sequence[int]) -> None:
    for servo_id in servo_ids:
        await bus.send(requests.write_register(servo_id, "torque_enable", _OFF))


async def _read_torque(bus: Bus, servo_id: int) -> int | None:
    done = await bus.transact(requests.read_memory(servo_id, _REGISTER.address, _REGISTER.size))
    if not done.ok or done.values is None or "torque_enable" not in done.values:
        return None
    return int(done.values["torque_enable"])


async def torque_off(bus: Bus, outcome: Outcome) -> None:
    """Torque off on the servos of ``outcome`` (and on any other, by broadcast), read back."""
    ids = outcome.servo_ids
    bus.transport.discard_input()  # whatever a killed daemon's last transaction left behind
    await bus.write_register(ids, "torque_enable", _OFF)  # one long packet, as the daemon does
    await bus.send(requests.write_register(proto.BROADCAST_ID, "torque_enable", _OFF))
    pending = list(ids)
    for round_no in range(ROUNDS):
        if round_no:
            await asyncio.sleep(ROUND_PAUSE_S)
            await _write_off(bus, pending)  # each one that did not read back off, on its own
        left: list[int] = []
        for servo_id in pending:
            value = await _read_torque(bus, servo_id)
            if value == _OFF:
                outcome.off.add(servo_id)
                outcome.still_on.pop(servo_id, None)
                continue
            if value is not None:
                outcome.still_on[servo_id] = value
            left.append(servo_id)
        pending = left
        if not pending:
            return


async def stop_bus(target: Target, timeout_s: float, say: Say) -> int:
    """Open the port, torque off, read back; the exit status."""
    bus_section = target.config.bus
    options = SerialOptions(
        baud=bus_section.baud, rs485=bus_section.rs485, low_latency=bus_section.low_latency
    )
    outcome = Outcome(target.config.robot.all_servo_ids())
    try:
        transport = SerialTransport.open(target.port, options)
    except WormdError as exc:
        say(ERROR, f"torque NOT switched off: {exc}")
        return EXIT_FAILURE
    bus = Bus(transport, bus_section.bus_config())
    try:
        async with asyncio.timeout(timeout_s):
            await torque_off(bus, outcome)
    except TimeoutError:
        say(ERROR, f"gave up after {timeout_s:g} s: {outcome.summary()}")
        return EXIT_FAILURE
    except WormdError as exc:  # the port failed under the helper (BusLostError)
        say(ERROR, f"torque off not finished: {exc}; {outcome.summary()}")
        return EXIT_FAILURE
    finally:
        bus.close()
    say(INFO if outcome.all_off else ERROR, outcome.summary())
    return EXIT_OK if outcome.all_off else EXIT_FAILURE


# ------------------------------------------------------------------------- main


def run(args: argparse.Namespace, environ: Mapping[str, str], say: Say) -> int:
    target = find_target(args.config, args.port, args.socket)
    logging = target.config.logging
    configure_logging(logging.level, logging.format)  # for the bus's and the port's warnings
    if target.config_error is not None:
        if args.port is None:
            say(
                ERROR,
                f"torque NOT switched off: {target.config_error}; and without --port the bus's "
                "port is unknown",
            )
            return EXIT_FAILURE
        say(
            WARNING,
            f"{target.config_error}; using the built-in defaults with --port {args.port}",
        )
    scheme = scheme_of(target.port)
    if scheme is not None and scheme in BACKENDS:
        say(
            INFO,
            f"{target.port} is the daemon's in-process simulator, which ended with it: nothing "
            "to switch off",
        )
        return EXIT_OK
    latch = EstopLatch(latch_path(target.socket.parent))
    verdict = decide(
        args.mode, target.config.safety.on_shutdown, environ, latch, target.config_error
    )
    if not verdict.torque_off:
        say(INFO, verdict.reason)
        return EXIT_OK
    ids = target.config.robot.all_servo_ids()
    say(INFO, f"torque off on {len(ids)} servos on {target.port}: {verdict.reason}")
    return asyncio.run(stop_bus(target, args.timeout_s, say))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    environ = os.environ
    say = Say(environ)
    try:
        return run(args, environ, say)
    except KeyboardInterrupt:
        say(ERROR, "interrupted: the servos may still have torque on")
        return 130
    except (WormdError, OSError, ValueError) as exc:  # nothing expected; still one line
        say(ERROR, f"torque NOT switched off: {exc}")
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
