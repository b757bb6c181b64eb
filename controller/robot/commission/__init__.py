"""Commissioning: bringing real servos up on the line, and the robot's own calibration.

The line-level procedures work on the bus alone, one servo or the whole line at a time, with
the daemon in its ``commissioning`` state (no gait runs): :mod:`.scan` (who answers, at which
baud rate, with which ROM settings; missing, unexpected and colliding IDs), :mod:`.registers`
(read and write a register by name, with read-back; change a servo's ID) and :mod:`.baud` (move
the whole line to another baud rate, and recover a move that was interrupted). The robot-level
ones (calibration, self-test) stand on them.

Every procedure raises :class:`CommissioningError` with a message for the person at the bench:
what is wrong, with the servo IDs and the numbers, and what to do next. Waits that the hardware
imposes (a flash write keeps a servo deaf for about a second) go through a ``sleep`` the caller
may replace (a test on a manual clock advances it).
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable

from wormcore.errors import WormdError

__all__ = ["CommissioningError", "Progress", "Sleep"]


class CommissioningError(WormdError):
    """A commissioning step could not be done, or its result did not verify; the message says
    what to do about it."""


#: ``progress(fraction, message)``: how far a procedure has come (0..1) and what it does now.
Progress = Callable[[float, str], None]
#: ``await sleep(seconds)``: the procedures' waits (``asyncio.sleep`` unless a test replaces it).
Sleep = Callable[[float], Awaitable[None]]
