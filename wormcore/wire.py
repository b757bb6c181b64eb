"""The JSON-lines wire format of wormd's control sockets, shared by both ends of each.

Two sockets speak it: the daemon's command socket (``controller.daemon.server``, the client in
``controller.tools.wormctl``) and a separate simulator's control socket (``sim.control``). Each
line is one JSON object, compact ASCII, ending in ``\\n``, at most :data:`MAX_LINE_BYTES` bytes
without the newline. A reply is ``{"id": ..., "ok": true, "result": ...}`` or
``{"id": ..., "ok": false, "error": {"code": <ErrorCode>, "message": "<one line>"}}``.

Every error code either socket sends is an :class:`ErrorCode`; :class:`CommandError` refuses to
be made with another.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from enum import StrEnum
from typing import Any, Final

from wormcore.errors import WormdError

#: The longest line either side may send, not counting the newline.
MAX_LINE_BYTES: Final = 65536
#: A Unix socket path has at most this many bytes (sun_path is 108 bytes with its NUL).
MAX_SOCKET_PATH_BYTES: Final = 107


class ErrorCode(StrEnum):
    """Why a request failed: the ``error.code`` of an ``ok: false`` reply."""

    BAD_JSON = "bad_json"  # the line is not UTF-8 JSON
    BAD_REQUEST = "bad_request"  # JSON, but not a request (no cmd, wrong types, too long)
    UNKNOWN_COMMAND = "unknown_command"
    BAD_ARGS = "bad_args"  # the command's arguments are wrong
    REFUSED = "refused"  # the command cannot be carried out in the robot's state
    FORBIDDEN = "forbidden"  # the client's role (socket.operator_group) may not send it
    ESTOPPED = "estopped"  # the estop is latched: `arm` first (walk, relax, learn, health clear)
    NOT_SIM = "not_sim"  # a simulator-only command on a real robot
    SIM_UNREACHABLE = "sim_unreachable"  # the separate simulator does not answer
    BAD_FAULT = "bad_fault"  # the simulator cannot inject that fault
    INTERNAL = "internal"  # a bug: the daemon logged the traceback
    LINE_TOO_LONG = "line_too_long"  # the connection is closed after this reply
    BUSY = "busy"  # too many clients; this connection is closed


class CommandError(WormdError):
    """A request that cannot be carried out; becomes an ``ok: false`` reply with this code."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = ErrorCode(code)  # also at run time: ValueError for a code not in the enum
        self.message = message

    def to_json(self) -> dict[str, str]:
        return {"code": self.code.value, "message": one_line(self.message)}


def one_line(text: str) -> str:
    """``text`` with its line breaks (and the runs of white space around them) folded."""
    return " ".join(text.split()) if "\n" in text or "\r" in text else text


def _finite(obj: Any) -> Any:
    """A copy with NaN and infinities replaced by null, which JSON cannot carry."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {key: _finite(value) for key, value in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(value) for value in obj]
    return obj


def encode_line(obj: Any) -> bytes:
    """One line: compact ASCII JSON and a newline (non-finite floats become null).

    Raises TypeError or ValueError for what JSON cannot carry.
    """
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        try:
            text = json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False)
        except RecursionError:
            raise ValueError("circular reference") from None
    return text.encode("ascii") + b"\n"


def ok_reply(request_id: Any, result: Any) -> dict[str, Any]:
    return {"id": request_id, "ok": True, "result": result}


def error_reply(request_id: Any, code: ErrorCode, message: str) -> dict[str, Any]:
    """An ``ok: false`` reply; ``message`` folded onto one line."""
    return {
        "id": request_id,
        "ok": False,
        "error": {"code": ErrorCode(code).value, "message": one_line(message)},
    }
