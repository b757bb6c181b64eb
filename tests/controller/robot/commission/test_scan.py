"""The line scan against the simulated robot, through the real codec and the sim:// port.

The robot runs on a manual clock, so its physics stands still and a flash write's deafness
lasts exactly as long as the test's sleep advances the clock. Servos at another baud, colliding
IDs and missing servos come from the simulator's world (``sim.world``), or from raw codec writes
to the simulated servos (an ID rewritten in RAM, a baud code flashed and rebooted).
"""

from __future__ import annotations

import asyncio
import inspect
import itertools
import json
import os
from collections.abc import Iterator
from typing import Any

import pytest
import structlog

from controller.bus import requests
from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialTransport
from controller.robot.commission import CommissioningError
from controller.robot.commission.scan import ALL_BAUDS, ScanReport, format_ids, scan
from sim.clock import ManualClock
from sim.faults import Fault, FaultKind
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from tests.controller.bus.test_bus import ScriptedLine
from wormcore import protocol as p
from wormcore.params import RobotParams

try:
    from sim.world import World

    WORLD_READY = "world" in inspect.signature(SimRobot).parameters and hasattr(
        SimRobot, "line_baud"
    )
except ImportError:  # helper W's sim.world has not landed
    WORLD_READY = False

needs_world = pytest.mark.skipif(
    not WORLD_READY,
    reason="sim.world (servos at another baud, colliding IDs) is not in the simulator yet",
)

EXPECTED = tuple(range(1, 25))
# A ROM area as the servos report it (model 0x3010, firmware 0x12, ID 2, baud code 07, limits
# +-120.0 deg, temperature limit 80 C), written out by hand; the present values are zeros.
ROM_OF_2 = bytes.fromhex(
    "10 30 12 00 02 00 07 00 B0 04 50 FB 00 00 50 00 00 00 00 00 00 00 00 00 02 02 08 08 08 00"
)
_names = itertools.count()


class SimLine:
    """A simulated robot on a manual clock behind ``sim://NAME``, and buses on it."""

    def __init__(self, **robot_kwargs: Any) -> None:
        self.clock = ManualClock()
        self.robot = SimRobot(clock=self.clock, seed=3, **robot_kwargs)
        self.name = f"commission-{os.getpid()}-{next(_names)}"
        register_robot(self.name, self.robot)
        self.url = f"sim://{self.name}"
        self.slept_s = 0.0

    def bus(self, **config: Any) -> Bus:
        config.setdefault("timeout_margin_s", 0.002)
        return Bus(SerialTransport.open(self.url), BusConfig(**config))

    async def sleep(self, seconds: float) -> None:
        """A procedure's wait: the robot's time moves on, the test's does not."""
        self.slept_s += seconds
        self.clock.advance(seconds)
        await asyncio.sleep(0)

    def close(self) -> None:
        unregister(self.name)


@pytest.fixture
def lines() -> Iterator[list[SimLine]]:
    made: list[SimLine] = []
    yield made
    for line in made:
        line.close()


def make_line(lines: list[SimLine], **robot_kwargs: Any) -> SimLine:
    line = SimLine(**robot_kwargs)
    lines.append(line)
    return line


async def raw_write(bus: Bus, servo_id: int, name: str, value: float) -> None:
    """A register written straight through the codec (no commissioning code involved)."""
    await bus.transact(requests.write_register(servo_id, name, value))


async def move_servos_to(line: SimLine, bus: Bus, servo_ids: list[int], baud: int) -> None:
    """Servos moved to ``baud`` by hand, as an interrupted ``wormctl baud`` leaves them."""
    for sid in servo_ids:
        await raw_write(bus, sid, "baud_rate_code", p.baud_rate_code(baud))
        await bus.transact(requests.special(sid, p.CommandFlag.WRITE_FLASH))
    line.clock.advance(1.5)
    for sid in servo_ids:
        await bus.transact(requests.special(sid, p.CommandFlag.REBOOT))


