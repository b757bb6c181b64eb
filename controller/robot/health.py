"""Which servos and segments still work: evidence from replies, positions and currents.

What a healthy servo draws is never taken from the onboard model (``wormcore.params.ServoSpec``:
a real robot's servos differ from it, and from each other). With a press-calibrated profile
(:meth:`HealthMonitor.use_profile`, ``wormctl calibrate press``) it comes from what the
calibration measured on this robot: each servo's idle current, and the load current it draws
against press depth (:meth:`~controller.robot.profile.Profile.expected_load_ma`). Without a
profile a servo is judged against its siblings (the other three servos of its segment) and its
own free-air current only: there is then no absolute expectation, so a segment whose four servos
are all weak, or a robot whose segments all fight, is not found.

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
* **Status flags.** TEMPERATURE_ERROR (0x80: the servo switched its torque off) is a lagging
  indicator (PROTOCOL.md): the schedule confirms it at once, in the same cycle, by reading the
  servo's torque and temperature (:meth:`HealthMonitor.overheat_due`,
  :meth:`HealthMonitor.observe_temperature`). Failed, "overheated", if that read shows the torque
  off or the temperature within ``TEMPERATURE_NEAR_C`` of the servo's limit (its
  ``temperature_limit`` register); otherwise suspect, confirmed again every
  ``OVERHEAT_RECONFIRM_CYCLES`` while the flag stays. TEMPERATURE_ALARM or BAD_PACKET: suspect.
* **Free air.** In each cycle in which its segment stands still at its goal (within
  ``FREE_AIR_LAG_DEG``, the goal unchanged), not gripping, every servo's current is a free-air
  sample: no wall loads a segment that stands where it was sent. A servo's free-air current is
  the median of its last ``FREE_AIR_SAMPLES``. Compared with what it should draw there (the
  profile's idle current; without a profile, the median free-air current of the other segments'
  servos), a servo that draws ``FIGHT_MIN_MA`` more (``FIGHT_MIN_SAMPLES`` samples) is
  *fighting* its siblings (a wrong offset or sign, a bent link): suspect, with a reason naming
  the servos and their currents, and an entry in :meth:`HealthMonitor.fighting`. That is no
  failure: the robot walks on. But it would make the grip sensing lie (a segment drawing that
  much in free air would read as gripping), so the segment's excess over what it should draw is
  handed to its grip sensor (``GripSensor.excess_ma``), which counts its threshold and release
  from there; and a grip also needs the segment held short of its goal by a wall
  (:class:`~controller.robot.segments.GripSensor`).
* **Position against its siblings.** The four servos of a segment imply one angle. A servo whose
  implied angle stays more than ``stuck_deg`` from the median of its segment's others for
  ``stuck_cycles`` cycles: failed, "stuck"; at once when, in that first cycle, it also draws far
  more load than its siblings (``STUCK_LOAD_RATIO`` x theirs and ``STUCK_LOAD_MA`` more: its
  setpoint runs away from where it sticks while theirs follow the mechanism); and after
  ``stuck_cycles`` cycles of such a load when it is only more than half ``stuck_deg`` off (a servo
  stuck near its goal holds its siblings back by little, and strains against them). A whole segment
  commanded to contract by more than ``stuck_deg`` that does not move for ``stuck_cycles`` + 1
  cycles: failed, "does not move" (no wall stops a contraction; an expansion may be stopped by
  the wall, which is a grip).

Evidence per segment while a step presses it on the wall (pressing is gripping, not a fault: the
currents are judged against what the press explains), judged within the step at every new
sample, and at the step's end:

* A press sample is a cycle in which the segment presses (the executor's phase says it gripped,
  or the step is to press it and it grips now) held short of its goal, with every servo read,
  the angle steady since the last cycle, the goal for ``press.SETTLE_CYCLES`` cycles (a goal
  written in one cycle shows whole in the currents two cycles later: in the cycle after it the
  servos' readings, taken one after another as their currents fall or rise, disagree by
  hundreds of mA), and the servos' setpoints arrived at the goal (no slewing current is
  judged): estimated from the fastest the segment was seen to move (late, never early), or
  failing that every servo's current steady since the last cycle. A servo's load is its current
  above its idle current (the profile's; without one, its free-air current).
* **Weak.** A servo whose load falls below ``weak_ratio`` of what its siblings' press says it
  should draw, by ``WEAK_MIN_DEFICIT_MA`` or more (``WEAK_MIN_DEFICIT_CALIBRATED_MA`` with a
  profile: noise on a light press is no weakness), with that at least ``press_min_load_ma``:
  "weak". What the siblings' press says: without a profile their median load; with one, their
  loads each against its own calibrated curve at the press depth (the goal's distance beyond
  where the wall stops the segment, clipped to the deepest press calibrated, where each servo's
  own measurement holds), times this servo's curve there:
  a servo whose current reads high or low, as calibrated, is judged by its own scale; and never
  more than the stall current allows. With a profile the whole segment is also judged against
  its curve (the profile's ``expected_load_ma`` at the press depth; beyond the calibrated
  presses its slope, up to the datasheet's stall current): its mean load below ``weak_ratio`` of
  the curve's, by ``WEAK_MIN_DEFICIT_CALIBRATED_MA`` or more: the segment is "weak".
* **Short of its press** (with a profile): a servo whose load stays below
  ``WEAK_SUSPECT_RATIO`` of what its siblings' press and its own curve say, by
  ``WEAK_SUSPECT_MIN_DEFICIT_MA`` or more, in ``WEAK_SUSPECT_STEPS`` pressing steps in a row,
  short of a weak verdict: suspect, the reason naming the servo and pointing at ``wormctl
  selftest``. A servo that lost most of its torque gives what a light press asks of it nearly
  whole (at 30 % of its torque it gives about 80 % of a press at a third of the stall current,
  the rest its siblings' share), and no verdict from current alone can tell that from a servo
  that reads a little low without calling healthy robots failed; the self-test's torque-limited
  press tells them apart.
* **Cannot press** (a broken link): a segment the step is to press that opened to the mechanical
  limit without load, while the other segments found the wall, measured within the last
  ``CONTACT_FRESH_STEPS`` steps, well inside its reach (``limit_margin_deg``), and, with a
  profile, its own calibrated contact was within reach. The wall comes from measured contacts
  only (where a segment gripped, held short of its goal), never from the model's nominal one: a
  wall out of reach (a wide section, or a pipe wider than any segment reaches: no segment, or
  not this one at calibration, finds it) is "no grip here", not a failed segment.

``step_evidence`` such steps in a row fail the segment (within the step whose evidence completes
the count), and so does any failed servo of it. Failures latch until ``clear``; a suspect
segment is ok after ``window_cycles`` clean cycles.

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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from controller.bus.exchange import ReadOutcome
from controller.robot.press import SETTLE_CYCLES
from controller.robot.profile import Profile
from controller.robot.segments import GRIP_LAG_DEG, Segment, ServoMap
from wormcore.protocol import ReplyFlag
from wormcore.settings import Section, spec

SUSPECT_FLAGS = ReplyFlag.TEMPERATURE_ALARM | ReplyFlag.BAD_PACKET
#: A servo silent this many times ``dead_missed_cycles`` cycles in a row fails even when some or
#: all of those misses were host-late: a host late every cycle must not hide a dead servo (it is
#: then found 3x later, not never).
HOST_LATE_SILENT_FACTOR = 3
#: A goal (segment degrees) that moved less than this since the last cycle is unchanged ...
GOAL_STEADY_DEG = 0.5
#: ... an angle that moved less than this is still ...
ANGLE_STEADY_DEG = 1.0
#: ... and a servo's current is steady when it changed by at most this (mA) or this fraction.
CURRENT_STEADY_MA = 60.0
CURRENT_STEADY_FRACTION = 0.1
#: A still segment this close to its goal (segment degrees) stands in free air.
FREE_AIR_LAG_DEG = 2.0
#: A servo's free-air current is the median of its last this many free-air samples.
FREE_AIR_SAMPLES = 9
#: A servo drawing this much more than it should in free air (mA) fights its siblings ...
FIGHT_MIN_MA = 150.0
#: ... judged once it has this many free-air samples.
FIGHT_MIN_SAMPLES = 3
#: A weak servo's load falls short of what its siblings' press says by at least this (mA),
#: without a profile: uncalibrated servos' readings differ from one another as well as by noise.
WEAK_MIN_DEFICIT_MA = 200.0
#: ... and with a profile (each servo against its own curve, only the readings' noise is left):
#: 3.75 standard deviations of the noisiest current reading the harness injects (40 mA).
WEAK_MIN_DEFICIT_CALIBRATED_MA = 150.0
#: A pressing servo below this fraction of what its siblings' press and its curve say ...
WEAK_SUSPECT_RATIO = 0.9
#: ... by this much (mA) or more ...
WEAK_SUSPECT_MIN_DEFICIT_MA = 60.0
#: ... in this many pressing steps in a row is suspect (short of its press).
WEAK_SUSPECT_STEPS = 4
#: An expected load (mA) below this does not normalise a servo's load (too light a press).
MIN_EXPECTED_MA = 50.0
#: A servo off its siblings' angle that draws this many times their load, and this much more
#: (mA), is stuck at once (its setpoint runs away from where it sticks).
STUCK_LOAD_RATIO = 2.0
STUCK_LOAD_MA = 200.0
#: A contact measured within this many steps tells where the wall is now.
CONTACT_FRESH_STEPS = 4
#: A segment this close to its mechanical limit (segment degrees) has opened to it.
AT_LIMIT_DEG = 2.0
#: An overheat flag is confirmed when the servo reads within this of its temperature limit (C).
TEMPERATURE_NEAR_C = 5.0
#: While an unconfirmed overheat flag stays, it is confirmed again every this many cycles.
OVERHEAT_RECONFIRM_CYCLES = 10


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
            "a pressing servo's load current below this fraction of what its siblings' press "
            "(and, with a profile, its calibrated curve) says is weak",
            low=0.0,
            low_open=True,
            high=1.0,
        ),
    )
    press_min_load_ma: float = field(
        default=300.0,
        metadata=spec("expected load current above which a weak verdict is possible", low=0.0),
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


@dataclass(frozen=True)
class _Heat:
    """What a confirming read of an overheat flag found."""

    temperature_c: float
    torque_on: bool | None
    limit_c: float | None
    cycle: int


@dataclass
class _ServoEvidence:
    missed_in_row: int = 0  # misses in a row (host-late ones neither count nor break the run)
    silent_in_row: int = 0  # reads in a row without a reply, host-late ones included
    window: collections.deque[bool] = field(default_factory=lambda: collections.deque(maxlen=50))
    off_siblings: int = 0  # cycles in a row more than stuck_deg off its siblings' angle
    fighting_off: int = 0  # ... more than half that off, drawing far more load than they do
    flags: int = 0
    last_current_ma: float = math.nan  # last cycle's, if it answered then
    free_air_ma: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=FREE_AIR_SAMPLES)
    )
    heat: _Heat | None = None  # the latest confirming read of an overheat flag


@dataclass(frozen=True)
class _PressSample:
    """One settled cycle of a press: per servo its load and what its curve expects (mA)."""

    loads_ma: Mapping[int, float]
    expected_ma: Mapping[int, float] | None  # with a profile: at the press's depth
    scale_ma: Mapping[int, float] | None  # ... at it, clipped to the deepest press calibrated
    depth_deg: float


@dataclass
class _SegmentEvidence:
    still: int = 0
    last_deg: float = math.nan
    last_goal_deg: float = math.nan
    goal_still: int = 0  # cycles in a row its goal stood still (SETTLE_CYCLES: settled)
    unpressed_steps: int = 0
    unpressed_now: bool = False  # this step opened it to the limit without load
    weak_steps: int = 0
    short_steps: int = 0  # pressing steps in a row a servo of it was short of its press
    short_note: str | None = None  # the suspect reason once that is WEAK_SUSPECT_STEPS
    samples: list[_PressSample] = field(default_factory=list)  # this step's press samples
    clean_cycles: int = 0
    suspect_reason: str | None = None
    contact_deg: float = math.nan  # where it last gripped, held short of its goal
    contact_step: int = -1
    fighting: dict[str, object] | None = None
    last_s: float = math.nan  # when it was last judged
    speed_deg_per_s: float = 0.0  # the fastest it was seen to move
    setpoint_deg: float = math.nan  # where its servos' setpoints are, at that speed (estimated)


@dataclass(frozen=True)
class _Weak:
    servos: tuple[int, ...] | None  # None: the whole segment
    reason: str


@dataclass(frozen=True)
class _Short:
    """A servo short of its press: not weak, but below ``WEAK_SUSPECT_RATIO`` of it."""

    servo_id: int
    load_ma: float
    should_ma: float


def _median_of_others(values: Mapping[int, float], servo_id: int) -> float:
    """The median of a segment's servos' values without ``servo_id``'s: its siblings'."""
    return statistics.median(v for other, v in values.items() if other != servo_id)


def _medians(
    samples: Sequence[Mapping[int, float] | None], ids: Sequence[int]
) -> dict[int, float] | None:
    """Per servo the median over the samples that have values (None: none has)."""
    known = [m for m in samples if m is not None]
    if not known:
        return None
    return {sid: statistics.median(m[sid] for m in known) for sid in ids}


def _steady(now_ma: float, before_ma: float) -> bool:
    return abs(now_ma - before_ma) <= max(CURRENT_STEADY_MA, CURRENT_STEADY_FRACTION * before_ma)


class HealthMonitor:
    """Judges every servo and segment from the evidence the runtime feeds it."""

    def __init__(
        self,
        servo_map: ServoMap,
        settings: HealthConfig,
        max_angle_deg: float,
        *,
        profile: Profile | None = None,
    ) -> None:
        """``profile``: as :meth:`use_profile` (nothing here is judged by the onboard model)."""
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
        self._heat_reads: list[tuple[int, _Heat]] = []  # this cycle's overheat confirmations
        #: Misses not counted against a servo because the host was late (since the start).
        self.host_late_misses = 0
        #: Runs of misses a confirming read disproved (the servo answered it), since the start.
        self.misses_disproved = 0
        self._uncounted_by_servo: dict[int, list[int]] = {}  # servo -> [host-late, disproved]
        #: Each servo's temperature limit (C), once read (the schedule reads it when needed).
        self.temperature_limit_c: dict[int, float] = {}
        self.cycle = 0
        self.step = 0
        self.now_s = 0.0
        self.profile: Profile | None = None
        self._deepest_deg: dict[int, float] = {}
        self._robot_deepest_deg: float | None = None
        self.use_profile(profile)

    def use_profile(self, profile: Profile | None) -> None:
        """Judge by ``profile`` from now on (None, or one without a press calibration: by the
        siblings only)."""
        if profile is not None and not profile.press_calibrated:
            profile = None
        self.profile = profile
        self._deepest_deg = {}
        if profile is not None:
            for sid in self.servo_map.all_ids:
                curve = profile.servo(sid).press_curve
                if curve:
                    self._deepest_deg[sid] = curve[-1][0]
        depths = list(self._deepest_deg.values())
        self._robot_deepest_deg = statistics.median(depths) if depths else None

    # ------------------------------------------------------------------------- queries

    def failed(self, segment: int) -> bool:
        return segment in self.failures

    def health(self, segment: int) -> tuple[str, str | None]:
        failure = self.failures.get(segment)
        if failure is not None:
            return "failed", failure.reason
        reason = self._segment[segment].suspect_reason
        return ("suspect", reason) if reason else ("ok", None)

    def fighting(self) -> dict[int, dict[str, object]]:
        """Per segment whose servos fight each other (see the module docstring): the servos,
        what each draws standing in free air and what it should (mA)."""
        return {
            k: dict(ev.fighting)
            for k, ev in enumerate(self._segment)
            if ev.fighting is not None and k not in self.failures
        }

    def contact_deg(self, segment: int) -> float | None:
        """Where the segment last gripped the wall (measured), or None."""
        value = self._segment[segment].contact_deg
        return None if math.isnan(value) else value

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

    def overheat_due(self, servo_id: int, flags: int) -> bool:
        """Should a reply of ``servo_id`` with ``flags`` be confirmed at once by a read of its
        torque and temperature? Yes for the overheat flag (TEMPERATURE_ERROR), unless its
        segment has failed or a confirmation in the last ``OVERHEAT_RECONFIRM_CYCLES`` cycles
        found it cool with its torque on."""
        if not flags & ReplyFlag.TEMPERATURE_ERROR:
            return False
        if self._segment_of[servo_id] in self.failures:
            return False
        heat = self._servo[servo_id].heat
        return heat is None or self.cycle - heat.cycle >= OVERHEAT_RECONFIRM_CYCLES

    def observe_temperature(
        self,
        servo_id: int,
        temperature_c: float,
        torque_enable: float | None,
        limit_c: float | None = None,
    ) -> None:
        """What the confirming read of an overheat flag found: the temperature (C), the
        ``torque_enable`` register (0: off; None: not read) and the servo's temperature limit
        (C; None: not known). Judged with the cycle's reads."""
        if limit_c is not None and math.isfinite(limit_c):
            self.temperature_limit_c[servo_id] = float(limit_c)
        limit = self.temperature_limit_c.get(servo_id)
        torque_on = None if torque_enable is None else int(torque_enable) != 0
        self._heat_reads.append((servo_id, _Heat(float(temperature_c), torque_on, limit, -1)))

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
        self._heat_reads.clear()

    def bus_restored(self) -> None:
        """The bus is back after a loss: forget this cycle's reads and the press evidence of the
        step the loss interrupted (the robot starts a fresh step when it walks on)."""
        self.discard_cycle()
        for ev in self._servo.values():
            ev.last_current_ma = math.nan
        for seg_ev in self._segment:
            seg_ev.samples.clear()
            seg_ev.unpressed_now = False
            seg_ev.setpoint_deg = math.nan  # the take-over set every goal to where it stood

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

    # ------------------------------------------------------------------------- the cycle

    def end_cycle(
        self,
        segments: Sequence[Segment],
        goals_deg: Sequence[float] | None,
        pressing: Sequence[bool],
        now_s: float,
        grip_targets: Sequence[bool] | None = None,
    ) -> list[Failure]:
        """Judge after a cycle's reads; returns the failures found this cycle.

        ``goals_deg``: the goals sent this cycle (None: torque off, nothing commanded);
        ``pressing``: per segment, whether a step presses it on the wall now (gripped);
        ``grip_targets``: per segment, whether the step under way is to press it (None: no step
        under way)."""
        reads, self._reads = self._reads, []
        for servo_id, outcome, flags, host_late in reads:
            self._apply_read(servo_id, outcome, flags, host_late)
        disproved, self._disproved = self._disproved, []
        for servo_id in disproved:
            self.misses_disproved += 1
            self._uncounted_by_servo.setdefault(servo_id, [0, 0])[1] += 1
        self.cycle += 1
        heat_reads, self._heat_reads = self._heat_reads, []
        for servo_id, heat in heat_reads:
            self._servo[servo_id].heat = _Heat(
                heat.temperature_c, heat.torque_on, heat.limit_c, self.cycle
            )
        self.now_s = now_s
        s = self.settings
        free_air = self._free_air_references()
        found: list[Failure] = []
        for k, segment in enumerate(segments):
            if k in self.failures:
                continue
            suspect: list[str] = []
            failure = self._replies(k, segment, suspect)
            if failure is not None:
                found.append(failure)
                continue
            seg_ev = self._segment[k]
            goal = goals_deg[k] if goals_deg is not None else math.nan
            angle = segment.angle_deg
            fresh = all(r.ok and not math.isnan(r.current_ma) for r in segment.servos)
            # the first cycle judged (after a take-over: the goal is where the servos stood)
            first = math.isnan(seg_ev.last_goal_deg) and math.isnan(seg_ev.last_deg)
            goal_steady = first or abs(goal - seg_ev.last_goal_deg) < GOAL_STEADY_DEG
            angle_steady = first or abs(angle - seg_ev.last_deg) < ANGLE_STEADY_DEG
            if first:
                seg_ev.goal_still = SETTLE_CYCLES
            else:
                seg_ev.goal_still = seg_ev.goal_still + 1 if goal_steady else 0
            held = goal - angle > GRIP_LAG_DEG
            arrived = self._track_setpoint(seg_ev, angle, now_s)
            # pressing: the executor's phase says so from the cycle after the grip is felt; a
            # segment the step presses that grips now presses now
            presses = pressing[k] or bool(
                grip_targets is not None and grip_targets[k] and segment.gripping
            )
            if fresh and goal_steady and angle_steady:
                if not segment.gripping and abs(angle - goal) < FREE_AIR_LAG_DEG:
                    for r in segment.servos:
                        self._servo[r.servo_id].free_air_ma.append(r.current_ma)
                steady = arrived or all(
                    _steady(r.current_ma, self._servo[r.servo_id].last_current_ma)
                    for r in segment.servos
                )
                if presses and held and steady and seg_ev.goal_still >= SETTLE_CYCLES:
                    seg_ev.samples.append(self._press_sample(segment, goal - angle))
            if segment.gripping and held:
                seg_ev.contact_deg, seg_ev.contact_step = angle, self.step
            fight = self._fighting(k, segment, free_air)
            if fight is not None:
                suspect.append(fight)
            if seg_ev.short_note is not None:
                suspect.append(seg_ev.short_note)
            stuck = self._stuck(k, segment, goals_deg)
            seg_ev.last_deg = angle
            seg_ev.last_goal_deg = goal
            seg_ev.last_s = now_s
            for r in segment.servos:
                self._servo[r.servo_id].last_current_ma = r.current_ma if r.ok else math.nan
            if stuck is not None:
                found.append(stuck)
                continue
            if grip_targets is not None and grip_targets[k]:
                unpressed = self._unpressed(k, segment)
                if unpressed is not None:
                    found.append(unpressed)
                    continue
            if seg_ev.samples and presses:
                weak = self._weak(k)
                if weak is not None and seg_ev.weak_steps + 1 >= s.step_evidence:
                    found.append(self._fail_weak(k, weak))
                    continue
            if suspect:
                seg_ev.suspect_reason = "; ".join(suspect)
                seg_ev.clean_cycles = 0
            elif seg_ev.suspect_reason is not None:
                seg_ev.clean_cycles += 1
                if seg_ev.clean_cycles >= s.window_cycles:
                    seg_ev.suspect_reason = None
        return found

    @staticmethod
    def _track_setpoint(seg_ev: _SegmentEvidence, angle_deg: float, now_s: float) -> bool:
        """Follow where the segment's servos' setpoints are: toward the goal in force since the
        last cycle, at the fastest speed the segment was seen to move (a servo's setpoint slews
        at its speed limit; the segment never moves faster than its setpoints, so the estimate
        arrives late, never early). True when the setpoints have reached the goal by now: the
        currents read now are those of the goal, not of a slew."""
        dt = now_s - seg_ev.last_s
        goal = seg_ev.last_goal_deg  # the goal that acted until these readings
        if dt > 0 and not math.isnan(angle_deg) and not math.isnan(seg_ev.last_deg):
            speed = abs(angle_deg - seg_ev.last_deg) / dt
            seg_ev.speed_deg_per_s = max(seg_ev.speed_deg_per_s, speed)
        if math.isnan(goal) or math.isnan(seg_ev.setpoint_deg) or not dt > 0:
            seg_ev.setpoint_deg = angle_deg  # not known: no further than the angle
            return False
        step = seg_ev.speed_deg_per_s * dt
        seg_ev.setpoint_deg += min(max(goal - seg_ev.setpoint_deg, -step), step)
        return abs(goal - seg_ev.setpoint_deg) < GOAL_STEADY_DEG

    def _replies(self, k: int, segment: Segment, suspect: list[str]) -> Failure | None:
        """The verdicts of the replies and their flags (a failure, or suspect reasons)."""
        s = self.settings
        for servo in segment.servos:
            sid = servo.servo_id
            ev = self._servo[sid]
            misses = sum(ev.window)
            if (
                ev.missed_in_row >= s.dead_missed_cycles
                or ev.silent_in_row >= HOST_LATE_SILENT_FACTOR * s.dead_missed_cycles
            ):
                # the misses that counted; those with the host late only when they decided
                reason = f"servo {sid}: no reply for {ev.missed_in_row} cycles"
                if ev.missed_in_row < s.dead_missed_cycles:
                    late = ev.silent_in_row - ev.missed_in_row
                    reason = (
                        f"servo {sid}: no reply for {ev.silent_in_row} cycles "
                        f"({late} of them with the host late)"
                    )
                return self._fail(k, (sid,), "no_reply", reason)
            if len(ev.window) >= s.window_cycles // 2 and misses > (
                s.intermittent_fail_fraction * len(ev.window)
            ):
                return self._fail(
                    k,
                    (sid,),
                    "drops_replies",
                    f"servo {sid}: {misses} of its last {len(ev.window)} replies missing",
                )
            flags = ReplyFlag(ev.flags)
            if flags & ReplyFlag.TEMPERATURE_ERROR:
                verdict = self._overheat(sid, servo.temperature_c)
                if verdict is not None and verdict[0]:
                    return self._fail(k, (sid,), "overheated", verdict[1])
                if verdict is not None:
                    suspect.append(verdict[1])
            if misses:
                suspect.append(f"servo {sid}: {misses} replies missing lately")
            if flags & SUSPECT_FLAGS:
                names = "|".join(f.name or "?" for f in ReplyFlag if f & flags & SUSPECT_FLAGS)
                suspect.append(f"servo {sid}: status flags {names}")
        return None

    def _overheat(self, sid: int, last_c: float) -> tuple[bool, str] | None:
        """(failed?, reason) for a servo whose replies carry the overheat flag."""
        heat = self._servo[sid].heat
        if heat is None or self.cycle - heat.cycle >= OVERHEAT_RECONFIRM_CYCLES:
            return False, (
                f"servo {sid}: its replies say overheated, not confirmed yet "
                f"({last_c:.0f} C when last read)"
            )
        limit = heat.limit_c
        limit_text = "its limit unknown" if limit is None else f"its limit {limit:.0f} C"
        if heat.torque_on is False:
            return True, (
                f"servo {sid}: overheated, its torque is off ({heat.temperature_c:.0f} C, "
                f"{limit_text})"
            )
        if limit is not None and heat.temperature_c >= limit - TEMPERATURE_NEAR_C:
            return True, (f"servo {sid}: overheated, {heat.temperature_c:.0f} C at {limit_text}")
        return False, (
            f"servo {sid}: its replies say overheated, but it reads {heat.temperature_c:.0f} C "
            f"({limit_text}) with its torque "
            f"{'on' if heat.torque_on else 'unknown'} (the flag lags: watched)"
        )

    # ------------------------------------------------------------------------- free air

    def _free_air_ma(self, sid: int) -> float | None:
        samples = self._servo[sid].free_air_ma
        return statistics.median(samples) if samples else None

    def _idle_ma(self, sid: int) -> float:
        """What the servo draws unloaded: the profile's idle current, else its own free-air
        current (0 while neither is known)."""
        if self.profile is not None:
            idle = self.profile.servo(sid).idle_ma
            if idle is not None:
                return idle
        free = self._free_air_ma(sid)
        return 0.0 if free is None else free

    def _free_air_references(self) -> list[float | None]:
        """Per segment, what one of its servos should draw standing in free air without a
        profile: the median free-air current of the other segments' servos (None: unknown)."""
        values = {
            sid: v for sid in self.servo_map.all_ids if (v := self._free_air_ma(sid)) is not None
        }
        refs: list[float | None] = []
        for ids in self.servo_map.ids:
            others = [v for sid, v in values.items() if sid not in ids]
            refs.append(statistics.median(others) if len(others) >= len(ids) else None)
        return refs

    def _fighting(self, k: int, segment: Segment, refs: Sequence[float | None]) -> str | None:
        """Fighting servos of segment k (a suspect reason), and its grip sensor's excess."""
        seg_ev = self._segment[k]
        ids = [r.servo_id for r in segment.servos]
        drawn: dict[int, float] = {}
        should: dict[int, float] = {}
        for sid in ids:
            free = self._free_air_ma(sid)
            if free is None:
                continue
            ref: float | None = refs[k]
            if self.profile is not None:
                ref = self.profile.servo(sid).idle_ma
            if ref is None:
                continue
            drawn[sid], should[sid] = free, ref
        excess = sum(drawn[sid] - should[sid] for sid in drawn) / len(drawn) if drawn else 0.0
        segment.grip.excess_ma = max(excess, 0.0)
        enough = [sid for sid in drawn if len(self._servo[sid].free_air_ma) >= FIGHT_MIN_SAMPLES]
        fighting = [sid for sid in enough if drawn[sid] - should[sid] >= FIGHT_MIN_MA]
        if not fighting:
            seg_ev.fighting = None
            return None
        seg_ev.fighting = {
            "servos": fighting,
            "free_air_ma": [round(drawn[sid]) for sid in fighting],
            "expected_ma": [round(should[sid]) for sid in fighting],
            "by": "profile" if self.profile is not None else "other segments",
        }
        where = "the profile measured" if self.profile is not None else "the other segments' draw"
        return (
            f"servos {', '.join(map(str, fighting))} draw "
            f"{', '.join(f'{drawn[sid]:.0f}' for sid in fighting)} mA standing still in free air "
            f"where {where} {', '.join(f'{should[sid]:.0f}' for sid in fighting)} mA "
            "(fighting each other? check their offsets and signs: wormctl calibrate zero)"
        )

    # ------------------------------------------------------------------------- positions

    def _stuck(self, k: int, segment: Segment, goals_deg: Sequence[float] | None) -> Failure | None:
        s = self.settings
        fresh = [r for r in segment.servos if r.ok and not math.isnan(r.position_deg)]
        implied = {
            r.servo_id: self.servo_map.servo_angle_deg(r.servo_id, r.position_deg) for r in fresh
        }
        loads = {
            r.servo_id: r.current_ma - self._idle_ma(r.servo_id)
            for r in fresh
            if not math.isnan(r.current_ma)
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
                off = abs(angle - others)
                fight = self._fights(sid, loads) if off > s.stuck_deg / 2 else None
                ev.off_siblings = ev.off_siblings + 1 if off > s.stuck_deg else 0
                ev.fighting_off = ev.fighting_off + 1 if fight is not None else 0
                if (
                    ev.off_siblings >= s.stuck_cycles
                    or ev.fighting_off >= s.stuck_cycles
                    or (fight is not None and off > s.stuck_deg)
                ):
                    how = (
                        ""
                        if fight is None
                        else f", drawing {fight[0]:.0f} mA of load against its siblings' "
                        f"{fight[1]:.0f}"
                    )
                    return self._fail(
                        k,
                        (sid,),
                        "stuck",
                        f"servo {sid}: stuck at {angle:.0f} deg of segment angle while its "
                        f"segment is at {others:.0f} deg{how}",
                    )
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

    def _fights(self, sid: int, loads: Mapping[int, float]) -> tuple[float, float] | None:
        """(its load, its siblings' median) when servo ``sid`` draws ``STUCK_LOAD_RATIO`` times
        its siblings' load and ``STUCK_LOAD_MA`` more (with a profile, each load scaled by the
        servo's calibrated press slope against theirs: a servo whose current reads high is no
        fighter); None otherwise, or when not every servo's load is known."""
        if sid not in loads or len(loads) < len(self.servo_map.ids[self._segment_of[sid]]):
            return None
        scaled = dict(loads)
        if self.profile is not None:
            slopes = {i: self.profile.servo(i).press_ma_per_deg for i in loads}
            known = [v for v in slopes.values() if v]
            if len(known) == len(slopes):
                typical = statistics.median(known)
                scaled = {i: load * typical / (slopes[i] or typical) for i, load in loads.items()}
        mine, theirs = scaled[sid], max(_median_of_others(scaled, sid), 0.0)
        if mine >= STUCK_LOAD_RATIO * theirs and mine - theirs >= STUCK_LOAD_MA:
            return mine, theirs
        return None

    # ------------------------------------------------------------------------- presses

    def _wall_deg(self, k: int) -> float | None:
        """Where the other segments found the wall lately (measured contacts), or None."""
        fresh = [
            ev.contact_deg
            for j, ev in enumerate(self._segment)
            if j != k
            and not math.isnan(ev.contact_deg)
            and self.step - ev.contact_step <= CONTACT_FRESH_STEPS
        ]
        return statistics.median(fresh) if fresh else None

    def _unpressed(self, k: int, segment: Segment) -> Failure | None:
        """Segment k, which this step is to press, opened to the limit without load while the
        others find the wall well inside its reach (and, with a profile, it met the wall when
        calibrated): this step's evidence of a broken link, and the verdict when it completes
        ``step_evidence`` steps."""
        s = self.settings
        seg_ev = self._segment[k]
        if seg_ev.unpressed_now or segment.gripping or math.isnan(segment.angle_deg):
            return None
        if segment.angle_deg < self.max_angle_deg - AT_LIMIT_DEG:
            return None
        if segment.current_ma >= segment.grip.release_ma + segment.grip.excess_ma:
            return None
        wall = self._wall_deg(k)
        if wall is None or wall >= self.max_angle_deg - s.limit_margin_deg:
            return None  # no wall in reach here: no grip here, no fault
        if self.profile is not None and self.profile.contact_deg(k) is None:
            return None  # it found no wall when calibrated either: a wide place, maybe
        seg_ev.unpressed_now = True
        if seg_ev.unpressed_steps + 1 < s.step_evidence:
            return None
        return self._fail(
            k,
            self.servo_map.ids[k],
            "cannot_press",
            f"segment {k}: opened to {segment.angle_deg:.0f} deg without load while the wall is "
            f"at about {wall:.0f} deg (a broken link?)",
        )

    def _expected_ma(
        self, servo_ids: Sequence[int], depth_deg: float, *, clipped: bool
    ) -> dict[int, float] | None:
        """What each servo's calibrated curve says it draws above idle at ``depth_deg`` (beyond
        the curve its slope, up to the stall current: the profile's
        :meth:`~controller.robot.profile.Profile.expected_load_ma`); ``clipped``: at the depth
        clipped to the deepest press calibrated, where each servo's own measurement still
        holds (its scale against its siblings'). None without a profile, or a curve."""
        profile = self.profile
        if profile is None:
            return None
        values: dict[int, float] = {}
        for sid in servo_ids:
            deepest = self._deepest_deg.get(sid, self._robot_deepest_deg)
            if deepest is None:
                return None
            value = profile.expected_load_ma(sid, min(depth_deg, deepest) if clipped else depth_deg)
            if value is None:
                return None
            values[sid] = value
        return values

    def _press_sample(self, segment: Segment, depth_deg: float) -> _PressSample:
        loads = {r.servo_id: r.current_ma - self._idle_ma(r.servo_id) for r in segment.servos}
        return _PressSample(
            loads,
            self._expected_ma(list(loads), depth_deg, clipped=False),
            self._expected_ma(list(loads), depth_deg, clipped=True),
            depth_deg,
        )

    def _weak(self, k: int) -> _Weak | None:
        """The weakness this step's press samples of segment k show, if any."""
        return self._press_verdict(k)[0]

    def _press_verdict(self, k: int) -> tuple[_Weak | None, _Short | None]:
        """What this step's press samples of segment k show: a weakness, or (with a profile,
        short of that) the servo furthest short of its press, if any."""
        s = self.settings
        samples = self._segment[k].samples
        if not samples:
            return None, None
        ids = list(samples[0].loads_ma)
        load = {sid: statistics.median(p.loads_ma[sid] for p in samples) for sid in ids}
        expected = _medians([p.expected_ma for p in samples], ids)
        scale = _medians([p.scale_ma for p in samples], ids)
        depth = statistics.median(p.depth_deg for p in samples)
        if expected is not None:  # the whole segment against its calibrated curve
            measured, wanted = statistics.mean(load.values()), statistics.mean(expected.values())
            if (
                wanted >= s.press_min_load_ma
                and measured < s.weak_ratio * wanted
                and wanted - measured >= WEAK_MIN_DEFICIT_CALIBRATED_MA
            ):
                return _Weak(
                    None,
                    f"segment {k}: presses with {measured:.0f} mA of load where its calibration "
                    f"says {wanted:.0f} mA at {depth:.0f} deg past the wall (weak)",
                ), None
        if len(ids) < 3:
            return None, None
        if scale is not None and any(v < MIN_EXPECTED_MA for v in scale.values()):
            scale = None  # too light a press to tell a servo's scale by
        ratio = load if scale is None else {sid: load[sid] / scale[sid] for sid in ids}
        floor_ma = WEAK_MIN_DEFICIT_MA if scale is None else WEAK_MIN_DEFICIT_CALIBRATED_MA
        worst: tuple[float, int, float] | None = None
        short: _Short | None = None
        for sid in ids:
            theirs = _median_of_others(ratio, sid)
            should = theirs if scale is None else theirs * scale[sid]
            if self.profile is not None:  # no servo draws more than the stall current
                should = min(should, self.profile.stall_current_ma - self._idle_ma(sid))
            if should < s.press_min_load_ma:
                continue
            if load[sid] < s.weak_ratio * should and should - load[sid] >= floor_ma:
                share = load[sid] / should
                if worst is None or share < worst[0]:
                    worst = (share, sid, should)
            elif (
                scale is not None
                and load[sid] < WEAK_SUSPECT_RATIO * should
                and should - load[sid] >= WEAK_SUSPECT_MIN_DEFICIT_MA
                and (short is None or load[sid] / should < short.load_ma / short.should_ma)
            ):
                short = _Short(sid, load[sid], should)
        if worst is None:
            return None, short
        _, sid, should = worst
        return _Weak(
            (sid,),
            f"servo {sid}: presses with {load[sid]:.0f} mA of load where its siblings' press "
            f"says {should:.0f} mA (weak)",
        ), None

    def _fail_weak(self, k: int, weak: _Weak) -> Failure:
        servos = self.servo_map.ids[k] if weak.servos is None else weak.servos
        return self._fail(k, tuple(servos), "weak", weak.reason)

    def end_step(
        self,
        segments: Sequence[Segment],
        grip_targets: Sequence[bool],
        gripped: Sequence[bool],
    ) -> list[Failure]:
        """Judge the grips of the step that ended (what the step's evidence did not fail within
        it); ``gripped``: per segment, whether it ended the step pressing on the wall."""
        self.step += 1
        s = self.settings
        found: list[Failure] = []
        for k in range(len(segments)):
            seg_ev = self._segment[k]
            if k in self.failures:
                seg_ev.samples.clear()
                continue
            if grip_targets[k] and not gripped[k] and not seg_ev.unpressed_now:
                unpressed = self._unpressed(k, segments[k])  # if end_cycle was not told
                if unpressed is not None:
                    found.append(unpressed)
                    seg_ev.samples.clear()
                    continue
            if grip_targets[k] and not gripped[k] and seg_ev.unpressed_now:
                seg_ev.unpressed_steps += 1
            elif grip_targets[k]:
                seg_ev.unpressed_steps = 0
            seg_ev.unpressed_now = False
            if seg_ev.samples:
                weak, short = self._press_verdict(k)
                if weak is not None:
                    seg_ev.weak_steps += 1
                    if seg_ev.weak_steps >= s.step_evidence:
                        found.append(self._fail_weak(k, weak))
                else:
                    seg_ev.weak_steps = 0
                self._judge_short(seg_ev, short)
            seg_ev.samples.clear()
        return found

    @staticmethod
    def _judge_short(seg_ev: _SegmentEvidence, short: _Short | None) -> None:
        """Count a pressing step's shortfall; the suspect reason once it has lasted."""
        if short is None:
            seg_ev.short_steps, seg_ev.short_note = 0, None
            return
        seg_ev.short_steps += 1
        if seg_ev.short_steps >= WEAK_SUSPECT_STEPS:
            seg_ev.short_note = (
                f"servo {short.servo_id}: presses with {short.load_ma:.0f} mA of load where its "
                f"siblings' press says {short.should_ma:.0f} mA, {seg_ev.short_steps} pressing "
                "steps in a row (short of torque? `wormctl commission`, then `wormctl selftest`)"
            )

    def _fail(self, k: int, servos: tuple[int, ...], kind: str, reason: str) -> Failure:
        failure = Failure(k, tuple(servos), kind, reason, self.cycle, self.step, self.now_s)
        self.failures[k] = failure
        return failure
