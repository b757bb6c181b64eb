"""Which servos and segments still work: evidence from replies, positions and currents.

Evidence per servo, every cycle:

* **Replies.** A read that ends in a timeout (nothing came back, after the bus's retries) is a
  *miss*; a corrupted reply is the line's fault, not the servo's, and is not counted against it
  (line noise must not fail a segment). ``dead_missed_cycles`` misses in a row: failed, "no
  reply". More than ``intermittent_fail_fraction`` of the last ``window_cycles`` reads missed:
  failed, "drops replies"; any miss in the window: suspect.
* **The host's starvation is not the servo's fault.** A miss the read schedule observes as
  *host-late* (its cycle started late, or its transaction overran its own deadline: the host was
  descheduled) counts toward neither the misses in a row nor the window; it is counted apart
  (:meth:`HealthMonitor.uncounted`). A servo silent (misses and host-late misses together) for
  ``HOST_LATE_SILENT_FACTOR`` x ``dead_missed_cycles`` cycles in a row is failed all the same,
  so that a dead servo is still found on a host that is late every cycle. Before a miss
  (host-late or not) latches "no reply", the schedule confirms it with one long read
  (:meth:`HealthMonitor.verdict_due` says when): an answer disproves the misses
  (:meth:`HealthMonitor.observe_disproved`; the answer is the cycle's read, which ends the run
  of misses); silence through that long wait is evidence that holds on a late host too, so the
  miss it confirms is observed as counted.
* **Status flags.** TEMPERATURE_ERROR (the servo switched its torque off): failed at once,
  "overheated"; TEMPERATURE_ALARM or BAD_PACKET: suspect.
* **Position against its siblings.** The four servos of a segment imply one angle. A servo whose
  implied angle stays more than ``stuck_deg`` from the median of its segment's others for
  ``stuck_cycles`` cycles: failed, "stuck". A whole segment commanded to contract by more than
  ``stuck_deg`` that does not move for ``stuck_cycles`` + 1 cycles: failed, "does not move" (no wall
  stops a contraction; an expansion may be stopped by the wall, which is a grip).

Evidence per segment, at the end of each step in which it was to grip (pressing on the wall is
gripping, not a fault: the currents are judged against what the press explains):

* It opened to the mechanical limit without any load current, while the other segments find the
  wall well inside its reach: "cannot press" (a broken link).
* Pressing, one servo's load current (above idle) is below ``weak_ratio`` of its siblings'
  median: that servo is "weak".

``step_evidence`` such steps in a row fail the segment, and so does any failed servo of it.
Failures latch until ``clear``; a suspect segment is ok after ``window_cycles`` clean cycles.

Reads come in as the bus's :class:`~controller.bus.exchange.ReadOutcome` (``observe_read``);
only TIMEOUT is a miss. The ``health`` config section (:class:`HealthConfig`) is declared here.

A lost bus (the port itself failed, see :class:`wormcore.errors.BusLostError`) is no evidence
about any servo: the reads of a cycle count only once ``end_cycle`` judges them, so the runtime
drops those of a cycle the loss cut short (``discard_cycle``), feeds nothing while the bus is
down, and drops the interrupted step's press evidence when it is back (``bus_restored``).
"""

from __future__ import annotations

import collections
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field

from controller.bus.exchange import ReadOutcome
from controller.robot.segments import Segment, ServoMap
from wormcore.params import ServoSpec
from wormcore.protocol import ReplyFlag
from wormcore.settings import Section, spec

#: Cycles a pressing segment's goal and angle must have stood still before its current is
#: judged against what the press explains (the servos' setpoints slew; the current follows).
SETTLED_CYCLES = 2
SUSPECT_FLAGS = ReplyFlag.TEMPERATURE_ALARM | ReplyFlag.BAD_PACKET
#: A servo silent this many times ``dead_missed_cycles`` cycles in a row fails even when some or
#: all of those misses were host-late: a host late every cycle must not hide a dead servo (it is
#: then found 3x later, not never).
HOST_LATE_SILENT_FACTOR = 3


