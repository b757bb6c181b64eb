"""Registers by name and set-id against the simulated servos, through the real codec."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import pytest

from controller.bus import requests
from controller.bus.bus import Bus
from controller.robot.commission import CommissioningError
from controller.robot.commission.registers import (
    FLASH_WAIT_S,
    SetIdResult,
    get_register,
    set_id,
    set_register,
)
from tests.controller.robot.commission.test_scan import SimLine, make_line, raw_write
from wormcore import protocol as p


@pytest.fixture
def lines() -> Iterator[list[SimLine]]:
    made: list[SimLine] = []
    yield made
    for line in made:
        line.close()


async def reboot(bus: Bus, servo_id: int) -> None:
    """A reboot straight through the codec: the ROM area comes back from flash."""
    await bus.transact(requests.special(servo_id, p.CommandFlag.REBOOT))


def test_get_register_by_name_in_its_unit(lines):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        await raw_write(bus, 3, "max_torque", 55)
        torque = await get_register(bus, 3, "max_torque")
        assert torque.value == 55
        assert torque.text() == "servo 3: max_torque = 55 % (RAM 0x23)"
        limit = await get_register(bus, 3, "cw_angle_limit")
        assert limit.value == pytest.approx(120.0)
        assert limit.as_dict() == {
            "servo_id": 3,
            "register": "cw_angle_limit",
            "address": 0x08,
            "area": "ROM",
            "value": pytest.approx(120.0),
            "unit": "deg",
            "raw": 1200,
        }
        with pytest.raises(CommissioningError, match="did you mean 'max_torque'"):
            await get_register(bus, 3, "max_torq")
        with pytest.raises(CommissioningError, match="servo 99 does not answer at 115200 baud"):
            await get_register(bus, 99, "max_torque")
        with pytest.raises(CommissioningError, match="servo ID 0 is not valid"):
            await get_register(bus, 0, "max_torque")
        bus.close()

    asyncio.run(go())


def test_a_rom_write_without_flash_is_read_back_and_lost_at_reboot(lines):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        result = await set_register(bus, 3, "reverse", 1, sleep=line.sleep)
        assert (result.previous, result.value, result.flashed) == (0, 1, False)
        assert not result.persistent
        assert "NOT written to flash" in result.note and "--flash" in result.note
        assert result.as_dict()["persistent"] is False
        assert line.robot.servo(3).register("reverse") == 1
        assert line.slept_s == 0.0  # no flash: no wait
        await reboot(bus, 3)
        assert (await get_register(bus, 3, "reverse")).value == 0  # lost, as the note said
        bus.close()

    asyncio.run(go())


def test_a_rom_write_with_flash_survives_a_reboot(lines):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        result = await set_register(bus, 3, "cw_angle_limit", 100.0, flash=True, sleep=line.sleep)
        assert result.value == pytest.approx(100.0) and result.previous == pytest.approx(120.0)
        assert result.flashed and result.persistent
        assert "written to flash: kept across power-off" in result.text()
        # the servo was left alone for its flash write: no ping went unanswered
        assert line.slept_s >= FLASH_WAIT_S
        assert bus.servo_counters(3).timeouts == 0
        await reboot(bus, 3)
        assert (await get_register(bus, 3, "cw_angle_limit")).value == pytest.approx(100.0)
        bus.close()

    asyncio.run(go())


def test_a_ram_write_says_it_does_not_survive(lines):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        result = await set_register(bus, 5, "max_torque", 30)
        assert result.value == 30 and result.area == "RAM" and not result.persistent
        assert "RAM register (0x23)" in result.note
        assert line.robot.servo(5).max_torque_pct == 30
        bus.close()

    asyncio.run(go())


@pytest.mark.parametrize(
    ("name", "value", "flash", "message"),
    [
        ("present_position", 1.0, False, "read-only"),
        ("model_number", 1, False, "read-only"),
        ("servo_id", 9, False, "set-id NEW"),
        ("baud_rate_code", 0x0A, True, "wormctl baud B"),
        ("torque_enable", 1, False, "goal = present first"),
        ("max_torque", 80, True, "RAM register .* drop --flash"),
        ("max_torque", 300, False, "does not fit"),
        ("max_torque", 150, False, "refused max_torque = 150 %: it reads back 100"),
        ("goal_position", float("nan"), False, "not a finite number"),
        ("reverse", 0.5, False, "takes a whole number, got 0.5"),
    ],
)
def test_writes_that_are_refused_say_why(lines, name, value, flash, message):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        with pytest.raises(CommissioningError, match=message):
            await set_register(bus, 2, name, value, flash=flash, sleep=line.sleep)
        bus.close()

    asyncio.run(go())
    servo = line.robot.servo(2)
    assert (servo.servo_id, servo.max_torque_pct, servo.register("baud_rate_code")) == (2, 100, 7)


def test_torque_off_may_be_written(lines):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        await raw_write(bus, 2, "torque_enable", p.TorqueMode.ON)
        result = await set_register(bus, 2, "torque_enable", 0)
        assert (result.previous, result.value) == (1, 0)
        bus.close()

    asyncio.run(go())


def test_set_id_writes_flashes_reboots_and_verifies(lines):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        result = await set_id(bus, 3, 30, sleep=line.sleep)
        assert (result.old_id, result.new_id, result.model_number) == (3, 30, 0x3010)
        assert "answers at ID 30 and ID 3 is silent" in result.text()
        assert line.slept_s >= FLASH_WAIT_S  # deaf while it flashed: left alone
        assert await bus.ping(30) and not await bus.ping(3)
        await reboot(bus, 30)  # flashed: the new ID survives
        assert await bus.ping(30)
        assert (await get_register(bus, 30, "servo_id")).value == 30
        bus.close()

    asyncio.run(go())
    assert line.robot.servo_ids[0] == [1, 2, 30, 4]


def test_set_id_refuses_before_writing_anything(lines):
    line = make_line(lines)

    async def go() -> None:
        bus = line.bus()
        with pytest.raises(CommissioningError, match="ID 4 is taken"):
            await set_id(bus, 3, 4, sleep=line.sleep)
        with pytest.raises(CommissioningError, match="servo 99 does not answer"):
            await set_id(bus, 99, 100, sleep=line.sleep)
        with pytest.raises(CommissioningError, match="has ID 3 already"):
            await set_id(bus, 3, 3, sleep=line.sleep)
        with pytest.raises(CommissioningError, match="servo ID 128 is not valid"):
            await set_id(bus, 3, 128, sleep=line.sleep)
        await raw_write(bus, 6, "servo_id", 5)  # two servos answer at 5 now
        with pytest.raises(CommissioningError, match="two servos seem to answer at ID 5"):
            await set_id(bus, 5, 50, sleep=line.sleep)
        bus.close()

    asyncio.run(go())
    assert line.robot.servo_ids[0] == [1, 2, 3, 4]
    assert line.robot.servo_ids[1] == [5, 5, 7, 8]
    assert line.slept_s == 0.0  # nothing was flashed


def test_set_id_that_does_not_take_says_where_to_look(lines):
    line: SimLine = make_line(lines)

    async def go() -> None:
        bus = line.bus()

        async def servo_dies_in_its_flash(seconds: float) -> None:
            line.robot.servo(30).dead = True  # e.g. power lost while it wrote its flash
            await line.sleep(seconds)

        with pytest.raises(CommissioningError, match=r"does not answer at 30.*scan --all-bauds"):
            await set_id(bus, 3, 30, sleep=servo_dies_in_its_flash)
        bus.close()

    asyncio.run(go())


@pytest.mark.parametrize("configured", [None, False, True])
def test_set_id_says_whether_the_config_must_name_the_new_id(configured: bool | None) -> None:
    result = SetIdResult(30, 24, 0x3010, 1.2, configured=configured)
    text = result.text()
    assert text.startswith("servo 30 is now servo 24: written, flashed, rebooted;")
    assert ("Put 24 in the config's robot.servo_ids" in text) is (not configured)
    assert ("robot.servo_ids has 24 already" in text) is bool(configured)
    assert result.as_dict()["configured"] is configured
