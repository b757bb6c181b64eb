"""Move the whole line to another baud rate, and finish a move that was interrupted.

A servo's baud rate is its ROM register 0x06, in effect from its next boot: so every servo is
written (and read back), flashed (deaf for about a second), rebooted, and only then does the
host move its own end of the line (:meth:`controller.bus.bus.Bus.set_baud`) and ping every one of
them at the new rate. 460800 baud cuts a control cycle's wire time about four times.

A move can stop part way (power lost during the flash writes, a servo that fell silent, the
daemon stopped): some servos answer at the old rate, some at the new. :func:`recover` finds
every servo with a scan across Futaba's rates (only the IDs asked for: quick) and moves each
group to the target rate; :func:`change_baud` does so by itself when, before it starts, some of
its servos do not answer at the line's rate. Nothing is written while a servo cannot be found at
any rate, or two servos share an ID: the error says where each one is.

The daemon opens the line at its config's ``bus.baud``: after a move that value must change
too (the result says so).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final

from controller.bus import requests
from controller.bus.bus import Bus
from controller.robot.commission import CommissioningError, Progress, Sleep
from controller.robot.commission.registers import (
    READ_ATTEMPTS,
    reboot,
    wait_for_answer,
    write_flash,
)
from controller.robot.commission.scan import ALL_BAUDS, ScanReport, format_ids, scan
from wormcore import protocol as proto

__all__ = ["BaudChange", "change_baud", "recover"]

_BAUD: Final = proto.REGISTER["baud_rate_code"]


@dataclass(frozen=True)
class BaudChange:
    """A line moved (or found and moved back together) to ``new_baud``, every servo verified.

    ``moved`` maps each servo written, flashed and rebooted to the rate it answered at before;
    ``already`` lists the servos that answered at ``new_baud`` already; ``recovered`` is True
    when the servos were not all at the line's rate to begin with (an interrupted move);
    ``retried`` the servos silent at the new rate after the move, found across the rates and
    the move finished; ``config_baud`` the config's ``bus.baud`` (None: not known), to say
    whether the config must change.
    """

    old_baud: int
    new_baud: int
    servo_ids: tuple[int, ...]
    moved: Mapping[int, int]
    already: tuple[int, ...]
    recovered: bool
    duration_s: float
    found_at: Mapping[int, int] = field(default_factory=dict)
    retried: tuple[int, ...] = ()
    config_baud: int | None = None

    @property
    def config_to_change(self) -> bool:
        """Whether the config's ``bus.baud`` must be set to ``new_baud`` (when it is not known:
        whenever the line moved)."""
        if self.config_baud is None:
            return self.new_baud != self.old_baud or self.recovered
        return self.config_baud != self.new_baud

    def as_dict(self) -> dict[str, object]:
        return {
            "old_baud": self.old_baud,
            "new_baud": self.new_baud,
            "servo_ids": list(self.servo_ids),
            "moved": {str(k): v for k, v in sorted(self.moved.items())},
            "already": list(self.already),
            "recovered": self.recovered,
            "found_at": {str(k): v for k, v in sorted(self.found_at.items())},
            "retried": list(self.retried),
            "duration_s": round(self.duration_s, 3),
            "config_baud_to_set": self.new_baud if self.config_to_change else None,
        }

    def text(self) -> str:
        lines = []
        if self.recovered:
            by_rate: dict[int, list[int]] = {}
            for sid, baud in self.found_at.items():
                by_rate.setdefault(baud, []).append(sid)
            where = "; ".join(
                f"{format_ids(ids)} at {baud} baud" for baud, ids in sorted(by_rate.items())
            )
            lines.append(f"an interrupted move was found: {where}")
        if self.moved:
            lines.append(
                f"servos {format_ids(self.moved)} written, flashed and rebooted to "
                f"{self.new_baud} baud"
            )
        if self.retried:
            lines.append(
                f"servos {format_ids(self.retried)} were silent at {self.new_baud} baud after the "
                "move (a missed flash write or reboot?): found across the rates and the move "
                "finished"
            )
        if self.already:
            lines.append(f"servos {format_ids(self.already)} were at {self.new_baud} baud already")
        lines.append(
            f"the line is at {self.new_baud} baud and all {len(self.servo_ids)} servos "
            f"({format_ids(self.servo_ids)}) answer there ({self.duration_s:.1f} s)"
        )
        if self.config_to_change:
            lines.append(
                f"set bus.baud: {self.new_baud} in the config: wormd opens the line at "
                "bus.baud when it starts"
            )
        elif self.config_baud is not None:
            lines.append(f"the config's bus.baud is {self.new_baud} already")
        return "\n".join(lines)


def _check(bus: Bus, servo_ids: Sequence[int], baud: int) -> tuple[int, ...]:
    if baud not in proto.BAUD_RATES:
        rates = ", ".join(map(str, ALL_BAUDS))
        raise CommissioningError(f"{baud} baud is not a Futaba servo rate (one of {rates})")
    ids = tuple(sorted(set(servo_ids)))
    if not ids:
        raise CommissioningError("no servo to move: the config names none")
    bad = [i for i in ids if not proto.MIN_SERVO_ID <= i <= proto.MAX_SERVO_ID]
    if bad:
        raise CommissioningError(f"servo IDs {bad} are outside 1..127")
    if not bus.baud_settable:
        raise CommissioningError(
            f"the port {bus.transport.name} cannot change its baud rate: the servos would be "
            "moved and the host could not follow; nothing was changed"
        )
    return ids


async def _read_code(bus: Bus, servo_id: int) -> int | None:
    for _ in range(READ_ATTEMPTS):
        values = await bus.read_registers(servo_id, _BAUD.name)
        if values is not None and _BAUD.name in values:
            return int(values[_BAUD.name])
    return None


async def _move_group(bus: Bus, servo_ids: Sequence[int], target: int, sleep: Sleep) -> None:
    """At the line's present rate: write every servo's baud code (read back), flash them all,
    reboot them all. A servo that does not take its code stops the move before any flash: the
    codes already written are put back (nothing has reached flash)."""
    code = proto.baud_rate_code(target)
    here = bus.config.baud
    written: list[tuple[int, int]] = []
    for sid in servo_ids:
        before = await _read_code(bus, sid)
        await bus.transact(requests.write(sid, _BAUD.address, _BAUD.encode(code)))
        after = await _read_code(bus, sid)
        if before is None or after != code:
            for done, old in written:
                await bus.transact(requests.write(done, _BAUD.address, _BAUD.encode(old)))
            state = "does not answer" if after is None else f"reads baud code {after}"
            raise CommissioningError(
                f"servo {sid} did not take the baud code {code:#04x} ({target} baud): it "
                f"{state}. Nothing was flashed: every servo is still at {here} baud. Check "
                "it with `wormctl servo ID get baud_rate_code`, then `wormctl baud` again"
            )
        written.append((sid, before))
    await write_flash(bus, servo_ids, sleep=sleep)
    await reboot(bus, servo_ids)


async def _verify(bus: Bus, servo_ids: Sequence[int], sleep: Sleep) -> list[int]:
    """The servos that do not answer at the line's present rate (each given the boot time)."""
    silent = []
    for sid in servo_ids:
        if not await wait_for_answer(bus, sid, sleep=sleep):
            silent.append(sid)
    return silent


