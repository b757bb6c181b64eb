"""A servo's registers by name: read one, write one (read back, flashed on request), set its ID.

Names are the memory map's (:data:`wormcore.protocol.REGISTER`): ``max_torque``, ``reverse``,
``cw_angle_limit``... Values are in the register's unit (degrees, percent, C). A write is always
read back: a servo that refuses a value (it keeps the old one) or a write that did not land is
an error, never a silent success. The ROM area (addresses 4..29) is the servo's settings; a
write there is in its memory at once but kept across a power-off only once it has been written
to flash (``flash=True``, wormctl's ``--flash``), and the result says which. A flash write keeps
the servo deaf for about a second (PROTOCOL.md): nothing is sent to it meanwhile.

Two settings are not written here: the ID (:func:`set_id`: the servo changes its address, so
it is flashed, rebooted and found again at the new one) and the baud rate (the whole line must
move together: :func:`controller.robot.commission.baud.change_baud`).
"""

from __future__ import annotations

import asyncio
import difflib
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from controller.bus import requests
from controller.bus.bus import Bus, ReadOutcome
from controller.robot.commission import CommissioningError, Sleep
from controller.robot.commission.scan import probe
from wormcore import protocol as proto
from wormcore.errors import ProtocolError

__all__ = [
    "BOOT_TIMEOUT_S",
    "FLASH_WAIT_S",
    "RegisterValue",
    "RegisterWrite",
    "SetIdResult",
    "get_register",
    "reboot",
    "set_id",
    "set_register",
    "wait_for_answer",
    "write_flash",
]

#: Silence kept after a flash write: Futaba's "about 1 s", with a quarter more for safety.
FLASH_WAIT_S: Final = 1.25 * proto.FLASH_WRITE_S
#: How long a rebooted (or flashed) servo is given to answer again, and the poll between pings.
BOOT_TIMEOUT_S: Final = 2.0
POLL_S: Final = 0.05
#: Reads of a register before the servo is called silent (each with the bus's own retries).
READ_ATTEMPTS: Final = 3

#: Registers this module does not write, and what does.
_ELSEWHERE: Final = {
    "servo_id": "a new ID is set with `wormctl servo ID set-id NEW` (written, flashed, "
    "rebooted and found again at the new ID)",
    "baud_rate_code": "the baud rate is changed for the whole line at once with `wormctl baud B` "
    "(a servo moved alone would fall silent)",
}


