"""The control sockets' wire format: one line of compact JSON, codes from one enum."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import pytest

from wormcore.wire import (
    MAX_LINE_BYTES,
    CommandError,
    ErrorCode,
    encode_line,
    error_reply,
    ok_reply,
)


def test_encode_line_is_compact_ascii_json_with_one_newline() -> None:
    data = encode_line({"id": 1, "ok": True, "result": {"name": "wörm", "x": [1, 2.5]}})
    assert data.endswith(b"\n") and data.count(b"\n") == 1
    assert b" " not in data
    assert data.decode("ascii")  # non-ASCII characters are escaped
    assert json.loads(data) == {"id": 1, "ok": True, "result": {"name": "wörm", "x": [1, 2.5]}}


def test_non_finite_floats_become_null_everywhere() -> None:
    data = encode_line({"a": math.nan, "b": [math.inf, 1.0, (-math.inf,)]})
    assert json.loads(data) == {"a": None, "b": [None, 1.0, [None]]}


def test_what_json_cannot_carry_raises() -> None:
    with pytest.raises(TypeError):
        encode_line({"a": object()})
    loop: list[object] = []
    loop.append(loop)
    with pytest.raises(ValueError, match="circular"):
        encode_line(loop)


def test_replies_have_the_documented_shape() -> None:
    assert ok_reply(7, {"x": 1}) == {"id": 7, "ok": True, "result": {"x": 1}}
    reply = error_reply("a", ErrorCode.BAD_ARGS, "first line\n  second line")
    assert reply == {
        "id": "a",
        "ok": False,
        "error": {"code": "bad_args", "message": "first line second line"},
    }


def test_a_code_outside_the_enum_is_refused() -> None:
    # mypy refuses a plain string; these check the run-time guard behind it
    with pytest.raises(ValueError, match="not_a_code"):
        CommandError("not_a_code", "x")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="nope"):
        error_reply(None, "nope", "x")  # type: ignore[arg-type]
    error = CommandError("sim_unreachable", "the simulator is gone")  # type: ignore[arg-type]
    assert error.code is ErrorCode.SIM_UNREACHABLE
    assert error.to_json() == {"code": "sim_unreachable", "message": "the simulator is gone"}


def test_codes_are_their_wire_strings() -> None:
    assert {code.value for code in ErrorCode} >= {
        "bad_json",
        "bad_request",
        "unknown_command",
        "bad_args",
        "refused",
        "not_sim",
        "internal",
        "line_too_long",
        "busy",
    }
    assert all(code.value == code for code in ErrorCode)
    assert MAX_LINE_BYTES == 65536


def test_every_code_the_project_raises_is_an_error_code_member() -> None:
    """No code is spelled as a string in the source: each one names an ErrorCode member."""
    root = Path(__file__).resolve().parents[2]
    # where each maker takes its code: CommandError(code, message), error_reply(id, code, ...)
    makers = {"CommandError": 0, "error_reply": 1}
    members: list[str] = []
    spelled: list[str] = []
    for path in [*root.glob("controller/**/*.py"), *root.glob("sim/*.py")]:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.Call):
                continue
            name = getattr(node.func, "id", getattr(node.func, "attr", None))
            if name not in makers or len(node.args) <= makers[name]:
                continue
            arg = node.args[makers[name]]
            where = f"{path.relative_to(root)}:{node.lineno}"
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                spelled.append(f"{where} {arg.value!r}")
            elif isinstance(arg, ast.Attribute) and getattr(arg.value, "id", None) == "ErrorCode":
                assert arg.attr in ErrorCode.__members__, f"{where}: no ErrorCode.{arg.attr}"
                members.append(where)
    assert len(members) > 20, "the scan found too few error codes: it is not reading the source"
    assert not spelled, f"codes spelled as strings: {spelled}"
