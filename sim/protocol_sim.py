"""The simulator as an in-process serial port: a pyserial URL handler for ``sim://NAME?...``.

With ``"sim"`` in :data:`serial.protocol_handler_packages` (:func:`install`, which importing
this module does), ``serial.serial_for_url(url)`` imports this module and uses its
:class:`Serial`::

    protocol_sim.install()
    port = serial.serial_for_url("sim://bench?segments=6&wire_time=1", timeout=0.05)

URL options (all optional; an unknown one is a :class:`serial.SerialException`):

==========  =========  ==========================================================
segments    6          number of segments (4 servos each, IDs 4k+1..4k+4)
seed        0          seed of every random fault effect
wire_time   0          1: replies become readable only after their wire time
baud        (port's)   line speed for the wire time (default: the port's baudrate)
echo        0          1: the host's own bytes come back first (one-wire adapter)
faults      -          path of a YAML fault scenario (see :mod:`sim.faults`)
==========  =========  ==========================================================

``NAME`` selects the robot: opening ``sim://NAME`` uses the robot registered under that name
(:func:`register_robot`, e.g. one with a manual clock, or the one an earlier open created), else
it creates a default :class:`~sim.robot.SimRobot` on the real-time clock from the options and
registers it, so a reopened port talks to the same robot. Options given for an existing robot
must agree with it.

The port's baudrate is the line's (:attr:`SimRobot.line_baud <sim.robot.SimRobot.line_baud>`):
set when the port opens and whenever the host changes it, so servos listening at another baud
(a world's ``servo_baud``, or after a baud change and a reboot) are silent until the host's port
runs at theirs.

The receive side is an ``os.pipe``: reply bytes are written into it when they become due (at
once, or from one delivery thread when wire time or a slow fault delays them), ``fileno()`` is
its read end, so ``loop.add_reader(port.fileno(), ...)`` works exactly as on a real tty.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import heapq
import os
import select
import termios
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from sim.clock import MonotonicClock
from sim.faults import check_targets, load_scenario
from sim.robot import SimRobot
from wormcore.errors import ConfigError
from wormcore.params import RobotParams

#: URL options and their defaults (baud: the port's own baudrate).
OPTIONS: tuple[str, ...] = ("segments", "seed", "wire_time", "baud", "echo", "faults")
DEFAULT_NAME = "default"
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


def install() -> None:
    """Make pyserial open ``sim://`` URLs with this module (idempotent).

    pyserial looks a URL's scheme up as a module of each package named in
    :data:`serial.protocol_handler_packages`: with ``"sim"`` there, ``sim://`` is
    ``sim.protocol_sim``. Importing this module installs it, so whoever registers a robot here
    can open it with ``serial.serial_for_url`` (or anything built on it).
    """
    if "sim" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("sim")


@dataclass(frozen=True)
class SimURL:
    """A parsed ``sim://`` URL: the robot's name and the options it gave explicitly."""

    name: str
    options: dict[str, Any]


def parse_url(url: str) -> SimURL:
    """Parse ``sim://NAME?key=value&...``; SerialException with the reason if it is not one."""
    parts = urllib.parse.urlsplit(url)
    form = "sim://NAME?segments=6&seed=0&wire_time=0&baud=115200&echo=0&faults=PATH"
    if parts.scheme != "sim":
        raise SerialException(f"expected a URL of the form {form}, got {url!r}")
    if parts.path not in ("", "/") or parts.fragment:
        raise SerialException(f"{url!r}: unexpected path or fragment; expected {form}")
    name = parts.netloc or DEFAULT_NAME
    options: dict[str, Any] = {}
    for key, values in urllib.parse.parse_qs(parts.query, keep_blank_values=True).items():
        if key not in OPTIONS:
            raise SerialException(
                f"sim://{name}: unknown option {key!r}; known options: {', '.join(OPTIONS)}"
            )
        if len(values) != 1:
            raise SerialException(f"sim://{name}: option {key!r} given {len(values)} times")
        options[key] = _parse_option(name, key, values[0])
    return SimURL(name, options)


def _parse_option(name: str, key: str, text: str) -> Any:
    where = f"sim://{name}: option {key}={text!r}"
    if key in ("wire_time", "echo"):
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise SerialException(f"{where}: expected 0 or 1")
    if key == "faults":
        if not text:
            raise SerialException(f"{where}: expected the path of a YAML fault scenario")
        return text
    try:
        value = int(text)
    except ValueError:
        raise SerialException(f"{where}: expected an integer") from None
    if key == "segments" and value < 1:
        raise SerialException(f"{where}: expected at least 1 segment")
    if key == "baud" and value <= 0:
        raise SerialException(f"{where}: expected a positive baud rate")
    return value