@dataclass(frozen=True)
class HealthConfig(Section):
    """When a servo or segment counts as failed (the ``health`` config section)."""

    dead_missed_cycles: int = field(
        default=3, metadata=spec("replies missed in a row that fail a servo", low=1)
    )
    window_cycles: int = field(
        default=50, metadata=spec("cycles over which lost replies are counted", low=2)
    )
    intermittent_fail_fraction: float = field(
        default=0.2,
        metadata=spec(
            "fraction of lost replies in the window that fails a servo",
            low=0.0,
            low_open=True,
            high=1.0,
        ),
    )
    stuck_deg: float = field(
        default=10.0,
        metadata=spec(
            "a servo this far from its siblings' angle (or a segment from its "
            "goal while contracting) is not moving",
            low=0.0,
            low_open=True,
        ),
    )
    stuck_cycles: int = field(default=2, metadata=spec("cycles of that before the verdict", low=1))
    weak_ratio: float = field(
        default=0.7,
        metadata=spec(
            "a pressing servo's load current below this fraction of its siblings' is weak",
            low=0.0,
            low_open=True,
            high=1.0,
        ),
    )
    press_min_load_ma: float = field(
        default=300.0,
        metadata=spec("siblings' load current above which a weak verdict is possible", low=0.0),
    )
    limit_margin_deg: float = field(
        default=12.0,
        metadata=spec(
            "a segment opening to the limit without load fails only if the others "
            "find the wall this far inside its reach",
            low=0.0,
        ),
    )
    step_evidence: int = field(
        default=1, metadata=spec("steps of grip evidence that fail a segment", low=1)
    )


@dataclass(frozen=True)
class Failure:
    """A latched failure of one segment (and the servos that caused it, if any)."""

    segment: int
    servos: tuple[int, ...]
    kind: str  # no_reply, drops_replies, overheated, stuck, does_not_move, cannot_press, weak
    reason: str
    cycle: int
    step: int
    at_s: float

    def as_dict(self) -> dict[str, object]:
        return {
            "segment": self.segment,
            "servos": list(self.servos),
            "kind": self.kind,
            "reason": self.reason,
            "cycle": self.cycle,
            "step": self.step,
            "at_s": round(self.at_s, 3),
        }


@dataclass
class _ServoEvidence:
    missed_in_row: int = 0  # misses in a row (host-late ones neither count nor break the run)
    silent_in_row: int = 0  # reads in a row without a reply, host-late ones included
    window: collections.deque[bool] = field(default_factory=lambda: collections.deque(maxlen=50))
    off_siblings: int = 0
    flags: int = 0
    load_ma: list[float] = field(default_factory=list)  # while pressing, this step
    weak_steps: int = 0


@dataclass
class _SegmentEvidence:
    still: int = 0
    last_deg: float = math.nan
    unpressed_steps: int = 0
    weak_steps: int = 0
    last_goal_deg: float = math.nan
    settled: int = 0  # cycles with the goal and the angle unchanged
    expected_load_ma: list[float] = field(default_factory=list)  # pressing, settled, this step
    settled_load_ma: list[float] = field(default_factory=list)
    clean_cycles: int = 0
    suspect_reason: str | None = None


def _median_of_others(values: dict[int, float], servo_id: int) -> float:
    """The median of a segment's servos' values without ``servo_id``'s: its siblings'."""
    return statistics.median(v for other, v in values.items() if other != servo_id)


