"""wormctl's commissioning commands: bringing the servos up through the daemon, which owns the bus.

Commands and the requests they send (wormctl's conventions: an argument in brackets is sent
only when given; every command takes ``--json``, ``--socket`` and ``--timeout``)::

    wormctl commission                    {"cmd": "commission", "args": {"action": "enter"}}
    wormctl commission --done             {"cmd": "commission", "args": {"action": "done"}}
    wormctl scan [--baud B | --all-bauds] {"cmd": "scan", "args": {["baud": int] |
                                                                ["all_bauds": true]}}
    wormctl servo ID get REGISTER         {"cmd": "servo", "args": {"id": int, "action": "get",
                                                                "register": str}}
    wormctl servo ID set REGISTER VALUE [--flash]
        {"cmd": "servo", "args": {"id": int, "action": "set", "register": str, "value": number,
                                  ["flash": true]}}
    wormctl servo ID set-id NEW           {"cmd": "servo", "args": {"id": int, "action": "set-id",
                                                                "new": int}}
    wormctl baud B                        {"cmd": "baud", "args": {"baud": int}}
    wormctl calibrate zero|press          {"cmd": "calibrate", "args": {"what": "zero" | "press"}}
    wormctl selftest                      {"cmd": "selftest", "args": {}}
    wormctl profile                       {"cmd": "profile", "args": {}}

What can be checked here is checked before anything is sent (a usage error, exit 2): a servo ID
is 1..127, a baud rate one of Futaba's (:data:`wormcore.protocol.BAUD_RATE_CODES`), a register
one of the memory map's (:data:`wormcore.protocol.REGISTER`), written only if writable, with a
value it can hold, and flashed only if it is in the ROM area.

Confirmation: ``calibrate``, ``selftest``, ``baud``, ``servo ID set-id`` and ``servo ID set
... --flash`` ask the person first (hold the links straight; clear the pipe; the ROM will be
rewritten), only when stdin and stdout are terminals; ``--yes`` skips the question, and a
script (input not a terminal) is never asked. Any answer but yes exits 1 having sent nothing.

The jobs (``scan``, ``servo``, ``baud``, ``calibrate``, ``selftest``) may take minutes: the
answer is awaited on one connection as long as the daemon keeps answering ``status`` on a
second one, polled every :data:`POLL_S` (``--timeout`` bounds connecting and each poll). The
job's progress (``status``'s ``commissioning.job``) shows on stderr: one line rewritten in place
on a terminal, a line every :data:`LINE_EVERY_S` otherwise, nothing with ``--json``. Ctrl-C
leaves the job running in the daemon (``wormctl estop`` stops it) and exits 130.

Output: the daemon's ``text`` (the report's table, made by the robot layer), ``commission``'s
``detail``, ``profile``'s text and age. Exit status as wormctl's: 0 done, 1 refused (or not
confirmed, or a self-test that failed: its table is printed all the same), 2 unreachable or a
usage error.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import difflib
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final, TextIO

from controller.tools import statusview, wormctl
from wormcore import protocol as proto
from wormcore.cliutil import OneLineParser
from wormcore.errors import ProtocolError

#: The commissioning commands wormctl hands over to this module.
COMMANDS: Final = frozenset(
    {"commission", "scan", "servo", "baud", "calibrate", "selftest", "profile"}
)
#: The commands that run a job in the daemon: awaited while status is polled for progress.
JOBS: Final = frozenset({"scan", "servo", "baud", "calibrate", "selftest"})
#: The daemon's ``controller.daemon.commissioning.CALIBRATIONS`` (a test keeps them equal; not
#: imported: that module pulls in the bus and the robot, a third of a second at every start).
CALIBRATIONS: Final = ("zero", "press")
#: Seconds between status polls while a job runs; between progress lines when stderr is not a
#: terminal.
POLL_S: Final = 0.5
LINE_EVERY_S: Final = 5.0

_HOLD_STRAIGHT: Final = (
    "Torque is off on every servo now: hold (or jig) every segment's links straight, each "
    "segment at 0 deg. The positions are read as soon as you answer; let go then: two seconds "
    "later each segment opens 10 deg at 20 % torque to check its servos' signs."
)
_CLEAR_PIPE: Final = (
    "The segments will move at reduced torque{what}: place the robot in the pipe, clear its "
    "surroundings and keep hands and cables away."
)
_ROM: Final = "The servos' ROM will be rewritten: {what}. Keep the power on until it is done."


# ---- argument types --------------------------------------------------------------------------


def servo_id(text: str) -> int:
    """An argparse type: a servo ID (1..127)."""
    expected = f"a servo ID {proto.MIN_SERVO_ID}..{proto.MAX_SERVO_ID}"
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if not proto.MIN_SERVO_ID <= value <= proto.MAX_SERVO_ID:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
    return value


def baud_rate(text: str) -> int:
    """An argparse type: one of the servos' baud rates."""
    rates = ", ".join(map(str, proto.BAUD_RATE_CODES.values()))
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value not in proto.BAUD_RATES:
        raise argparse.ArgumentTypeError(f"expected a baud rate, one of {rates}; got {text!r}")
    return value


