"""The in-process fake bus: ``serial.serial_for_url("sim://...")``."""

from __future__ import annotations

import asyncio
import select
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from sim import protocol_sim
from sim.clock import ManualClock
from sim.faults import Fault, FaultKind
from sim.robot import SimRobot
from wormcore import protocol as p
from wormcore.params import RobotParams

PRESENT_1 = p.read_block(1, p.ReplySelect.PRESENT)


@pytest.fixture(autouse=True)
def sim_handlers() -> Iterator[None]:
    if "sim" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("sim")
    before = set(protocol_sim._registry)
    yield
    for name in set(protocol_sim._registry) - before:
        protocol_sim.unregister(name)


@pytest.fixture
def ports() -> Iterator[list[protocol_sim.Serial]]:
    opened: list[protocol_sim.Serial] = []
    yield opened
    for port in opened:
        port.close()


def open_port(ports: list[protocol_sim.Serial], url: str, **kwargs) -> protocol_sim.Serial:
    port = serial.serial_for_url(url, **kwargs)
    assert isinstance(port, protocol_sim.Serial)
    ports.append(port)
    return port


def test_read_request_gets_the_exact_reply(ports):
    robot = SimRobot(RobotParams(n_segments=3), clock=ManualClock())
    protocol_sim.register_robot("exact", robot)
    port = open_port(ports, "sim://exact", timeout=1.0)
    assert port.robot is robot
    assert port.write(p.read_block(12, p.ReplySelect.PRESENT)) == 8
    reply = port.read(26)
    # At rest at power on: 0.0 deg, 0 s, 0 deg/s, 45 mA, 25 C, 9.6 V - 12 x 45 mA x 0.1 ohm.
    data = bytes.fromhex("0000 0000 0000 2d00 1900 bb03 0000 0000 0000")
    assert reply == p.reply(12, 0x2A, data)
    assert p.decode_present(p.decode_reply(reply)).voltage_v == pytest.approx(9.55)


def test_default_robot_from_the_url(ports):
    port = open_port(ports, "sim://test?segments=3", timeout=0.5)
    robot = protocol_sim.get_robot("test")
    assert robot.n_segments == 3
    port.write(p.read_block(12, p.ReplySelect.PRESENT))
    assert p.decode_reply(port.read(26)).servo_id == 12
    port.close()
    again = open_port(ports, "sim://test", timeout=0.5)  # same name: the same robot
    assert again.robot is robot


def test_timeout_is_honoured_when_nobody_answers(ports):
    robot = SimRobot(RobotParams(n_segments=1), clock=ManualClock())
    robot.inject(Fault(FaultKind.DEAD, servo=1))
    protocol_sim.register_robot("dead", robot)
    port = open_port(ports, "sim://dead", timeout=0.2)
    port.write(PRESENT_1)
    start = time.monotonic()
    assert port.read(26) == b""
    assert 0.19 <= time.monotonic() - start < 0.6
    port.timeout = 0
    start = time.monotonic()
    assert port.read(26) == b""
    assert time.monotonic() - start < 0.05


def test_fileno_is_readable_exactly_when_bytes_wait(ports):
    port = open_port(ports, "sim://sel?segments=1", timeout=0)
    fd = port.fileno()
    assert select.select([fd], [], [], 0)[0] == []
    assert port.in_waiting == 0
    port.write(PRESENT_1)
    assert select.select([fd], [], [], 1.0)[0] == [fd]
    assert port.in_waiting == 26
    assert len(port.read(100)) == 26
    assert select.select([fd], [], [], 0)[0] == []


def test_wire_time_delays_delivery(ports):
    port = open_port(ports, "sim://slowline?segments=1&wire_time=1&baud=9600", timeout=1.0)
    robot = port.robot
    assert robot is not None
    expected = robot.pending_reply_time(26, 8)  # 34 bytes at 9600 baud + 100 us = 35.5 ms
    assert expected == pytest.approx(34 * 10 / 9600 + 100e-6)
    start = time.monotonic()
    port.write(PRESENT_1)
    assert port.in_waiting == 0
    assert select.select([port.fileno()], [], [], 1.0)[0]
    elapsed = time.monotonic() - start
    assert expected <= elapsed < expected + 0.15  # not early; late only by scheduling
    assert p.decode_reply(port.read(26)).servo_id == 1


def test_baud_defaults_to_the_port_setting(ports):
    port = open_port(ports, "sim://b?segments=1&wire_time=1", baudrate=57600)
    assert port.robot is not None and port.robot.baud == 57600


def test_blocking_read_returns_when_all_bytes_came(ports):
    robot = SimRobot(RobotParams(n_segments=1), clock=ManualClock())
    robot.inject(Fault(FaultKind.SLOW, servo=1, value=0.05))  # held back 50 ms, in real time
    protocol_sim.register_robot("late", robot)
    port = open_port(ports, "sim://late", timeout=None)
    start = time.monotonic()
    port.write(PRESENT_1)
    assert len(port.read(26)) == 26
    assert 0.05 <= time.monotonic() - start < 0.5