class HealthMonitor:
    """Judges every servo and segment from the evidence the runtime feeds it."""

    def __init__(
        self,
        servo_map: ServoMap,
        settings: HealthConfig,
        max_angle_deg: float,
        servo_spec: ServoSpec,
    ) -> None:
        self.idle_current_ma = servo_spec.idle_current_ma
        self._stiffness = servo_spec.stiffness_nm_per_deg
        self._max_torque_nm = servo_spec.max_torque_nm
        self._ma_per_nm = servo_spec.ma_per_nm
        self.servo_map = servo_map
        self.settings = settings
        self.max_angle_deg = max_angle_deg
        self._servo = {
            sid: _ServoEvidence(window=collections.deque(maxlen=settings.window_cycles))
            for sid in servo_map.all_ids
        }
        self._segment = [_SegmentEvidence() for _ in servo_map.ids]
        self._segment_of = {sid: k for k, ids in enumerate(servo_map.ids) for sid in ids}
        self.failures: dict[int, Failure] = {}
        # this cycle's reads (servo, outcome, flags, host-late), judged in end_cycle
        self._reads: list[tuple[int, ReadOutcome, int, bool]] = []
        self._disproved: list[int] = []  # this cycle's servos whose misses a long read disproved
        #: Misses not counted against a servo because the host was late (since the start).
        self.host_late_misses = 0
        #: Runs of misses a confirming read disproved (the servo answered it), since the start.
        self.misses_disproved = 0
        self._uncounted_by_servo: dict[int, list[int]] = {}  # servo -> [host-late, disproved]
        self.cycle = 0
        self.step = 0
        self.now_s = 0.0

    # ------------------------------------------------------------------------- queries

    def failed(self, segment: int) -> bool:
        return segment in self.failures

    def health(self, segment: int) -> tuple[str, str | None]:
        failure = self.failures.get(segment)
        if failure is not None:
            return "failed", failure.reason
        reason = self._segment[segment].suspect_reason
        return ("suspect", reason) if reason else ("ok", None)

    def clear(self, segment: int | None = None) -> list[int]:
        """Unlatch failures (all, or one segment's); returns the segments cleared."""
        cleared = [k for k in self.failures if segment is None or k == segment]
        for k in cleared:
            del self.failures[k]
            self._segment[k] = _SegmentEvidence()
            for sid in self.servo_map.ids[k]:
                self._servo[sid] = _ServoEvidence(
                    window=collections.deque(maxlen=self.settings.window_cycles)
                )
        return cleared

    # ------------------------------------------------------------------------- evidence

    def observe_read(
        self, servo_id: int, outcome: ReadOutcome, flags: int = 0, *, host_late: bool = False
    ) -> None:
        """One read of one servo this cycle, as the bus's transaction ended: OK, a miss (TIMEOUT:
        nothing came back), or any other failure, which is the line's corruption, not the
        servo's (a reply cut short, a bad checksum, a wrong or implausible packet, a NACK).

        ``host_late``: the host did not keep up while it was read (its cycle started late, or the
        transaction overran its deadline); a miss then is no evidence against the servo: it is
        counted apart, toward neither the misses in a row nor the window.

        It counts when :meth:`end_cycle` judges the cycle (unless :meth:`discard_cycle` first).
        """
        self._reads.append((servo_id, outcome, flags, host_late))

    def verdict_due(self, servo_id: int) -> bool:
        """Would a counted miss of ``servo_id`` this cycle fail it, "no reply"?

        The read schedule asks before it observes a miss (host-late or not), and confirms one
        that would with a long read. From the cycles judged so far (each servo is read once a
        cycle); False when its segment has failed already.
        """
        if self._segment_of[servo_id] in self.failures:
            return False
        ev = self._servo[servo_id]
        dead = self.settings.dead_missed_cycles
        return (
            ev.missed_in_row + 1 >= dead or ev.silent_in_row + 1 >= HOST_LATE_SILENT_FACTOR * dead
        )

    def observe_disproved(self, servo_id: int) -> None:
        """A long read of ``servo_id`` answered where a miss would have failed it: its misses
        were not its fault. Counted apart when the cycle is judged, like a read; the answer,
        observed as the cycle's read, is what ends the run of misses."""
        self._disproved.append(servo_id)

    def uncounted(self) -> dict[str, object]:
        """What was not counted against the servos, since the start: misses while the host was
        late (``host_late_misses``), runs of misses a confirming read disproved
        (``misses_disproved``), and both per servo (``servos``: id -> [host-late, disproved])."""
        return {
            "host_late_misses": self.host_late_misses,
            "misses_disproved": self.misses_disproved,
            "servos": {sid: list(v) for sid, v in sorted(self._uncounted_by_servo.items())},
        }

    def discard_cycle(self) -> None:
        """Forget the reads of a cycle that will not be judged (the bus was lost part way)."""
        self._reads.clear()
        self._disproved.clear()

    def bus_restored(self) -> None:
        """The bus is back after a loss: forget this cycle's reads and the press evidence of the
        step the loss interrupted (the robot starts a fresh step when it walks on)."""
        self._reads.clear()
        self._disproved.clear()
        for ev in self._servo.values():
            ev.load_ma.clear()
        for seg_ev in self._segment:
            seg_ev.expected_load_ma.clear()
            seg_ev.settled_load_ma.clear()
            seg_ev.settled = 0

    def _apply_read(self, servo_id: int, outcome: ReadOutcome, flags: int, host_late: bool) -> None:
        evidence = self._servo[servo_id]
        missed = outcome.silent
        if not missed and not outcome.ok:  # corrupt: the line's fault, not the servo's
            return
        evidence.silent_in_row = evidence.silent_in_row + 1 if missed else 0
        if missed and host_late:  # the host's, not the servo's: counted apart
            self.host_late_misses += 1
            self._uncounted_by_servo.setdefault(servo_id, [0, 0])[0] += 1
            return
        evidence.window.append(missed)
        evidence.missed_in_row = evidence.missed_in_row + 1 if missed else 0
        if not missed:
            evidence.flags = int(flags)

    def end_cycle(
        self,
        segments: Sequence[Segment],
        goals_deg: Sequence[float] | None,
        pressing: Sequence[bool],
        now_s: float,
    ) -> list[Failure]:
        """Judge after a cycle's reads; returns the failures found this cycle."""
        reads, self._reads = self._reads, []
        for servo_id, outcome, flags, host_late in reads:
            self._apply_read(servo_id, outcome, flags, host_late)
        disproved, self._disproved = self._disproved, []
        for servo_id in disproved:
            self.misses_disproved += 1
            self._uncounted_by_servo.setdefault(servo_id, [0, 0])[1] += 1
        self.cycle += 1
        self.now_s = now_s
        s = self.settings
        found: list[Failure] = []
        for k, segment in enumerate(segments):
            if k in self.failures:
                continue
            suspect: list[str] = []
            for servo in segment.servos:
                ev = self._servo[servo.servo_id]
                misses = sum(ev.window)
                if (
                    ev.missed_in_row >= s.dead_missed_cycles
                    or ev.silent_in_row >= HOST_LATE_SILENT_FACTOR * s.dead_missed_cycles
                ):
                    # the misses that counted; those with the host late only when they decided
                    reason = f"servo {servo.servo_id}: no reply for {ev.missed_in_row} cycles"
                    if ev.missed_in_row < s.dead_missed_cycles:
                        late = ev.silent_in_row - ev.missed_in_row
                        reason = (
                            f"servo {servo.servo_id}: no reply for {ev.silent_in_row} cycles "
                            f"({late} of them with the host late)"
                        )
                    found.append(self._fail(k, (servo.servo_id,), "no_reply", reason))
                    break
                if len(
                    ev.window
                ) >= s.window_cycles // 2 and misses > s.intermittent_fail_fraction * len(
                    ev.window
                ):
                    found.append(
                        self._fail(
                            k,
                            (servo.servo_id,),
                            "drops_replies",
                            f"servo {servo.servo_id}: {misses} of its last {len(ev.window)} "
                            "replies missing",
                        )
                    )
                    break
                flags = ReplyFlag(ev.flags)
                if flags & ReplyFlag.TEMPERATURE_ERROR:
                    found.append(
                        self._fail(
                            k,
                            (servo.servo_id,),
                            "overheated",
                            f"servo {servo.servo_id}: overheated, its torque is off "
                            f"({servo.temperature_c:.0f} C when last read)",
                        )
                    )
                    break
                if misses:
                    suspect.append(f"servo {servo.servo_id}: {misses} replies missing lately")
                if flags & SUSPECT_FLAGS:
                    names = "|".join(f.name or "?" for f in ReplyFlag if f & flags & SUSPECT_FLAGS)
                    suspect.append(f"servo {servo.servo_id}: status flags {names}")
            seg_ev = self._segment[k]
            goal = goals_deg[k] if goals_deg is not None else math.nan
            steady = (
                abs(goal - seg_ev.last_goal_deg) < 0.5
                and abs(segment.angle_deg - seg_ev.last_deg) < 1.0
            )
            seg_ev.settled = seg_ev.settled + 1 if steady else 0
            seg_ev.last_goal_deg = goal
            if pressing[k] and seg_ev.settled >= SETTLED_CYCLES:
                # what the press explains once the servos have settled: the position loop's
                # torque for the servo-angle error; and what the servos draw then
                error_deg = max(goal - segment.angle_deg, 0.0) / 2.0
                torque = min(self._stiffness * error_deg, self._max_torque_nm)
                seg_ev.expected_load_ma.append(torque * self._ma_per_nm)
                seg_ev.settled_load_ma.append(segment.current_ma - self.idle_current_ma)
                for servo in segment.servos:  # the siblings compared, on settled presses too
                    if servo.ok and not math.isnan(servo.current_ma):
                        load = servo.current_ma - self.idle_current_ma
                        self._servo[servo.servo_id].load_ma.append(load)
            if k in self.failures:
                continue
            stuck = self._stuck(k, segment, goals_deg)
            self._segment[k].last_deg = segment.angle_deg
            if stuck is not None:
                found.append(stuck)
                continue
            seg_ev = self._segment[k]
            if suspect:
                seg_ev.suspect_reason = "; ".join(suspect)
                seg_ev.clean_cycles = 0
            elif seg_ev.suspect_reason is not None:
                seg_ev.clean_cycles += 1
                if seg_ev.clean_cycles >= s.window_cycles:
                    seg_ev.suspect_reason = None
        return found

    def _stuck(self, k: int, segment: Segment, goals_deg: Sequence[float] | None) -> Failure | None:
        s = self.settings
        fresh = [r for r in segment.servos if r.ok and not math.isnan(r.position_deg)]
        implied = {
            r.servo_id: self.servo_map.servo_angle_deg(r.servo_id, r.position_deg) for r in fresh
        }
        seg_ev = self._segment[k]
        angle_now = segment.angle_deg
        # reads of one segment are a few ms apart (more when one of them timed out): compare the
        # servos only while the segment is still, so that a fast move does not look like a stuck
        # servo
        still = not math.isnan(seg_ev.last_deg) and abs(angle_now - seg_ev.last_deg) < 2.0
        all_fresh = len(fresh) == len(segment.servos)
        if len(implied) >= 3 and (still or all_fresh):
            for sid, angle in implied.items():
                others = _median_of_others(implied, sid)
                ev = self._servo[sid]
                if abs(angle - others) > s.stuck_deg:
                    ev.off_siblings += 1
                    if ev.off_siblings >= s.stuck_cycles:
                        return self._fail(
                            k,
                            (sid,),
                            "stuck",
                            f"servo {sid}: stuck at {angle:.0f} deg of segment angle while its "
                            f"segment is at {others:.0f} deg",
                        )
                else:
                    ev.off_siblings = 0
        angle = angle_now
        if goals_deg is not None and not math.isnan(angle):
            moved = math.isnan(seg_ev.last_deg) or abs(angle - seg_ev.last_deg) > 0.5
            contracting = goals_deg[k] < angle - s.stuck_deg
            seg_ev.still = 0 if moved or not contracting else seg_ev.still + 1
            # one cycle more than for a servo: a segment that was pressing first unwinds its
            # servos' press (up to ~40 ms at the speed limit) before its shaft moves
            if seg_ev.still >= s.stuck_cycles + 1:
                return self._fail(
                    k,
                    self.servo_map.ids[k],
                    "does_not_move",
                    f"segment {k}: commanded to {goals_deg[k]:.0f} deg, stays at {angle:.0f} deg",
                )
        return None

    def end_step(
        self,
        segments: Sequence[Segment],
        grip_targets: Sequence[bool],
        gripped: Sequence[bool],
        wall_deg: Sequence[float],
    ) -> list[Failure]:
        """Judge the grips of the step that ended; ``wall_deg``: each segment's contact estimate."""
        self.step += 1
        s = self.settings
        found: list[Failure] = []
        for k, segment in enumerate(segments):
            if k in self.failures:
                for servo in segment.servos:
                    self._servo[servo.servo_id].load_ma.clear()
                continue
            seg_ev = self._segment[k]
            if grip_targets[k]:
                others = [w for j, w in enumerate(wall_deg) if j != k and math.isfinite(w)]
                wall = statistics.median(others) if others else math.nan
                at_limit = segment.angle_deg >= self.max_angle_deg - 2.0
                unloaded = not gripped[k] and segment.current_ma < self.idle_current_ma + 100.0
                if (
                    at_limit
                    and unloaded
                    and math.isfinite(wall)
                    and wall < self.max_angle_deg - s.limit_margin_deg
                ):
                    seg_ev.unpressed_steps += 1
                    if seg_ev.unpressed_steps >= s.step_evidence:
                        found.append(
                            self._fail(
                                k,
                                self.servo_map.ids[k],
                                "cannot_press",
                                f"segment {k}: opened to {segment.angle_deg:.0f} deg without "
                                f"load while the wall is at about {wall:.0f} deg (a broken link?)",
                            )
                        )
                        continue
                else:
                    seg_ev.unpressed_steps = 0
            weak = self._weak(k, segment)
            if weak is not None:
                found.append(weak)
        for ev in self._servo.values():
            ev.load_ma.clear()
        for seg_ev in self._segment:
            seg_ev.expected_load_ma.clear()
            seg_ev.settled_load_ma.clear()
        return found

    def _weak(self, k: int, segment: Segment) -> Failure | None:
        s = self.settings
        loads = {
            r.servo_id: statistics.median(self._servo[r.servo_id].load_ma)
            for r in segment.servos
            if self._servo[r.servo_id].load_ma
        }
        if len(loads) < 3:
            return None
        seg_ev = self._segment[k]
        expected = statistics.median(seg_ev.expected_load_ma) if seg_ev.expected_load_ma else 0.0
        measured = statistics.median(seg_ev.settled_load_ma) if seg_ev.settled_load_ma else 0.0
        if expected >= s.press_min_load_ma:  # the whole segment against what its press explains
            if measured < s.weak_ratio * expected:
                seg_ev.weak_steps += 1
                if seg_ev.weak_steps >= s.step_evidence:
                    return self._fail(
                        k,
                        self.servo_map.ids[k],
                        "weak",
                        f"segment {k}: presses with {measured:.0f} mA of load current where "
                        f"its press explains {expected:.0f} mA (weak)",
                    )
            else:
                seg_ev.weak_steps = 0
        for sid, load in loads.items():
            others = _median_of_others(loads, sid)
            ev = self._servo[sid]
            if others >= s.press_min_load_ma:
                if load < s.weak_ratio * others:
                    ev.weak_steps += 1
                    if ev.weak_steps >= s.step_evidence:
                        return self._fail(
                            k,
                            (sid,),
                            "weak",
                            f"servo {sid}: presses with {load:.0f} mA against its siblings' "
                            f"{others:.0f} mA (weak)",
                        )
                else:
                    ev.weak_steps = 0
        return None

    def _fail(self, k: int, servos: tuple[int, ...], kind: str, reason: str) -> Failure:
        failure = Failure(k, tuple(servos), kind, reason, self.cycle, self.step, self.now_s)
        self.failures[k] = failure
        return failure