def _report_where(report: ScanReport) -> str:
    parts = [f"{sid} at {'/'.join(map(str, rates))}" for sid, rates in report.where.items()]
    return ", ".join(parts) if parts else "none answers at any rate"


async def _located(bus: Bus, ids: Sequence[int], progress: Progress | None) -> ScanReport:
    return await scan(bus, ids, bauds=ALL_BAUDS, ids=ids, progress=progress)


async def _failed_verify(
    bus: Bus, ids: Sequence[int], silent: Sequence[int], target: int
) -> CommissioningError:
    report = await _located(bus, ids, None)
    return CommissioningError(
        f"after the move to {target} baud, servos {format_ids(silent)} do not answer at "
        f"{target} baud. Where each servo answers now: {_report_where(report)}. Run "
        f"`wormctl baud {target}` again: it finds every servo and finishes the move"
    )


async def change_baud(
    bus: Bus,
    servo_ids: Sequence[int],
    new_baud: int,
    *,
    sleep: Sleep = asyncio.sleep,
    progress: Progress | None = None,
) -> BaudChange:
    """Move ``servo_ids`` (the whole line) and the host to ``new_baud``, and verify every servo
    answers there.

    If some servos do not answer at the line's present rate before anything is written, the
    line is taken for an interrupted move and :func:`recover` finishes it to ``new_baud``; if
    some do not answer at ``new_baud`` after the move (a missed flash write or reboot), they are
    found across the rates and moved again, once. Raises :class:`CommissioningError` naming
    where each servo is when it cannot.
    """
    started = time.monotonic()
    ids = _check(bus, servo_ids, new_baud)
    old = bus.config.baud

    def step(fraction: float, message: str) -> None:
        if progress is not None:
            progress(fraction, message)

    step(0.0, f"pinging {len(ids)} servos at {old} baud")
    silent = [sid for sid in ids if not await bus.ping(sid, retries=1)]
    if silent:
        return await _recover(bus, ids, new_baud, sleep, progress, after_move=False)
    if new_baud == old:
        step(1.0, f"all at {new_baud} baud already")
        return BaudChange(old, new_baud, ids, {}, ids, False, time.monotonic() - started)
    step(0.1, f"writing baud code for {new_baud} baud, flashing, rebooting")
    await _move_group(bus, ids, new_baud, sleep)
    step(0.7, f"moving the port to {new_baud} baud")
    await bus.set_baud(new_baud)
    step(0.8, f"pinging {len(ids)} servos at {new_baud} baud")
    silent = await _verify(bus, ids, sleep)
    retried: tuple[int, ...] = ()
    if silent:
        step(0.85, f"servos {format_ids(silent)} are silent at {new_baud} baud: finding them")
        await _recover(bus, ids, new_baud, sleep, progress, after_move=True)
        retried = tuple(silent)
    step(1.0, f"the line is at {new_baud} baud")
    return BaudChange(
        old,
        new_baud,
        ids,
        dict.fromkeys(ids, old),
        (),
        False,
        time.monotonic() - started,
        retried=retried,
    )


