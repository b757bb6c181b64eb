"""Moving the whole line to another baud rate, and recovering a move that stopped part way.

The simulated servos hear only the rate their ROM's baud code named at their last boot (the
world's ``servo_baud``), as real ones do; the host's port tells the robot its rate.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator

import pytest

from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialTransport
from controller.robot.commission import CommissioningError
from controller.robot.commission.baud import BaudChange, change_baud, recover
from controller.robot.commission.registers import FLASH_WAIT_S, POLL_S
from controller.robot.commission.scan import scan
from sim.faults import Fault, FaultKind
from tests.controller.robot.commission.test_scan import (
    EXPECTED,
    WORLD_READY,
    SimLine,
    make_line,
    move_servos_to,
    needs_world,
)
from wormcore.params import RobotParams

if WORLD_READY:
    from sim.world import World

pytestmark = needs_world


@pytest.fixture
def lines() -> Iterator[list[SimLine]]:
    made: list[SimLine] = []
    yield made
    for line in made:
        line.close()


def strict_line(lines: list[SimLine]) -> SimLine:
    """Servos that hear 115200 baud only (until a new baud code and a reboot)."""
    return make_line(lines, world=World(servo_baud=115200))


async def answering(bus: Bus, ids: tuple[int, ...] = EXPECTED) -> list[int]:
    return [sid for sid in ids if await bus.ping(sid)]


def test_the_whole_line_moves_to_460800_baud(lines):
    line = strict_line(lines)
    steps: list[str] = []

    async def go() -> None:
        bus = line.bus()
        result = await change_baud(
            bus, EXPECTED, 460800, sleep=line.sleep, progress=lambda f, m: steps.append(m)
        )
        assert (result.old_baud, result.new_baud, result.recovered) == (115200, 460800, False)
        assert result.moved == dict.fromkeys(EXPECTED, 115200)
        assert result.retried == ()  # every servo answered after the first pass
        assert "set bus.baud: 460800 in the config" in result.text()
        assert json.loads(json.dumps(result.as_dict()))["config_baud_to_set"] == 460800
        # the host followed: its port, its timeouts, and the robot's line
        assert bus.config.baud == 460800 and bus.transport.baud == 460800
        assert line.robot.line_baud == 460800
        assert await answering(bus) == list(EXPECTED)
        assert line.slept_s >= FLASH_WAIT_S  # one wait for all 24 flash writes
        for sid in EXPECTED:
            assert line.robot.servo(sid).register("baud_rate_code") == 0x0A
        # the servos hear nothing at the old rate any more
        await bus.set_baud(115200)
        assert await answering(bus) == []
        bus.close()

    asyncio.run(go())
    assert steps[-1] == "the line is at 460800 baud"


def test_an_interrupted_move_is_found_and_finished(lines):
    line = strict_line(lines)

    async def go() -> None:
        bus = line.bus(timeout_margin_s=0.001)
        await move_servos_to(line, bus, list(range(13, 25)), 460800)  # stopped half way
        assert await answering(bus) == list(range(1, 13))
        result = await change_baud(bus, EXPECTED, 460800, sleep=line.sleep)
        assert result.recovered
        assert result.found_at == {
            **dict.fromkeys(range(1, 13), 115200),
            **dict.fromkeys(range(13, 25), 460800),
        }
        assert result.moved == dict.fromkeys(range(1, 13), 115200)
        assert result.already == tuple(range(13, 25))
        text = result.text()
        assert "an interrupted move was found: 1-12 at 115200 baud; 13-24 at 460800 baud" in text
        assert bus.config.baud == 460800
        assert await answering(bus) == list(EXPECTED)
        bus.close()

    asyncio.run(go())


def test_recover_brings_every_servo_back_to_the_line_rate(lines):
    line = strict_line(lines)

    async def go() -> None:
        bus = line.bus(timeout_margin_s=0.001)
        await move_servos_to(line, bus, [3, 4, 5], 57600)
        await move_servos_to(line, bus, [20], 460800)
        result = await recover(bus, EXPECTED, sleep=line.sleep)
        assert result.new_baud == 115200 and result.recovered
        assert result.moved == {3: 57600, 4: 57600, 5: 57600, 20: 460800}
        assert bus.config.baud == 115200
        report = await scan(bus, EXPECTED)
        assert report.found_all, report.text()
        bus.close()

    asyncio.run(go())


def test_nothing_is_written_while_a_servo_cannot_be_found(lines):
    line = strict_line(lines)
    line.robot.inject(Fault(FaultKind.DEAD, servo=7))

    async def go() -> None:
        bus = line.bus(timeout_margin_s=0.001)
        with pytest.raises(CommissioningError, match="servos 7 answer at no baud rate") as err:
            await change_baud(bus, EXPECTED, 460800, sleep=line.sleep)
        assert "1 at 115200" in str(err.value) and "Nothing was changed" in str(err.value)
        assert bus.config.baud == 115200
        bus.close()

    asyncio.run(go())
    assert all(
        line.robot.servo(sid).register("baud_rate_code") == 0x07 for sid in EXPECTED if sid != 7
    )
    assert line.slept_s == 0.0


def test_two_servos_on_one_id_stop_the_move(lines):
    ids = ((1, 2, 3, 4), (5, 6, 7, 7))
    line = make_line(
        lines,
        params=RobotParams(n_segments=2),
        world=World(servo_baud=115200, servo_ids=ids),
    )

    async def go() -> None:
        bus = line.bus(timeout_margin_s=0.001)
        with pytest.raises(CommissioningError, match="IDs 7 are held by two servos"):
            await change_baud(bus, tuple(range(1, 8)), 460800, sleep=line.sleep)
        bus.close()

    asyncio.run(go())
    assert line.slept_s == 0.0


def test_refusals_before_anything_is_written(lines):
    line = strict_line(lines)

    class FixedRate:
        def __init__(self, inner: SerialTransport) -> None:
            self.inner, self.name, self.baud = inner, inner.name, inner.baud

        async def write(self, data: bytes) -> None:
            await self.inner.write(data)

        async def read(self, max_bytes: int, deadline: float) -> bytes:
            return await self.inner.read(max_bytes, deadline)

        def discard_input(self) -> int:
            return self.inner.discard_input()

        def close(self) -> None:
            self.inner.close()

    async def go() -> None:
        bus = line.bus()
        with pytest.raises(CommissioningError, match="12345 baud is not a Futaba servo rate"):
            await change_baud(bus, EXPECTED, 12345, sleep=line.sleep)
        with pytest.raises(CommissioningError, match="no servo to move"):
            await change_baud(bus, (), 460800, sleep=line.sleep)
        same = await change_baud(bus, EXPECTED, 115200, sleep=line.sleep)
        assert same.moved == {} and same.already == EXPECTED
        bus.close()
        fixed = Bus(FixedRate(SerialTransport.open(line.url)))
        with pytest.raises(CommissioningError, match="cannot change its baud rate"):
            await change_baud(fixed, EXPECTED, 460800, sleep=line.sleep)
        fixed.close()

    asyncio.run(go())
    assert all(line.robot.servo(sid).register("baud_rate_code") == 0x07 for sid in EXPECTED)


def test_a_servo_lost_during_the_move_is_named_with_where_the_others_are(lines):
    line = strict_line(lines)

    async def go() -> None:
        bus = line.bus(timeout_margin_s=0.001)

        async def servo_dies_in_its_flash(seconds: float) -> None:
            line.robot.servo(9).dead = True
            await line.sleep(seconds)

        with pytest.raises(CommissioningError) as err:
            await change_baud(bus, EXPECTED, 460800, sleep=servo_dies_in_its_flash)
        message = str(err.value)
        assert "after the move to 460800 baud, servos 9 answer at no baud rate" in message
        assert "1 at 460800" in message and "`wormctl baud 460800` again" in message
        assert "Nothing was changed" not in message  # the others were moved
        bus.close()

    asyncio.run(go())


def test_a_servo_that_missed_its_reboot_is_found_and_moved_again(lines):
    line = strict_line(lines)
    nine = line.robot.servo(9)

    async def go() -> None:
        bus = line.bus(timeout_margin_s=0.001)

        flash_waits: list[float] = []

        async def nine_misses_its_reboot(seconds: float) -> None:
            if seconds == FLASH_WAIT_S:
                flash_waits.append(seconds)
                if len(flash_waits) == 1:
                    nine.dead = True  # (after its flash write, before its reboot)
            elif seconds == POLL_S and nine.dead:
                nine.dead = False  # back, still at the old rate
            await line.sleep(seconds)

        result = await change_baud(bus, EXPECTED, 460800, sleep=nine_misses_its_reboot)
        assert result.retried == (9,)
        assert len(flash_waits) == 2  # the line, then servo 9 again
        assert "servos 9 were silent at 460800 baud after the move" in result.text()
        assert await answering(bus) == list(EXPECTED)
        bus.close()

    asyncio.run(go())


@pytest.mark.timeout(60)
def test_the_line_moves_through_a_real_tty_to_wormsim(processes, tmp_path):
    """The host's end moved by termios on a pseudo-terminal, the simulator in its own process
    hearing the speed the tty was set to; real waits (the flash write's second)."""
    world = tmp_path / "world.yaml"
    world.write_text("world:\n  servo_baud: 115200\n")
    proc, path = processes.wormsim("--pty", "--segments", "1", "--world", str(world))
    ids = (1, 2, 3, 4)

    async def go() -> None:
        bus = Bus(SerialTransport.open(path), BusConfig(timeout_margin_s=0.02))
        result = await change_baud(bus, ids, 460800)
        assert result.moved == dict.fromkeys(ids, 115200)
        assert bus.config.baud == 460800 and bus.transport.baud == 460800
        assert await answering(bus, ids) == list(ids)
        await bus.set_baud(115200)
        assert await answering(bus, ids) == []  # they hear 460800 only now
        back = await recover(bus, ids)  # and back again, found by the scan across rates
        assert back.moved == dict.fromkeys(ids, 460800)
        assert await answering(bus, ids) == list(ids)
        bus.close()

    asyncio.run(go())
    proc.terminate()
    proc.wait(timeout=10)


@pytest.mark.parametrize(
    ("config_baud", "old_baud", "recovered", "to_set"),
    [
        (None, 115200, False, 460800),  # not known: the line moved, so the config must follow
        (None, 460800, False, None),  # not known, nothing moved
        (None, 460800, True, 460800),  # an interrupted move finished
        (115200, 115200, False, 460800),  # the config is at the old rate
        (460800, 115200, False, None),  # the config says the new rate already
        (460800, 460800, True, None),
    ],
)
def test_the_config_change_is_advised_only_when_the_config_differs(
    config_baud: int | None, old_baud: int, recovered: bool, to_set: int | None
) -> None:
    change = BaudChange(
        old_baud, 460800, (1, 2), {}, (1, 2), recovered, 1.0, config_baud=config_baud
    )
    assert change.as_dict()["config_baud_to_set"] == to_set
    advice = "set bus.baud: 460800 in the config" in change.text()
    assert advice is (to_set is not None)
    already = "the config's bus.baud is 460800 already" in change.text()
    assert already is (to_set is None and config_baud is not None)