# ---------------------------------------------------------------------------------------------
# The registry of named robots


@dataclass
class _Entry:
    robot: SimRobot
    faults_path: str | None  # the scenario an URL-created robot was loaded with


_registry: dict[str, _Entry] = {}
_registry_lock = threading.Lock()


def register_robot(name: str, robot: SimRobot) -> None:
    """Make ``sim://name`` open ``robot`` (e.g. one with a ManualClock or injected faults)."""
    with _registry_lock:
        entry = _registry.get(name)
        if entry is not None and entry.robot is not robot:
            raise ValueError(f"a different robot is already registered as {name!r}")
        _registry[name] = _Entry(robot, None)


def get_robot(name: str) -> SimRobot:
    """The robot registered as ``name`` (KeyError if there is none)."""
    with _registry_lock:
        entry = _registry.get(name)
        if entry is None:
            known = ", ".join(sorted(_registry)) or "none"
            raise KeyError(
                f"no simulated robot named {name!r} (registered: {known}); "
                f"open sim://{name} or call register_robot() first"
            )
        return entry.robot


def is_registered(name: str) -> bool:
    """True if ``sim://name`` would open an existing robot."""
    with _registry_lock:
        return name in _registry


def unregister(name: str) -> SimRobot | None:
    """Forget ``name`` (open ports keep their robot); returns the robot it named, or None."""
    with _registry_lock:
        entry = _registry.pop(name, None)
        return entry.robot if entry is not None else None


def _robot_for(url: SimURL, default_baud: int) -> SimRobot:
    options = url.options
    with _registry_lock:
        entry = _registry.get(url.name)
        if entry is not None:
            _check_agrees(url, entry)
            return entry.robot
        robot = SimRobot(
            RobotParams(n_segments=options.get("segments", 6)),
            clock=MonotonicClock(),
            seed=options.get("seed", 0),
            wire_time=options.get("wire_time", False),
            baud=options.get("baud", default_baud),
            echo=options.get("echo", False),
        )
        faults_path = options.get("faults")
        if faults_path is not None:
            try:
                faults = load_scenario(faults_path)
                check_targets(faults, robot.n_segments, {s.servo_id for s in robot.servos})
            except ConfigError as exc:
                raise SerialException(f"sim://{url.name}: {exc}") from None
            for fault in faults:
                robot.inject(fault)
        _registry[url.name] = _Entry(robot, faults_path)
        return robot


def _check_agrees(url: SimURL, entry: _Entry) -> None:
    robot = entry.robot
    actual: dict[str, Any] = {
        "segments": robot.n_segments,
        "seed": robot.seed,
        "wire_time": robot.wire_time,
        "baud": robot.baud,
        "echo": robot.echo,
        "faults": entry.faults_path,
    }
    for key, value in url.options.items():
        if key == "faults" and entry.faults_path is not None:
            same = Path(value).resolve() == Path(entry.faults_path).resolve()
        else:
            same = actual[key] == value
        if not same:
            raise SerialException(
                f"sim://{url.name} is an existing robot with {key}={actual[key]!r}, "
                f"but the URL asks for {key}={value!r} (use another name, or unregister it)"
            )


# ---------------------------------------------------------------------------------------------
# Delivery of late bytes