def _register(name: str) -> proto.Register:
    reg = proto.REGISTER.get(name)
    if reg is None:
        close = difflib.get_close_matches(name, proto.REGISTER, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise CommissioningError(
            f"unknown register {name!r}: {hint}known: {', '.join(proto.REGISTER)}"
        )
    return reg


def _area(reg: proto.Register) -> str:
    return "ROM" if reg.address < proto.RAM_START else "RAM"


def _silent(bus: Bus, servo_id: int) -> CommissioningError:
    return CommissioningError(
        f"servo {servo_id} does not answer at {bus.config.baud} baud: check its power and "
        "wiring, and its ID and baud rate with `wormctl scan --all-bauds`"
    )


@dataclass(frozen=True)
class RegisterValue:
    """One register of one servo, as read."""

    servo_id: int
    name: str
    value: float

    @property
    def register(self) -> proto.Register:
        return proto.REGISTER[self.name]

    @property
    def area(self) -> str:
        return _area(self.register)

    def as_dict(self) -> dict[str, object]:
        reg = self.register
        return {
            "servo_id": self.servo_id,
            "register": self.name,
            "address": reg.address,
            "area": self.area,
            "value": self.value,
            "unit": reg.unit.value,
            "raw": reg.to_raw(self.value),
        }

    def text(self) -> str:
        reg = self.register
        unit = "" if reg.unit is proto.Unit.RAW else f" {reg.unit.value}"
        return (
            f"servo {self.servo_id}: {self.name} = {_show(self.value)}{unit} "
            f"({self.area} 0x{reg.address:02X})"
        )


@dataclass(frozen=True)
class RegisterWrite:
    """A register written and read back: what it held before, what it holds now, and whether
    the value survives a power-off."""

    servo_id: int
    name: str
    previous: float
    value: float
    flashed: bool

    @property
    def area(self) -> str:
        return _area(proto.REGISTER[self.name])

    @property
    def persistent(self) -> bool:
        """True when the value is kept across a power-off (a ROM register, flashed)."""
        return self.area == "ROM" and self.flashed

    @property
    def note(self) -> str:
        address = proto.REGISTER[self.name].address
        if self.area == "RAM":
            return (
                f"RAM register (0x{address:02X}): in effect now; a power-off or reboot puts "
                "back its power-on value"
            )
        if self.flashed:
            return f"ROM register (0x{address:02X}) written to flash: kept across power-off"
        return (
            f"ROM register (0x{address:02X}) NOT written to flash: in the servo's memory now, "
            "LOST at the next power-off or reboot; add --flash to keep it"
        )

    def as_dict(self) -> dict[str, object]:
        reg = proto.REGISTER[self.name]
        return {
            "servo_id": self.servo_id,
            "register": self.name,
            "address": reg.address,
            "area": self.area,
            "unit": reg.unit.value,
            "previous": self.previous,
            "value": self.value,
            "flashed": self.flashed,
            "persistent": self.persistent,
            "note": self.note,
        }

    def text(self) -> str:
        reg = proto.REGISTER[self.name]
        unit = "" if reg.unit is proto.Unit.RAW else f" {reg.unit.value}"
        return (
            f"servo {self.servo_id}: {self.name} {_show(self.previous)} -> {_show(self.value)}"
            f"{unit} (read back). {self.note}"
        )


@dataclass(frozen=True)
class SetIdResult:
    """A servo moved from one ID to another, verified after its reboot."""

    old_id: int
    new_id: int
    model_number: int | None
    duration_s: float
    #: whether the config's ``robot.servo_ids`` holds the new ID already (None: not known)
    configured: bool | None = None

    def as_dict(self) -> dict[str, object]:
        return {
            "old_id": self.old_id,
            "new_id": self.new_id,
            "model_number": self.model_number,
            "duration_s": round(self.duration_s, 3),
            "configured": self.configured,
        }

    def text(self) -> str:
        done = (
            f"servo {self.old_id} is now servo {self.new_id}: written, flashed, rebooted; it "
            f"answers at ID {self.new_id} and ID {self.old_id} is silent."
        )
        if self.configured:
            return f"{done} The config's robot.servo_ids has {self.new_id} already."
        return f"{done} Put {self.new_id} in the config's robot.servo_ids where this servo sits."


def _show(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.1f}"


async def _read(bus: Bus, servo_id: int, name: str) -> float | None:
    for _ in range(READ_ATTEMPTS):
        values = await bus.read_registers(servo_id, name)
        if values is not None and name in values:
            return values[name]
    return None


async def _ping(bus: Bus, servo_id: int) -> ReadOutcome:
    """The ping's outcome (one retry): silent, an ACK, or an answer garbled or refused."""
    return (await bus.transact(requests.ack_request(servo_id), retries=1, warn=False)).outcome


async def get_register(bus: Bus, servo_id: int, name: str) -> RegisterValue:
    """Read register ``name`` of ``servo_id`` in its unit."""
    reg = _register(name)
    _check_id(servo_id)
    value = await _read(bus, servo_id, reg.name)
    if value is None:
        raise _silent(bus, servo_id)
    return RegisterValue(servo_id, reg.name, value)


def _check_id(servo_id: int) -> None:
    if not proto.MIN_SERVO_ID <= servo_id <= proto.MAX_SERVO_ID:
        raise CommissioningError(
            f"servo ID {servo_id} is not valid: expected {proto.MIN_SERVO_ID}..{proto.MAX_SERVO_ID}"
        )


async def wait_for_answer(
    bus: Bus,
    servo_id: int,
    *,
    timeout_s: float = BOOT_TIMEOUT_S,
    poll_s: float = POLL_S,
    sleep: Sleep = asyncio.sleep,
) -> bool:
    """Ping ``servo_id`` every ``poll_s`` until it answers; False after ``timeout_s`` of polls
    (counted in polls, not read off a clock: a test's sleep may be a manual clock's)."""
    polls = max(1, round(timeout_s / poll_s))
    for attempt in range(polls + 1):
        if await bus.ping(servo_id):
            return True
        if attempt < polls:
            await sleep(poll_s)
    return False


async def write_flash(bus: Bus, servo_ids: Sequence[int], *, sleep: Sleep = asyncio.sleep) -> None:
    """Write the ROM area of each servo to flash, then keep silent while they write
    (:data:`FLASH_WAIT_S`: they are deaf meanwhile)."""
    for servo_id in servo_ids:
        await bus.transact(requests.special(servo_id, proto.CommandFlag.WRITE_FLASH))
    if servo_ids:
        await sleep(FLASH_WAIT_S)


async def reboot(bus: Bus, servo_ids: Sequence[int]) -> None:
    """Reboot each servo: its ROM area comes back from flash, its RAM to power-on values
    (torque off, max torque 100 %)."""
    for servo_id in servo_ids:
        await bus.transact(requests.special(servo_id, proto.CommandFlag.REBOOT))


async def set_register(
    bus: Bus,
    servo_id: int,
    name: str,
    value: float,
    flash: bool = False,
    *,
    sleep: Sleep = asyncio.sleep,
) -> RegisterWrite:
    """Write ``value`` (in the register's unit) into register ``name`` of ``servo_id``, read it
    back, and with ``flash`` write the ROM area to flash (kept across power-off).

    Refused with :class:`CommissioningError`: an unknown or read-only register, the ID and the
    baud rate (they have their own procedures), turning torque on (that goes through the safe
    torque-on: goal = present first), ``flash`` for a RAM register (flash keeps the ROM
    area only), a value the register cannot hold, a servo that does not answer, and a value
    that does not read back (the servo refused it).
    """
    reg = _register(name)
    _check_id(servo_id)
    if not reg.writable:
        raise CommissioningError(f"{reg.name} is read-only (it is the servo's own report)")
    if reg.name in _ELSEWHERE:
        raise CommissioningError(f"{reg.name} is not written here: {_ELSEWHERE[reg.name]}")
    if reg.name == "torque_enable" and value != proto.TorqueMode.OFF:
        raise CommissioningError(
            "torque is not turned on by a register write: the servo would jump to whatever its "
            "goal register holds. Commands that drive the servos (calibrate, selftest, walk) "
            "turn it on safely (goal = present first); 0 turns it off"
        )
    if flash and _area(reg) == "RAM":
        raise CommissioningError(
            f"{reg.name} is a RAM register (0x{reg.address:02X}): a flash write keeps only the "
            "ROM area (0x04..0x1D), a RAM value is back to its power-on value after a reboot; "
            "drop --flash"
        )
    if reg.unit is proto.Unit.RAW and not float(value).is_integer():
        raise CommissioningError(f"{reg.name} takes a whole number, got {value}")
    try:
        packet = requests.write(servo_id, reg.address, reg.encode(value))
    except ProtocolError as exc:
        raise CommissioningError(f"servo {servo_id}: {exc}") from exc
    previous = await _read(bus, servo_id, reg.name)
    if previous is None:
        raise _silent(bus, servo_id)
    await bus.transact(packet)
    landed = await _read(bus, servo_id, reg.name)
    if landed is None:
        raise CommissioningError(
            f"servo {servo_id} fell silent after {reg.name} was written: check it with "
            "`wormctl scan`"
        )
    if reg.to_raw(landed) != reg.to_raw(value):
        raise CommissioningError(
            f"servo {servo_id} refused {reg.name} = {_show(value)} {reg.unit.value}: it reads "
            f"back {_show(landed)} (was {_show(previous)}); the value is outside what this servo "
            "accepts"
        )
    if flash:
        await write_flash(bus, (servo_id,), sleep=sleep)
        if not await wait_for_answer(bus, servo_id, sleep=sleep):
            raise CommissioningError(
                f"servo {servo_id} did not answer after its flash write: power it off and on, "
                "then `wormctl scan` (the flash may have failed part way)"
            )
        after = await _read(bus, servo_id, reg.name)
        if after is None or reg.to_raw(after) != reg.to_raw(value):
            raise CommissioningError(
                f"servo {servo_id}: {reg.name} reads {after} after the flash write, not "
                f"{_show(value)}: write it again with --flash"
            )
    return RegisterWrite(servo_id, reg.name, previous, landed, flash)


async def set_id(
    bus: Bus, old_id: int, new_id: int, *, sleep: Sleep = asyncio.sleep
) -> SetIdResult:
    """Give the servo at ``old_id`` the ID ``new_id``: write it, flash it (the servo is deaf
    for about a second), reboot it, and verify: it answers at ``new_id`` and ``old_id`` is
    silent.

    Refused with :class:`CommissioningError` before anything is written: an invalid ID, the
    same ID twice, no servo at ``old_id``, two servos at ``old_id`` (both would move), and a
    servo answering at ``new_id`` already (they would collide).
    """
    started = time.monotonic()
    _check_id(old_id)
    _check_id(new_id)
    if old_id == new_id:
        raise CommissioningError(f"servo {old_id} has ID {new_id} already")
    if (await _ping(bus, old_id)).silent:
        raise _silent(bus, old_id)
    if not (await _ping(bus, new_id)).silent:  # a garbled answer is someone there too
        raise CommissioningError(
            f"ID {new_id} is taken: a servo answers there already, and two servos on one ID "
            f"collide. Pick a free ID (`wormctl scan` lists the IDs in use), or move that "
            f"servo first"
        )
    found = await probe(bus, old_id)
    if found.colliding:
        raise CommissioningError(
            f"two servos seem to answer at ID {old_id} ({found.corrupt_answers} of "
            f"{found.answers_asked} answers corrupt): both would take ID {new_id}. Connect "
            "only the servo to change, then run set-id again"
        )
    reg = proto.REGISTER["servo_id"]
    await bus.transact(requests.write(old_id, reg.address, reg.encode(new_id)))
    # Whether the new ID answers before the reboot differs between models: ask both.
    at = new_id if await bus.ping(new_id, retries=1) else old_id
    written = await _read(bus, at, "servo_id")
    if written is None or int(written) != new_id:
        raise CommissioningError(
            f"servo {old_id} did not take ID {new_id} (its ID register reads {written}); "
            "nothing was flashed: it keeps its ID after a power-off"
        )
    await write_flash(bus, (at,), sleep=sleep)
    await reboot(bus, (at,))
    if not await wait_for_answer(bus, new_id, sleep=sleep):
        old_answers = await bus.ping(old_id, retries=1)
        where = (
            f"it still answers at ID {old_id}: the flash did not take"
            if old_answers
            else "it answers at neither ID"
        )
        raise CommissioningError(
            f"servo {old_id} was given ID {new_id}, flashed and rebooted, but does not answer "
            f"at {new_id}: {where}. Run `wormctl scan --all-bauds` to find it"
        )
    if await bus.ping(old_id, retries=1):
        raise CommissioningError(
            f"servo {new_id} answers, and so does ID {old_id}: another servo had ID {old_id} "
            "too (two servos shared it). Run `wormctl scan`"
        )
    rom = await bus.read_rom(new_id)
    model = None if rom is None or "model_number" not in rom else int(rom["model_number"])
    if rom is not None and int(rom.get("servo_id", new_id)) != new_id:
        raise CommissioningError(
            f"servo at ID {new_id} reports ID {int(rom['servo_id'])} in its ROM: run set-id again"
        )
    return SetIdResult(old_id, new_id, model, time.monotonic() - started)