def register_name(text: str) -> str:
    """An argparse type: a register of the memory map, by name."""
    if text in proto.REGISTER:
        return text
    close = difflib.get_close_matches(text, proto.REGISTER, n=1)
    hint = f"did you mean {close[0]!r}? " if close else ""
    raise argparse.ArgumentTypeError(
        f"unknown register {text!r}: {hint}known: {', '.join(proto.REGISTER)}"
    )


def register_value(text: str) -> int | float:
    """An argparse type: a finite number (an integer stays one), in the register's unit."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


# ---- the parsers and the requests ------------------------------------------------------------


def add_parsers(
    add: Callable[..., argparse.ArgumentParser], common: argparse.ArgumentParser
) -> None:
    """Add the commissioning commands to wormctl's subparsers (``add``: their ``add_parser``;
    ``common``: the global options, accepted after the command too)."""
    yes = OneLineParser(add_help=False)
    yes.add_argument("--yes", "-y", action="store_true", help="do not ask to confirm first")
    commission = add(
        "commission",
        parents=[common],
        help="enter the commissioning state (no gait runs); --done leaves it",
    )
    commission.add_argument(
        "--done", action="store_true", help="leave it: the servos are taken over again"
    )
    scan = add(
        "scan",
        parents=[common],
        help="ping every ID 1..127: each servo's model and ROM settings; missing, unexpected, "
        "colliding IDs",
    )
    bauds = scan.add_mutually_exclusive_group()
    bauds.add_argument("--baud", type=baud_rate, metavar="B", help="at this baud rate")
    bauds.add_argument("--all-bauds", action="store_true", help="at every baud rate")
    servo = add("servo", parents=[common], help="read or write a servo's register; change its ID")
    servo.add_argument("servo_id", type=servo_id, metavar="ID", help="the servo's ID (1..127)")
    actions = servo.add_subparsers(dest="servo_action", metavar="ACTION", required=True)
    get = actions.add_parser("get", parents=[common], help="read a register")
    get.add_argument("register", type=register_name, metavar="REGISTER", help="e.g. max_torque")
    put = actions.add_parser("set", parents=[common, yes], help="write a register (read back)")
    put.add_argument("register", type=register_name, metavar="REGISTER", help="e.g. max_torque")
    put.add_argument("value", type=register_value, metavar="VALUE", help="in its unit")
    put.add_argument(
        "--flash", action="store_true", help="flash the ROM area: kept across power-off"
    )
    renumber = actions.add_parser(
        "set-id", parents=[common, yes], help="change its ID (written, flashed, rebooted, pinged)"
    )
    renumber.add_argument("new_id", type=servo_id, metavar="NEW", help="the new ID (1..127)")
    baud = add(
        "baud", parents=[common, yes], help="move every servo and the line to another baud rate"
    )
    baud.add_argument("baud", type=baud_rate, metavar="B", help="e.g. 460800")
    calibrate = add(
        "calibrate",
        parents=[common, yes],
        help="zero: offsets and signs (links held straight); press: currents and the wall",
    )
    calibrate.add_argument("what", choices=CALIBRATIONS, metavar="zero|press")
    add(
        "selftest",
        parents=[common, yes],
        help="every segment contracts, expands to the wall, grips, lets go: pass/fail",
    )
    add("profile", parents=[common], help="the calibration profile and how old it is")


def build_request(ns: argparse.Namespace) -> tuple[str, dict[str, Any]]:
    """The (cmd, args) of a commissioning command line. Raises ValueError for an impossible
    one (a usage error)."""
    command: str = ns.command
    if command == "commission":
        return command, {"action": "done" if ns.done else "enter"}
    if command == "scan":
        if ns.baud is not None:
            return command, {"baud": ns.baud}
        return command, {"all_bauds": True} if ns.all_bauds else {}
    if command == "baud":
        return command, {"baud": ns.baud}
    if command == "calibrate":
        return command, {"what": ns.what}
    if command != "servo":
        return command, {}
    args: dict[str, Any] = {"id": ns.servo_id, "action": ns.servo_action}
    if ns.servo_action == "get":
        args["register"] = ns.register
    elif ns.servo_action == "set-id":
        if ns.new_id == ns.servo_id:
            raise ValueError(f"servo {ns.servo_id} has ID {ns.new_id} already")
        args["new"] = ns.new_id
    else:
        _check_write(ns.register, ns.value, ns.flash)
        args |= {"register": ns.register, "value": ns.value}
        if ns.flash:
            args["flash"] = True
    return command, args


def _check_write(name: str, value: float, flash: bool) -> None:
    reg = proto.REGISTER[name]
    if not reg.writable:
        writable = ", ".join(r.name for r in proto.REGISTERS if r.writable)
        raise ValueError(f"{name} is read-only; writable: {writable}")
    try:
        reg.to_raw(value)
    except ProtocolError as exc:
        raise ValueError(str(exc)) from None
    if flash and reg.address >= proto.RAM_START:
        raise ValueError(
            f"{name} is a RAM register (0x{reg.address:02X}): a flash keeps only the ROM area; "
            "drop --flash"
        )


def label(cmd: str, args: dict[str, Any]) -> str:
    """The command as a person names it: ``calibrate zero``, ``servo 5 set-id``."""
    if cmd == "calibrate":
        return f"calibrate {args.get('what')}"
    if cmd == "servo":
        return f"servo {args.get('id')} {args.get('action')}"
    return cmd


def confirmation(cmd: str, args: dict[str, Any]) -> str | None:
    """What the person is asked to confirm before ``cmd`` is sent, or None."""
    if cmd == "calibrate" and args.get("what") == "zero":
        return _HOLD_STRAIGHT
    if cmd == "calibrate":
        return _CLEAR_PIPE.format(what=", each segment in turn out to the wall and back")
    if cmd == "selftest":
        return _CLEAR_PIPE.format(what=": each contracts, expands to the wall, grips, lets go")
    if cmd == "baud":
        return _ROM.format(what=f"every servo moves to {args['baud']} baud (flashed, rebooted)")
    if cmd == "servo" and args.get("action") == "set-id":
        return _ROM.format(what=f"servo {args['id']} gets ID {args['new']} (flashed, rebooted)")
    if cmd == "servo" and args.get("flash"):
        return _ROM.format(
            what=f"servo {args['id']}'s {args['register']} = {args['value']}, flashed"
        )
    return None


# ---- running ---------------------------------------------------------------------------------


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # replaced or closed
        return False


def _confirmed(question: str) -> bool:
    """Ask on the terminal; True for yes. EOF is no."""
    sys.stdout.write(f"{question}\nGo on? [y/N] ")
    sys.stdout.flush()
    answer = sys.stdin.readline()
    return answer.strip().lower() in ("y", "yes")


class Progress:
    """The job's progress on stderr, from the polled status."""

    def __init__(self, stream: TextIO, *, enabled: bool, rewrite: bool) -> None:
        self.stream = stream
        self.enabled = enabled
        self.rewrite = rewrite  # a terminal: one line rewritten in place
        self._shown = 0  # characters of the line on the terminal now
        self._last_line_s: float | None = None

    def show(self, job: Any) -> None:
        if not self.enabled or not isinstance(job, dict):
            return
        text = format_job(job)
        if self.rewrite:
            text = text[: max(20, shutil.get_terminal_size().columns - 1)]
            self.stream.write("\r" + text.ljust(self._shown))
            self.stream.flush()
            self._shown = len(text)
            return
        now = time.monotonic()
        if self._last_line_s is None or now - self._last_line_s >= LINE_EVERY_S:
            print(text, file=self.stream, flush=True)
            self._last_line_s = now

    def finish(self) -> None:
        """Clear the terminal's progress line (the answer comes next)."""
        if self._shown:
            self.stream.write("\r" + " " * self._shown + "\r")
            self.stream.flush()
            self._shown = 0