async def recover(
    bus: Bus,
    servo_ids: Sequence[int],
    baud: int | None = None,
    *,
    sleep: Sleep = asyncio.sleep,
    progress: Progress | None = None,
) -> BaudChange:
    """Find every servo of ``servo_ids`` across Futaba's baud rates and move all of them, and
    the host, to ``baud`` (None: the line's present rate).

    Refused with :class:`CommissioningError`, before anything is written, when a servo answers
    at no rate or an ID is held by two servos; the message says where each one is.
    """
    target = bus.config.baud if baud is None else baud
    return await _recover(bus, servo_ids, target, sleep, progress, after_move=False)


async def _recover(
    bus: Bus,
    servo_ids: Sequence[int],
    target: int,
    sleep: Sleep,
    progress: Progress | None,
    *,
    after_move: bool,
) -> BaudChange:
    """:func:`recover`; ``after_move``: a move has just written the servos (so the messages
    do not say nothing was changed)."""
    started = time.monotonic()
    old = bus.config.baud
    ids = _check(bus, servo_ids, target)
    report = await _located(bus, ids, progress)
    where = report.where
    if after_move:
        context = f"after the move to {target} baud, "
        outcome = (
            f"Run `wormctl baud {target}` again once they answer: it finds every servo and "
            "finishes the move"
        )
    else:
        context, outcome = "", "Nothing was changed"
    if report.missing:
        raise CommissioningError(
            f"{context}servos {format_ids(report.missing)} answer at no baud rate: check their "
            f"power and wiring. The others: {_report_where(report)}. {outcome}"
        )
    if report.duplicates:
        raise CommissioningError(
            f"{context}IDs {format_ids(report.duplicates)} are held by two servos (corrupt "
            f"answers, or answers at two rates): {_report_where(report)}. Give each servo its "
            f"own ID (connect them one at a time) before moving the line. {outcome}"
        )
    found_at = {sid: rates[0] for sid, rates in where.items()}
    groups: dict[int, list[int]] = {}
    for sid, rate in found_at.items():
        if rate != target:
            groups.setdefault(rate, []).append(sid)
    for rate, group in sorted(groups.items()):
        if progress is not None:
            progress(0.5, f"moving servos {format_ids(group)} from {rate} to {target} baud")
        if bus.config.baud != rate:
            await bus.set_baud(rate)
        await _move_group(bus, group, target, sleep)
    if bus.config.baud != target:
        await bus.set_baud(target)
    silent = await _verify(bus, ids, sleep)
    if silent:
        raise await _failed_verify(bus, ids, silent, target)
    moved = {sid: rate for rate, group in groups.items() for sid in group}
    already = tuple(sid for sid in ids if found_at[sid] == target)
    recovered = any(rate != old for rate in found_at.values())
    if progress is not None:
        progress(1.0, f"the line is at {target} baud")
    return BaudChange(
        old, target, ids, moved, already, recovered, time.monotonic() - started, found_at
    )