def test_cancel_read_unblocks_a_blocking_read(ports):
    port = open_port(ports, "sim://cancel?segments=1", timeout=None)
    threading.Timer(0.1, port.cancel_read).start()
    start = time.monotonic()
    assert port.read(5) == b""
    assert time.monotonic() - start < 1.0


def test_reset_input_buffer_discards_waiting_bytes(ports):
    port = open_port(ports, "sim://reset?segments=1", timeout=0)
    port.write(PRESENT_1)
    assert port.in_waiting == 26
    port.reset_input_buffer()
    port.reset_output_buffer()
    assert port.in_waiting == 0
    assert port.read(26) == b""


def test_echo_from_the_url(ports):
    port = open_port(ports, "sim://echo?segments=1&echo=1", timeout=0.5)
    port.write(PRESENT_1)
    assert port.read(8) == PRESENT_1
    assert p.decode_reply(port.read(26)).servo_id == 1


def test_faults_from_the_url(ports, tmp_path: Path):
    scenario = tmp_path / "faults.yaml"
    scenario.write_text("faults:\n  - {kind: dead, servo: 1}\n")
    port = open_port(ports, f"sim://faulty?segments=1&faults={scenario}", timeout=0.1)
    port.write(PRESENT_1)
    assert port.read(26) == b""
    port.write(p.read_block(2, p.ReplySelect.PRESENT))
    assert len(port.read(26)) == 26
    bad = tmp_path / "bad.yaml"
    bad.write_text("faults:\n  - {kind: dead, servo: 9}\n")
    with pytest.raises(serial.SerialException, match=r"faults\[0\]\.servo: no servo with ID 9"):
        serial.serial_for_url(f"sim://other?segments=1&faults={bad}")


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("sim://x?colour=red", "unknown option 'colour'"),
        ("sim://x?segments=zero", "segments='zero': expected an integer"),
        ("sim://x?segments=0", "at least 1 segment"),
        ("sim://x?wire_time=maybe", "expected 0 or 1"),
        ("sim://x?baud=-5", "positive baud rate"),
        ("sim://x?seed=1&seed=2", "given 2 times"),
        ("sim://x/extra", "unexpected path"),
    ],
)
def test_bad_urls_are_refused_clearly(url, message):
    with pytest.raises(serial.SerialException, match=message):
        serial.serial_for_url(url)


def test_options_must_agree_with_an_existing_robot(ports):
    open_port(ports, "sim://shared?segments=2")
    open_port(ports, "sim://shared?segments=2")
    with pytest.raises(serial.SerialException, match="segments=2, but the URL asks for segments=3"):
        serial.serial_for_url("sim://shared?segments=3")
    robot = SimRobot(RobotParams(n_segments=1), clock=ManualClock())
    protocol_sim.register_robot("mine", robot)
    with pytest.raises(ValueError, match="already registered"):
        protocol_sim.register_robot("mine", SimRobot(RobotParams(n_segments=1)))
    assert protocol_sim.get_robot("mine") is robot
    assert protocol_sim.unregister("mine") is robot
    assert not protocol_sim.is_registered("mine")
    with pytest.raises(KeyError, match="no simulated robot named 'mine'"):
        protocol_sim.get_robot("mine")
    assert protocol_sim.unregister("mine") is None


def test_closed_port_refuses_io(ports):
    port = open_port(ports, "sim://closed?segments=1")
    port.close()
    with pytest.raises(serial.PortNotOpenError):
        port.write(PRESENT_1)
    with pytest.raises(serial.PortNotOpenError):
        port.read(1)
    with pytest.raises(serial.PortNotOpenError):
        port.fileno()
    port.open()  # and it can be opened again
    port.write(PRESENT_1)
    port.timeout = 1.0
    assert len(port.read(26)) == 26


def test_asyncio_reader_on_the_fileno(ports):
    port = open_port(ports, "sim://aio?segments=2&wire_time=1", timeout=0)

    async def transact() -> bytes:
        loop = asyncio.get_running_loop()
        received = bytearray()
        done = asyncio.Event()

        def on_readable() -> None:
            received.extend(port.read(port.in_waiting or 1))
            if len(received) >= 26:
                done.set()

        loop.add_reader(port.fileno(), on_readable)
        try:
            port.write(p.read_block(6, p.ReplySelect.PRESENT))
            await asyncio.wait_for(done.wait(), 1.0)
        finally:
            loop.remove_reader(port.fileno())
        return bytes(received)

    reply = asyncio.run(transact())
    assert p.decode_reply(reply).servo_id == 6
