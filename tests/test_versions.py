"""Every tool answers --version with its name and the installed distribution's version."""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable

import pytest

from controller.daemon import main as wormd
from controller.tools import safestop, wormctl
from learning import cli as wormlearn
from sim import cli as wormsim

TOOLS: dict[str, Callable[[list[str]], int]] = {
    "wormd": wormd.main,
    "wormctl": wormctl.main,
    "wormd-safe-stop": safestop.main,
    "wormsim": wormsim.main,
    "wormlearn": wormlearn.main,
}


@pytest.mark.parametrize("name", sorted(TOOLS))
def test_version(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    try:
        status = TOOLS[name](["--version"])
    except SystemExit as exited:  # argparse's exit, for a tool that lets it through
        status = exited.code  # type: ignore[assignment]
    assert status == 0
    assert capsys.readouterr().out.strip() == f"{name} {importlib.metadata.version('wormd')}"