def format_job(job: dict[str, Any]) -> str:
    """``scan 42 %: pinging ID 53 at 115200 baud (3.5 s)`` from status's commissioning job."""
    name = job.get("name") or "job"
    fraction = job.get("fraction")
    pct = (
        f" {100.0 * fraction:.0f} %"
        if isinstance(fraction, int | float) and math.isfinite(fraction)
        else ""
    )
    message = " ".join(str(job.get("message") or "").split())
    elapsed = job.get("elapsed_s")
    after = f" ({elapsed:.1f} s)" if isinstance(elapsed, int | float) else ""
    return f"{name}{pct}: {message or 'under way'}{after}"


def _job_of(reply: dict[str, Any]) -> Any:
    return statusview._get(statusview._get(reply.get("result"), "commissioning"), "job")


async def _poll_status(path: Path, timeout_s: float, progress: Progress, name: str) -> None:
    """Show the job's progress until cancelled; raises UnreachableError if status goes
    unanswered; returns if the daemon will not answer status (no progress, no liveness)."""
    try:
        async with asyncio.timeout(timeout_s):
            connection = await wormctl.Connection.open(path)
    except TimeoutError:
        raise wormctl.UnreachableError(path, f"no answer within {timeout_s:g} s") from None
    except wormctl.RejectedError:
        return
    async with connection:
        while True:
            await asyncio.sleep(POLL_S)  # first after a while: a quick job shows nothing
            try:
                async with asyncio.timeout(timeout_s):
                    reply = await connection.call("status")
            except TimeoutError:
                reason = f"no answer to status within {timeout_s:g} s while {name} was under way"
                raise wormctl.UnreachableError(path, reason) from None
            if reply.get("ok") is not True:
                return
            progress.show(_job_of(reply))