def test_scan_of_127_ids_finds_the_24_servos_quickly(lines):
    line = make_line(lines)
    seen: list[tuple[float, str]] = []

    async def go() -> tuple[ScanReport, Bus]:
        bus = Bus(SerialTransport.open(line.url), BusConfig())  # the daemon's default margin
        report = await scan(bus, EXPECTED, progress=lambda f, m: seen.append((f, m)))
        bus.close()
        return report, bus

    with structlog.testing.capture_logs() as logs:
        report, bus = asyncio.run(go())
    print(f"\nscan of 127 IDs at 115200 baud on the simulator: {report.duration_s:.3f} s")
    assert logs == []  # 103 silent IDs are the scan's answer, not 103 warnings
    assert report.found_all, report.text()
    assert report.found_ids == EXPECTED
    assert (report.missing, report.unexpected, report.colliding) == ((), (), ())
    assert report.pings == 127 and report.bauds == (115200,)
    # A missing ID costs one ping and one computed timeout: no retry.
    assert all(bus.servo_counters(i).requests == 1 for i in range(25, 128))
    window_s = 9 * bus.config.byte_time_s + bus.config.return_delay_s + bus.config.timeout_margin_s
    assert report.duration_s < 103 * window_s * 1.5 + 0.5
    # progress after every ping, up to 1
    assert len(seen) == 127 and seen[-1][0] == 1.0
    assert [f for f, _ in seen] == sorted(f for f, _ in seen)
    assert seen[0][1] == "115200 baud: ID 1"


def test_each_servo_reports_model_firmware_and_rom_settings(lines):
    line = make_line(lines)

    async def go() -> ScanReport:
        bus = line.bus()
        await raw_write(bus, 6, "max_torque", 40)
        await raw_write(bus, 6, "reverse", 1)
        report = await scan(bus, EXPECTED, ids=range(1, 9))
        bus.close()
        return report

    report = asyncio.run(go())
    servo = report.servo(6)
    assert (servo.model_number, servo.firmware_version) == (0x3010, 0x12)
    assert servo.baud == 115200 and servo.rom_baud == 115200
    assert servo.return_delay_us == pytest.approx(100.0)
    assert servo.max_torque_pct == 40
    row = servo.as_dict()
    assert row["model"] == "0x3010"
    assert row["reverse"] is True
    assert (row["cw_angle_limit_deg"], row["ccw_angle_limit_deg"]) == (120.0, -120.0)
    assert row["temperature_limit_c"] == 80
    assert row["colliding"] is False and row["corrupt_answers"] == 0
    assert report.servo(5).as_dict()["reverse"] is False
    table = report.text()
    assert "0x3010" in table and "40 %" in table


def test_missing_and_unexpected_ids_against_the_config(lines):
    line = make_line(lines)
    line.robot.inject(Fault(FaultKind.DEAD, servo=7))

    async def go() -> ScanReport:
        bus = line.bus()
        await raw_write(bus, 24, "servo_id", 40)  # in RAM only: what a stray servo looks like
        report = await scan(bus, EXPECTED)
        bus.close()
        return report

    report = asyncio.run(go())
    assert report.missing == (7, 24)
    assert report.unexpected == (40,)
    assert report.colliding == ()
    assert not report.found_all
    assert report.servo(40).notes == ()
    text = report.text()
    assert "missing: 7, 24" in text and "--all-bauds" in text
    assert "unexpected: 40" in text and "set-id" in text
    data = json.loads(json.dumps(report.as_dict()))
    assert data["missing"] == [7, 24] and data["unexpected"] == [40]
    assert data["found_all"] is False
    assert len(data["servos"]) == 23


def test_two_servos_on_one_id_are_reported_colliding(lines):
    # Today's wire hands the host both answers back to back; a world that garbles them gives
    # corrupt packets instead: either way the ID is reported colliding.
    line = make_line(lines)

    async def go() -> ScanReport:
        bus = line.bus()
        await raw_write(bus, 6, "servo_id", 5)
        report = await scan(bus, range(1, 9), ids=range(1, 12))
        bus.close()
        return report

    report = asyncio.run(go())
    assert report.colliding == (5,)
    assert report.duplicates == (5,)
    assert report.missing == (6,)
    assert not report.servo(4).colliding
    five = report.servo(5)
    assert five.corrupt_answers >= 2
    assert "colliding: 5" in report.text() and "two servos share the ID" in report.text()


def test_two_clean_answers_to_one_request_are_a_collision_too():
    # Two alike servos whose replies do not overlap (one answers after the other): every answer
    # is clean, but twice as many bytes come as one answer takes.
    memory = bytearray(128)
    memory[0:30] = ROM_OF_2
    memory[0x23] = 100

    def respond(request: bytes) -> bytes:
        packet = p.decode_command(request)
        assert isinstance(packet, p.CommandPacket)
        if packet.servo_id not in (1, 2):
            return b""
        if packet.reply_select == p.ReplySelect.ACK:
            answer = bytes([p.ACK_BYTE])
        else:
            span = p.reply_range(packet)
            assert span is not None
            start, length = span
            answer = p.reply(packet.servo_id, start, bytes(memory[start : start + length]))
        return answer * (2 if packet.servo_id == 2 else 1)

    async def go() -> ScanReport:
        bus = Bus(ScriptedLine(respond), BusConfig(timeout_margin_s=0.0005))
        return await scan(bus, (1, 2), ids=range(1, 4))

    report = asyncio.run(go())
    assert report.colliding == (2,)
    assert report.servo(2).corrupt_answers >= 2
    assert not report.servo(1).colliding and report.servo(1).corrupt_answers == 0


