"""The robot's states, and the snapshot of the runtime's own state that the report reads.

The runtime (``controller.daemon.runtime``) owns the state machine; its collaborators read the
state through :class:`Snapshot` (the report) or through a narrow protocol of the runtime (the
command handlers, the bus link), never through its attributes.
"""

from __future__ import annotations

import collections
import enum
from dataclasses import dataclass
from typing import Any

#: The logger of the runtime and its collaborators: their events keep the ``logger`` they had
#: when the runtime was one module (``logger`` is a field of every log line).
LOGGER = "controller.daemon.runtime"

#: The angle the segments rest at (long and thin, clear of the walls).
REST_DEG = 0.0


class State(enum.StrEnum):
    IDLE = "idle"
    WALKING = "walking"
    HOLDING = "holding"
    RELEARNING = "relearning"
    IMMOBILE = "immobile"
    ESTOP = "estop"


@dataclass(frozen=True)
class Snapshot:
    """The runtime's own state at one moment (``Runtime.snapshot``), on the runtime's clock."""

    now_s: float  # the runtime's clock (``Runtime.now_s``)
    started_s: float  # when the daemon started, on that clock
    state: State
    reason: str | None  # the state's own reason (the report leads it with a lost bus)
    working: tuple[int, ...]
    gait_name: str | None
    steps_done: int
    step_index: int
    segment_phases: list[str]
    torque_on: bool
    odometry_mm: float
    speed_mm_per_s: float | None
    failures: list[dict[str, Any]]  # every segment failure, as logged
    step_end_cycles: collections.deque[int]

    def since_start_s(self, t_s: float) -> float:
        """A time of the runtime's clock as ``status`` and telemetry give times: seconds since
        the daemon started (ms resolution)."""
        return round(t_s - self.started_s, 3)