async def _await_job(
    path: Path,
    cmd: str,
    args: dict[str, Any],
    timeout_s: float,
    progress: Progress,
    sent: list[bool],
) -> dict[str, Any]:
    """Send ``cmd`` and wait for its answer while status is polled (``sent[0]``: it went)."""
    try:
        async with asyncio.timeout(timeout_s):
            connection = await wormctl.Connection.open(path)
    except TimeoutError:
        raise wormctl.UnreachableError(path, f"no answer within {timeout_s:g} s") from None
    except wormctl.RejectedError as exc:
        return exc.reply
    async with connection:
        answer = asyncio.create_task(connection.call(cmd, args))
        sent[0] = True
        poller = asyncio.create_task(_poll_status(path, timeout_s, progress, label(cmd, args)))
        try:
            await asyncio.wait({answer, poller}, return_when=asyncio.FIRST_COMPLETED)
            if not answer.done():
                poller.result()  # raises if the daemon stopped answering
            return await answer
        finally:
            for task in (poller, answer):
                task.cancel()
            await asyncio.gather(poller, answer, return_exceptions=True)
            progress.finish()


def _limp(path: Path, timeout_s: float) -> int | None:
    """Torque off on every servo (``calibrate zero``'s first stage); None when done, else the
    exit status of the failure (reported)."""
    try:
        reply = asyncio.run(
            wormctl.request(path, "calibrate", {"what": "zero", "stage": "limp"}, timeout_s)
        )
    except wormctl.UnreachableError as exc:
        wormctl._say(sys.stderr, f"wormctl: {exc}")
        return wormctl.EXIT_UNREACHABLE
    if reply.get("ok") is not True:
        wormctl._report_refusal(reply, False)
        return wormctl.EXIT_REFUSED
    return None


