"""Simulated faults held for a gait step: the ``fault`` command's ``at_step``.

:class:`StepFaults` owns the runtime's fault injector (``controller.bus.backends.FaultInjector``:
the in-process simulator's, or a separate simulator's control socket) and the faults waiting for
a gait step. The runtime tells it when a step begins (:meth:`StepFaults.began`, from the step
advance) and forwards the faults due before that step's first goal packet
(:meth:`StepFaults.forward`), which in lockstep is also before the simulator's clock moves on.
``status`` lists the newest of them (a :class:`~controller.daemon.state.BoundedLog`); one that
still waits for its step takes effect however many were made after it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import structlog

from controller.bus.backends import FaultInjector, InjectableFault
from controller.daemon.state import LOGGER, BoundedLog
from wormcore.errors import WormdError

log = structlog.get_logger(LOGGER)


@dataclass
class StepFault:
    """A simulated fault held until the daemon begins gait step ``at_step`` (``fault`` command),
    then where it took effect: the cycle that step began in and the simulator's time."""

    at_step: int
    fault: InjectableFault  # parsed by the runtime's FaultInjector
    state: str = (
        "pending"  # pending, forwarding (to a separate simulator), injected, failed, cleared
    )
    cycle: int | None = None
    sim_at_s: float | None = None
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "at_step": self.at_step,
            "fault": self.fault.to_dict(),
            "describe": self.fault.describe(),
            "state": self.state,
            "cycle": self.cycle,
            "sim_at_s": self.sim_at_s,
            "error": self.error,
        }


class StepFaults:
    """The fault injector, if there is one, and the faults at a gait step, pending and past."""

    def __init__(self, injector: FaultInjector | None) -> None:
        self.injector = injector
        self.faults: BoundedLog[StepFault] = BoundedLog()  # the newest, pending and past: status
        self._waiting: list[StepFault] = []  # pending or forwarding, however old
        self._due: list[StepFault] = []  # to forward before the next goal packet

    @property
    def held(self) -> bool:
        """True once any step fault was made (the step advance then tells each step's start)."""
        return self.faults.total > 0

    @property
    def due(self) -> bool:
        """True when a step began that faults wait for: they go in before its goals."""
        return bool(self._due)

    def hold(self, at_step: int, fault: InjectableFault) -> None:
        pending = StepFault(at_step, fault)
        self.faults.append(pending)
        self._waiting.append(pending)

    def _prune(self) -> None:
        """Forget the faults that no longer wait (injected, failed, cleared); status keeps them."""
        self._waiting = [f for f in self._waiting if f.state in ("pending", "forwarding")]

    def began(self, step: int, cycle: int) -> None:
        """Gait step ``step`` begins, in cycle ``cycle``: the faults waiting for it take effect
        now. They go to the injector before this cycle ends (:meth:`forward`); to a separate
        simulator they are "forwarding" until it acknowledges them."""
        assert self.injector is not None  # step faults are made by the fault command only
        self._prune()
        for pending in self._waiting:
            if pending.state != "pending" or pending.at_step > step:
                continue
            pending.cycle = cycle
            if self.injector.forwards:
                pending.state = "forwarding"
            self._due.append(pending)

    async def forward(self) -> None:
        """Inject the faults of the step that began, waiting for each (a separate simulator's
        acknowledgement); one that cannot be injected is reported (status, log), never fatal."""
        injector = self.injector
        assert injector is not None
        due, self._due = self._due, []
        for pending in due:
            if pending.state == "cleared":  # cleared while an earlier one was on its way
                continue
            try:
                at_s = await injector.inject(pending.fault)
            except (ValueError, WormdError) as exc:
                pending.state, pending.error = "failed", str(exc)
                if injector.forwards:
                    log.error("step_fault_not_forwarded", **pending.as_dict())
                else:
                    log.warning("step_fault", step=pending.at_step, **pending.as_dict())
                continue
            pending.state = "injected"
            pending.sim_at_s = float(at_s) if at_s is not None else None
            log.warning("step_fault", step=pending.at_step, **pending.as_dict())

    def drop(self, servo: int | None, segment: int | None, ids: Sequence[Sequence[int]]) -> int:
        """Drop the waiting step faults that a clear of ``servo`` or ``segment`` (or of
        everything, with neither) covers, as the simulator's clear does; returns how many.
        ``ids``: the servo IDs of each segment."""
        home = next((k for k, members in enumerate(ids) if servo in members), None)
        members = ids[segment] if segment is not None and 0 <= segment < len(ids) else ()
        count = 0
        for pending in self._waiting:
            if pending.state not in ("pending", "forwarding"):
                continue
            fault = pending.fault
            if servo is not None:
                hit = fault.servo == servo or (home is not None and fault.segment == home)
            elif segment is not None:
                hit = fault.segment == segment or fault.servo in members
            else:
                hit = True
            if hit:
                pending.state = "cleared"
                count += 1
        self._prune()
        return count

    def as_status(self) -> dict[str, Any]:
        """``step_faults`` (the newest, oldest first), ``step_faults_total``, ``..._dropped``."""
        return self.faults.as_status("step_faults", StepFault.as_dict)

    def true_position_mm(self) -> float | None:
        """Where the simulated robot really is (None without a simulator, or if it cannot say)."""
        return self.injector.true_position_mm() if self.injector is not None else None
