"""Time sources for the simulator: the real monotonic clock, and a manual one for tests.

The simulator never reads the time itself; it asks a :class:`Clock` (seconds; only differences
matter). Deterministic tests drive a :class:`ManualClock` by hand (it never moves backward), so
the same packets at the same clock times always produce the same bytes.
"""

from __future__ import annotations

import math
import time
from typing import Protocol


class Clock(Protocol):
    """Anything that can say what time it is, in seconds (only differences matter)."""

    def now(self) -> float: ...


class MonotonicClock:
    """Real time: :func:`time.monotonic`."""

    def now(self) -> float:
        return time.monotonic()


class ManualClock:
    """A clock that only moves when told to (never backward)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = self._check_finite("start_s", start_s)

    def now(self) -> float:
        return self._now

    def advance(self, dt_s: float) -> float:
        """Move forward by ``dt_s`` seconds (>= 0); returns the new time."""
        dt = self._check_finite("dt_s", dt_s)
        if dt < 0.0:
            raise ValueError(f"a clock cannot go backward: advance({dt_s})")
        self._now += dt
        return self._now

    def set(self, t_s: float) -> None:
        """Jump to ``t_s`` (not earlier than now)."""
        t = self._check_finite("t_s", t_s)
        if t < self._now:
            raise ValueError(f"a clock cannot go backward: set({t_s}) but it is {self._now}")
        self._now = t

    @staticmethod
    def _check_finite(name: str, value: float) -> float:
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
        return value