@needs_world
def test_colliding_ids_of_the_world_garble_and_are_reported(lines):
    ids = ((1, 2, 3, 4), (5, 6, 7, 7))  # servos 7 and 8 both answer to 7; ID 8 is missing
    line = make_line(lines, params=RobotParams(n_segments=2), world=World(servo_ids=ids))

    async def go() -> ScanReport:
        bus = line.bus()
        report = await scan(bus, range(1, 9), ids=range(1, 12))
        bus.close()
        return report

    report = asyncio.run(go())
    assert report.colliding == (7,)
    assert report.missing == (8,)
    assert [s.servo_id for s in report.servos if not s.colliding] == [1, 2, 3, 4, 5, 6]


@needs_world
def test_world_with_a_missing_and_an_extra_servo(lines):
    ids = ((1, 2, None, 4),)
    line = make_line(
        lines, params=RobotParams(n_segments=1), world=World(servo_ids=ids, extra_servo_ids=(99,))
    )

    async def go() -> ScanReport:
        bus = line.bus()
        report = await scan(bus, range(1, 5))
        bus.close()
        return report

    report = asyncio.run(go())
    assert (report.missing, report.unexpected, report.colliding) == ((3,), (99,), ())


@needs_world
def test_scan_across_baud_rates_says_where_each_servo_is(lines):
    line = make_line(lines, world=World(servo_baud=115200))  # servos hear their own rate only

    # IDs 9..16 across all 11 rates (all 127 IDs take ~7 s of wire time: 9600 baud is slow)
    ids = range(9, 17)

    async def go() -> tuple[ScanReport, ScanReport, Bus]:
        bus = line.bus(timeout_margin_s=0.001)
        await move_servos_to(line, bus, list(range(13, 25)), 460800)
        at_line = await scan(bus, EXPECTED)
        everywhere = await scan(bus, EXPECTED, bauds=ALL_BAUDS, ids=ids)
        bus.close()
        return at_line, everywhere, bus

    at_line, everywhere, bus = asyncio.run(go())
    print(f"\nscan of 8 IDs x 11 baud rates: {everywhere.duration_s:.2f} s")
    assert at_line.missing == tuple(range(13, 25))
    assert "--all-bauds" in at_line.text()
    assert everywhere.missing == ()
    assert everywhere.elsewhere == dict.fromkeys(range(13, 17), (460800,))
    assert everywhere.bauds[0] == 115200 and len(everywhere.bauds) == 11
    assert everywhere.pings == 8 * 11
    assert {s.servo_id: s.baud for s in everywhere.servos} == {
        **dict.fromkeys(range(9, 13), 115200),
        **dict.fromkeys(range(13, 17), 460800),
    }
    assert everywhere.servo(13).rom_baud == 460800
    assert not everywhere.found_all
    assert "not at the line's 115200 baud: 13-16 at 460800:" in everywhere.text()
    assert "`wormctl baud 115200`" in everywhere.text()
    # the line is left at the rate it had
    assert bus.config.baud == 115200 and line.robot.line_baud == 115200


def test_scan_refuses_rates_futaba_does_not_have_and_ports_that_cannot_move(lines):
    line = make_line(lines)

    class FixedRate:
        """A transport that cannot change its baud rate."""

        def __init__(self, inner: SerialTransport) -> None:
            self.inner = inner
            self.name = inner.name
            self.baud = inner.baud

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
        with pytest.raises(CommissioningError, match="12345 baud: not a Futaba servo rate"):
            await scan(bus, EXPECTED, bauds=[12345])
        with pytest.raises(CommissioningError, match=r"outside 1\.\.127"):
            await scan(bus, EXPECTED, ids=[0])
        bus.close()
        fixed = Bus(FixedRate(SerialTransport.open(line.url)))
        with pytest.raises(CommissioningError, match="cannot change its baud rate"):
            await scan(fixed, EXPECTED, bauds=ALL_BAUDS)
        report = await scan(fixed, EXPECTED, bauds=[115200], ids=range(1, 3))
        assert report.found_ids == (1, 2)
        fixed.close()

    asyncio.run(go())


def test_format_ids_runs():
    assert format_ids([1, 2, 3, 5, 7, 8]) == "1-3, 5, 7-8"
    assert format_ids([]) == "none"