def run(
    ns: argparse.Namespace, path: Path, timeout_s: float, cmd: str, args: dict[str, Any]
) -> int:
    """Run a commissioning command (parsed by wormctl); returns the exit status."""
    name = label(cmd, args)
    question = confirmation(cmd, args)
    if (
        question is not None
        and not getattr(ns, "yes", False)
        and _is_terminal(sys.stdin)
        and _is_terminal(sys.stdout)
    ):
        limp = cmd == "calibrate" and args.get("what") == "zero"
        if limp:  # the servos go limp first, so that the links can be held straight at all
            failed = _limp(path, timeout_s)
            if failed is not None:
                return failed
        try:
            confirmed = _confirmed(question)
        except KeyboardInterrupt:
            wormctl._say(sys.stderr, f"\nwormctl: interrupted; {name} was not sent")
            return wormctl.EXIT_INTERRUPTED
        if not confirmed:
            done = (
                "nothing was measured; torque stays off on every servo"
                if limp
                else "nothing was sent"
            )
            wormctl._say(sys.stderr, f"wormctl: {name} not confirmed; {done}")
            return wormctl.EXIT_REFUSED
    sent = [False]
    try:
        if cmd in JOBS:
            progress = Progress(sys.stderr, enabled=not ns.json, rewrite=_is_terminal(sys.stderr))
            reply = asyncio.run(_await_job(path, cmd, args, timeout_s, progress, sent))
        else:
            reply = asyncio.run(wormctl.request(path, cmd, args, timeout_s))
        return show(cmd, reply, ns.json)
    except wormctl.UnreachableError as exc:
        wormctl._say(sys.stderr, f"wormctl: {exc}")
        return wormctl.EXIT_UNREACHABLE
    except KeyboardInterrupt:
        if cmd in JOBS and sent[0]:
            wormctl._say(
                sys.stderr,
                f"wormctl: interrupted; {name} goes on in the daemon (`wormctl status` shows "
                "it; `wormctl estop` stops it)",
            )
        else:
            wormctl._say(sys.stderr, "wormctl: interrupted")
        return wormctl.EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader went away (`wormctl scan | head`)
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return wormctl.EXIT_OK


# ---- output ----------------------------------------------------------------------------------


def age_words(age_s: float) -> str:
    """``40 s``, ``12 min``, ``3 h``, ``5 days``."""
    if age_s < 90:
        return f"{max(age_s, 0.0):.0f} s"
    if age_s < 90 * 60:
        return f"{age_s / 60:.0f} min"
    if age_s < 36 * 3600:
        return f"{age_s / 3600:.0f} h"
    return f"{age_s / 86400:.0f} days"


def format_reply(cmd: str, result: Any) -> str:
    """A commissioning command's result for a person: mostly the daemon's own text."""
    text = statusview._get(result, "text")
    if cmd == "commission":
        detail = statusview._get(result, "detail")
        if isinstance(detail, str) and detail:
            return " ".join(detail.split())
    if cmd == "profile":
        age_s = statusview._get(result, "age_s")
        path = statusview._get(result, "path")
        age = (
            f"measured {age_words(age_s)} ago"
            if isinstance(age_s, int | float) and math.isfinite(age_s)
            else "age unknown"
        )
        if isinstance(text, str) and text:  # the text gives the age already
            return f"{text}\nthe profile is {path}" if path else text
        return f"{age}; the profile is {path}" if path else age
    if isinstance(text, str) and text:
        return text.rstrip("\n")
    return statusview.format_result(result)


def show(cmd: str, reply: dict[str, Any], as_json: bool) -> int:
    """Print the reply (the daemon's whole reply with ``--json``); the exit status."""
    if reply.get("ok") is not True:
        wormctl._report_refusal(reply, as_json)
        return wormctl.EXIT_REFUSED
    result = reply.get("result")
    wormctl._say(sys.stdout, json.dumps(reply) if as_json else format_reply(cmd, result))
    if cmd == "selftest" and statusview._get(result, "passed") is False:
        wormctl._say(sys.stderr, "wormctl: the self-test failed (see its table for the reasons)")
        return wormctl.EXIT_REFUSED
    return wormctl.EXIT_OK
