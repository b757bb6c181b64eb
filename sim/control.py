"""The simulator's control socket: faults put into a running ``wormsim --pty`` at an exact moment.

    wormsim --pty --control PATH ...

Why it exists: a fault "at gait step N" must take effect when the daemon begins that step, but
the simulator sees servo packets, not steps, and a harness that watches the daemon's ``status``
and then injects would hit a step or two later depending on how fast the machine is. So the one
that knows, the daemon, tells the simulator: told of the simulator's control socket
(``sim.control_socket`` in its config), it keeps a scenario's step faults and, in the cycle in
which the step begins, sends each one here and waits for the reply before it sends that cycle's
next goal packet. In lockstep (``wormsim --lockstep``, ``loop.clock: lockstep``) the simulator's
clock moves only at goal packets, so the fault takes effect at exactly the simulated time the
step began, on any machine. The same socket serves ``wormctl fault`` against a ``wormsim --pty``,
and the hands of a person that commissioning asks for (``straighten``: the simulated-fault
harness commissions each scenario's robot through the daemon before it walks).

The protocol is the daemon's socket protocol in small (the line format, the reply shapes, the
error codes and the line limit are :mod:`wormcore.wire`'s): a Unix stream socket, one JSON
object per line, each request answered by one line, in order::

    {"id": 1, "cmd": "inject", "fault": {"kind": "stuck", "servo": 10, "duration_s": 5}}
    {"id": 1, "ok": true, "result": {"injected": "stuck on servo 10 for 5 s", "at_s": 12.3}}

    {"id": 2, "cmd": "clear"}                     every fault; or "servo": ID, "segment": K,
    {"id": 2, "ok": true, "result": {"cleared": 1}}          or "line": true (as SimRobot.clear)

    {"id": 3, "cmd": "faults"}
    {"id": 3, "ok": true, "result": {"t_s": 12.4, "active": [...], "pending": [...]}}

    {"id": 4, "cmd": "straighten"}                or "angle_deg": A (default 0)
    {"id": 4, "ok": true, "result": {"placed": [0, 1, 2, 3, 4, 5], "t_s": 12.4}}

``fault`` is a fault record as in the scenario files (:func:`sim.faults.fault_from_dict`: kind,
servo or segment, at_s, the kind's parameter, duration_s); ``at_s`` in a reply is the robot time
(seconds since it was made, :attr:`SimRobot.clock_s`) at which the fault takes effect.
``straighten`` is a person's hands: every segment whose servos do not drive it (torque off, or
dead) is put at ``angle_deg``, clipped to the links' range and the wall
(:meth:`SimRobot.straighten`), as ``wormctl calibrate zero`` asks a person to hold the links
straight once torque is off; ``placed`` lists those segments (a driven one cannot be moved by
hand and stays), ``t_s`` is the robot time (the hands do not move the clock).
A bad line gets ``{"id": ..., "ok": false, "error": {"code": "...", "message": "..."}}`` (codes
``bad_request``, ``bad_fault``, ``unknown_command``) and the connection stays open; a line over
the limit gets ``bad_request`` and the connection is closed. Nothing a client sends stops the
simulator, and nothing here decides when a fault is due: the caller sends it at that moment.

:class:`SimControlServer` is the simulator's end (non-blocking, driven by ``wormsim``'s select
loop); :class:`SimControlClient` the daemon's (asyncio, one request at a time, with a timeout;
the daemon holds it in :class:`sim.backend.RemoteFaultInjector`), raising
:class:`SimControlError` when the simulator cannot be reached and :class:`SimControlRefusedError`
when it answers ``ok: false``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import socket
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

from sim.faults import fault_from_dict
from sim.robot import SimRobot
from wormcore.errors import ConfigError, WormdError
from wormcore.wire import (
    MAX_LINE_BYTES,
    CommandError,
    ErrorCode,
    encode_line,
    error_reply,
    ok_reply,
)

#: How long the daemon waits for the simulator's reply.
DEFAULT_TIMEOUT_S: Final = 2.0
_CLEAR_KEYS = ("id", "cmd", "servo", "segment", "line")
#: The requests the socket answers.
COMMANDS: Final = ("inject", "clear", "faults", "straighten")


class SimControlError(WormdError):
    """The simulator's control socket cannot be reached or does not answer properly."""


