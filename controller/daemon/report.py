"""The report: ``status``, the telemetry events and the periodic summary (the ``loop`` log line
and systemd's STATUS=), built from a :class:`~controller.daemon.state.Snapshot` of the runtime
and what its collaborators say of themselves; and the loop's statistics (:class:`LoopStats`).

The status fields are only ever added to (outside tests and the harness read them). Its logs
(``failures``, ``resumes``, ``refinements``, ``step_faults``) are the newest
:data:`~controller.daemon.state.STATUS_LOG_LIMIT` entries of each, beside ``<key>_total`` (every
entry since the start) and ``<key>_dropped`` (the older ones left out).
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import structlog

from controller.bus.bus import Bus
from controller.daemon.faults import StepFaults
from controller.daemon.latch import EstopLatch
from controller.daemon.link import BusLink
from controller.daemon.relearn import RelearnSupervisor
from controller.daemon.sdnotify import Notifier
from controller.daemon.state import LOGGER, BoundedLog, Snapshot
from controller.robot.health import HealthMonitor
from controller.robot.segments import Segment

log = structlog.get_logger(LOGGER)

#: How many cycle times the statistics keep (p50/p99 over the last this many cycles).
STATS_WINDOW = 2000
#: Overruns are persistent (status and STATUS= say so) when at least this fraction of a window
#: of at least OVERRUN_MIN_CYCLES cycles overran.
OVERRUN_PERSISTENT = 0.5
OVERRUN_MIN_CYCLES = 50


def _percentiles(values: collections.deque[float], *qs: float) -> list[float]:
    """The ``qs`` quantiles of ``values`` (nearest rank), sorting them once."""
    if not values:
        return [0.0] * len(qs)
    ordered = sorted(values)
    n = len(ordered)
    return [ordered[min(n - 1, max(0, math.ceil(q * n) - 1))] for q in qs]


@dataclass
class LoopStats:
    """Cycle durations, start jitter, overruns and CPU time of the control loop."""

    period_s: float
    cycles: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    step_timeouts: int = 0
    durations_s: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=STATS_WINDOW)
    )
    jitters_s: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=STATS_WINDOW)
    )
    #: Whether each cycle of the window overran (ended after the next one's deadline).
    overran: collections.deque[bool] = field(
        default_factory=lambda: collections.deque(maxlen=STATS_WINDOW)
    )
    cpu_s: float = 0.0
    overrun_streak: int = 0
    refused_goals: int = 0  # cycles in which a segment's goal was not finite (held instead)

    def overrun_fraction(self) -> float:
        """The fraction of the window's cycles that overran (0 before any cycle)."""
        return sum(self.overran) / len(self.overran) if self.overran else 0.0

    def overrunning(self) -> bool:
        """Persistent overruns: over a window of at least OVERRUN_MIN_CYCLES cycles, at least
        OVERRUN_PERSISTENT of them ended late. The loop still runs (skipping periods), but
        each of its goals goes out late: the period is too short for this line and host."""
        return (
            len(self.overran) >= OVERRUN_MIN_CYCLES
            and self.overrun_fraction() >= OVERRUN_PERSISTENT
        )

    def overrun_text(self) -> str | None:
        """One line saying the loop overruns and what period it needs, or None."""
        if not self.overrunning():
            return None
        p99_s = _percentiles(self.durations_s, 0.99)[0]
        needed_s = math.ceil(p99_s * 1.1 * 1000) / 1000  # the p99 cycle, and 10 % headroom
        return (
            f"overrunning: {sum(self.overran)} of the last {len(self.overran)} cycles late, "
            f"cycle p99 {1000 * p99_s:.1f} ms against a period of {1000 * self.period_s:.1f} "
            f"ms; set loop.period_s >= {needed_s:g}"
        )

    def cycle_p99_ms(self) -> float:
        return round(1000 * _percentiles(self.durations_s, 0.99)[0], 3)

    def as_dict(self) -> dict[str, Any]:
        cycle_p50, cycle_p99 = _percentiles(self.durations_s, 0.50, 0.99)
        jitter_p50, jitter_p99 = _percentiles(self.jitters_s, 0.50, 0.99)
        return {
            "period_s": round(self.period_s, 6),
            "cycles": self.cycles,
            "cycle_p50_ms": round(1000 * cycle_p50, 3),
            "cycle_p99_ms": round(1000 * cycle_p99, 3),
            "jitter_p50_ms": round(1000 * jitter_p50, 3),
            "jitter_p99_ms": round(1000 * jitter_p99, 3),
            "overruns": self.overruns,
            "skipped_periods": self.skipped_periods,
            "cpu_ms_per_cycle": round(1000 * self.cpu_s / self.cycles, 3) if self.cycles else 0.0,
            "step_timeouts": self.step_timeouts,
            "overrun_fraction": round(self.overrun_fraction(), 3),
            "overrunning": self.overrun_text(),
            "refused_goals": self.refused_goals,
        }


def _rounded(value: float, digits: int) -> float | None:
    return None if math.isnan(value) else round(value, digits)


