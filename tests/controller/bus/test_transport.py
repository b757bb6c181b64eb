"""SerialTransport on a real pseudo-terminal and on a port without a file descriptor."""

from __future__ import annotations

import asyncio
import itertools
import os
import tty

import pytest
import serial
import structlog

from controller.bus.transport import SerialOptions, SerialTransport, open_serial, port_holders
from wormcore.errors import TransportError


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    yield master, path
    os.close(master)
    os.close(slave)


def test_pty_read_write_and_deadline(pty_pair):
    master, path = pty_pair

    async def go():
        transport = SerialTransport.open(path, SerialOptions(baud=115200))
        assert transport.uses_fd
        loop = asyncio.get_running_loop()
        await transport.write(b"\xfa\xaf\x01")
        assert os.read(master, 10) == b"\xfa\xaf\x01"
        # Nothing arrives: read returns b"" at the deadline, not before, not much after.
        start = loop.time()
        assert await transport.read(100, start + 0.05) == b""
        assert 0.045 <= loop.time() - start < 0.2
        # Bytes that arrive while waiting wake the reader at once.
        loop.call_later(0.01, os.write, master, b"\xfd\xdf")
        start = loop.time()
        data = await transport.read(100, start + 1.0)
        assert data == b"\xfd\xdf"
        assert loop.time() - start < 0.5
        os.write(master, b"stale")
        await asyncio.sleep(0.01)
        assert transport.discard_input() == 5
        transport.close()
        transport.close()  # idempotent
        with pytest.raises(TransportError, match="closed"):
            await transport.write(b"x")

    asyncio.run(go())


def test_rs485_and_low_latency_refusals_are_tolerated(pty_pair):
    _master, path = pty_pair
    with structlog.testing.capture_logs() as logs:
        port = open_serial(path, SerialOptions(rs485=True, low_latency=True))
    port.close()
    events = {entry["event"] for entry in logs}
    # A pty refuses kernel RS485 mode; the refusal is logged, not raised.
    assert "rs485_mode_unavailable" in events


def test_open_missing_device_says_what_to_check():
    with pytest.raises(TransportError, match="dialout"):
        open_serial("/dev/does-not-exist-wormd")


def test_a_backends_opener_opens_the_port_and_its_failures_say_what_to_check(pty_pair):
    _master, path = pty_pair
    opened: list[str] = []

    def opener() -> serial.SerialBase:
        opened.append(path)
        return serial.serial_for_url(path, baudrate=115200, timeout=0)

    transport = SerialTransport.open("scheme://robot", SerialOptions(), opener)
    try:
        assert opened == [path] and transport.name == "scheme://robot" and transport.uses_fd
    finally:
        transport.close()

    def refusing() -> serial.SerialBase:
        raise serial.SerialException("no robot named 'robot'")

    with pytest.raises(
        TransportError, match=r"^cannot open serial port 'scheme://robot' at 115200"
    ):
        open_serial("scheme://robot", None, refusing)


def test_port_without_fileno_uses_a_thread_and_never_blocks_the_loop():
    async def go():
        transport = SerialTransport.open("loop://")
        assert not transport.uses_fd
        loop = asyncio.get_running_loop()
        ticks: list[float] = []

        async def ticker():
            for _ in range(30):
                ticks.append(loop.time())
                await asyncio.sleep(0.001)

        tick_task = asyncio.create_task(ticker())
        assert await transport.read(10, loop.time() + 0.03) == b""
        await transport.write(b"hello")
        assert await transport.read(10, loop.time() + 0.5) == b"hello"
        await tick_task
        gaps = [b - a for a, b in itertools.pairwise(ticks)]
        assert max(gaps) < 0.02
        transport.close()

    asyncio.run(go())


def test_a_second_open_of_a_device_is_refused_naming_who_holds_it(pty_pair):
    _master, device = pty_pair
    first = open_serial(device)
    try:
        with pytest.raises(TransportError) as refused:
            open_serial(device)
        message = str(refused.value)
        assert f"serial port {device!r} is in use by pid {os.getpid()} (" in message
        assert "only one program may drive the bus" in message
    finally:
        first.close()
    open_serial(device).close()  # released with the port: the next one opens it


def test_port_holders_lists_the_processes_with_the_device_open(pty_pair, tmp_path):
    _master, device = pty_pair  # the fixture holds the slave end open
    assert any(h.startswith(f"pid {os.getpid()} (") for h in port_holders(device))
    unopened = tmp_path / "ttyNOBODY"
    unopened.write_bytes(b"")
    assert port_holders(str(unopened)) == []
    with open(unopened, "rb"):
        assert port_holders(str(unopened)) == [port_holders(device)[0]]
    assert port_holders(device, proc=tmp_path / "no-proc") == []
