"""Bytes in and out of a serial line without ever blocking the asyncio event loop.

One class, :class:`SerialTransport`, drives anything pyserial can open: a real tty (a USB-RS485
adapter or an on-board UART), a pseudo-terminal (the simulator in its own process), or a port
that a transport backend opens for its URL scheme (``controller.bus.backends``: its
:data:`Opener` is handed to :func:`open_serial`). The port is put in non-blocking mode
(``timeout=0``, ``write_timeout=0``); reads wait on ``loop.add_reader(port.fileno())`` and so
cost the loop nothing while the line is quiet. A port without a file descriptor falls back to
reads in a worker thread with a short poll, so even then nothing blocks the loop. Every failure
of the port is a :class:`~wormcore.errors.TransportError`. Bytes only: framing, timeouts and
retries are the bus's. :meth:`SerialTransport.set_baud` changes the open port's rate (the
:class:`BaudSettable` seam: commissioning moves a whole line to another baud rate).

Linux extras that a real adapter wants and a pty or some USB adapters refuse (they answer
ENOTTY or EINVAL): kernel RS485 mode (the driver toggles the transmitter) and ``low_latency``
(FTDI adapters otherwise hold received bytes for up to 16 ms). Both are requested when
configured and a refusal is logged and tolerated, never fatal.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import termios
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import serial
import serial.rs485
import structlog

from wormcore.errors import TransportError

log = structlog.get_logger(__name__)

#: Poll period of the thread fallback for ports without a file descriptor.
_THREAD_POLL_S = 0.002


@runtime_checkable
class Transport(Protocol):
    """The seam between the bus and the line: everything the bus needs, nothing more."""

    name: str
    baud: int

    async def write(self, data: bytes) -> None:
        """Queue ``data`` on the line; returns once the OS has taken all of it."""

    async def read(self, max_bytes: int, deadline: float) -> bytes:
        """Bytes that have arrived (at least one), or ``b""`` once ``loop.time()`` >= deadline."""

    def discard_input(self) -> int:
        """Drop whatever is waiting in the receive buffer; returns how many bytes."""

    def close(self) -> None:
        """Release the port. Idempotent."""


@runtime_checkable
class BaudSettable(Protocol):
    """A transport whose line speed can change while it is open (commissioning moves a line)."""

    def set_baud(self, baud: int) -> None:
        """Reconfigure the open port to ``baud`` (and ``self.baud`` with it); TransportError if
        the port refuses."""


@dataclass(frozen=True)
class SerialOptions:
    """How to open a line (these come from the ``bus`` section of the config)."""

    baud: int = 115200
    rs485: bool = False  # ask the kernel driver to switch the transmitter (TIOCSRS485)
    low_latency: bool = True  # ask the driver to hand bytes over at once (ASYNC_LOW_LATENCY)


#: Opens a port in non-blocking mode (a transport backend's, for its URL scheme).
Opener = Callable[[], serial.SerialBase]


def port_holders(device: str, proc: Path = Path("/proc")) -> list[str]:
    """The processes that have ``device`` open, as ``"pid N (command)"``, from ``/proc``.

    Processes this user may not look into are not listed; an empty list means none was found.
    """
    try:
        target = os.path.realpath(device)
    except OSError:
        return []
    holders: list[str] = []
    for entry in proc.iterdir() if proc.is_dir() else ():
        if not entry.name.isdigit():
            continue
        try:
            fds = list((entry / "fd").iterdir())
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(fd) != target:
                    continue
            except OSError:
                continue
            try:
                command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
            except OSError:
                command = "?"
            holders.append(f"pid {entry.name} ({command or '?'})")
            break
    return holders


def _in_use(url: str) -> TransportError:
    holders = port_holders(url)
    held_by = "; ".join(holders) if holders else "another process (not visible to this user)"
    return TransportError(
        f"serial port {url!r} is in use by {held_by}: only one program may drive the bus. "
        "Stop it first (another wormd: systemctl stop wormd)."
    )


def open_serial(
    url: str, options: SerialOptions | None = None, opener: Opener | None = None
) -> serial.SerialBase:
    """Open ``url`` (a device path, a /dev/pts path or a pyserial URL) in non-blocking mode,
    with ``opener`` if given (a backend's, for a URL of its scheme), else with pyserial.

    A device is opened exclusively (``flock``): a second program that opens it, wormd or
    another, gets a TransportError naming the process that holds it.
    """
    opts = options or SerialOptions()
    try:
        port = (
            opener()
            if opener is not None
            else serial.serial_for_url(url, baudrate=opts.baud, timeout=0, exclusive=True)
        )
    except (serial.SerialException, ValueError, OSError) as exc:
        if isinstance(exc, serial.SerialException) and "exclusively lock" in str(exc):
            raise _in_use(url) from exc
        raise TransportError(
            f"cannot open serial port {url!r} at {opts.baud} baud: {exc}. Check the device path "
            "(ls /dev/serial/by-id/), that the adapter is plugged in, and that this user may "
            "open it (ls -l: a plain ttyUSB is the dialout group's, /dev/wormd-rs485 user "
            "wormd's)."
        ) from exc
    if opts.rs485:
        try:
            port.rs485_mode = serial.rs485.RS485Settings()
        except (ValueError, NotImplementedError, OSError, AttributeError) as exc:
            log.warning(
                "rs485_mode_unavailable",
                port=url,
                error=str(exc),
                hint="fine for a pty or an adapter that switches direction itself",
            )
    if opts.low_latency:
        setter = getattr(port, "set_low_latency_mode", None)
        if setter is not None:
            try:
                setter(True)
            except (ValueError, NotImplementedError, OSError) as exc:
                log.info("low_latency_unavailable", port=url, error=str(exc))
    return port


class SerialTransport:
    """A pyserial port made asyncio-friendly. Use :meth:`open` or wrap an already open port."""

    def __init__(self, port: serial.SerialBase, name: str | None = None) -> None:
        self._port = port
        self.name = name or str(port.port or port.name or "serial")
        self.baud = int(port.baudrate)
        self._closed = False
        self._fd: int | None
        try:
            self._fd = port.fileno()
        except (AttributeError, NotImplementedError, OSError, serial.SerialException):
            self._fd = None
        if self._fd is not None:
            port.timeout = 0
            port.write_timeout = 0
        else:
            # In-process handlers without a descriptor take writes at once; their reads poll
            # in a worker thread.
            port.timeout = _THREAD_POLL_S
            port.write_timeout = None

    @classmethod
    def open(
        cls, url: str, options: SerialOptions | None = None, opener: Opener | None = None
    ) -> SerialTransport:
        return cls(open_serial(url, options, opener), name=url)

    @property
    def uses_fd(self) -> bool:
        """True when reads wait on the port's file descriptor (no thread involved)."""
        return self._fd is not None

    @property
    def port(self) -> serial.SerialBase:
        return self._port

    async def write(self, data: bytes) -> None:
        self._check_open()
        if not data:
            return
        # The whole packet first, as it is (a port usually takes all of it at once); a
        # memoryview of the rest only when the OS took part of it.
        try:
            sent = self._port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise TransportError(f"write to {self.name} failed: {exc}") from exc
        if sent is None or sent >= len(data):
            return
        view = memoryview(data)[sent:]
        while view:
            await self._wait_writable()
            try:
                sent = self._port.write(view)
            except (serial.SerialException, OSError) as exc:
                raise TransportError(f"write to {self.name} failed: {exc}") from exc
            sent = len(view) if sent is None else sent
            view = view[sent:]

    async def _wait_writable(self) -> None:
        loop = asyncio.get_running_loop()
        if self._fd is None:
            await asyncio.sleep(_THREAD_POLL_S)
            return
        ready: asyncio.Future[None] = loop.create_future()

        def wake() -> None:
            if not ready.done():
                ready.set_result(None)

        loop.add_writer(self._fd, wake)
        try:
            await ready
        finally:
            loop.remove_writer(self._fd)

    async def read(self, max_bytes: int, deadline: float) -> bytes:
        self._check_open()
        fd = self._fd
        if fd is not None:
            # What has arrived already (the usual case once a reply is due): no loop needed.
            data = self._read_now(max_bytes)
            if data:
                return data
        loop = asyncio.get_running_loop()
        while True:
            if deadline - loop.time() <= 0:
                return b""
            if fd is None:
                data = await loop.run_in_executor(None, self._read_blocking, max_bytes)
                if data:
                    return data
                continue
            ready: asyncio.Future[None] = loop.create_future()

            def wake(fut: asyncio.Future[None] = ready) -> None:
                if not fut.done():
                    fut.set_result(None)

            loop.add_reader(fd, wake)
            timer = loop.call_at(deadline, wake)
            try:
                await ready
            finally:
                loop.remove_reader(fd)
                timer.cancel()
            data = self._read_now(max_bytes)
            if data:
                return data

    def _read_now(self, max_bytes: int) -> bytes:
        """A non-blocking read of a port with a descriptor (``timeout=0``)."""
        try:
            data = self._port.read(max_bytes)
        except (serial.SerialException, OSError) as exc:
            raise TransportError(f"read from {self.name} failed: {exc}") from exc
        return data if type(data) is bytes else bytes(data)

    def _read_blocking(self, max_bytes: int) -> bytes:
        try:
            return bytes(self._port.read(max_bytes))
        except (serial.SerialException, OSError) as exc:
            raise TransportError(f"read from {self.name} failed: {exc}") from exc

    def discard_input(self) -> int:
        self._check_open()
        port = self._port
        dropped = 0
        try:
            waiting = int(getattr(port, "in_waiting", 0))
            if waiting:
                dropped = len(port.read(waiting)) if self._fd is not None else waiting
            # Always, even with nothing counted: on a real tty tcflush also drops what the
            # driver has received but not yet handed to the line discipline, which
            # ``in_waiting`` does not count.
            reset = getattr(port, "reset_input_buffer", None)
            if reset is not None:
                reset()
        except (serial.SerialException, OSError, termios.error) as exc:  # tcflush: termios.error
            raise TransportError(f"flush of {self.name} failed: {exc}") from exc
        return dropped

    def set_baud(self, baud: int) -> None:
        """Reconfigure the open port to ``baud`` (termios on a tty; the ``sim://`` handler tells
        its robot). The caller makes sure nothing is still going out at the old rate."""
        self._check_open()
        try:
            self._port.baudrate = baud
        except (serial.SerialException, ValueError, OSError, termios.error) as exc:
            raise TransportError(f"cannot set {self.name} to {baud} baud: {exc}") from exc
        self.baud = int(self._port.baudrate)

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError(f"serial port {self.name} is closed")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._port.close()
