"""Logging set-up for wormd's tools: readable on a terminal, JSON lines journald keeps levels of.

:func:`configure_logging` sends structlog events and the stdlib :mod:`logging` records of other
libraries through one handler, filtered at one level:

- on a terminal (``fmt="auto"`` and the stream is a tty, or ``fmt="console"``): structlog's
  console renderer, coloured on a tty;
- otherwise (``fmt="auto"`` on a pipe, as under systemd, or ``fmt="json"``): one JSON object per
  line, prefixed with the sd-daemon(3) priority (``<7>`` debug, ``<6>`` info, ``<4>`` warning,
  ``<3>`` error, ``<2>`` critical), which journald strips and stores as the entry's priority.

Every event carries ``timestamp`` (ISO 8601, UTC), ``level`` and ``logger`` (the module name).
Calling it again replaces the previous set-up (tests and a config reload do);
:func:`reset_logging` undoes it.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping
from typing import Any, Final, TextIO

import structlog
from structlog.typing import EventDict, Processor, WrappedLogger

#: The levels a user may ask for, by name.
LEVELS: Final[Mapping[str, int]] = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}

#: sd-daemon(3) / syslog priorities of those levels (there is no NOTICE level in Python).
JOURNAL_PRIORITIES: Final[Mapping[str, int]] = {
    "debug": 7,
    "info": 6,
    "warning": 4,
    "error": 3,
    "critical": 2,
}

FORMATS: Final = ("auto", "console", "json")

_LEADING_KEYS: Final = ("timestamp", "level", "logger", "event")


class _WormdHandler(logging.StreamHandler[TextIO]):
    """The handler :func:`configure_logging` installs on the root logger (found by its type)."""


class JournalJSONRenderer:
    """Render an event as one JSON line behind its journald priority prefix, e.g. ``<6>{...}``."""

    def __init__(self) -> None:
        self._json = structlog.processors.JSONRenderer()

    def __call__(self, logger: WrappedLogger, method_name: str, event_dict: EventDict) -> str:
        priority = JOURNAL_PRIORITIES.get(str(event_dict.get("level", "info")), 6)
        # The fixed fields first, so that a human scanning `journalctl` finds them in place.
        ordered = {key: event_dict.pop(key) for key in _LEADING_KEYS if key in event_dict}
        ordered.update(event_dict)
        rendered = self._json(logger, method_name, ordered)
        if isinstance(rendered, bytes):  # only with a bytes serializer, which we do not pass
            rendered = rendered.decode("utf-8")
        return f"<{priority}>{rendered}"


def _level_number(level: str) -> int:
    try:
        return LEVELS[level.lower()]
    except (KeyError, AttributeError):
        raise ValueError(
            f"unknown log level {level!r}: expected one of {', '.join(LEVELS)}"
        ) from None


def configure_logging(level: str = "info", fmt: str = "auto", stream: TextIO | None = None) -> None:
    """Route structlog and stdlib logging to ``stream`` (default: stderr) at ``level``.

    ``level`` is one of debug, info, warning, error, critical; ``fmt`` one of auto, console, json.
    Raises ValueError naming the bad value and the choices.
    """
    level_number = _level_number(level)
    if fmt not in FORMATS:
        raise ValueError(f"unknown log format {fmt!r}: expected one of {', '.join(FORMATS)}")
    out = sys.stderr if stream is None else stream
    is_tty = _isatty(out)
    console = fmt == "console" or (fmt == "auto" and is_tty)

    # Run for structlog events and for stdlib records alike, before rendering.
    shared: list[Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_logger_name,
        structlog.stdlib.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    renderer: list[Processor]
    if console:
        renderer = [structlog.dev.ConsoleRenderer(colors=is_tty)]
    else:
        # Tracebacks become one JSON string (escaped newlines), so a line stays one event.
        renderer = [structlog.processors.format_exc_info, JournalJSONRenderer()]

    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=shared,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, *renderer],
    )
    handler = _WormdHandler(out)
    handler.setFormatter(formatter)

    root = logging.getLogger()
    _remove_wormd_handlers(root)
    root.addHandler(handler)
    root.setLevel(level_number)

    structlog.configure(
        processors=[
            *shared,
            structlog.processors.StackInfoRenderer(),
            structlog.processors.UnicodeDecoder(),
            structlog.stdlib.ProcessorFormatter.wrap_for_formatter,
        ],
        logger_factory=structlog.stdlib.LoggerFactory(),
        # Filtered-out calls (debug in the hot loop) return at once, before any processor runs.
        wrapper_class=structlog.make_filtering_bound_logger(level_number),
        # Not cached: a later configure_logging() (or a test's reset) must reach every logger,
        # including the module-level ones created at import time.
        cache_logger_on_first_use=False,
    )


def reset_logging() -> None:
    """Undo :func:`configure_logging`: structlog's defaults, and our handler off the root logger."""
    structlog.reset_defaults()
    _remove_wormd_handlers(logging.getLogger())


def _remove_wormd_handlers(root: logging.Logger) -> None:
    for old in [h for h in root.handlers if isinstance(h, _WormdHandler)]:
        root.removeHandler(old)
        # Only our handler object is closed; the stream belongs to the caller (stderr, usually).
        old.close()


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False
