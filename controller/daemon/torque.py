"""Every torque write of the runtime, and the rule that keeps them safe.

:class:`TorqueControl` turns the servos' torque on and off for the runtime: at start and when
the bus is back (:meth:`~TorqueControl.take_over`), for ``walk`` and ``relax``
(:meth:`~TorqueControl.turn_on`), for the servos of failures cleared
(:meth:`~TorqueControl.restore`), and off for an estop or an exit (:meth:`~TorqueControl.off`).

* **No jump.** Torque goes on through :func:`~controller.robot.power.safe_torque_on`: each
  servo's goal set to its present position and read back first; a servo that does not answer,
  or whose goal did not land, is left off, logged, and listed (:meth:`~TorqueControl.status`,
  status ``torque_left_off``) until a later torque-on reaches it.
* **No torque-on after an estop.** Every torque-on is written under one lock and re-checks the
  estop latch inside it (before the torque write, and after). An estop never waits for the lock:
  it latches first, then writes torque off, so whichever write reaches a servo last, a torque-on
  under way sees the latch and turns torque off again.
* **The angle limits.** With a zero-calibrated profile the servos' angle-limit registers are
  written from the geometry before a take-over (from the measured offsets only: the config's
  may be "TO BE MEASURED").

``on`` is what the runtime believes: torque on the working servos. It is set only once the
goals to hold are known (the loop sends goals only while it is on, so it never sends stale
ones to servos that have just been switched on).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable, Sequence

import structlog

from controller.bus.bus import Bus
from controller.daemon.latch import EstopLatch
from controller.daemon.state import LOGGER
from controller.robot.power import PowerError, PowerReport, safe_torque_on, write_angle_limits
from controller.robot.segments import ServoMap
from wormcore import protocol as proto

__all__ = ["TorqueControl"]

log = structlog.get_logger(LOGGER)


class TorqueControl:
    """The runtime's torque: on, off, and which servos a torque-on left off."""

    def __init__(
        self, bus: Bus, servo_map: ServoMap, latch: EstopLatch, failed_mode: proto.TorqueMode
    ) -> None:
        """``failed_mode``: what a failed segment's servos are left in (``safety.failed_segment``:
        OFF or BRAKE)."""
        self.bus = bus
        self.servo_map = servo_map
        self.latch = latch
        self.failed_mode = failed_mode
        #: torque on the working servos, as the runtime drives them
        self.on = False
        #: servos a torque-on left off, and why
        self.left_off: dict[int, str] = {}
        self._lock = asyncio.Lock()

    def status(self) -> dict[str, str]:
        """``torque_left_off``: servo (as a string) -> why."""
        return {str(k): v for k, v in sorted(self.left_off.items())}

    async def take_over(
        self,
        working: Sequence[int],
        torque: proto.TorqueMode,
        *,
        write_limits: bool,
        then: Callable[[], Awaitable[None]],
    ) -> None:
        """``torque`` (OFF unless the estop allows it) on the ``working`` segments' servos, the
        failed ones' left in ``failed_mode``; ``write_limits``: the angle-limit registers first.
        ``then``: read the servos and set the goals to hold (called after the writes)."""
        ids = self.servo_map.all_ids
        driven = [sid for k in working for sid in self.servo_map.ids[k]]
        passive = [sid for sid in ids if sid not in driven]
        async with self._lock:
            if self.latch.latched:
                torque = proto.TorqueMode.OFF
            if write_limits:
                await write_angle_limits(self.bus, self.servo_map)
            if driven:
                await self._switch(driven, torque)
            if passive:
                await self._switch(passive, self.failed_mode)
            if torque is proto.TorqueMode.ON and self.latch.latched:  # an estop meanwhile
                await self.off()
                torque = proto.TorqueMode.OFF
            self.on = torque is proto.TorqueMode.ON
        await then()

    async def turn_on(self, cmd: str, then: Callable[[], Awaitable[None]]) -> None:
        """Torque on every servo for the command ``cmd``, holding where they stand: refused
        (the latch's ``estopped`` error) if the estop is latched before, during or after the
        writes. ``then``: read the servos and set the goals to hold, before ``on`` is set."""
        async with self._lock:
            self.latch.check(cmd)
            await self.power_up(
                list(self.servo_map.all_ids),
                proto.TorqueMode.ON,
                before_torque=lambda: self.latch.check(cmd),  # an estop while the goals went out
            )
            if self.latch.latched:  # an estop while it went out: its torque-off may be first
                await self.off()
                raise self.latch.refusal(cmd)
            await then()
            if self.latch.latched:  # an estop while the servos were read: it turned torque off
                raise self.latch.refusal(cmd)
            self.on = True

    async def restore(self, servo_ids: Sequence[int]) -> None:
        """Servos whose failure was cleared: torque as the working servos have it."""
        async with self._lock:
            torque = proto.TorqueMode.ON if self.on else proto.TorqueMode.OFF
            if self.latch.latched:
                torque = proto.TorqueMode.OFF
            await self._switch(list(servo_ids), torque)
            if torque is proto.TorqueMode.ON and self.latch.latched:  # an estop meanwhile
                await self.off()

    async def off(self) -> None:
        """Torque off on every servo (an estop's, an exit's: never waits for the lock)."""
        await self.bus.write_register(
            self.servo_map.all_ids, "torque_enable", int(proto.TorqueMode.OFF)
        )
        self.on = False

    async def _switch(self, servo_ids: list[int], mode: proto.TorqueMode) -> None:
        if mode is proto.TorqueMode.OFF:
            await self.bus.write_register(servo_ids, "torque_enable", int(mode))
        else:
            await self.power_up(servo_ids, mode)

    async def power_up(
        self,
        servo_ids: list[int],
        mode: proto.TorqueMode,
        before_torque: Callable[[], None] | None = None,
    ) -> PowerReport | None:
        """``mode`` on ``servo_ids`` without a jump (goal = present, read back, then torque);
        those left off are logged. None when not one of them answered (the line is silent: the
        bus link finds out and says so)."""
        try:
            report = await safe_torque_on(
                self.bus, servo_ids, mode=mode, before_torque=before_torque
            )
        except PowerError as exc:
            log.error("torque_on_refused", mode=mode.name.lower(), error=str(exc))
            return None
        self.left_off = {sid: why for sid, why in self.left_off.items() if sid not in servo_ids}
        self.left_off.update(dict.fromkeys(report.silent, "no answer"))
        self.left_off.update(report.refused)
        if report.left_off:
            log.warning(
                "servos_left_torque_off",
                silent=sorted(report.silent),
                refused=list(report.refused.values()),
                hint=(
                    "their goal could not be set to where they stand, so torque stays off on "
                    "them: check their power and wiring (`wormctl commission`, `wormctl scan`), "
                    "or move a shaft that stands beyond its angle limits back by hand"
                ),
            )
        return report