class Report:
    """Builds what the daemon says of itself; publishes telemetry and the summary on time."""

    def __init__(
        self,
        *,
        segments: Sequence[Segment],
        health: HealthMonitor,
        stats: LoopStats,
        bus: Bus,
        link: BusLink,
        relearn: RelearnSupervisor,
        faults: StepFaults,
        latch: EstopLatch,
        wire_time_s: float,
        telemetry_hz: float,
        summary_interval_s: float,
        notifier: Notifier | None = None,
        publish: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self._segments = segments
        self._health = health
        self._stats = stats
        self._bus = bus
        self._link = link
        self._relearn = relearn
        self._faults = faults
        self._latch = latch
        self._wire_time_s = wire_time_s
        self._telemetry_hz = telemetry_hz
        self._summary_interval_s = summary_interval_s
        self._notifier = notifier
        self._publish = publish
        self._last_telemetry_s = -math.inf
        self._last_summary_s = 0.0
        self._summary_cycles = 0

    def start(self, loop_now_s: float) -> None:
        """The loop starts (its clock at ``loop_now_s``): the first summary is one interval on."""
        self._last_summary_s = loop_now_s

    def status(self, snap: Snapshot) -> dict[str, Any]:
        health = self._health
        segments = [
            {
                "index": seg.index,
                "health": health.health(seg.index)[0],
                "reason": health.health(seg.index)[1],
                "gripping": seg.gripping,
                "angle_deg": _rounded(seg.angle_deg, 2),
                "current_ma": _rounded(seg.current_ma, 0),
                "servos": [s.as_dict() for s in seg.servos],
            }
            for seg in self._segments
        ]
        counters = self._bus.counters.as_dict() | self._link.as_dict(snap.now_s, snap.since_start_s)
        true_mm = self._faults.true_position_mm()
        sim = {"true_position_mm": round(true_mm, 2)} if true_mm is not None else None
        relearn = self._relearn
        return {
            "state": snap.state.value,
            "reason": self._link.reason(snap.reason, snap.now_s),
            "segments": segments,
            "working_segments": list(snap.working),
            # misses the host's starvation explains, and runs a confirming read disproved
            "misses_not_counted": health.uncounted(),
            # segments whose servos draw current standing still in free air (fighting each other)
            "fighting": {str(k): fight for k, fight in health.fighting().items()},
            "gait": None
            if snap.gait_name is None
            else {
                "name": snap.gait_name,
                "step": snap.steps_done,
                "phase": snap.step_index,
                "segment_phases": snap.segment_phases,
            },
            "torque": "on" if snap.torque_on else "off",
            "estop": self._latch.as_dict(),
            "learning": None if relearn.learn_job is None else relearn.learn_job.as_dict(),
            **BoundedLog.newest_of(snap.failures).as_status("failures"),
            "step_end_cycles": list(snap.step_end_cycles),
            **relearn.resumes.as_status("resumes"),
            "refinement": None
            if relearn.refiner is None
            else relearn.refiner.as_dict() | {"from_cycle": relearn.refine_from_cycle},
            **relearn.refinements.as_status("refinements"),
            "refine_unavailable": relearn.refine_error,
            **self._faults.as_status(),
            "gait_files_ignored": relearn.state_errors,
            "odometry_mm": round(snap.odometry_mm, 2),
            "speed_mm_per_s": snap.speed_mm_per_s,
            "sim": sim,
            "loop": self._stats.as_dict() | {"wire_time_ms": round(1000 * self._wire_time_s, 3)},
            "bus": counters,
        }

    def telemetry(self, snap: Snapshot) -> dict[str, Any]:
        event: dict[str, Any] = {
            "event": "telemetry",
            "t_s": snap.since_start_s(snap.now_s),
            "state": snap.state.value,
            "step": snap.steps_done,
            "gait": snap.gait_name,
            "odometry_mm": round(snap.odometry_mm, 2),
            "speed_mm_per_s": snap.speed_mm_per_s,
            "angles_deg": [_rounded(s.angle_deg, 1) for s in self._segments],
            "gripping": [s.gripping for s in self._segments],
            "cycle_p99_ms": self._stats.cycle_p99_ms(),
            "overruns": self._stats.overruns,
            "bus_lost": self._link.lost,
        }
        true_mm = self._faults.true_position_mm()
        if true_mm is not None:
            event["true_position_mm"] = round(true_mm, 2)
        return event

    def after_cycle(self, loop_now_s: float, snapshot: Callable[[], Snapshot]) -> None:
        """A cycle ended at ``loop_now_s`` (the event loop's clock): telemetry at
        ``socket.telemetry_hz``, and every ``loop.summary_interval_s`` the summary."""
        hz = self._telemetry_hz
        publish = self._publish
        if publish is not None and hz > 0 and loop_now_s - self._last_telemetry_s >= 1.0 / hz:
            self._last_telemetry_s = loop_now_s
            publish(self.telemetry(snapshot()))
        self._summary_cycles += 1
        if loop_now_s - self._last_summary_s >= self._summary_interval_s:
            self._summary(snapshot())
            self._last_summary_s = loop_now_s
            self._summary_cycles = 0

    def _summary(self, snap: Snapshot) -> None:
        loop_stats = self._stats.as_dict()
        link = self._link
        log.info(
            "loop",
            state=snap.state.value,
            cycles=self._summary_cycles,
            step=snap.steps_done,
            odometry_mm=round(snap.odometry_mm, 1),
            cycle_p99_ms=loop_stats["cycle_p99_ms"],
            overruns=loop_stats["overruns"],
            timeouts=self._bus.counters.timeouts,
            bus_lost_s=None
            if link.lost_since_s is None
            else round(snap.now_s - link.lost_since_s, 1),
        )
        if self._notifier is not None:
            text = (
                f"{snap.state.value}, {snap.odometry_mm:.0f} mm, "
                f"cycle p99 {loop_stats['cycle_p99_ms']:.1f} ms"
            )
            overrunning = self._stats.overrun_text()
            if overrunning is not None:
                text = f"{text}; {overrunning}"
            if self._latch.latched:
                text = f"{self._latch.status_text()}; {text}"
            if link.lost:
                text = f"{link.lost_text(snap.now_s)}; {text}"
            self._notifier.status(text)
