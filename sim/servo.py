"""One simulated Futaba RS601CR command-type servo: its memory map, its packets, its physics.

A :class:`SimServo` answers :class:`~wormcore.protocol.CommandPacket` s exactly as
``PROTOCOL.md`` describes (requests decoded by the project's codec, replies framed exactly as its
``ReplyPacket.encode``, which the tests check byte for byte) and carries the physical state the
replies report: a setpoint that slews toward the goal at the speed limit, the present position
the mechanism allows (set by :class:`sim.robot.SimRobot`, or equal to the setpoint for a free
servo), the load torque of the position error, current, temperature and supply voltage.

Positions here are register degrees of a servo with ``reverse = 0`` ("mechanical" degrees); the
reverse flag only flips the sign between the registers and the mechanism.

Figures the datasheet does not give are collected in :class:`SimAssumptions`, the one place for
them; every one of them is a guess, to be replaced by a measurement on real hardware. Behaviour
assumed where the manuals are silent: at power-on and after a reboot the goal register holds the
present position (enabling torque does not jump; ``power_on_goal="zero"``: it holds 0, so
enabling torque moves the shaft toward 0, as on a servo whose goal was never preset); with
torque off the electronics still draw the idle current; a flash write keeps the servo deaf for
``flash_write_s``; the bad-packet flag (0x02) is reported in the first reply after the bad
packet, then cleared; a new ID takes effect at once (the flash write and the reboot go to the new
ID), a new baud-rate code at the next power-on or reboot.

A servo listens at the baud of the ROM code it last powered on with (``listen_baud``; the wire,
:class:`sim.robot.SimRobot`, checks it against the host's line). How one real servo's current
differs from the model (gain, offset, own idle current) comes from a
:class:`sim.world.ServoWorld`.
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass
from typing import Final

from sim.world import PowerOnGoal, ServoWorld
from wormcore.params import ServoSpec
from wormcore.protocol import (
    ACK_BYTE,
    BAUD_RATE_CODES,
    BROADCAST_ID,
    MAX_SERVO_ID,
    MEMORY_SIZE,
    MIN_SERVO_ID,
    RAM_START,
    REGISTER,
    REGISTERS,
    REPLY_BLOCKS,
    REPLY_HEADER,
    CommandFlag,
    CommandPacket,
    ReplyFlag,
    ReplySelect,
    TorqueMode,
    checksum,
)

#: Model number reported at 0x00. The RS301CR's value, used as a stand-in: the RS601CR's is
#: unconfirmed (PROTOCOL.md, "Unconfirmed").
MODEL_NUMBER: Final = 0x3010
#: Firmware version reported at 0x02 (a stand-in value).
FIRMWARE_VERSION: Final = 0x12
#: Factory angle limits, register degrees: the paper quotes a 240 deg movable range. As in
#: PROTOCOL.md, clockwise is positive, so the CW limit is the positive one.
CW_ANGLE_LIMIT_DEG: Final = 120.0
CCW_ANGLE_LIMIT_DEG: Final = -120.0
#: Temperature limit (0x0E, read only): above it the servo switches its torque off.
TEMPERATURE_LIMIT_C: Final = 80
#: Factory baud-rate code (0x07 = 115200) and return delay code (0 = 100 us).
BAUD_RATE_CODE: Final = 0x07
RETURN_DELAY_CODE: Final = 0x00
#: Factory compliance margins (0.1 deg), slopes and punch: stored and reported, not modelled
#: (the position loop's stiffness is ServoSpec.stiffness_nm_per_deg). RS30x-style stand-ins.
COMPLIANCE_MARGIN: Final = 0x02
COMPLIANCE_SLOPE: Final = 0x08
PUNCH: Final = 0x0008


@dataclass(frozen=True)
class SimAssumptions:
    """Everything the servo model needs that no datasheet gives: all guesses, kept in one place.

    Thermal model, first order: ``dT/dt = (ambient + R_th P - T) / tau_th`` with the electrical
    power ``P = supply_voltage x current`` (plus any injected extra heat). With the defaults a
    stalled servo (about 1.9 A, 18 W) settles toward 98 C, heats by about 20 C in its first minute
    and reaches the 80 C limit after about four minutes; idle it sits 2 C above ambient.
    """

    ambient_c: float = 25.0
    thermal_resistance_c_per_w: float = 4.0
    thermal_time_constant_s: float = 180.0
    alarm_margin_c: float = 5.0
    """The temperature alarm (reply flag 0x20) is on from ``limit - alarm_margin``."""
    release_margin_c: float = 10.0
    """After a thermal cut-out, torque can be re-enabled only below ``limit - release_margin``."""
    brake_torque_fraction: float = 0.2
    """Torque cap in BRAKE mode as a fraction of the normal cap (weak, back-drivable hold)."""
    supply_resistance_ohm: float = 0.1
    """Internal resistance of the supply and harness: the voltage sags by R x total current."""
    flash_write_s: float = 1.0
    """Time a flash write keeps the servo busy (PROTOCOL.md: about 1 s); it ignores packets."""

    def __post_init__(self) -> None:
        for name in ("thermal_resistance_c_per_w", "thermal_time_constant_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.brake_torque_fraction <= 1.0:
            raise ValueError(
                f"brake_torque_fraction must be in 0..1, got {self.brake_torque_fraction}"
            )


_ADDR = {r.name: r.address for r in REGISTERS}
_GOAL = _ADDR["goal_position"]
_GOAL_TIME = _ADDR["goal_time"]
_MAX_TORQUE = _ADDR["max_torque"]
_TORQUE_ENABLE = _ADDR["torque_enable"]
_SERVO_ID = _ADDR["servo_id"]
_BAUD_CODE = _ADDR["baud_rate_code"]
_REVERSE = _ADDR["reverse"]
_RETURN_DELAY = _ADDR["return_delay_code"]
_CW_LIMIT = _ADDR["cw_angle_limit"]
_CCW_LIMIT = _ADDR["ccw_angle_limit"]
_PRESENT = _ADDR["present_position"]
_PRESENT_END = REGISTER["present_voltage"].end
_SPECIAL_ADDRESS = 0xFF
_SPECIAL_FLAGS = int(CommandFlag.WRITE_FLASH | CommandFlag.REBOOT | CommandFlag.FACTORY_RESET)
#: Reply select (Flags low nibble) -> (address, length) of the fixed blocks.
_BLOCK_SPANS: dict[int, tuple[int, int]] = {int(k): v for k, v in REPLY_BLOCKS.items()}
_ACK = bytes((ACK_BYTE,))
_TEMPERATURE_ERROR = int(ReplyFlag.TEMPERATURE_ERROR)
_TEMPERATURE_ALARM = int(ReplyFlag.TEMPERATURE_ALARM)
_BAD_PACKET = int(ReplyFlag.BAD_PACKET)
_PRESENT_LAYOUT = struct.Struct("<hHhHHH")  # position, time, speed, current, temperature, volts
_INT16 = 32767
_UINT16 = 0xFFFF

#: True for every address a host may write (the read-only registers are protected).
_WRITABLE: tuple[bool, ...] = tuple(
    not any(r.address <= a < r.end and not r.writable for r in REGISTERS)
    for a in range(MEMORY_SIZE)
)
#: Address ranges [start, end) that contain read-only bytes.
_READ_ONLY_SPANS: tuple[tuple[int, int], ...] = tuple(
    (r.address, r.end) for r in REGISTERS if not r.writable
)


def _touches_read_only(address: int, end: int) -> bool:
    key = (address, end)
    hit = _READ_ONLY_CACHE.get(key)
    if hit is None:
        hit = _READ_ONLY_CACHE[key] = any(address < hi and lo < end for lo, hi in _READ_ONLY_SPANS)
    return hit


_READ_ONLY_CACHE: dict[tuple[int, int], bool] = {}


def factory_memory(servo_id: int = 1) -> bytearray:
    """The 128-byte memory map of a servo fresh from the factory (RAM at its power-on values)."""
    memory = bytearray(MEMORY_SIZE)
    values: dict[str, float] = {
        "model_number": MODEL_NUMBER,
        "firmware_version": FIRMWARE_VERSION,
        "servo_id": servo_id,
        "reverse": 0,
        "baud_rate_code": BAUD_RATE_CODE,
        "return_delay_code": RETURN_DELAY_CODE,
        "cw_angle_limit": CW_ANGLE_LIMIT_DEG,
        "ccw_angle_limit": CCW_ANGLE_LIMIT_DEG,
        "temperature_limit": TEMPERATURE_LIMIT_C,
        "cw_compliance_margin": COMPLIANCE_MARGIN,
        "ccw_compliance_margin": COMPLIANCE_MARGIN,
        "cw_compliance_slope": COMPLIANCE_SLOPE,
        "ccw_compliance_slope": COMPLIANCE_SLOPE,
        "punch": PUNCH,
        "max_torque": 100,
        "torque_enable": int(TorqueMode.OFF),
    }
    for name, value in values.items():
        reg = REGISTER[name]
        memory[reg.address : reg.end] = reg.encode(value)
    return memory


def encode_reply(servo_id: int, flags: int, address: int, data: bytes | bytearray) -> bytes:
    """``ReplyPacket(servo_id, flags, address, data).encode()`` without its argument checks.

    The servo's own fields are valid by construction, and this runs for every reply; the test
    suite checks it against the codec byte for byte.
    """
    body = bytes((servo_id, flags, address, len(data), 1)) + data
    return REPLY_HEADER + body + bytes((checksum(body),))


def _clamp(value: int, low: int, high: int) -> int:
    return low if value < low else high if value > high else value


class SimServo:
    """One RS601CR: memory map, packet handling and physical state.

    Physical state (public, read by the robot and by tests; written by the robot):

    - ``setpoint_deg``: where the position loop wants to be; slews toward the goal at the speed
      limit (or at ``|goal - start| / goal_time`` when a goal time is set), frozen in BRAKE,
      follows the present position when torque is off.
    - ``position_deg``: where the output shaft is (what the mechanism allows).
    - ``torque_nm``: signed load torque ``clamp(stiffness (setpoint - position), +-cap)``.
    - ``current_ma``, ``temperature_c``, ``voltage_v``, ``speed_deg_per_s``.

    Fault modifiers (set by the robot from its active faults): ``dead``, ``stuck``,
    ``broken_link``, ``weak_factor``, ``noise_sigma_ma``, ``extra_heat_w`` act here (a dead
    servo ignores every packet); ``reply_drop_fraction`` and ``reply_delay_s`` are applied by the
    wire (:class:`sim.robot.SimRobot`), which also counts ``replies_sent`` and
    ``replies_dropped``.
    """

    __slots__ = (
        "_alpha",
        "_alpha_dt",
        "_ambient_c",
        "_c_per_ma",
        "_cap",
        "_driving_idle_ma",
        "_extra_c",
        "_extra_heat_w",
        "_flash",
        "_goal_deg",
        "_goal_raw_limits",
        "_goal_set_at_s",
        "_idle_ma",
        "_ma_per_nm",
        "_move_rate",
        "_moving_extra_ma",
        "_rng",
        "_speed_limit",
        "_stiffness",
        "_temperature_limit_c",
        "_weak_factor",
        "_zero_goal",
        "assumptions",
        "bad_packet",
        "broken_link",
        "busy_until_s",
        "current_ma",
        "dead",
        "direction",
        "listen_baud",
        "max_torque_pct",
        "memory",
        "moved",
        "noise_sigma_ma",
        "packets_received",
        "position_deg",
        "replies_dropped",
        "replies_sent",
        "reply_delay_s",
        "reply_drop_fraction",
        "servo_id",
        "setpoint_deg",
        "spec",
        "speed_deg_per_s",
        "stuck",
        "temperature_c",
        "thermal_error",
        "torque_mode",
        "torque_nm",
        "voltage_v",
    )

    def __init__(
        self,
        servo_id: int = 1,
        spec: ServoSpec | None = None,
        *,
        assumptions: SimAssumptions | None = None,
        position_deg: float = 0.0,
        rng: random.Random | None = None,
        world: ServoWorld | None = None,
        power_on_goal: PowerOnGoal = "present",
        baud_code: int = BAUD_RATE_CODE,
    ) -> None:
        if not MIN_SERVO_ID <= servo_id <= MAX_SERVO_ID:
            raise ValueError(f"servo ID must be {MIN_SERVO_ID}..{MAX_SERVO_ID}, got {servo_id}")
        if baud_code not in BAUD_RATE_CODES:
            raise ValueError(f"baud_code must be one of {sorted(BAUD_RATE_CODES)}, got {baud_code}")
        if power_on_goal not in ("present", "zero"):
            raise ValueError(f"power_on_goal must be 'present' or 'zero', got {power_on_goal!r}")
        self.spec = spec if spec is not None else ServoSpec()
        self.assumptions = assumptions if assumptions is not None else SimAssumptions()
        own = world if world is not None else ServoWorld()
        self._rng = rng if rng is not None else random.Random(servo_id)
        self.memory = factory_memory(servo_id)
        self.memory[_BAUD_CODE] = baud_code
        self._flash = bytes(self.memory[:RAM_START])
        self.listen_baud = BAUD_RATE_CODES[baud_code]
        self._zero_goal = power_on_goal == "zero"
        self.servo_id = servo_id
        self.direction = 1
        self._goal_raw_limits = (round(CCW_ANGLE_LIMIT_DEG * 10), round(CW_ANGLE_LIMIT_DEG * 10))
        self._temperature_limit_c = TEMPERATURE_LIMIT_C
        self._cap = 0.0
        self._weak_factor = 1.0
        self._alpha_dt = 0.0
        self._alpha = 0.0
        spec = self.spec
        a = self.assumptions
        self._stiffness = spec.stiffness_nm_per_deg
        self._speed_limit = spec.speed_deg_per_s
        # the world's differences as plain floats (settle runs every tick for every servo)
        gain = own.current_gain
        self._idle_ma = spec.idle_current_ma if own.idle_current_ma is None else own.idle_current_ma
        self._moving_extra_ma = (spec.moving_current_ma - spec.idle_current_ma) * gain
        self._ma_per_nm = spec.ma_per_nm * gain
        self._driving_idle_ma = self._idle_ma + own.current_offset_ma
        self._c_per_ma = a.thermal_resistance_c_per_w * spec.supply_voltage_v * 0.001
        self._ambient_c = a.ambient_c
        self._extra_heat_w = 0.0
        self._extra_c = 0.0
        # Physical state.
        self.position_deg = float(position_deg)
        self.setpoint_deg = self.position_deg
        self.speed_deg_per_s = 0.0
        self.torque_nm = 0.0
        self.current_ma = self._idle_ma
        self.temperature_c = self.assumptions.ambient_c
        self.voltage_v = self.spec.supply_voltage_v
        self.moved = False
        # Status flags.
        self.bad_packet = False
        self.thermal_error = False
        self.busy_until_s = -math.inf
        # Fault modifiers.
        self.dead = False
        self.stuck = False
        self.broken_link = False
        self.noise_sigma_ma = 0.0
        self.reply_drop_fraction = 0.0
        self.reply_delay_s = 0.0
        # Counters.
        self.packets_received = 0
        self.replies_sent = 0
        self.replies_dropped = 0
        self._power_on(0.0)

    # ----------------------------------------------------------------------------------------
    # Registers

    def _power_on(self, now_s: float) -> None:
        """RAM to its power-on values: torque off, goal = where the shaft is (no jump on enable;
        with ``power_on_goal="zero"``: 0); the baud it listens at from the ROM."""
        fresh = factory_memory(self.servo_id)
        self.memory[RAM_START:] = fresh[RAM_START:]
        self._sync_rom()
        # the baud it listens at until the next power-on (an unknown code: none at all)
        self.listen_baud = BAUD_RATE_CODES.get(self.memory[_BAUD_CODE], 0)
        self.torque_mode = TorqueMode.OFF
        self.max_torque_pct = 100
        self._refresh_cap()
        self.thermal_error = False
        self.bad_packet = False
        raw = 0 if self._zero_goal else round(self.position_deg * self.direction * 10)
        goal = self._clamp_goal(raw)
        self.memory[_GOAL : _GOAL + 2] = goal.to_bytes(2, "little", signed=True)
        self._goal_deg = goal * 0.1 * self.direction
        self._goal_set_at_s = now_s
        self._move_rate = self.spec.speed_deg_per_s

    def power_on(self, now_s: float) -> None:
        """Power comes (back): the ROM from flash, RAM to its power-on values (as a reboot)."""
        self.memory[:RAM_START] = self._flash
        self.busy_until_s = -math.inf
        self._power_on(now_s)

    def power_off(self) -> None:
        """Power goes: the torque with it (the shaft is limp until power and torque return)."""
        self.torque_mode = TorqueMode.OFF
        self.memory[_TORQUE_ENABLE] = TorqueMode.OFF
        self._refresh_cap()

    def _sync_rom(self) -> None:
        memory = self.memory
        self.servo_id = memory[_SERVO_ID]
        self.direction = -1 if memory[_REVERSE] else 1
        cw = int.from_bytes(memory[_CW_LIMIT : _CW_LIMIT + 2], "little", signed=True)
        ccw = int.from_bytes(memory[_CCW_LIMIT : _CCW_LIMIT + 2], "little", signed=True)
        self._goal_raw_limits = (min(cw, ccw), max(cw, ccw))
        self._temperature_limit_c = int.from_bytes(memory[0x0E:0x10], "little")

    def _clamp_goal(self, raw: int) -> int:
        low, high = self._goal_raw_limits
        return low if raw < low else high if raw > high else raw

    @property
    def goal_deg(self) -> float:
        """The goal in mechanical degrees (after clamping to the angle limits)."""
        return self._goal_deg

    @property
    def return_delay_code(self) -> int:
        return self.memory[_RETURN_DELAY]

    @property
    def temperature_limit_c(self) -> int:
        return self._temperature_limit_c

    @property
    def weak_factor(self) -> float:
        """Fault modifier: the torque cap is multiplied by this (1 = healthy)."""
        return self._weak_factor

    @weak_factor.setter
    def weak_factor(self, factor: float) -> None:
        self._weak_factor = float(factor)
        self._refresh_cap()

    @property
    def extra_heat_w(self) -> float:
        """Fault modifier: heat added to the thermal model (0 = healthy)."""
        return self._extra_heat_w

    @extra_heat_w.setter
    def extra_heat_w(self, power_w: float) -> None:
        self._extra_heat_w = float(power_w)
        self._extra_c = self.assumptions.thermal_resistance_c_per_w * self._extra_heat_w

    def _refresh_cap(self) -> None:
        if self.torque_mode == TorqueMode.OFF:
            self._cap = 0.0
            return
        cap = self.spec.max_torque_nm * self.max_torque_pct * 0.01 * self._weak_factor
        if self.torque_mode == TorqueMode.BRAKE:
            cap *= self.assumptions.brake_torque_fraction
        self._cap = cap

    def register(self, name: str) -> float:
        """A register's current value in its unit (present values as last refreshed)."""
        reg = REGISTER[name]
        return reg.decode(bytes(self.memory[reg.address : reg.end]))

    def write(self, address: int, data: bytes, now_s: float = 0.0) -> bool:
        """Write ``data`` at ``address`` as a host would; False (nothing written) if out of range.

        Read-only bytes are left alone, the goal is clamped to the angle limits, an invalid ID,
        torque mode or percentage is refused (the register keeps its old value).
        """
        end = address + len(data)
        if address < 0 or end > MEMORY_SIZE or not data:
            return False
        memory = self.memory
        if address >= _GOAL and end <= _GOAL_TIME + 2:  # the control loop's write: goals only
            memory[address:end] = data
            self._new_goal(now_s)
            return True
        old_id = memory[_SERVO_ID]
        old_mode = memory[_TORQUE_ENABLE]
        old_torque = memory[_MAX_TORQUE]
        if _touches_read_only(address, end):
            for i, byte in enumerate(data):
                if _WRITABLE[address + i]:
                    memory[address + i] = byte
        else:
            memory[address:end] = data
        rom_touched = address < RAM_START
        if rom_touched:
            if address <= _SERVO_ID < end and not MIN_SERVO_ID <= memory[_SERVO_ID] <= MAX_SERVO_ID:
                memory[_SERVO_ID] = old_id
            self._sync_rom()
        touches_goal = address < _GOAL_TIME + 2 and end > _GOAL
        if touches_goal or rom_touched:
            self._clamp_goal_register()
        if address <= _MAX_TORQUE < end:
            if memory[_MAX_TORQUE] > 100:
                memory[_MAX_TORQUE] = old_torque
            self.max_torque_pct = memory[_MAX_TORQUE]
            self._refresh_cap()
        if address <= _TORQUE_ENABLE < end:
            self._set_torque_mode(memory[_TORQUE_ENABLE], old_mode)
        if touches_goal or (address <= _TORQUE_ENABLE < end and old_mode == TorqueMode.OFF):
            self._start_move(now_s)
        return True

    def _new_goal(self, now_s: float) -> None:
        self._clamp_goal_register()
        self._start_move(now_s)

    def _clamp_goal_register(self) -> None:
        memory = self.memory
        raw = int.from_bytes(memory[_GOAL : _GOAL + 2], "little", signed=True)
        goal = self._clamp_goal(raw)
        if goal != raw:
            memory[_GOAL : _GOAL + 2] = goal.to_bytes(2, "little", signed=True)
        self._goal_deg = goal * 0.1 * self.direction

    def _set_torque_mode(self, value: int, old: int) -> None:
        if value not in (TorqueMode.OFF, TorqueMode.ON, TorqueMode.BRAKE):
            self.memory[_TORQUE_ENABLE] = old
            return
        if value != TorqueMode.OFF and self.thermal_error:
            limit = self.temperature_limit_c
            if self.temperature_c < limit - self.assumptions.release_margin_c:
                self.thermal_error = False
            else:
                self.memory[_TORQUE_ENABLE] = TorqueMode.OFF
                value = TorqueMode.OFF
        self.torque_mode = TorqueMode(value)
        self._refresh_cap()

    def _start_move(self, now_s: float) -> None:
        self._goal_set_at_s = now_s
        memory = self.memory
        limit = self._speed_limit
        if memory[_GOAL_TIME] or memory[_GOAL_TIME + 1]:
            goal_time_s = (memory[_GOAL_TIME] | memory[_GOAL_TIME + 1] << 8) * 0.01
            distance = abs(self._goal_deg - self.setpoint_deg)
            self._move_rate = min(limit, distance / goal_time_s) if distance > 0.0 else limit
        else:
            self._move_rate = limit

    def status_flags(self) -> int:
        """The reply Flags byte as of now (0x80 cut-out, 0x20 alarm, 0x02 bad packet seen)."""
        flags = _TEMPERATURE_ERROR if self.thermal_error else 0
        if self.temperature_c >= self._temperature_limit_c - self.assumptions.alarm_margin_c:
            flags |= _TEMPERATURE_ALARM
        if self.bad_packet:
            flags |= _BAD_PACKET
        return flags

    def refresh_present(self, now_s: float) -> None:
        """Write the physical state into the present registers (0x2A..0x35)."""
        current = self.current_ma
        if self.noise_sigma_ma > 0.0:
            current += self._rng.gauss(0.0, self.noise_sigma_ma)
        direction = self.direction
        _PRESENT_LAYOUT.pack_into(
            self.memory,
            _PRESENT,
            _clamp(round(self.position_deg * direction * 10.0), -_INT16, _INT16),
            _clamp(round((now_s - self._goal_set_at_s) * 100.0), 0, _UINT16),
            _clamp(round(self.speed_deg_per_s * direction), -_INT16, _INT16),
            _clamp(round(current), 0, _UINT16),
            _clamp(round(self.temperature_c), 0, _UINT16),
            _clamp(round(self.voltage_v * 100.0), 0, _UINT16),
        )

    # ----------------------------------------------------------------------------------------
    # Packets

    def handle_record(self, address: int, data: bytes, now_s: float = 0.0) -> None:
        """This servo's record of a long packet: a write, never answered."""
        if self.dead or now_s < self.busy_until_s:
            return
        self.packets_received += 1
        if not self.write(address, data, now_s):
            self.bad_packet = True

    def note_bad_packet(self) -> None:
        """A packet with this servo's ID failed its checksum: report it in the next reply."""
        if not self.dead:
            self.bad_packet = True

    def handle(self, packet: CommandPacket, now_s: float = 0.0) -> bytes:
        """Act on a short packet meant for this servo (or broadcast); return the reply bytes.

        Broadcasts are acted on and never answered. A dead or busy (flash-writing) servo ignores
        everything. A malformed request (special command not at Adr FF, a range outside the map)
        only sets the bad-packet flag.
        """
        if self.dead or now_s < self.busy_until_s:
            return b""
        self.packets_received += 1
        flags = packet.flags
        special = flags & _SPECIAL_FLAGS
        if special:
            if packet.address != _SPECIAL_ADDRESS or packet.count != 0 or packet.length != 0:
                self.bad_packet = True
                return b""
            if special & CommandFlag.FACTORY_RESET:
                self.memory[:RAM_START] = factory_memory(1)[:RAM_START]
                self._flash = bytes(self.memory[:RAM_START])
                self._power_on(now_s)
                return b""
            if special & CommandFlag.REBOOT:
                self.memory[:RAM_START] = self._flash
                self._power_on(now_s)
                return b""
            self._flash = bytes(self.memory[:RAM_START])
            self.busy_until_s = now_s + self.assumptions.flash_write_s
        elif (
            packet.count == 1
            and packet.length > 0
            and not self.write(packet.address, packet.data, now_s)
        ):
            self.bad_packet = True
            return b""
        if packet.servo_id == BROADCAST_ID:
            return b""
        select = flags & 0x0F
        if select == ReplySelect.ACK:
            return _ACK
        if select == ReplySelect.ADDRESS:
            address, length = packet.address, packet.length
        else:
            span = _BLOCK_SPANS.get(select)  # the same table as protocol.reply_range
            if span is None:  # NONE, or a reserved value: no reply
                return b""
            address, length = span
        end = address + length
        if length == 0 or end > MEMORY_SIZE:
            self.bad_packet = True
            return b""
        if address < _PRESENT_END and end > _PRESENT:
            self.refresh_present(now_s)
        reply = encode_reply(self.servo_id, self.status_flags(), address, self.memory[address:end])
        self.bad_packet = False
        return reply

    # ----------------------------------------------------------------------------------------
    # Physics

    @property
    def driving(self) -> bool:
        """True when the servo pushes its joint: torque on or brake, alive, link intact."""
        return self.torque_mode != TorqueMode.OFF and not self.dead and not self.broken_link

    def torque_cap_nm(self) -> float:
        """Largest torque the servo can exert now (0 when off or dead)."""
        return 0.0 if self.dead else self._cap

    def slew(self, dt_s: float) -> bool:
        """Move the setpoint toward the goal for ``dt_s`` (torque ON only); True if it moved."""
        if self.torque_mode != TorqueMode.ON or self.dead:
            return False
        delta = self._goal_deg - self.setpoint_deg
        if delta == 0.0:
            return False
        step = self._move_rate * dt_s
        if abs(delta) <= step:
            self.setpoint_deg = self._goal_deg
        else:
            self.setpoint_deg += step if delta > 0.0 else -step
        return True

    def load_torque_nm(self, position_deg: float) -> float:
        """Signed torque the position loop would exert with the shaft at ``position_deg``."""
        cap = self._cap
        if cap <= 0.0 or self.broken_link or self.dead:
            return 0.0
        tau = self.spec.stiffness_nm_per_deg * (self.setpoint_deg - position_deg)
        return cap if tau > cap else -cap if tau < -cap else tau

    def settle(self, position_deg: float, dt_s: float, supply_v: float) -> bool:
        """The shaft is at ``position_deg`` after ``dt_s``: update torque, current, heat.

        Returns True if the thermal cut-out switched the torque off just now.
        """
        if dt_s > 0.0:
            self.speed_deg_per_s = (position_deg - self.position_deg) / dt_s
        self.position_deg = position_deg
        self.voltage_v = supply_v
        if self.dead:
            self.setpoint_deg = position_deg
            self.torque_nm = 0.0
            self.current_ma = 0.0
        else:
            cap = self._cap
            if self.torque_mode is TorqueMode.OFF:  # limp: the setpoint follows the shaft
                self.setpoint_deg = position_deg
                tau = 0.0
                base = self._idle_ma
            elif self.broken_link or cap <= 0.0:
                tau = 0.0
                base = self._idle_ma
            else:  # driving: servos fighting each other draw the world's offset too
                tau = self._stiffness * (self.setpoint_deg - position_deg)
                tau = cap if tau > cap else -cap if tau < -cap else tau
                base = self._driving_idle_ma
            self.torque_nm = tau
            current = base + (tau if tau >= 0.0 else -tau) * self._ma_per_nm
            self.current_ma = current + self._moving_extra_ma if self.moved else current
        return self.heat(dt_s)

    def steady_temperature_c(self) -> float:
        """Where the temperature goes at the present current."""
        return self._ambient_c + self._c_per_ma * self.current_ma + self._extra_c

    def heat(self, dt_s: float) -> bool:
        """Integrate the thermal model exactly over ``dt_s`` at the present current.

        At the temperature limit the cut-out latches (flag 0x80) and switches the torque off;
        returns True if that switched a running servo off just now.
        """
        if dt_s <= 0.0:
            return False
        if dt_s != self._alpha_dt:
            self._alpha_dt = dt_s
            self._alpha = 1.0 - math.exp(-dt_s / self.assumptions.thermal_time_constant_s)
        temperature = self.temperature_c
        target = self._ambient_c + self._c_per_ma * self.current_ma + self._extra_c
        temperature += (target - temperature) * self._alpha
        self.temperature_c = temperature
        if temperature < self._temperature_limit_c:
            return False
        self.thermal_error = True
        if self.torque_mode is TorqueMode.OFF:
            return False
        self.torque_mode = TorqueMode.OFF
        self.memory[_TORQUE_ENABLE] = TorqueMode.OFF
        self._refresh_cap()
        return True

    def time_to_cutout_s(self) -> float:
        """Time until the thermal cut-out at the present current (inf if it never comes)."""
        if self.thermal_error or self.torque_mode == TorqueMode.OFF:
            return math.inf
        target = self.steady_temperature_c()
        limit = self.temperature_limit_c
        if target <= limit:
            return math.inf
        if self.temperature_c >= limit:
            return 0.0
        return self.assumptions.thermal_time_constant_s * math.log(
            (target - self.temperature_c) / (target - limit)
        )

    def step(self, dt_s: float) -> None:
        """A free servo with nothing attached: slew, and the shaft follows the setpoint."""
        self.moved = self.slew(dt_s)
        position = self.position_deg
        if self.torque_mode != TorqueMode.OFF and not self.dead and not self.stuck:
            position = self.setpoint_deg
        self.settle(position, dt_s, self.spec.supply_voltage_v)
