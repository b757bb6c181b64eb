"""The simulated robot behind the wire: n segments x 4 servos, the body in its channel, the line.

:class:`SimRobot` takes the host's bytes (``handle``), frames them with the project's codec,
lets each addressed :class:`~sim.servo.SimServo` act and answer, applies the line faults, and
returns the bytes the line carries back. Before every packet it integrates the physics up to the
clock's time (``advance_to``) in fixed ticks, so the same packets at the same clock times always
give the same bytes.

Per tick, each servo's setpoint slews toward its goal; each segment's FREE angle is the mean of the
angles its driving servos imply (``implied = 2 sign (setpoint - offset)``; a stuck servo implies
its locked position; a segment no servo drives is limp and rests where it is); the body moves
quasi-statically (the model of :mod:`wormcore.kinematics`: actual angle ``min(free, contact)``,
friction weights ``mu F`` for pressing segments, the tail moves by minus the weighted median);
and each servo's shaft goes where the mechanism lets it (``sign theta / 2 + offset``), so a servo
whose setpoint is beyond the wall loads up and draws current up to stall.

The body is a :class:`wormcore.kinematics.Body` (the kinematic model on plain floats, cheap
enough for sub-steps every tick, ``tick_s``: 5 ms by default). Each tick is cut into sub-steps of
at most ``substep_deg`` of free-angle change; per sub-step the robot gives
:meth:`~wormcore.kinematics.Body.advance` every segment's free angle and the summed torque with
which its driving servos press it on the wall (each one's compliant position loop against the
contact angle, saturating at its own torque cap, so a weak servo grips less). A limp segment is
first relaxed (:meth:`~wormcore.kinematics.Body.relax`: it rests where it is) and passed as limp;
a segment with a broken link is passed as unwalled.

Modelling choices beyond ``DESIGN.md``:

- A dead servo ignores every packet, draws no current and does not drive its joint; its shaft
  is dragged along by the mechanism (back-driven), unreadable anyway.
- A segment with a broken link (any of its servos) cannot press: it is not stopped by the wall
  (the body shifts sideways instead) and has only the casters' drag; the broken servo turns
  freely to its setpoint.
- Slow replies are held back: ``handle`` returns only bytes whose time has come on the clock;
  the rest come out of a later ``handle`` or ``poll``. Transports that model time themselves use
  ``process``, which gives every chunk with its delay.

The world (:class:`sim.world.World`; by default today's simulator) may differ from the onboard
model: its servo physics replace ``params.servo`` and its course ``params.course`` (``params``
is then the world's); each servo's current gain, offset and idle current act in
:class:`~sim.servo.SimServo`, its zero offset here (in the mechanism: the shaft reads
``sign theta / 2 + offset + zero_offset``); the line's latency, echo, power and baud here. A servo
hears a packet only when the servos have power and the line's baud (:attr:`SimRobot.line_baud`,
which the transport sets) is the one it listens at; in a world without ``servo_baud`` (today's
simulator) every servo hears at any line baud until the first servo powers on with another baud
code than it had (a baud change: from then on each hears only its own baud). Servos with the
same ID all act on a packet, and when two or more answer, their replies collide on the line
(:func:`collide`): the host reads the garbled bytes, not two clean packets. A missing servo
(``world.servo_ids``: null) never hears anything; an extra one (``world.extra_servo_ids``)
answers as any servo but drives nothing.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import random
import threading
from collections.abc import Sequence
from dataclasses import dataclass

from sim.clock import Clock, ManualClock, MonotonicClock
from sim.faults import Fault, FaultKind, check_targets
from sim.servo import BAUD_RATE_CODE, SimAssumptions, SimServo
from sim.world import World, check_world
from wormcore.errors import ConfigError
from wormcore.kinematics import Body
from wormcore.layout import (
    DEFAULT_CALIBRATION,
    SERVO_SLOTS,
    SERVOS_PER_SEGMENT,
    JointCalibration,
    default_servo_ids,
)
from wormcore.params import RobotParams
from wormcore.protocol import (
    BAUD_RATE_CODES,
    BITS_PER_BYTE,
    BROADCAST_ID,
    MAX_SERVO_ID,
    MIN_SERVO_ID,
    REGISTER,
    CommandFlag,
    CommandPacket,
    FrameError,
    Framer,
    LongPacket,
    ReplyPacket,
    TorqueMode,
    return_delay_s,
)


@dataclass(frozen=True)
class ServoState:
    """Ground truth about one servo (a snapshot)."""

    servo_id: int
    segment: int
    slot: str
    position_deg: float
    setpoint_deg: float
    goal_deg: float
    torque_mode: TorqueMode
    torque_nm: float
    current_ma: float
    temperature_c: float
    voltage_v: float
    flags: int
    packets_received: int
    replies_sent: int
    replies_dropped: int


#: Requests up to this size are remembered by their bytes (see SimRobot._frame).
_CACHED_PACKET_BYTES = 32
#: In lockstep the clock advances at each long write of goal positions alone: a control cycle's
#: start (other long writes, torque on or off, or the goals and goal times a safe torque-on presets
#: to the present positions, come between cycles and take no time of their own).
_GOAL_ADDRESS = REGISTER["goal_position"].address
_GOAL_RECORD_LENGTH = 1 + REGISTER["goal_position"].size  # the servo ID and the goal
#: A stuck servo shows (``faults_showing``) once its goal is this far from where it sticks.
STUCK_AWAY_DEG = 1.0
_DECODE_CACHE_SIZE = 4096
_OFF = TorqueMode.OFF
_SPECIAL_FLAGS = int(CommandFlag.WRITE_FLASH | CommandFlag.REBOOT | CommandFlag.FACTORY_RESET)
_BAUD_CODE_OF = {baud: code for code, baud in BAUD_RATE_CODES.items()}


def _uart_bits(data: bytes) -> list[int]:
    """The line levels of ``data`` sent 8N1: per byte a start bit (0), 8 data bits LSB first,
    a stop bit (1)."""
    bits: list[int] = []
    for byte in data:
        bits.append(0)
        bits.extend((byte >> k) & 1 for k in range(8))
        bits.append(1)
    return bits


def collide(replies: Sequence[tuple[bytes, int]]) -> bytes:
    """What a host's UART reads when several servos drive the line at once.

    ``replies`` are (bytes, start in bit times after the first one). The line is the AND of
    every driver's level (idle high: a driver sending 0 wins); the receiver finds each start bit,
    samples eight data bits, and reads a byte whose stop bit is low (a framing error) as 0x00, as
    Linux does with neither IGNPAR nor PARMRK set, then waits for the line to go high. Two
    servos never start within the same bit: their return delays and clocks differ, so even equal
    replies garble each other.
    """
    length = max(start + BITS_PER_BYTE * len(data) for data, start in replies)
    line = [1] * length
    for data, start in replies:
        for i, bit in enumerate(_uart_bits(data), start):
            if not bit:
                line[i] = 0
    out = bytearray()
    i = 0
    while i < length:
        if line[i]:
            i += 1
            continue
        value = 0
        for k in range(8):
            j = i + 1 + k
            if j >= length or line[j]:
                value |= 1 << k
        stop = i + 9
        i += BITS_PER_BYTE
        if stop < length and not line[stop]:
            out.append(0)  # framing error
            while i < length and not line[i]:
                i += 1
        else:
            out.append(value)
    return bytes(out)


class SimRobot:
    """n segments x 4 simulated servos on one RS485 line, with the body in its channel.

    ``servo_ids[k]`` are segment k's servos in slot order (near A, near C, far A, far C); the
    default is 4k+1..4k+4. ``tick_s`` is the physics step; ``wire_time`` makes replies arrive
    after their modelled wire time (``pending_reply_time``) at ``baud``; ``echo`` returns the
    host's own bytes first, like a one-wire adapter. ``seed`` seeds every random fault effect.
    ``calibration`` maps segment angles to the servos of every segment (default: the sim's own,
    :data:`DEFAULT_CALIBRATION`). Fault times (``Fault.at_s``) count from the robot's creation;
    a fault with a ``duration_s`` clears itself that long after it took effect, on this clock.
    ``lockstep_s``: the clock is a :class:`ManualClock` that every long write of goal positions
    alone (the host's goal write, which starts each control cycle) advances by that period; other
    long writes (torque on or off, goals with goal times) do not. So the robot's time is the
    host's cycle count times its period, however fast either side runs: the clock a daemon in
    lockstep mode shares with it.

    ``world`` (:class:`sim.world.World`, default: today's simulator) is how the world differs
    from ``params``, the onboard model (see the module docstring). ``baud`` and ``echo`` are the
    line as configured; the world's ``echo`` (when given) is the adapter's own
    (:attr:`adapter_echo`), and :attr:`line_baud` the speed the host's port runs at now (the
    transport sets it; the wire time follows it).

    Thread-safe: ``handle``, ``process``, ``poll``, ``advance_to``, ``inject``, ``clear`` and the
    snapshots take the robot's lock, so a transport thread and a test can share one robot.
    """

    def __init__(
        self,
        params: RobotParams | None = None,
        *,
        servo_ids: list[list[int]] | None = None,
        clock: Clock | None = None,
        seed: int = 0,
        tick_s: float = 0.005,
        wire_time: bool = False,
        baud: int = 115200,
        echo: bool = False,
        calibration: Sequence[JointCalibration] = DEFAULT_CALIBRATION,
        assumptions: SimAssumptions | None = None,
        lockstep_s: float | None = None,
        world: World | None = None,
    ) -> None:
        self.world = world if world is not None else World()
        given = params if params is not None else RobotParams()
        w = self.world
        if w.servo is not None or w.course is not None:
            given = dataclasses.replace(
                given,
                servo=given.servo if w.servo is None else w.servo,
                course=given.course if w.course is None else w.course,
            )
        self.params = given
        n = self.params.n_segments
        ids = servo_ids if servo_ids is not None else default_servo_ids(n)
        self._check_ids(ids, n)
        try:
            check_world(w, n, {sid for segment in ids for sid in segment})
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        if not (tick_s > 0.0 and math.isfinite(tick_s)):
            raise ValueError(f"tick_s must be finite and > 0, got {tick_s}")
        if baud <= 0:
            raise ValueError(f"baud must be > 0, got {baud}")
        if len(calibration) != SERVOS_PER_SEGMENT:
            raise ValueError(
                f"calibration needs {SERVOS_PER_SEGMENT} joints, got {len(calibration)}"
            )
        if lockstep_s is not None:
            if not (lockstep_s > 0.0 and math.isfinite(lockstep_s)):
                raise ValueError(f"lockstep_s must be finite and > 0, got {lockstep_s}")
            if clock is None:
                clock = ManualClock()
            if not isinstance(clock, ManualClock):
                raise ValueError("lockstep needs a ManualClock (or none: one is made)")
        self.lockstep_s = lockstep_s
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.seed = seed
        self.tick_s = float(tick_s)
        self.wire_time = bool(wire_time)
        self.baud = int(baud)
        self.echo = bool(echo)
        self.adapter_echo = self.echo if w.echo is None else w.echo
        self._line_baud = self.baud
        self._powered = w.powered
        self._latency_s = w.reply_latency_s
        self.calibration = tuple(calibration)
        self.assumptions = assumptions if assumptions is not None else SimAssumptions()
        self._lock = threading.Lock()
        self._noise_rng = random.Random(f"{seed}:noise")
        self._reply_rng = random.Random(f"{seed}:replies")
        self._line_rng = random.Random(f"{seed}:line")
        spec = self.params.servo
        self._body = Body(self.params)
        self._segments = tuple(
            tuple(range(k * SERVOS_PER_SEGMENT, (k + 1) * SERVOS_PER_SEGMENT)) for k in range(n)
        )
        # JointCalibration's sign and offset per servo index (plus the world's zero offset of
        # that servo): the tick loop below applies its formula inline (position = sign * theta /
        # 2 + offset), as the sub-steps are hot
        self._calibrations = tuple(self.calibration) * n
        configured = [sid for segment in ids for sid in segment]
        own = [w.servo_world(sid) for sid in configured]
        self._signs = tuple(c.sign for c in self._calibrations)
        self._offsets = tuple(
            c.offset_deg + o.zero_offset_deg for c, o in zip(self._calibrations, own, strict=True)
        )
        real: list[int | None] = list(configured)
        if w.servo_ids is not None:
            rows = w.servo_ids
            real = [
                rows[k][slot] if k < len(rows) and slot < len(rows[k]) else None
                for k in range(n)
                for slot in range(SERVOS_PER_SEGMENT)
            ]
        answering = [c if r is None else r for c, r in zip(configured, real, strict=True)]
        if w.servo_baud is not None:
            baud_code = _BAUD_CODE_OF[w.servo_baud]
        else:  # the line's: whatever the host's port runs at, until a baud change
            baud_code = _BAUD_CODE_OF.get(self.baud, BAUD_RATE_CODE)
        self._any_baud = w.servo_baud is None
        self.servos: tuple[SimServo, ...] = tuple(
            SimServo(
                answering[i],
                spec,
                assumptions=self.assumptions,
                position_deg=self._servo_position(
                    i, self._body.actual_deg[i // SERVOS_PER_SEGMENT]
                ),
                rng=self._noise_rng,
                world=own[i],
                power_on_goal=w.power_on_goal,
                baud_code=baud_code,
            )
            for i in range(len(configured))
        )
        #: servo indices with no servo in their place on the line (world.servo_ids: null)
        self.missing: frozenset[int] = frozenset(i for i, sid in enumerate(real) if sid is None)
        #: servos on the line that belong to no segment (world.extra_servo_ids)
        self.extra_servos: tuple[SimServo, ...] = tuple(
            SimServo(
                sid,
                spec,
                assumptions=self.assumptions,
                rng=self._noise_rng,
                power_on_goal=w.power_on_goal,
                baud_code=baud_code,
            )
            for sid in w.extra_servo_ids
        )
        self._line_servos = (
            tuple(s for i, s in enumerate(self.servos) if i not in self.missing) + self.extra_servos
        )
        self._by_id: dict[int, list[SimServo]] = {}
        self._hearing: tuple[SimServo, ...] = ()
        self._hearing_by_id: dict[int, list[SimServo]] = {}
        self._index_ids()
        self._framer = Framer("command")
        self._decoded: dict[bytes, CommandPacket] = {}
        self._byte_s = BITS_PER_BYTE / self._line_baud
        self._t0 = self.clock.now()
        self._ticks = 0
        self._next_tick_at = self._t0  # clock time from which advance_to has work to do
        self._at_rest = False
        self._supply_v = (
            spec.supply_voltage_v
            - self.assumptions.supply_resistance_ohm
            * 0.001
            * sum(s.current_ma for s in self.servos)
        )
        for servo in self.servos:
            servo.voltage_v = self._supply_v
        # the fault timeline: (fault, servo indices) waiting for their at_s, sorted by it, and
        # (fault, servo indices, robot time it clears itself at: inf for good) in effect
        self._pending: list[tuple[Fault, tuple[int, ...]]] = []
        self._active: list[tuple[Fault, tuple[int, ...], float]] = []
        self._next_clear_s = math.inf
        self._line_corrupt_p = 0.0
        self._line_drop_p = 0.0
        self._held: list[tuple[float, int, bytes]] = []
        self._held_seq = 0
        self.frame_errors = 0

    @staticmethod
    def _check_ids(ids: Sequence[Sequence[int]], n: int) -> None:
        if len(ids) != n:
            raise ValueError(f"servo_ids has {len(ids)} segments, the robot has {n}")
        seen: set[int] = set()
        for k, segment in enumerate(ids):
            if len(segment) != SERVOS_PER_SEGMENT:
                raise ValueError(
                    f"servo_ids[{k}] has {len(segment)} IDs, a segment has {SERVOS_PER_SEGMENT}"
                )
            for sid in segment:
                if not MIN_SERVO_ID <= sid <= MAX_SERVO_ID:
                    raise ValueError(
                        f"servo_ids[{k}]: ID {sid} is outside {MIN_SERVO_ID}..{MAX_SERVO_ID}"
                    )
                if sid in seen:
                    raise ValueError(f"servo_ids[{k}]: ID {sid} is used twice")
                seen.add(sid)

    def _index_ids(self) -> None:
        """The servos on the line by ID, and those that hear a packet now (the wire's)."""
        self._by_id = {}
        for servo in self._line_servos:
            self._by_id.setdefault(servo.servo_id, []).append(servo)
        baud = self._line_baud
        any_baud = self._any_baud
        self._hearing = (
            tuple(s for s in self._line_servos if any_baud or s.listen_baud == baud)
            if self._powered
            else ()
        )
        self._hearing_by_id = {}
        for servo in self._hearing:
            self._hearing_by_id.setdefault(servo.servo_id, []).append(servo)

    def _servo_position(self, index: int, segment_angle_deg: float) -> float:
        return self._signs[index] * segment_angle_deg * 0.5 + self._offsets[index]

    # ----------------------------------------------------------------------------------------
    # The line as the host's side sets it

    @property
    def line_baud(self) -> int:
        """The baud the host's port runs at (the transport sets it; at first ``baud``). A servo
        answers only at the baud it listens at; the wire time follows it."""
        return self._line_baud

    @line_baud.setter
    def line_baud(self, baud: int) -> None:
        baud = int(baud)
        if baud <= 0:
            raise ValueError(f"line_baud must be > 0, got {baud}")
        with self._lock:
            if baud == self._line_baud:
                return
            self._line_baud = baud
            self._byte_s = BITS_PER_BYTE / baud
            self._index_ids()

    @property
    def powered(self) -> bool:
        """Whether the servos have power. Switching it on is a power-on of every servo (RAM to
        its power-on values, the ROM from flash); off, they go limp and hear nothing."""
        return self._powered

    @powered.setter
    def powered(self, on: bool) -> None:
        with self._lock:
            on = bool(on)
            if on == self._powered:
                return
            now = self._now_elapsed()
            self._advance_to(self.clock.now())
            for servo in (*self.servos, *self.extra_servos):
                if on:
                    baud = servo.listen_baud
                    servo.power_on(now)
                    self._any_baud = self._any_baud and servo.listen_baud == baud
                else:
                    servo.power_off()
            self._powered = on
            self._at_rest = False
            self._index_ids()

    # ----------------------------------------------------------------------------------------
    # Ground truth (read only)

    @property
    def n_segments(self) -> int:
        return self.params.n_segments

    @property
    def elapsed_s(self) -> float:
        """Simulated time integrated so far (whole ticks since the robot was made)."""
        return self._ticks * self.tick_s

    @property
    def clock_s(self) -> float:
        """The clock's time since the robot was made: what ``Fault.at_s`` counts."""
        return self._now_elapsed()

    @property
    def true_position_mm(self) -> float:
        """World x of the tail end."""
        return self._body.tail_x_mm

    @property
    def segment_angles_deg(self) -> tuple[float, ...]:
        """Actual exterior angle of each segment (tail first)."""
        return self._body.actual_deg

    @property
    def free_angles_deg(self) -> tuple[float, ...]:
        """Angle each segment's servos command (what it would be without walls)."""
        return self._body.free_deg

    @property
    def servo_ids(self) -> list[list[int]]:
        """Present IDs per segment (a servo's ID can be rewritten through the protocol)."""
        return [[self.servos[i].servo_id for i in seg] for seg in self._segments]

    def servo(self, servo_id: int) -> SimServo:
        """The simulated servo answering to ``servo_id`` (for inspection; an extra servo too)."""
        found = self._by_id.get(servo_id)
        if not found:
            raise KeyError(f"no servo with ID {servo_id}")
        return found[0]

    def faults_showing(self) -> dict[str, list[int]]:
        """Servos whose fault shows on the line just now (what a host could see at best):
        ``cut_out``, over-temperature cut-out in force (torque off, the 0x80 flag);
        ``stuck_away``, stuck and commanded more than STUCK_AWAY_DEG away from where they
        stick (a stuck servo asked to stay looks like a healthy one). Only non-empty lists."""
        with self._lock:
            shown = {
                "cut_out": [s.servo_id for s in self.servos if s.thermal_error],
                "stuck_away": [
                    s.servo_id
                    for s in self.servos
                    if s.stuck and abs(s.goal_deg - s.position_deg) > STUCK_AWAY_DEG
                ],
            }
        return {name: ids for name, ids in shown.items() if ids}

    def servo_states(self) -> list[ServoState]:
        """A snapshot of every servo, segment by segment."""
        with self._lock:
            return [
                ServoState(
                    servo_id=s.servo_id,
                    segment=i // SERVOS_PER_SEGMENT,
                    slot=SERVO_SLOTS[i % SERVOS_PER_SEGMENT],
                    position_deg=s.position_deg,
                    setpoint_deg=s.setpoint_deg,
                    goal_deg=s.goal_deg,
                    torque_mode=s.torque_mode,
                    torque_nm=s.torque_nm,
                    current_ma=s.current_ma,
                    temperature_c=s.temperature_c,
                    voltage_v=s.voltage_v,
                    flags=s.status_flags(),
                    packets_received=s.packets_received,
                    replies_sent=s.replies_sent,
                    replies_dropped=s.replies_dropped,
                )
                for i, s in enumerate(self.servos)
            ]

    # ----------------------------------------------------------------------------------------
    # Faults

    def inject(self, fault: Fault) -> float:
        """Add a fault: now, or when the simulated time reaches ``fault.at_s``.

        Returns the robot time (seconds since its creation) at which it takes effect; with a
        ``duration_s`` it clears itself that long after.
        """
        with self._lock:
            mechanism = {s.servo_id for i, s in enumerate(self.servos) if i not in self.missing}
            try:
                check_targets([fault], self.n_segments, mechanism, path="fault")
            except ConfigError as exc:
                raise ValueError(str(exc).removeprefix("fault[0].")) from None
            targets: tuple[int, ...] = ()
            if fault.servo is not None:
                wanted = self._by_id[fault.servo]
                targets = tuple(i for i, s in enumerate(self.servos) if s in wanted)
            elif fault.segment is not None:
                targets = self._segments[fault.segment]
            now = self._now_elapsed()
            if fault.at_s is None or fault.at_s <= now:
                self._start_fault(fault, targets, now)
                self._apply_faults()
                return now
            self._pending.append((fault, targets))
            self._pending.sort(key=lambda e: e[0].at_s or 0.0)
            return fault.at_s

    def clear(
        self, *, servo_id: int | None = None, segment: int | None = None, line: bool = False
    ) -> int:
        """Remove faults; returns how many. No argument: all of them (line faults too).

        ``servo_id``: every fault affecting that servo (its own and its segment's);
        ``segment``: that segment's and its servos'; ``line``: the line faults.
        """
        if servo_id is not None and segment is not None:
            raise ValueError("clear() takes servo_id or segment, not both")
        with self._lock:
            members: set[int] | None = None  # None: every servo fault
            if servo_id is not None:
                members = {i for i, s in enumerate(self.servos) if s.servo_id == servo_id}
                if not members:
                    raise ValueError(f"no servo with ID {servo_id}")
            elif segment is not None:
                if not 0 <= segment < self.n_segments:
                    raise ValueError(f"no segment {segment} (segments 0..{self.n_segments - 1})")
                members = set(self._segments[segment])
            everything = members is None and not line

            def doomed(
                entry: tuple[Fault, tuple[int, ...]] | tuple[Fault, tuple[int, ...], float],
            ) -> bool:
                fault, targets = entry[0], entry[1]
                if everything or (line and fault.is_line):
                    return True
                return members is not None and not members.isdisjoint(targets)

            before = len(self._active) + len(self._pending)
            self._active = [e for e in self._active if not doomed(e)]
            self._pending = [e for e in self._pending if not doomed(e)]
            self._next_clear_s = min((e[2] for e in self._active), default=math.inf)
            self._apply_faults()
            return before - len(self._active) - len(self._pending)

    def active_faults(self) -> list[Fault]:
        """Faults in effect now."""
        with self._lock:
            return [e[0] for e in self._active]

    def pending_faults(self) -> list[Fault]:
        """Faults that will start later."""
        with self._lock:
            return [f for f, _ in self._pending]

    def _now_elapsed(self) -> float:
        return self.clock.now() - self._t0

    def _start_fault(self, fault: Fault, targets: tuple[int, ...], onset_s: float) -> None:
        until = math.inf if fault.duration_s is None else onset_s + fault.duration_s
        self._active.append((fault, targets, until))
        self._next_clear_s = min(self._next_clear_s, until)

    def _next_fault_event_s(self) -> float:
        """Robot time of the timeline's next change: a fault starts or clears itself."""
        start = (self._pending[0][0].at_s or 0.0) if self._pending else math.inf
        return min(start, self._next_clear_s)

    def _update_faults(self, elapsed_s: float) -> None:
        """Start the pending faults that are due, clear the timed ones that have run out."""
        due = elapsed_s + 1e-12
        if self._next_fault_event_s() > due:
            return
        pending = self._pending
        while pending and (pending[0][0].at_s or 0.0) <= due:
            fault, targets = pending.pop(0)
            # from its nominal onset, whichever tick it was found at: the same on any machine
            self._start_fault(fault, targets, fault.at_s or 0.0)
        if self._next_clear_s <= due:
            self._active = [e for e in self._active if e[2] > due]
            self._next_clear_s = min((e[2] for e in self._active), default=math.inf)
        self._apply_faults()

    def _apply_faults(self) -> None:
        for servo in self.servos:
            servo.dead = servo.stuck = servo.broken_link = False
            servo.weak_factor = 1.0
            servo.noise_sigma_ma = servo.extra_heat_w = 0.0
            servo.reply_drop_fraction = servo.reply_delay_s = 0.0
        keep_corrupt = keep_drop = 1.0
        for fault, targets, _until in self._active:
            kind = fault.kind
            if kind is FaultKind.LINE_CORRUPT:
                keep_corrupt *= 1.0 - fault.probability
            elif kind is FaultKind.LINE_DROP:
                keep_drop *= 1.0 - fault.probability
            for i in targets:
                servo = self.servos[i]
                if kind is FaultKind.DEAD:
                    servo.dead = True
                elif kind is FaultKind.STUCK:
                    servo.stuck = True
                elif kind is FaultKind.BROKEN_LINK:
                    servo.broken_link = True
                elif kind is FaultKind.WEAK:
                    servo.weak_factor *= fault.factor
                elif kind is FaultKind.NOISY_CURRENT:
                    servo.noise_sigma_ma = math.hypot(servo.noise_sigma_ma, fault.sigma_ma)
                elif kind is FaultKind.INTERMITTENT:
                    kept = 1.0 - servo.reply_drop_fraction
                    servo.reply_drop_fraction = 1.0 - kept * (1.0 - fault.fraction)
                elif kind is FaultKind.SLOW:
                    servo.reply_delay_s += fault.delay_s
                elif kind is FaultKind.OVERHEATING:
                    servo.extra_heat_w += fault.heat_w
        self._line_corrupt_p = 1.0 - keep_corrupt
        self._line_drop_p = 1.0 - keep_drop
        self._at_rest = False

    # ----------------------------------------------------------------------------------------
    # Physics

    def straighten(self, angle_deg: float = 0.0) -> list[int]:
        """A person's hands hold the links: every segment no servo drives (torque off, or dead)
        is put at ``angle_deg`` (``wormctl calibrate zero`` asks for the links held straight).
        A driven segment cannot be moved by hand and stays. Returns the segments placed."""
        with self._lock:
            self._advance_to(self.clock.now())
            placed = []
            for k, members in enumerate(self._segments):
                driven = any(
                    not self.servos[i].dead and self.servos[i].torque_mode is not _OFF
                    for i in members
                )
                if not driven:
                    self._body.place(k, angle_deg)
                    placed.append(k)
            self._settle_servos(0.0)
            self._at_rest = False
            return placed

    def advance_to(self, t_s: float) -> None:
        """Integrate the physics up to clock time ``t_s`` (whole ticks; never backward)."""
        with self._lock:
            self._advance_to(t_s)

    def _advance_to(self, t_s: float) -> None:
        if t_s < self._next_tick_at and self._next_fault_event_s() > t_s - self._t0 + 1e-12:
            return
        elapsed = t_s - self._t0
        target = math.floor(elapsed / self.tick_s + 1e-9)
        tick = self.tick_s
        while self._ticks < target:
            stop = target
            event = self._next_fault_event_s()
            if event < math.inf:  # tick up to the fault timeline's next change, not past it
                stop = min(stop, max(self._ticks + 1, math.ceil(event / tick - 1e-9)))
            if self._at_rest and stop - self._ticks > 1:
                self._rest(stop - self._ticks)
            else:
                self._tick()
            self._update_faults(self._ticks * tick)
        self._update_faults(elapsed)
        self._next_tick_at = self._t0 + (self._ticks + 1) * tick - 1e-9 * tick

    def _rest(self, max_ticks: int) -> None:
        """Nothing moves: only temperatures change, exactly; stop before a thermal cut-out."""
        tick = self.tick_s
        first_cutout = min(s.time_to_cutout_s() for s in (*self.servos, *self.extra_servos))
        n = max_ticks
        if first_cutout < n * tick:
            n = math.floor(first_cutout / tick)
        if n < 1:
            self._tick()
            return
        dt = n * tick
        tripped = False
        for servo in self.servos:
            tripped = servo.heat(dt) or tripped
        for servo in self.extra_servos:
            tripped = servo.heat(dt) or tripped
        self._ticks += n
        if tripped:
            self._at_rest = False

    def _tick(self) -> None:
        dt = self.tick_s
        servos = self.servos
        previous = [s.setpoint_deg for s in servos]
        moved_any = False
        for s in servos:
            moved = s.slew(dt)
            s.moved = moved
            moved_any = moved_any or moved
        for s in self.extra_servos:  # on the line, in no segment: free servos
            s.step(dt)
            moved_any = moved_any or s.moved
        body = self._body
        angles_before = body.actual_deg
        free_before = body.free_deg
        supply_before = self._supply_v
        plans = [self._plan_segment(members, previous) for members in self._segments]
        change = max((abs(plan[1] - plan[0]) for plan in plans if plan is not None), default=0.0)
        substeps = max(1, math.ceil(change / self.params.substep_deg - 1e-9))
        moved_body = False
        for k in range(1, substeps + 1):
            frac = k / substeps
            moved_body = self._body_step(plans, frac) != 0.0 or moved_body
        tripped = self._settle_servos(dt)
        self._ticks += 1
        self._at_rest = (
            not moved_any
            and not moved_body
            and not tripped
            and body.actual_deg == angles_before
            and body.free_deg == free_before
            and self._supply_v == supply_before
        )

    def _plan_segment(
        self, members: tuple[int, ...], previous: Sequence[float]
    ) -> tuple[float, float, bool, list[tuple[float, float, float, float, float]]] | None:
        """A segment's free angle at the start and end of this tick, and who pushes it.

        Returns None for a limp segment (no servo drives it), else (phi at the start, phi at the
        end, has a broken link, pushers) with a pusher (sign, offset, cap, setpoint at the start,
        setpoint at the end) for each servo whose torque can press the segment on the wall.
        """
        servos = self.servos
        signs = self._signs
        offsets = self._offsets
        start = end = 0.0
        count = 0
        broken = False
        pushers: list[tuple[float, float, float, float, float]] = []
        for i in members:
            s = servos[i]
            if s.broken_link:
                broken = True
                continue
            if s.dead or s.torque_mode is _OFF:
                continue
            sign = signs[i]
            offset = offsets[i]
            count += 1
            if s.stuck:
                implied = 2.0 * sign * (s.position_deg - offset)
                start += implied
                end += implied
                continue
            before = previous[i]
            after = s.setpoint_deg
            start += 2.0 * sign * (before - offset)
            end += 2.0 * sign * (after - offset)
            pushers.append((sign, offset, s.torque_cap_nm(), before, after))
        if count == 0:
            return None
        return start / count, end / count, broken, pushers

    def _body_step(
        self,
        plans: Sequence[
            tuple[float, float, bool, list[tuple[float, float, float, float, float]]] | None
        ],
        frac: float,
    ) -> float:
        """One quasi-static sub-step, ``frac`` of the way through this tick."""
        body = self._body
        clip = body.clip
        stiffness = self.params.servo.stiffness_nm_per_deg
        contact = body.contact_deg
        free: list[float] = []
        limp: list[bool] = []
        unwalled: list[bool] = []
        torques: list[float] = []
        for j, plan in enumerate(plans):
            if plan is None:
                # Limp: nothing drives it, so it rests where it is (free = actual), unpressed.
                body.relax(j)
                free.append(body.actual_deg[j])
                limp.append(True)
                unwalled.append(any(self.servos[i].broken_link for i in self._segments[j]))
                torques.append(0.0)
                continue
            phi_start, phi_end, broken, pushers = plan
            phi = clip(phi_end if frac >= 1.0 else phi_start + (phi_end - phi_start) * frac)
            free.append(phi)
            limp.append(False)
            unwalled.append(broken)
            torque = 0.0
            wall = contact[j]
            if not broken and phi > wall:
                actual = clip(wall)
                for sign, offset, cap, before, after in pushers:
                    setpoint = after if frac >= 1.0 else before + (after - before) * frac
                    tau = stiffness * (setpoint - (sign * actual * 0.5 + offset))
                    tau = cap if tau > cap else -cap if tau < -cap else tau
                    torque += sign * tau
            torques.append(torque)
        return body.advance(free, limp=limp, pressing_torques_nm=torques, unwalled=unwalled)

    def _settle_servos(self, dt: float) -> bool:
        """Put every shaft where the mechanism lets it; True if a thermal cut-out tripped."""
        angles = self._body.actual_deg
        signs = self._signs
        offsets = self._offsets
        supply = self._supply_v
        total_ma = 0.0
        tripped = False
        for i, s in enumerate(self.servos):
            if s.stuck:
                position = s.position_deg
            elif s.broken_link:
                # Disconnected from the mechanism: turns freely where it is driven, else stays.
                driven = s.torque_mode != TorqueMode.OFF and not s.dead
                position = s.setpoint_deg if driven else s.position_deg
            else:
                position = signs[i] * angles[i // SERVOS_PER_SEGMENT] * 0.5 + offsets[i]
            tripped = s.settle(position, dt, supply) or tripped
            total_ma += s.current_ma
        for s in self.extra_servos:
            total_ma += s.current_ma
        self._supply_v = (
            self.params.servo.supply_voltage_v
            - self.assumptions.supply_resistance_ohm * total_ma * 0.001
        )
        return tripped

    # ----------------------------------------------------------------------------------------
    # The wire

    def pending_reply_time(
        self, reply_bytes: int, request_bytes: int, return_delay_code: int = 0
    ) -> float:
        """Seconds the line takes for a request and its reply (plus the return delay)."""
        wire = (request_bytes + reply_bytes) * self._byte_s
        return wire + return_delay_s(return_delay_code) if reply_bytes else wire

    def process(self, data: bytes) -> list[tuple[float, bytes]]:
        """Act on the host's bytes now; the line's answer as (delay after the write, bytes).

        The delay is the modelled wire time (with ``wire_time``: the whole write goes out first,
        then each reply after its return delay, back to back) plus any slow-reply fault.
        """
        with self._lock:
            return self._process(bytes(data))

    def _process(self, data: bytes) -> list[tuple[float, bytes]]:
        now = self.clock.now()
        self._advance_to(now)
        elapsed = now - self._t0
        out: list[tuple[float, bytes]] = []
        line_s = len(data) * self._byte_s if self.wire_time else 0.0
        if self.adapter_echo and data:
            out.append((line_s, data))
        by_id = self._hearing_by_id
        for item in self._frame(data):
            if isinstance(item, FrameError):
                self.frame_errors += 1
                if item.kind != "junk" and len(item.data) >= 3:
                    for servo in by_id.get(item.data[2], ()):
                        servo.note_bad_packet()
                continue
            if isinstance(item, LongPacket):
                if (
                    self.lockstep_s is not None
                    and isinstance(self.clock, ManualClock)
                    and item.address == _GOAL_ADDRESS
                    and item.length == _GOAL_RECORD_LENGTH
                ):
                    # a control cycle begins: the previous one's goals acted for one period
                    self.clock.advance(self.lockstep_s)
                    now = self.clock.now()
                    self._advance_to(now)
                    elapsed = now - self._t0
                address = item.address
                for servo_id, payload in item.records:
                    for servo in by_id.get(servo_id, ()):
                        if servo.memory[address : address + len(payload)] != payload:
                            self._at_rest = False  # rewriting the same goals changes nothing
                        servo.handle_record(address, payload, elapsed)
                continue
            if not isinstance(item, CommandPacket):
                continue
            targets = (
                self._hearing if item.servo_id == BROADCAST_ID else by_id.get(item.servo_id, ())
            )
            if item.flags & _SPECIAL_FLAGS or (
                item.count
                and item.data
                and any(
                    s.memory[item.address : item.address + len(item.data)] != item.data
                    for s in targets
                )
            ):
                self._at_rest = False
            first: SimServo | None = None  # the first servo to answer, and its reply
            first_reply = b""
            collided: list[tuple[SimServo, bytes]] | None = None  # all, when several answer
            for servo in targets:
                old_id = servo.servo_id
                old_baud = servo.listen_baud
                reply = servo.handle(item, elapsed)
                if servo.servo_id != old_id or servo.listen_baud != old_baud:
                    if servo.listen_baud != old_baud:
                        self._any_baud = False  # a baud change: each servo hears only its own
                    self._index_ids()
                if not reply:
                    continue
                if servo.reply_drop_fraction and (
                    self._reply_rng.random() < servo.reply_drop_fraction
                ):
                    servo.replies_dropped += 1
                    continue
                servo.replies_sent += 1
                if first is None:
                    first, first_reply = servo, reply
                elif collided is None:
                    collided = [(first, first_reply), (servo, reply)]
                else:
                    collided.append((servo, reply))
            if first is None:
                continue
            if collided is None:
                servo, reply, reply_delay_s = first, first_reply, first.reply_delay_s
            else:  # servos with the same ID: their replies garble each other on the line
                servo, reply, reply_delay_s = self._collision(collided)
            if self.wire_time:
                line_s += return_delay_s(servo.return_delay_code) + len(reply) * self._byte_s
                delay = line_s + reply_delay_s
            else:
                delay = reply_delay_s
            delay += self._latency_s
            if self._line_corrupt_p or self._line_drop_p:
                reply = self._line_faults(reply)
            if reply:
                out.append((delay, reply))
        return out

    def _collision(
        self, answers: Sequence[tuple[SimServo, bytes]]
    ) -> tuple[SimServo, bytes, float]:
        """The first servo to answer, the bytes the line carries, the latest slow-fault delay.

        Each servo starts after its own return delay, and a bit later than the one before it
        (their clocks differ), in whole bit times (see :func:`collide`)."""
        bit_s = self._byte_s / BITS_PER_BYTE
        delays = [return_delay_s(s.return_delay_code) for s, _ in answers]
        first = min(delays)
        starts = [round((d - first) / bit_s) + j for j, d in enumerate(delays)]
        garbled = collide(
            [(reply, start) for (_, reply), start in zip(answers, starts, strict=True)]
        )
        leader = answers[delays.index(first)][0]
        return leader, garbled, max(s.reply_delay_s for s, _ in answers)

    def _frame(
        self, data: bytes
    ) -> Sequence[CommandPacket | LongPacket | ReplyPacket | FrameError]:
        """The framer's packets in ``data``, remembering requests that come again and again.

        A control loop sends the same read requests every cycle. When the framer holds nothing
        and ``data`` is exactly one short packet, the framer's answer depends on ``data`` alone,
        so it is cached by the bytes.
        """
        framer = self._framer
        if not framer.pending:
            cached = self._decoded.get(data)
            if cached is not None:
                return (cached,)
        items = framer.feed(data)
        if (
            len(items) == 1
            and not framer.pending
            and isinstance(items[0], CommandPacket)
            and len(data) <= _CACHED_PACKET_BYTES
        ):
            if len(self._decoded) >= _DECODE_CACHE_SIZE:
                self._decoded.clear()
            self._decoded[data] = items[0]
        return items

    def _line_faults(self, data: bytes) -> bytes:
        rng = self._line_rng
        corrupt = self._line_corrupt_p
        drop = self._line_drop_p
        out = bytearray()
        for byte in data:
            if drop and rng.random() < drop:
                continue
            if corrupt and rng.random() < corrupt:
                out.append((byte + rng.randrange(1, 256)) & 0xFF)
            else:
                out.append(byte)
        return bytes(out)

    def handle(self, data: bytes) -> bytes:
        """Host bytes in; the bytes the line carries back by now (clock time) out, in order.

        Replies delayed by wire time or a slow fault are held and come out of a later
        ``handle`` or ``poll`` once the clock has reached them.
        """
        with self._lock:
            deliveries = self._process(bytes(data))
            if not self._held and all(delay <= 0.0 for delay, _ in deliveries):
                return b"".join(chunk for _, chunk in deliveries)
            now = self.clock.now()
            for delay, chunk in deliveries:
                self._held_seq += 1
                heapq.heappush(self._held, (now + max(delay, 0.0), self._held_seq, chunk))
            return self._release(now)

    def poll(self) -> bytes:
        """Held-back bytes whose time has come."""
        with self._lock:
            return self._release(self.clock.now())

    def next_delivery_s(self) -> float | None:
        """Clock time at which the next held-back bytes come out, or None."""
        with self._lock:
            return self._held[0][0] if self._held else None

    def _release(self, now: float) -> bytes:
        out = []
        held = self._held
        while held and held[0][0] <= now:
            out.append(heapq.heappop(held)[2])
        return b"".join(out)
