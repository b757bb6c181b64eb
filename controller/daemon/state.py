"""The robot's states, the snapshot of the runtime's own state that the report reads, and the
bounded logs that ``status`` lists.

The runtime (``controller.daemon.runtime``) owns the state machine; its collaborators read the
state through :class:`Snapshot` (the report) or through a narrow protocol of the runtime (the
command handlers, the bus link), never through its attributes.

``status`` lists what happened since the daemon started (segment failures, resumes, refinements,
step faults). Each is a :class:`BoundedLog`: the newest :data:`STATUS_LOG_LIMIT` entries, and
counts of them all, so that a daemon running for weeks keeps its ``status`` within one line of
the socket (``wormcore.wire.MAX_LINE_BYTES``).
"""

from __future__ import annotations

import collections
import enum
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar, overload

#: The logger of the runtime and its collaborators: their events keep the ``logger`` they had
#: when the runtime was one module (``logger`` is a field of every log line).
LOGGER = "controller.daemon.runtime"

#: The angle the segments rest at (long and thin, clear of the walls).
REST_DEG = 0.0

#: How many entries each of ``status``'s logs shows (``failures``, ``resumes``, ``refinements``,
#: ``step_faults``): the newest; ``<key>_total`` counts every entry since the start and
#: ``<key>_dropped`` the older ones left out. With all four full of long entries (and 2000
#: seven-digit step ends), the six-segment robot's status is about 45 KB of the 64 KiB line, a
#: twelve-segment one's 54 KB (50 each: about 82 KB); the harness's scenarios make a few of each.
STATUS_LOG_LIMIT = 20

T = TypeVar("T")


class State(enum.StrEnum):
    IDLE = "idle"
    WALKING = "walking"
    HOLDING = "holding"
    RELEARNING = "relearning"
    IMMOBILE = "immobile"
    ESTOP = "estop"
    COMMISSIONING = "commissioning"  # the line belongs to a commissioning job: no gait runs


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
    # the segment failures, as logged: a BoundedLog, or a whole list (status shows its newest)
    failures: Sequence[dict[str, Any]]
    step_end_cycles: collections.deque[int]

    def since_start_s(self, t_s: float) -> float:
        """A time of the runtime's clock as ``status`` and telemetry give times: seconds since
        the daemon started (ms resolution)."""
        return round(t_s - self.started_s, 3)


class BoundedLog(Sequence[T]):
    """The newest ``limit`` entries of a log that grows for as long as the daemon runs, and how
    many there were: ``total`` since the start, ``dropped`` (the oldest) no longer kept.

    A sequence of the entries kept, oldest first. ``limit`` None: :data:`STATUS_LOG_LIMIT`.
    """

    def __init__(self, entries: Iterable[T] = (), limit: int | None = None) -> None:
        limit = STATUS_LOG_LIMIT if limit is None else limit
        if limit < 1:
            raise ValueError(f"a bounded log keeps at least one entry, got limit {limit}")
        self._entries: collections.deque[T] = collections.deque(maxlen=limit)
        self.total = 0
        self.extend(entries)

    @classmethod
    def newest_of(cls, entries: Sequence[T], limit: int | None = None) -> BoundedLog[T]:
        """The log of a whole list (``entries`` kept elsewhere, unbounded): its newest, its
        count; a BoundedLog is returned as it is."""
        if isinstance(entries, BoundedLog):
            return entries
        log = cls(limit=limit)
        log.extend(entries[-log.limit :])
        log.total = len(entries)
        return log

    @property
    def limit(self) -> int:
        maxlen = self._entries.maxlen
        assert maxlen is not None
        return maxlen

    @property
    def dropped(self) -> int:
        """How many entries, the oldest, were dropped to keep the newest ``limit``."""
        return self.total - len(self._entries)

    def append(self, entry: T) -> None:
        self._entries.append(entry)
        self.total += 1

    def extend(self, entries: Iterable[T]) -> None:
        for entry in entries:
            self.append(entry)

    def __len__(self) -> int:
        return len(self._entries)

    def __iter__(self) -> Iterator[T]:
        return iter(self._entries)

    @overload
    def __getitem__(self, index: int) -> T: ...
    @overload
    def __getitem__(self, index: slice) -> list[T]: ...
    def __getitem__(self, index: int | slice) -> T | list[T]:
        if isinstance(index, slice):
            return list(self._entries)[index]
        return self._entries[index]

    def __repr__(self) -> str:
        return f"BoundedLog({list(self._entries)!r}, limit={self.limit}, total={self.total})"

    def as_status(self, key: str, render: Callable[[T], Any] | None = None) -> dict[str, Any]:
        """``{key: [the newest entries, oldest first], key_total: n, key_dropped: m}``, each
        entry through ``render`` if given: the fields ``status`` gives a log under."""
        entries = list(self._entries) if render is None else [render(e) for e in self._entries]
        return {key: entries, f"{key}_total": self.total, f"{key}_dropped": self.dropped}
