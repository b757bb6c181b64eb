"""Test-suite wide hooks: ``async def`` tests run in a fresh event loop of their own."""

from __future__ import annotations

import asyncio
import inspect
from collections.abc import Iterator

import pytest

from tests.processes import Processes


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem: pytest.Function) -> bool | None:
    """Run a coroutine test function with ``asyncio.run`` (no plugin needed)."""
    function = pyfuncitem.obj
    if not inspect.iscoroutinefunction(function):
        return None
    names = pyfuncitem._fixtureinfo.argnames
    kwargs = {name: pyfuncitem.funcargs[name] for name in names}
    asyncio.run(function(**kwargs))
    return True


@pytest.fixture
def processes() -> Iterator[Processes]:
    """Start wormsim and wormd processes; what still runs at the end is killed."""
    started = Processes()
    yield started
    ended = started.close()
    assert not ended, ended
