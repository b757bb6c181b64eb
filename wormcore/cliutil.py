"""Command-line conventions shared by wormd's tools: one-line usage errors, exit status 2.

A user's mistake on the command line gets one line on stderr naming the tool and the problem,
and exit status 2, never a usage dump or a traceback.
"""

from __future__ import annotations

import argparse
import importlib.metadata
from typing import NoReturn

EXIT_USAGE = 2


def _installed_version() -> str:
    try:
        return importlib.metadata.version("wormd")
    except importlib.metadata.PackageNotFoundError:  # run from a tree that is not installed
        return "unknown"


#: The version of the installed wormd distribution (pyproject.toml's, once installed).
VERSION = _installed_version()


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as one line (no usage dump), exit status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")

    def add_version(self) -> None:
        """``--version``: print ``PROG VERSION`` and exit 0 (before any required argument)."""
        self.add_argument("--version", action="version", version=f"{self.prog} {VERSION}")


def _int_at_least(text: str, low: int, expected: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    return _int_at_least(text, 1, "a positive integer")


def non_negative_int(text: str) -> int:
    """An argparse type: an integer >= 0."""
    return _int_at_least(text, 0, "an integer >= 0")


def integer(text: str) -> int:
    """An argparse type: any integer, with a readable error."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
