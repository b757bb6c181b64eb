"""configure_logging: journald-prefixed JSON lines, console on a tty, stdlib records included."""

from __future__ import annotations

import io
import json
import logging
import re
from datetime import UTC, datetime
from typing import Any

import pytest
import structlog

from controller.daemon.logs import configure_logging, reset_logging

PREFIX = re.compile(r"<(\d)>")


@pytest.fixture(autouse=True)
def _restore_logging():
    """Leave structlog and the stdlib root logger as they were: nothing leaks into other tests."""
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    structlog.reset_defaults()
    root.handlers[:] = handlers
    root.setLevel(level)


class FakeTty(io.StringIO):
    def isatty(self) -> bool:
        return True


def json_lines(stream: io.StringIO) -> list[tuple[int, dict[str, Any]]]:
    """(priority, event) for every line; fails on a line without a prefix or with bad JSON."""
    out = []
    for line in stream.getvalue().splitlines():
        match = PREFIX.match(line)
        assert match, f"no priority prefix: {line!r}"
        out.append((int(match.group(1)), json.loads(line[match.end() :])))
    return out


def test_json_line_fields():
    stream = io.StringIO()
    configure_logging("info", "json", stream)
    structlog.get_logger("controller.bus.bus").info("bus_up", port="/dev/wormd-rs485", servos=24)
    [(priority, event)] = json_lines(stream)
    assert priority == 6
    assert event["event"] == "bus_up"
    assert event["level"] == "info"
    assert event["logger"] == "controller.bus.bus"
    assert event["port"] == "/dev/wormd-rs485"
    assert event["servos"] == 24
    assert event["timestamp"].endswith("Z")
    stamp = datetime.fromisoformat(event["timestamp"])
    offset = stamp.utcoffset()
    assert offset is not None and offset.total_seconds() == 0
    assert abs((datetime.now(UTC) - stamp).total_seconds()) < 60


def test_auto_on_a_pipe_is_json():
    stream = io.StringIO()  # isatty() is False, as for journald's stream under systemd
    configure_logging(stream=stream)
    structlog.get_logger("wormd").info("started")
    [(priority, event)] = json_lines(stream)
    assert (priority, event["event"]) == (6, "started")


@pytest.mark.parametrize(
    ("method", "priority"),
    [("debug", 7), ("info", 6), ("warning", 4), ("error", 3), ("critical", 2), ("exception", 3)],
)
def test_priority_prefix_per_level(method, priority):
    stream = io.StringIO()
    configure_logging("debug", "json", stream)
    getattr(structlog.get_logger("t"), method)("event_at_level")
    [(got, event)] = json_lines(stream)
    assert got == priority
    assert event["event"] == "event_at_level"


@pytest.mark.parametrize(
    ("method", "priority"),
    [("debug", 7), ("info", 6), ("warning", 4), ("error", 3), ("critical", 2)],
)
def test_stdlib_records_share_the_output(method, priority):
    stream = io.StringIO()
    configure_logging("debug", "json", stream)
    getattr(logging.getLogger("serial.tools"), method)("port %s gone", "/dev/ttyUSB0")
    [(got, event)] = json_lines(stream)
    assert got == priority
    assert event["event"] == "port /dev/ttyUSB0 gone"
    assert event["logger"] == "serial.tools"
    assert event["level"] == method
    assert event["timestamp"].endswith("Z")


def test_level_filtering_applies_to_both():
    stream = io.StringIO()
    configure_logging("warning", "json", stream)
    log = structlog.get_logger("controller.loop")
    log.debug("no")
    log.info("no")
    logging.getLogger("other.lib").info("no")
    log.warning("yes_structlog")
    logging.getLogger("other.lib").error("yes_stdlib")
    events = [event["event"] for _, event in json_lines(stream)]
    assert events == ["yes_structlog", "yes_stdlib"]


def test_level_names_are_case_insensitive():
    stream = io.StringIO()
    configure_logging("DEBUG", "json", stream)
    structlog.get_logger("t").debug("seen")
    assert [event["event"] for _, event in json_lines(stream)] == ["seen"]


def test_traceback_stays_on_one_line():
    stream = io.StringIO()
    configure_logging("info", "json", stream)
    try:
        raise RuntimeError("servo 7 on fire")
    except RuntimeError:
        structlog.get_logger("t").exception("loop_crashed")
        logging.getLogger("lib").exception("lib_crashed")
    lines = json_lines(stream)
    assert len(lines) == 2
    for priority, event in lines:
        assert priority == 3
        assert "RuntimeError: servo 7 on fire" in event["exception"]


def test_console_on_a_tty_has_no_prefix():
    stream = FakeTty()
    configure_logging("info", "auto", stream)
    structlog.get_logger("controller.bus.bus").info("bus_up", servos=24)
    logging.getLogger("serial").warning("from stdlib")
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2
    for line in lines:
        assert not PREFIX.match(line)
        assert not line.startswith("{")
    assert "bus_up" in lines[0] and "servos" in lines[0] and "controller.bus.bus" in lines[0]
    assert "from stdlib" in lines[1]
    assert "\x1b[" in lines[0]  # coloured: it is a terminal


def test_forced_console_on_a_pipe_is_plain():
    stream = io.StringIO()
    configure_logging("info", "console", stream)
    structlog.get_logger("t").info("plain_line")
    text = stream.getvalue()
    assert "plain_line" in text
    assert "\x1b[" not in text
    assert not PREFIX.match(text)


def test_json_forced_on_a_tty():
    stream = FakeTty()
    configure_logging("info", "json", stream)
    structlog.get_logger("t").info("journal_anyway")
    assert [event["event"] for _, event in json_lines(stream)] == ["journal_anyway"]


def test_bad_level_and_format():
    with pytest.raises(ValueError, match=r"unknown log level 'loud': expected one of debug, info"):
        configure_logging("loud")
    with pytest.raises(
        ValueError, match=r"unknown log format 'xml': expected one of auto, console"
    ):
        configure_logging("info", "xml")


def test_configuring_twice_replaces_the_first():
    first, second = io.StringIO(), io.StringIO()
    configure_logging("info", "json", first)
    configure_logging("debug", "json", second)
    structlog.get_logger("t").debug("only_second")
    logging.getLogger("lib").debug("only_second_stdlib")
    assert first.getvalue() == ""
    events = [event["event"] for _, event in json_lines(second)]
    assert events == ["only_second", "only_second_stdlib"]


def test_other_root_handlers_are_kept():
    keep = logging.NullHandler()
    logging.getLogger().addHandler(keep)
    configure_logging("info", "json", io.StringIO())
    configure_logging("info", "json", io.StringIO())
    assert keep in logging.getLogger().handlers


def test_module_level_loggers_follow_a_reconfiguration():
    log = structlog.get_logger("created.before")  # as modules do at import time
    first = io.StringIO()
    configure_logging("info", "json", first)
    log.info("one")
    second = io.StringIO()
    configure_logging("info", "json", second)
    log.info("two")
    assert [event["event"] for _, event in json_lines(first)] == ["one"]
    assert [event["event"] for _, event in json_lines(second)] == ["two"]


def test_default_stream_is_stderr(capsys):
    configure_logging("info", "json")
    structlog.get_logger("t").warning("to_stderr")
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("<4>{")


def test_reset_logging_removes_our_handler():
    before = logging.getLogger().handlers[:]
    configure_logging("info", "json", io.StringIO())
    reset_logging()
    assert logging.getLogger().handlers == before