class SimControlRefusedError(SimControlError):
    """The simulator answered ``ok: false`` (``code`` says why)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def _check_keys(request: Mapping[str, Any], allowed: tuple[str, ...]) -> None:
    for key in request:
        if key not in allowed:
            raise CommandError(
                ErrorCode.BAD_REQUEST,
                f"unknown key {key!r} for {request['cmd']!r} (keys: {', '.join(allowed)})",
            )


def _target(request: Mapping[str, Any], key: str) -> int | None:
    value = request.get(key)
    if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
        raise CommandError(ErrorCode.BAD_REQUEST, f"{key}: expected an integer, got {value!r}")
    return value


def handle_request(robot: SimRobot, request: object) -> dict[str, Any]:
    """Act on one decoded request; its result, or a :class:`~wormcore.wire.CommandError`."""
    if not isinstance(request, dict):
        raise CommandError(
            ErrorCode.BAD_REQUEST,
            'a request is a JSON object such as {"cmd": "inject", "fault": {"kind": "dead", '
            f'"servo": 3}}}}, got {json.dumps(request)[:80]}',
        )
    cmd = request.get("cmd")
    if cmd == "inject":
        _check_keys(request, ("id", "cmd", "fault"))
        try:
            fault = fault_from_dict(request.get("fault"), "fault")
            onset_s = robot.inject(fault)
        except ConfigError as exc:
            raise CommandError(ErrorCode.BAD_FAULT, str(exc)) from None
        except ValueError as exc:  # a servo or segment this robot does not have
            raise CommandError(ErrorCode.BAD_FAULT, f"fault: {exc}") from None
        return {"injected": fault.describe(), "at_s": onset_s}
    if cmd == "clear":
        _check_keys(request, _CLEAR_KEYS)
        servo, segment = _target(request, "servo"), _target(request, "segment")
        line = request.get("line", False)
        if not isinstance(line, bool):
            raise CommandError(ErrorCode.BAD_REQUEST, f"line: expected true or false, got {line!r}")
        try:
            return {"cleared": robot.clear(servo_id=servo, segment=segment, line=line)}
        except ValueError as exc:
            raise CommandError(ErrorCode.BAD_REQUEST, str(exc)) from None
    if cmd == "faults":
        _check_keys(request, ("id", "cmd"))
        robot.advance_to(robot.clock.now())  # what the next packet would see (timed clears)
        return {
            "t_s": robot.clock_s,
            "active": [f.to_dict() for f in robot.active_faults()],
            "pending": [f.to_dict() for f in robot.pending_faults()],
        }
    if cmd == "straighten":
        _check_keys(request, ("id", "cmd", "angle_deg"))
        angle = request.get("angle_deg", 0.0)
        if (
            isinstance(angle, bool)
            or not isinstance(angle, int | float)
            or not math.isfinite(angle)
        ):
            raise CommandError(
                ErrorCode.BAD_REQUEST, f"angle_deg: expected a number of degrees, got {angle!r}"
            )
        return {"placed": robot.straighten(float(angle)), "t_s": robot.clock_s}
    raise CommandError(
        ErrorCode.UNKNOWN_COMMAND,
        f"unknown command {cmd!r} (commands: {', '.join(COMMANDS)})",
    )


def reply_to_line(robot: SimRobot, line: bytes) -> dict[str, Any]:
    """The reply object to one request line (never raises for anything the line says)."""
    try:
        request = json.loads(line)
    except (ValueError, UnicodeDecodeError) as exc:
        return error_reply(None, ErrorCode.BAD_REQUEST, f"not JSON: {exc}")
    ident = request.get("id") if isinstance(request, dict) else None
    try:
        return ok_reply(ident, handle_request(robot, request))
    except CommandError as exc:
        return error_reply(ident, exc.code, exc.message)


class _Connection:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buffer = bytearray()


class SimControlServer:
    """The control socket at ``path``, serving ``robot``; poll ``fds`` and call ``on_readable``.

    A stale socket file at ``path`` (no simulator behind it) is replaced; anything else there,
    or a live simulator's socket, is a :class:`~wormcore.errors.ConfigError`.
    """

    def __init__(self, robot: SimRobot, path: str | os.PathLike[str]) -> None:
        self.robot = robot
        self.path = Path(path)
        _remove_stale_socket(self.path)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            listener.bind(os.fspath(self.path))
            listener.listen(8)
        except OSError as exc:
            listener.close()
            raise ConfigError(
                f"cannot serve the control socket {self.path}: {exc.strerror or exc}"
            ) from None
        listener.setblocking(False)
        self._listener = listener
        self._connections: dict[int, _Connection] = {}

    def fds(self) -> list[int]:
        """The descriptors to wait on: the listener's and every connection's."""
        return [self._listener.fileno(), *self._connections]

    def on_readable(self, fd: int) -> None:
        """Accept a connection, or read and answer one connection's complete lines."""
        if fd == self._listener.fileno():
            with contextlib.suppress(BlockingIOError, InterruptedError):
                sock, _ = self._listener.accept()
                sock.setblocking(False)
                self._connections[sock.fileno()] = _Connection(sock)
            return
        connection = self._connections.get(fd)
        if connection is None:
            return
        try:
            data = connection.sock.recv(MAX_LINE_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(fd)
            return
        connection.buffer += data
        while True:
            newline = connection.buffer.find(b"\n")
            if newline < 0:
                break
            line = bytes(connection.buffer[:newline])
            del connection.buffer[: newline + 1]
            if not line.strip():
                continue
            if not self._send(fd, reply_to_line(self.robot, line)):
                return
        if len(connection.buffer) > MAX_LINE_BYTES:
            message = f"request line longer than {MAX_LINE_BYTES} bytes; closing the connection"
            self._send(fd, error_reply(None, ErrorCode.BAD_REQUEST, message))
            self._drop(fd)

    def _send(self, fd: int, reply: dict[str, Any]) -> bool:
        """Write one reply line; a client that does not read its replies is dropped."""
        data = encode_line(reply)
        try:
            sent = self._connections[fd].sock.send(data)
        except OSError:
            sent = 0
        if sent != len(data):
            self._drop(fd)
            return False
        return True

    def _drop(self, fd: int) -> None:
        connection = self._connections.pop(fd, None)
        if connection is not None:
            connection.sock.close()

    def close(self) -> None:
        """Close every connection and the listener, and remove the socket file."""
        for fd in list(self._connections):
            self._drop(fd)
        self._listener.close()
        with contextlib.suppress(OSError):
            self.path.unlink()


def _remove_stale_socket(path: Path) -> None:
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return
    except OSError as exc:
        raise ConfigError(f"control socket {path}: {exc.strerror or exc}") from None
    if not stat.S_ISSOCK(mode):
        raise ConfigError(f"control socket {path}: a file that is not a socket is in the way")
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        probe.connect(os.fspath(path))
    except OSError:  # nobody listens: left over from a simulator that was killed
        path.unlink()
    else:
        raise ConfigError(f"control socket {path}: another simulator serves it already")
    finally:
        probe.close()


class SimControlClient:
    """The daemon's end of a simulator's control socket: one request at a time.

    Connects on the first request and again after a failure; every request waits at most
    ``timeout_s`` for its reply.
    """

    def __init__(self, path: str | os.PathLike[str], timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s
        self._lock = asyncio.Lock()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._next_id = 0

    async def request(self, cmd: str, **fields: Any) -> dict[str, Any]:
        """Send ``{"cmd": cmd, **fields}``; the reply's result."""
        async with self._lock:
            self._next_id += 1
            ident = self._next_id
            line = encode_line({"id": ident, "cmd": cmd, **fields})
            try:
                async with asyncio.timeout(self.timeout_s):
                    reader, writer = await self._connection()
                    writer.write(line)
                    await writer.drain()
                    answer = await reader.readline()
            except FileNotFoundError:
                await self._close()
                raise SimControlError(
                    f"no simulator control socket at {self.path} "
                    f"(start the simulator with wormsim --pty --control {self.path})"
                ) from None
            except TimeoutError:
                await self._close()
                raise SimControlError(
                    f"the simulator did not answer on {self.path} within {self.timeout_s:g} s"
                ) from None
            except (OSError, ValueError) as exc:  # refused, reset; ValueError: an endless line
                await self._close()
                raise SimControlError(
                    f"cannot talk to the simulator on {self.path}: {exc.strerror or exc}"
                    if isinstance(exc, OSError)
                    else f"bad reply from the simulator on {self.path}: {exc}"
                ) from None
            if not answer.endswith(b"\n"):
                await self._close()
                raise SimControlError(f"the simulator on {self.path} closed the connection")
            try:
                reply = json.loads(answer)
            except ValueError:
                await self._close()
                raise SimControlError(
                    f"bad reply from the simulator on {self.path}: {answer[:80]!r}"
                ) from None
            if not isinstance(reply, dict) or reply.get("id") != ident:
                await self._close()
                raise SimControlError(f"bad reply from the simulator on {self.path}: {reply!r}")
            if not reply.get("ok"):
                error = reply.get("error") or {}
                raise SimControlRefusedError(
                    str(error.get("code", "error")), str(error.get("message", reply))
                )
            result = reply.get("result")
            return result if isinstance(result, dict) else {"result": result}

    async def _connection(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self._reader is None or self._writer is None:
            self._reader, self._writer = await asyncio.open_unix_connection(
                self.path, limit=MAX_LINE_BYTES
            )
        return self._reader, self._writer

    async def _close(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()

    async def close(self) -> None:
        """Close the connection (the next request opens a new one)."""
        async with self._lock:
            await self._close()
