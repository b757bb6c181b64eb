"""The bus link: the bus's port as the runtime sees it, up or lost, and its reconnection.

A lost bus (:class:`~wormcore.errors.BusLostError`: the port itself failed, not a servo) is no
state of the robot's own: the periods go on without bus traffic (the servos hold their last goals
with torque on), walking pauses to ``holding``, the port is reopened every
``bus.reconnect_interval_s`` in a worker thread, and once servos answer on it they are taken over
as at start. A line on which no servo answers at all for ``health.dead_missed_cycles`` cycles in a
row (cut past the adapter, or the servos' power off) is lost the same way: twenty-four servos going
quiet in the same cycle is the line, not twenty-four failures. After ``bus.lost_exit_s`` (if > 0)
lost, the loop ends with ``BusLostError`` (exit status 1, for systemd to restart the daemon).

:class:`BusLink` owns that bookkeeping (since when, why, the attempts, the reopening in flight, an
estop that waits for the bus); what the robot does about it (hold, take the servos over) it asks
of its host, the runtime, through :class:`LinkHost`.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from typing import Any, Protocol

import structlog

from controller.bus.bus import Bus
from controller.daemon.config import BusSection
from controller.daemon.sdnotify import Notifier
from controller.daemon.state import LOGGER, State
from wormcore.errors import BusLostError
from wormcore.wire import CommandError, ErrorCode

log = structlog.get_logger(LOGGER)


class LinkHost(Protocol):
    """What the bus link needs of the runtime."""

    @property
    def state(self) -> State: ...

    def pause_for_bus(self) -> None:
        """Walking waits for the bus: the robot holds."""

    async def resume_bus(self, estop: bool) -> str | None:
        """The port is open again: take the servos over if any answers (torque off if
        ``estop``, or if it was off). The torque sent ("on"/"off"), or None if no servo
        answers; raises BusLostError if the port fails again."""


class BusLink:
    """The bus's port: up, or lost since when and why; the reopening; the reconnections."""

    def __init__(
        self,
        bus: Bus,
        settings: BusSection,
        silent_cycles: int,
        host: LinkHost,
        notifier: Notifier | None = None,
    ) -> None:
        """``silent_cycles``: the cycles in a row without any answer that lose the line
        (``health.dead_missed_cycles``)."""
        self.bus = bus
        self.settings = settings
        self.silent_limit = silent_cycles
        self._host = host
        self._notifier = notifier
        self.lost_since_s: float | None = None  # runtime clock; None: the bus is up
        self.lost_error: str | None = None  # what the port said when it was lost
        self.losses = 0
        self.reconnects = 0  # successful ones: the port reopened and the servos taken over
        self.reconnect_attempts = 0  # during the current loss
        self.reconnect_error: str | None = None  # why the last attempt failed
        self._silent_cycles = 0  # cycles in a row in which no servo answered
        #: Why the line is silent, as the line self-check at start found (None: not known).
        self.diagnosis: str | None = None
        self._next_reconnect_s = 0.0
        self._reopening: asyncio.Task[None] | None = None
        self._estop_pending = False  # an estop while lost: torque off once the bus is back

    @property
    def lost(self) -> bool:
        """True from a failure of the bus's port until the servos are taken over again."""
        return self.lost_since_s is not None

    @property
    def port(self) -> str:
        return self.bus.transport.name

    # ------------------------------------------------------------------------- the line

    def line_answered(self) -> None:
        """A cycle in which a servo answered: the line is alive (and the start's diagnosis of
        a silent line is over)."""
        self._silent_cycles = 0
        self.diagnosis = None

    def line_silent(self) -> None:
        """A cycle in which no servo answered (the caller discards its reads); after
        ``silent_cycles`` of them in a row, raises BusLostError: the bus is lost."""
        self._silent_cycles += 1
        cycles = self.silent_limit
        if self._silent_cycles >= cycles:
            self._silent_cycles = 0
            why = self.diagnosis or (
                "the line is cut past the adapter, or the servos have no power"
            )
            raise BusLostError(f"no servo has answered for {cycles} cycles: {why}")

    def lose(self, exc: BusLostError, now_s: float) -> None:
        """The port failed: the host holds, the loss is reported once, the port is reopened
        every interval from now on."""
        self.lost_since_s = now_s
        self.lost_error = self.bus.lost_error or str(exc)
        self.losses += 1
        self.reconnect_attempts = 0
        self.reconnect_error = None
        self._next_reconnect_s = now_s + self.settings.reconnect_interval_s
        state = self._host.state
        self._host.pause_for_bus()
        log.error(
            "bus_lost",
            port=self.port,
            error=self.lost_error,
            state=state.value,
            reconnect_interval_s=self.settings.reconnect_interval_s,
            lost_exit_s=self.settings.lost_exit_s,
        )
        if self._notifier is not None:
            self._notifier.status(f"{self.lost_text(now_s)}; {self._host.state.value}")

    async def poll(self, now_s: float) -> None:
        """A period without the bus: reopen the port every interval, in a worker thread so that
        the loop keeps its period; once it opens, the host takes the servos over as at start."""
        self._host.pause_for_bus()
        since = self.lost_since_s
        assert since is not None
        reopening = self._reopening
        if reopening is not None and reopening.done():
            self._reopening = None
            error = None if reopening.cancelled() else reopening.exception()
            if error is None and not reopening.cancelled():
                if await self._take_over_again(now_s, since):
                    return
            elif isinstance(error, BusLostError):
                self.reconnect_error = str(error)
                log.debug("bus_reopen_failed", error=str(error), attempt=self.reconnect_attempts)
            elif error is not None:
                raise error  # not the port: a bug, which must not pass for a lost bus
        lost_for_s = now_s - since
        exit_s = self.settings.lost_exit_s
        if exit_s > 0 and lost_for_s >= exit_s:
            await self.stop_reopening()
            log.error("bus_lost_giving_up", lost_s=round(lost_for_s, 3), lost_exit_s=exit_s)
            raise BusLostError(
                f"the bus on {self.port} has been lost for {lost_for_s:.1f} s "
                f"(bus.lost_exit_s is {exit_s:g} s): {self.lost_error}; "
                f"{self.reconnect_attempts} attempts to reconnect failed, the last: "
                f"{self.reconnect_error}. Check the adapter, its cable and the servo power; "
                "systemd restarts wormd"
            )
        if self._reopening is None and now_s >= self._next_reconnect_s:
            self.reconnect_attempts += 1
            self._next_reconnect_s = now_s + self.settings.reconnect_interval_s
            if self.bus.lost:
                self._reopening = asyncio.create_task(self.bus.reopen(), name="bus-reopen")
            else:  # the port is open, but no servo answered on it last time: ask again
                await self._take_over_again(now_s, since)

    async def stop_reopening(self) -> None:
        """Cancel a reopening in flight (a port it opens after all is closed, see Bus.reopen)."""
        reopening, self._reopening = self._reopening, None
        if reopening is not None and not reopening.done():
            reopening.cancel()
            with contextlib.suppress(asyncio.CancelledError, BusLostError):
                await reopening

    async def _take_over_again(self, now_s: float, since_s: float) -> bool:
        """The port is open again: the host takes the servos over if they answer. False if no
        servo answers or the port failed again at once: the bus is still lost."""
        try:
            torque = await self._host.resume_bus(self._estop_pending)
        except BusLostError as exc:
            self.reconnect_error = str(exc)
            log.warning("bus_take_over_failed", error=str(exc), attempt=self.reconnect_attempts)
            return False
        if torque is None:
            self.reconnect_error = (
                f"{self.port} is open again but no servo answers on it (servo "
                "power off? another device on that port?)"
            )
            log.debug("bus_reopened_but_silent", attempt=self.reconnect_attempts)
            return False
        self._estop_pending = False
        self.lost_since_s = None
        self.lost_error = None
        self.reconnects += 1
        lost_for_s = now_s - since_s
        log.warning(
            "bus_restored",
            port=self.port,
            lost_s=round(lost_for_s, 3),
            attempts=self.reconnect_attempts,
            reconnects=self.reconnects,
            state=self._host.state.value,
            torque=torque,
        )
        if self._notifier is not None:
            self._notifier.status(
                f"bus restored after {lost_for_s:.1f} s; {self._host.state.value}"
            )
        return True

    # ------------------------------------------------------------------------- commands

    def keep_estop(self) -> None:
        """An estop while lost: torque off is sent as soon as the bus is back."""
        self._estop_pending = True

    def refusal(self, cmd: str, now_s: float) -> CommandError:
        """The refusal of a command that needs the servos while the bus is lost (an estop is
        kept, see :meth:`keep_estop`)."""
        lost = self.lost_text(now_s)
        if cmd == "estop":
            return CommandError(
                ErrorCode.REFUSED,
                f"{lost}. Torque off cannot reach the servos now; it is sent the moment the bus "
                "is back (state estop). Cut the servo power if the robot must go limp at once",
            )
        return CommandError(ErrorCode.REFUSED, f"{lost}. {cmd} waits until the bus is back")

    # ------------------------------------------------------------------------- reports

    def lost_text(self, now_s: float) -> str:
        since = self.lost_since_s
        lost_for_s = 0.0 if since is None else now_s - since
        error = self.lost_error or self.bus.lost_error  # or the loop has yet to see it
        return (
            f"bus lost for {lost_for_s:.0f} s ({error}): the servos hold their "
            f"last goals; reopening {self.port} every "
            f"{self.settings.reconnect_interval_s:g} s"
        )

    def reason(self, reason: str | None, now_s: float) -> str | None:
        """The state's ``reason``, led by the lost bus while it is lost."""
        if self.lost_since_s is None:
            return reason
        lost = self.lost_text(now_s)
        return f"{lost}; {reason}" if reason else lost

    def as_dict(self, now_s: float, since_start: Callable[[float], float]) -> dict[str, Any]:
        """The line's state for ``status``: lost or not, since when (``since_start``: seconds
        since start, the clock of telemetry's ``t_s``), why, and the reconnections."""
        since = self.lost_since_s
        lost = since is not None
        return {
            "port": self.port,
            "lost": lost,
            "lost_since_s": None if since is None else since_start(since),
            "lost_for_s": None if since is None else round(now_s - since, 3),
            "lost_error": self.lost_error,
            "reconnect_attempts": self.reconnect_attempts if lost else 0,
            "reconnect_error": self.reconnect_error if lost else None,
            "reconnect_interval_s": self.settings.reconnect_interval_s,
            "losses": self.losses,
            "reconnects": self.reconnects,
        }