class _Courier:
    """Writes byte chunks into a pipe at their due (monotonic) times, from one thread."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._queue: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.overrun_bytes = 0

    def send(self, due: float, data: bytes) -> None:
        with self._cond:
            if due <= time.monotonic() and not self._queue:
                self._write(data)
                return
            self._seq += 1
            heapq.heappush(self._queue, (due, self._seq, data))
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="sim-serial-courier", daemon=True
                )
                self._thread.start()
            self._cond.notify()

    def _write(self, data: bytes) -> None:
        """Into the pipe; what does not fit is lost, like a UART overrun."""
        try:
            written = os.write(self._fd, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            if exc.errno not in (errno.EBADF, errno.EPIPE):
                raise
            return
        self.overrun_bytes += len(data) - written

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if not self._queue:
                    self._cond.wait()
                    continue
                wait = self._queue[0][0] - time.monotonic()
                if wait > 0.0:
                    self._cond.wait(wait)
                    continue
                self._write(heapq.heappop(self._queue)[2])

    def pending(self) -> int:
        with self._cond:
            return len(self._queue)

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._queue.clear()
            self._cond.notify()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)


# ---------------------------------------------------------------------------------------------
# The port


class Serial(SerialBase):
    """A serial port whose other end is a :class:`~sim.robot.SimRobot`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.robot: SimRobot | None = None
        self.robot_name = DEFAULT_NAME
        self._rx_r = self._rx_w = self._cancel_r = self._cancel_w = -1
        self._courier: _Courier | None = None
        self.tx_bytes = 0
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        url = self.from_url(self.port)
        robot = _robot_for(url, int(self.baudrate))
        robot.line_baud = int(self.baudrate)
        self.robot = robot
        self.robot_name = url.name
        self._rx_r, self._rx_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._cancel_r, self._cancel_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._courier = _Courier(self._rx_w)
        self.is_open = True

    def from_url(self, url: str) -> SimURL:
        """Parse the port's URL (pyserial's name for it)."""
        return parse_url(url)

    def close(self) -> None:
        if not self.is_open:
            return
        self.is_open = False
        if self._courier is not None:
            self._courier.close()
            self._courier = None
        for fd in (self._rx_r, self._rx_w, self._cancel_r, self._cancel_w):
            if fd >= 0:
                os.close(fd)
        self._rx_r = self._rx_w = self._cancel_r = self._cancel_w = -1

    def _reconfigure_port(self, *args: Any, **kwargs: Any) -> None:
        """The baudrate is the line's (the servos hear only their own baud; the wire time
        follows it); the other line settings mean nothing to the simulator."""
        if self.robot is not None:
            self.robot.line_baud = int(self.baudrate)

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True

    def _check_open(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    def fileno(self) -> int:
        """The read end of the receive pipe: readable exactly when bytes are waiting."""
        self._check_open()
        return self._rx_r

    @property
    def in_waiting(self) -> int:
        self._check_open()
        return _unread(self._rx_r)

    @property
    def out_waiting(self) -> int:
        """Bytes written but not yet answered: always 0 (the robot acts on each write)."""
        self._check_open()
        return 0

    @property
    def overrun_bytes(self) -> int:
        """Reply bytes lost because nobody read the receive pipe and it filled up."""
        return self._courier.overrun_bytes if self._courier is not None else 0

    def write(self, data: Any) -> int:
        """Hand ``data`` to the robot now; its answer becomes readable when due."""
        self._check_open()
        if isinstance(data, str):
            raise TypeError(f"unicode strings are not supported, please encode to bytes: {data!r}")
        payload = bytes(data)
        assert self.robot is not None and self._courier is not None
        start = time.monotonic()
        for delay, chunk in self.robot.process(payload):
            self._courier.send(start + delay, chunk)
        self.tx_bytes += len(payload)
        return len(payload)

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes: wait for all of them (timeout None), none (0), or up to timeout."""
        self._check_open()
        if size <= 0:
            return b""
        timeout = self.timeout
        if timeout == 0:
            # Non-blocking (how the bus reads): what is waiting now, in one read - a pipe's read
            # returns all it holds up to ``size``, so a second one could only find bytes that
            # arrived in between.
            try:
                return os.read(self._rx_r, size)
            except BlockingIOError:
                return b""
        deadline = None if timeout is None else time.monotonic() + timeout
        out = bytearray()
        while len(out) < size:
            try:
                chunk = os.read(self._rx_r, size - len(out))
            except BlockingIOError:
                chunk = None
            if chunk:
                out += chunk
                continue
            if chunk == b"" or timeout == 0:
                break  # b"": the write end is closed
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0.0:
                break
            ready, _, _ = select.select([self._rx_r, self._cancel_r], [], [], wait)
            if self._cancel_r in ready:
                self._drain(self._cancel_r)
                break
        return bytes(out)

    def cancel_read(self) -> None:
        """Make a blocked read() return what it has."""
        if self._cancel_w >= 0:
            with contextlib.suppress(BlockingIOError):
                os.write(self._cancel_w, b"x")

    def cancel_write(self) -> None:
        """Writes never block here: nothing to cancel."""

    def reset_input_buffer(self) -> None:
        """Discard the bytes waiting to be read (bytes still on their way arrive later)."""
        self._check_open()
        fd = self._rx_r
        waiting = _unread(fd)
        while waiting:  # (what the pipe holds, without an empty read that raises)
            os.read(fd, waiting)
            waiting = _unread(fd)

    def reset_output_buffer(self) -> None:
        """Nothing is ever waiting to go out: every write is acted on at once."""
        self._check_open()

    def flush(self) -> None:
        self._check_open()

    @staticmethod
    def _drain(fd: int) -> None:
        while True:
            try:
                if not os.read(fd, 65536):
                    return
            except BlockingIOError:
                return


def _unread(fd: int) -> int:
    """How many bytes the pipe ``fd`` holds (FIONREAD, as ``in_waiting`` is on a tty)."""
    buf = bytearray(4)
    fcntl.ioctl(fd, termios.FIONREAD, buf)
    return int.from_bytes(buf, "little")


install()
