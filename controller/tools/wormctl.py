"""wormctl: the command-line client of wormd's socket API, and the reference of its commands.

Usage::

    wormctl [--socket PATH] [--json] [--timeout S] COMMAND ...

The options may also follow the command (``wormctl status --json``). Without ``--socket`` the
daemon is looked for as :func:`controller.daemon.paths.client_socket_path` says (``$WORMD_SOCKET``
first). ``--timeout`` (default 5 s; for ``learn`` 5 s plus ``--budget-s``) bounds connecting
and the answer. Exit status: 0 done; 1 the daemon answered ``ok: false`` (refused, bad arguments,
busy, ...); 2 the daemon cannot be reached (no socket, connection refused, no answer in time,
the connection closed) or the command line is wrong. ``--json`` prints the daemon's whole reply
object (``{"id", "ok", "result" | "error"}``) as one line; every error is one ``wormctl: ...``
line on stderr.

Commands and the requests they send (the protocol's command reference: the daemon's handlers
accept exactly these argument names; an argument in brackets is sent only when given)::

    wormctl status                        {"cmd": "status", "args": {}}
    wormctl walk [GAIT] [--steps N]       {"cmd": "walk", "args": {["gait": str], ["steps": int>0]}}
    wormctl stop                          {"cmd": "stop", "args": {}}
    wormctl estop                         {"cmd": "estop", "args": {}}
    wormctl arm                           {"cmd": "arm", "args": {}}
    wormctl relax                         {"cmd": "relax", "args": {}}
    wormctl gaits                         {"cmd": "gaits", "args": {}}
    wormctl learn [--budget-s S]          {"cmd": "learn", "args": {["budget_s": number>0]}}
    wormctl learn cancel                  {"cmd": "learn", "args": {"action": "cancel"}}
    wormctl watch [--hz X] [--count N]    {"cmd": "watch", "args": {["hz": number>0]}}
    wormctl fault inject TARGET KIND [--segment] [--duration-s S] [--at-step N]
                         [--param NAME=VALUE ...]
        {"cmd": "fault", "args": {"action": "inject", "servo": int | "segment": int,
                                  "kind": str, ["duration_s": number>0], ["at_step": int>=0],
                                  [NAME: number ...]}}
    wormctl fault clear [TARGET] [--segment]
        {"cmd": "fault", "args": {"action": "clear", ["servo": int | "segment": int]}}
    wormctl health clear [SEGMENT]        {"cmd": "health", "args": {"action": "clear",
                                                                  ["segment": int]}}

The commissioning commands (``commission``, ``scan``, ``servo``, ``baud``, ``calibrate``,
``selftest``, ``profile``), their requests, prompts and progress, and how long a job's answer
is awaited (past ``--timeout``, while the daemon answers ``status``):
:mod:`controller.tools.commission_cli`.

``fault``: TARGET is a servo ID, or a segment index with ``--segment``; for the whole-line kinds
(``line_corrupt``, ``line_drop``) TARGET is the word ``line`` and neither ``servo`` nor
``segment`` is sent. ``--param`` passes a kind's parameter under its own name, as in the
simulator's scenario files (``--param factor=0.5`` for ``weak``). ``--duration-s``: the simulator
clears the fault that long after it took effect, on its clock; ``--at-step N``: the fault waits
until the daemon begins gait step N (as ``status`` counts steps; 0 is the first). ``fault clear``
without a target clears every fault. Fault injection exists only on the simulator: the in-process
one, or a ``wormsim --pty --control PATH`` named by ``sim.control_socket`` (``not_sim``
otherwise; ``sim_unreachable`` when that socket does not answer).

``learn cancel`` stops the learning run under way: the ``learn`` command's, or a relearning run
after a failure (the robot then holds, state ``holding``, and ``walk`` learns again); its worker
is gone when the answer comes, nothing is kept. It prints one line; with no run under way it is
refused (exit 1).

``status`` lists the newest entries of ``failures``, ``resumes``, ``refinements`` and
``step_faults`` (20 of each, ``controller.daemon.state.STATUS_LOG_LIMIT``) beside
``<key>_total`` and ``<key>_dropped``; it prints a line saying how many older ones were left out.

``estop`` latches, in memory and across restarts of the daemon (a latch file in its runtime
directory): until ``arm``, ``walk``, ``relax``, ``learn`` and ``health clear`` are refused with
``estopped`` (``learn cancel`` is not: it only makes things safer). ``arm`` clears the latch (the
state goes from ``estop`` to ``idle``, torque stays off until ``walk`` or ``relax``); arming a
daemon that is not estopped does nothing and says so.

``watch`` is answered by the server itself (see :mod:`controller.daemon.server`): after its
reply every telemetry event follows as one line; ``--count N`` stops after N events, Ctrl-C at
any time (exit 0). With ``--json`` the telemetry lines are printed as received (not the watch
reply itself).

The client side is reusable: :func:`request` (async) and :func:`request_sync` send one request
and return the reply object; :class:`Connection` keeps one connection for several requests and
events.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Final, TextIO

from controller.daemon.paths import client_socket_path
from controller.tools import commission_cli
from controller.tools.statusview import (
    _cell,
    _get,
    format_event,
    format_result,
    format_status,
)
from wormcore.cliutil import EXIT_USAGE, OneLineParser, non_negative_int, positive_int
from wormcore.errors import WormdError
from wormcore.wire import MAX_LINE_BYTES

DEFAULT_TIMEOUT_S: Final = 5.0
EXIT_OK: Final = 0
EXIT_REFUSED: Final = 1
EXIT_UNREACHABLE: Final = 2
EXIT_INTERRUPTED: Final = 130
HINT: Final = "is it running? see `systemctl status wormd`"
#: Fault kinds that act on the whole line: TARGET is "line".
LINE_TARGET: Final = "line"
_FAULT_RESERVED: Final = frozenset({"action", "kind", "servo", "segment", "duration_s"})


class UnreachableError(WormdError, ConnectionError):
    """The daemon cannot be reached, does not answer in time, or left the conversation."""

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(f"cannot reach wormd at {path}: {reason} ({HINT})")
        self.path = Path(path)
        self.reason = reason


class RejectedError(WormdError):
    """The daemon answered the connection with an error line (``busy``) instead of hello."""

    def __init__(self, reply: dict[str, Any]) -> None:
        super().__init__(_error_text(reply))
        self.reply = reply


# ---- the client ------------------------------------------------------------------------------


class Connection:
    """One connection to wormd: the hello, then requests (one at a time) and events.

    Events that arrive while a reply is awaited are kept for :meth:`next_event`.
    """

    def __init__(
        self,
        path: Path,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        hello: dict[str, Any],
    ) -> None:
        self.path = path
        self.hello = hello
        self._reader = reader
        self._writer = writer
        self._events: collections.deque[tuple[dict[str, Any], bytes]] = collections.deque()
        self._next_id = 1

    @classmethod
    async def open(cls, path: Path | str) -> Connection:
        """Connect and read the hello. Raises UnreachableError or RejectedError."""
        path = Path(path)
        try:
            reader, writer = await asyncio.open_unix_connection(path, limit=MAX_LINE_BYTES)
        except FileNotFoundError:
            raise UnreachableError(path, "no socket there") from None
        except ConnectionRefusedError:
            raise UnreachableError(path, "connection refused (a stale socket)") from None
        except PermissionError:
            raise UnreachableError(path, "permission denied") from None
        except OSError as exc:
            raise UnreachableError(path, exc.strerror or str(exc)) from None
        try:
            first, _raw = await cls._read_line(path, reader)
        except BaseException:
            writer.close()
            raise
        if first.get("ok") is False:
            writer.close()
            raise RejectedError(first)
        if first.get("event") != "hello":
            writer.close()
            raise UnreachableError(path, "the other side did not greet like wormd")
        return cls(path, reader, writer, first)

    @staticmethod
    async def _read_line(path: Path, reader: asyncio.StreamReader) -> tuple[dict[str, Any], bytes]:
        try:
            raw = await reader.readuntil(b"\n")
        except asyncio.IncompleteReadError:
            raise UnreachableError(path, "the daemon closed the connection") from None
        except asyncio.LimitOverrunError:
            raise UnreachableError(path, f"a line longer than {MAX_LINE_BYTES} bytes") from None
        except OSError as exc:
            raise UnreachableError(path, f"connection lost ({exc.strerror or exc})") from None
        try:
            obj = json.loads(raw)
        except (ValueError, RecursionError):
            raise UnreachableError(path, "the daemon sent a line that is not JSON") from None
        if not isinstance(obj, dict):
            raise UnreachableError(path, "the daemon sent a line that is not a JSON object")
        return obj, raw

    async def call(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        """Send one request and return its reply object (``ok`` true or false)."""
        request_id = self._next_id
        self._next_id += 1
        line = json.dumps({"id": request_id, "cmd": cmd, "args": args or {}}).encode() + b"\n"
        try:
            self._writer.write(line)
            await self._writer.drain()
        except OSError as exc:
            raise UnreachableError(self.path, f"connection lost ({exc.strerror or exc})") from None
        while True:
            obj, raw = await self._read_line(self.path, self._reader)
            if "event" in obj:
                self._events.append((obj, raw))
            elif obj.get("id") == request_id:
                return obj
            elif obj.get("ok") is False and obj.get("id") is None:
                return obj  # about the connection itself (line_too_long)

    async def next_event(self) -> tuple[dict[str, Any], bytes]:
        """The next event line (decoded and raw); waits as long as it takes."""
        if self._events:
            return self._events.popleft()
        while True:
            obj, raw = await self._read_line(self.path, self._reader)
            if "event" in obj:
                return obj, raw

    async def close(self) -> None:
        self._writer.close()
        with contextlib.suppress(OSError):
            await self._writer.wait_closed()

    async def __aenter__(self) -> Connection:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()


async def request(
    path: Path | str,
    cmd: str,
    args: dict[str, Any] | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> dict[str, Any]:
    """Send one request on a new connection and return the daemon's reply object.

    The reply may say ``ok: false`` (that is an answer, not an exception; a ``busy`` daemon
    answers so too). Raises UnreachableError when there is no answer within ``timeout_s``.
    """
    try:
        async with asyncio.timeout(timeout_s):
            try:
                connection = await Connection.open(path)
            except RejectedError as exc:
                return exc.reply
            async with connection:
                return await connection.call(cmd, args)
    except TimeoutError:
        raise UnreachableError(path, f"no answer within {timeout_s:g} s") from None


def request_sync(
    path: Path | str,
    cmd: str,
    args: dict[str, Any] | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> dict[str, Any]:
    """:func:`request` for code without an event loop (not callable inside a running one)."""
    return asyncio.run(request(path, cmd, args, timeout_s))


def wait_for_daemon(
    path: Path | str, daemon: subprocess.Popen[Any], timeout_s: float = 30.0
) -> None:
    """Wait until the wormd process ``daemon`` answers ``status`` on ``path``.

    Raises RuntimeError if it exits first or does not answer within ``timeout_s``.
    """
    socket_path = Path(path)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if daemon.poll() is not None:
            raise RuntimeError(f"wormd exited with status {daemon.returncode} while starting")
        if socket_path.exists():
            with contextlib.suppress(OSError):
                if request_sync(socket_path, "status", timeout_s=2.0).get("ok"):
                    return
        time.sleep(0.05)
    raise RuntimeError(f"wormd did not answer on {socket_path} within {timeout_s:g} s")


# ---- rendering -------------------------------------------------------------------------------


def _error_text(reply: dict[str, Any]) -> str:
    error = reply.get("error")
    if not isinstance(error, dict):
        return "the daemon refused without saying why"
    code = error.get("code") or "error"
    message = error.get("message") or "(no message)"
    return f"{code}: {message}"


# ---- the command line ------------------------------------------------------------------------


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def fault_target(text: str) -> int | str:
    """An argparse type: a servo ID or segment index, or ``line``."""
    if text == LINE_TARGET:
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a servo ID, a segment index or {LINE_TARGET!r}, got {text!r}"
        ) from None


def fault_param(text: str) -> tuple[str, int | float]:
    """An argparse type: ``NAME=NUMBER``."""
    name, sep, raw = text.partition("=")
    if not sep or not name.isidentifier():
        raise argparse.ArgumentTypeError(f"expected NAME=NUMBER, got {text!r}")
    if name in _FAULT_RESERVED:
        raise argparse.ArgumentTypeError(f"{name} has its own option or argument")
    try:
        return name, int(raw)
    except ValueError:
        pass
    try:
        value = float(raw)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number after {name}=, got {raw!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number after {name}=, got {raw!r}")
    return name, value


def build_parser() -> OneLineParser:
    # The global options are accepted after the command too; SUPPRESS keeps a subcommand from
    # overwriting what was given before it.
    common = OneLineParser(add_help=False, argument_default=argparse.SUPPRESS)
    parser = OneLineParser(
        prog="wormctl", description="Control and watch wormd, the crawling robot's daemon."
    )
    parser.add_version()
    for target in (parser, common):
        target.add_argument(
            "--socket",
            type=Path,
            metavar="PATH",
            help="the daemon's socket (default: $WORMD_SOCKET, else the runtime directory)",
        )
        target.add_argument(
            "--json", action="store_true", help="print the daemon's reply as one JSON line"
        )
        target.add_argument(
            "--timeout",
            type=positive_float,
            metavar="S",
            help=f"seconds to wait for the daemon (default {DEFAULT_TIMEOUT_S:g})",
        )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add = commands.add_parser
    add("status", parents=[common], help="the robot's state, segments, servos, loop and bus")
    walk = add("walk", parents=[common], help="start walking")
    walk.add_argument("gait", nargs="?", metavar="GAIT", help="gait name (default: the daemon's)")
    walk.add_argument("--steps", type=positive_int, metavar="N", help="stop after N steps")
    add("stop", parents=[common], help="finish the step, then hold, gripping")
    add(
        "estop",
        parents=[common],
        help="emergency stop: torque off on every servo at once; latches until arm",
    )
    add("arm", parents=[common], help="clear a latched estop (torque stays off until walk)")
    add("relax", parents=[common], help="move every segment to its resting angle (0 deg)")
    add("gaits", parents=[common], help="the known gaits")
    learn = add(
        "learn",
        parents=[common],
        help="relearn a gait for the working segments; learn cancel stops a run under way",
    )
    learn.add_argument(
        "action",
        nargs="?",
        choices=["cancel"],
        metavar="cancel",
        help="cancel the learning (or relearning) run under way instead",
    )
    learn.add_argument("--budget-s", type=positive_float, metavar="S", help="time budget")
    watch = add("watch", parents=[common], help="stream telemetry")
    watch.add_argument("--hz", type=positive_float, metavar="X", help="at most X events a second")
    watch.add_argument("--count", type=positive_int, metavar="N", help="stop after N events")
    fault = add("fault", parents=[common], help="inject or clear simulated faults (sim only)")
    actions = fault.add_subparsers(dest="action", metavar="ACTION", required=True)
    inject = actions.add_parser("inject", parents=[common], help="inject a fault")
    inject.add_argument("target", type=fault_target, metavar="TARGET", help="servo ID or 'line'")
    inject.add_argument("kind", metavar="KIND", help="dead, stuck, broken_link, weak, ...")
    inject.add_argument("--segment", action="store_true", help="TARGET is a segment index")
    inject.add_argument("--duration-s", type=positive_float, metavar="S", help="then it clears")
    inject.add_argument(
        "--at-step",
        type=non_negative_int,
        metavar="N",
        help="when the daemon begins gait step N (status counts steps; 0 is the first)",
    )
    inject.add_argument(
        "--param",
        type=fault_param,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="the kind's parameter, e.g. factor=0.5 for weak (repeatable)",
    )
    clear = actions.add_parser("clear", parents=[common], help="clear faults (all by default)")
    clear.add_argument("target", type=fault_target, nargs="?", metavar="TARGET", help="servo ID")
    clear.add_argument("--segment", action="store_true", help="TARGET is a segment index")
    health = add("health", parents=[common], help="unlatch failed segments after a repair")
    health_actions = health.add_subparsers(dest="action", metavar="ACTION", required=True)
    unlatch = health_actions.add_parser(
        "clear", parents=[common], help="clear failures (every segment's by default)"
    )
    unlatch.add_argument("segment", type=int, nargs="?", metavar="SEGMENT", help="segment index")
    commission_cli.add_parsers(add, common)
    return parser


def build_request(ns: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """The (cmd, args) a parsed command line sends. Raises ValueError for an impossible one."""
    command: str = ns.command
    if command in commission_cli.COMMANDS:
        return commission_cli.build_request(ns)
    args: dict[str, Any] = {}
    if command == "walk":
        if ns.gait is not None:
            args["gait"] = ns.gait
        if ns.steps is not None:
            args["steps"] = ns.steps
    elif command == "learn":
        if ns.action == "cancel":
            if ns.budget_s is not None:
                raise ValueError("learn cancel takes no --budget-s")
            args["action"] = "cancel"
        elif ns.budget_s is not None:
            args["budget_s"] = ns.budget_s
    elif command == "watch":
        if ns.hz is not None:
            args["hz"] = ns.hz
    elif command == "health":
        args["action"] = ns.action
        if ns.segment is not None:
            args["segment"] = ns.segment
    elif command == "fault":
        args["action"] = ns.action
        target = ns.target
        if target == LINE_TARGET:
            if ns.segment:
                raise ValueError("--segment needs a segment index, not 'line'")
            if ns.action == "clear":
                raise ValueError("fault clear takes a servo ID or segment index (or nothing)")
        elif target is not None:
            args["segment" if ns.segment else "servo"] = target
        elif ns.segment:
            raise ValueError("--segment needs a TARGET segment index")
        if ns.action == "inject":
            args["kind"] = ns.kind
            if ns.duration_s is not None:
                args["duration_s"] = ns.duration_s
            if ns.at_step is not None:
                args["at_step"] = ns.at_step
            for name, value in ns.param:
                args[name] = value
    return command, args


def _say(stream: TextIO, text: str) -> None:
    print(text, file=stream, flush=True)


async def _run_watch(
    path: Path, args: dict[str, Any], count: int | None, as_json: bool, timeout_s: float
) -> int:
    try:
        async with asyncio.timeout(timeout_s):
            connection = await Connection.open(path)
    except TimeoutError:
        raise UnreachableError(path, f"no answer within {timeout_s:g} s") from None
    except RejectedError as exc:
        _report_refusal(exc.reply, as_json)
        return EXIT_REFUSED
    async with connection:
        try:
            async with asyncio.timeout(timeout_s):
                reply = await connection.call("watch", args)
        except TimeoutError:
            raise UnreachableError(path, f"no answer within {timeout_s:g} s") from None
        if reply.get("ok") is not True:
            _report_refusal(reply, as_json)
            return EXIT_REFUSED
        shown = 0
        while count is None or shown < count:
            event, raw = await connection.next_event()
            if event.get("event") == "hello":
                continue
            text = raw.decode("utf-8", "replace").rstrip("\r\n") if as_json else None
            _say(sys.stdout, text if text is not None else format_event(event))
            shown += 1
    return EXIT_OK


def _report_refusal(reply: dict[str, Any], as_json: bool) -> None:
    if as_json:
        _say(sys.stdout, json.dumps(reply))
    _say(sys.stderr, f"wormctl: {_error_text(reply)}")


def format_cancelled(result: Any) -> str:
    """``learn cancel``'s answer as one line: the daemon's detail, else what it cancelled."""
    detail = _get(result, "detail")
    if isinstance(detail, str) and detail:
        return " ".join(detail.split())
    return f"cancelled: {_cell(_get(result, 'cancelled'))}; state {_cell(_get(result, 'state'))}"


def _show(
    command: str, reply: dict[str, Any], as_json: bool, args: dict[str, Any] | None = None
) -> int:
    if reply.get("ok") is not True:
        _report_refusal(reply, as_json)
        return EXIT_REFUSED
    if as_json:
        _say(sys.stdout, json.dumps(reply))
    elif command == "status":
        _say(sys.stdout, format_status(reply.get("result")))
    elif command == "learn" and (args or {}).get("action") == "cancel":
        _say(sys.stdout, format_cancelled(reply.get("result")))
    else:
        _say(sys.stdout, format_result(reply.get("result")))
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """Run wormctl; returns the exit status (0 ok, 1 refused, 2 unreachable or usage)."""
    parser = build_parser()
    try:
        ns = parser.parse_args(argv)
        cmd, args = build_request(ns)
    except SystemExit as exc:  # argparse's usage errors and --help
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    except ValueError as exc:
        _say(sys.stderr, f"wormctl: {exc} (see wormctl --help)")
        return EXIT_USAGE
    path: Path = ns.socket if ns.socket is not None else client_socket_path()
    timeout_s: float = ns.timeout if ns.timeout is not None else DEFAULT_TIMEOUT_S
    if cmd == "learn" and ns.timeout is None and "budget_s" in args:
        timeout_s += args["budget_s"]  # in case the daemon answers when learning is done
    if cmd in commission_cli.COMMANDS:
        return commission_cli.run(ns, path, timeout_s, cmd, args)
    try:
        if cmd == "watch":
            return asyncio.run(_run_watch(path, args, ns.count, ns.json, timeout_s))
        reply = asyncio.run(request(path, cmd, args, timeout_s))
        return _show(cmd, reply, ns.json, args)
    except UnreachableError as exc:
        _say(sys.stderr, f"wormctl: {exc}")
        return EXIT_UNREACHABLE
    except KeyboardInterrupt:
        if cmd == "watch":
            return EXIT_OK
        _say(sys.stderr, "wormctl: interrupted")
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (`wormctl watch | head`): quietly, and without Python
        # complaining again when it flushes stdout at exit.
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
