"""``wormsim``: the simulated robot as a separate process behind a pseudo-terminal.

    wormsim scenario FILE... [--out DIR] [--keep] [--state-dir DIR]   (the harness: sim.scenario)
    wormsim --pty [--segments N] [--faults FILE] [--world FILE] [--wire-time] [--baud B]
                  [--seed S] [--echo] [--lockstep PERIOD_S] [--wall-width-mm W] [--friction MU]
                  [--narrowing X0:X1:W ...] [--report FILE] [--control PATH]

``--world FILE``: the world the servos live in, apart from the onboard model (a YAML
``world:`` mapping, :mod:`sim.world`; docs/harness.md lists its keys): their physics, per-servo
current gains and zero offsets, the adapter's latency and echo, power, the servos' baud and IDs,
the wall (its ``course`` replaces ``--wall-width-mm``, ``--friction`` and ``--narrowing``).
The line's baud is the terminal's: the speed the client set on its side of the pty, read when
bytes arrive, so servos at another baud stay silent as on a real line (and the wire time follows
it).

``--lockstep PERIOD_S``: the robot's clock advances by PERIOD_S at each goal packet (the start of
the host's control cycle) instead of following the wall clock: the clock a daemon in lockstep
mode (``loop.clock: lockstep``) shares with it, so a run gives the same figures on any machine.
``--report FILE``: after each such cycle one JSON line ``{"t_s": ..., "x_mm": ...}`` with the
robot's true tail position (what the simulated-fault harness measures speeds with), and the
servos whose fault shows just then (``SimRobot.faults_showing``: ``"cut_out": [IDS]`` for an
over-temperature cut-out, ``"stuck_away": [IDS]`` for a stuck servo commanded away from where
it sticks), from which the harness times those detections.
``--control PATH``: a Unix socket at PATH through which faults are injected and cleared while
the simulator runs (JSON lines, see :mod:`sim.control`; the daemon's ``sim.control_socket``):
how a fault lands exactly at a gait step. Its ``straighten`` is a person's hands holding the
limp links straight (``wormctl calibrate zero``'s request). It is listening before the tty path
is printed.

The first line on stdout is the path of the terminal to open (``/dev/pts/N``), flushed at once;
nothing else is ever written to stdout. The simulator then answers on that terminal, like servos
on an RS485 adapter, until SIGTERM or SIGINT (exit status 0). A bad argument or fault scenario
is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import array
import errno
import fcntl
import heapq
import os
import select
import signal
import sys
import termios
import time
import tty
from collections.abc import Sequence
from types import FrameType
from typing import TextIO

from sim.clock import MonotonicClock
from sim.control import SimControlServer
from sim.faults import check_targets, load_scenario
from sim.robot import SimRobot
from sim.world import World, check_world, load_world
from wormcore.cliutil import EXIT_USAGE, OneLineParser, integer, positive_int
from wormcore.errors import ConfigError
from wormcore.params import Course, RobotParams

PROG = "wormsim"
_READ_CHUNK = 4096


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog=PROG,
        description="Run the simulated peristaltic robot as a fake RS485 servo bus.",
    )
    parser.add_version()
    parser.add_argument(
        "--pty",
        action="store_true",
        help="serve on a new pseudo-terminal; its path is the first line on stdout",
    )
    parser.add_argument(
        "--segments", type=positive_int, default=6, help="number of segments (default 6)"
    )
    parser.add_argument("--faults", metavar="FILE", help="YAML fault scenario to inject")
    parser.add_argument(
        "--world", metavar="FILE", help="YAML world: how the servos differ from the model"
    )
    parser.add_argument(
        "--wire-time",
        action="store_true",
        help="deliver replies only after their wire time (bytes x 10 / baud + return delay)",
    )
    parser.add_argument(
        "--baud", type=positive_int, default=115200, help="baud rate for the wire time"
    )
    parser.add_argument("--seed", type=integer, default=0, help="seed of the random fault effects")
    parser.add_argument(
        "--echo", action="store_true", help="echo the host's bytes back first (one-wire adapter)"
    )
    parser.add_argument(
        "--lockstep",
        type=_positive_float,
        metavar="PERIOD_S",
        help="advance the clock by PERIOD_S at each goal packet (shared with the host)",
    )
    parser.add_argument(
        "--wall-width-mm", type=_positive_float, default=250.0, help="channel width (default 250)"
    )
    parser.add_argument(
        "--friction", type=_positive_float, default=0.5, help="grip friction (default 0.5)"
    )
    parser.add_argument(
        "--narrowing",
        type=_narrowing,
        action="append",
        default=[],
        metavar="X0:X1:W",
        help="a section from X0 to X1 mm of width W mm (repeatable)",
    )
    parser.add_argument("--report", metavar="FILE", help="true position per cycle (lockstep)")
    parser.add_argument(
        "--control",
        metavar="PATH",
        help="serve a control socket at PATH: inject and clear faults, straighten limp links "
        "(sim.control)",
    )
    return parser


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def _narrowing(text: str) -> tuple[float, float, float]:
    try:
        x0, x1, width = (float(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected X0:X1:W in mm (e.g. 500:900:230), got {text!r}"
        ) from None
    return x0, x1, width


def _error(message: str) -> int:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)
    return EXIT_USAGE


def main(argv: Sequence[str] | None = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    if arguments[:1] == ["scenario"]:  # the fault harness (sim.scenario)
        # The harness (the daemon's config, wormctl, learning) is imported only for `scenario`:
        # at module level it doubled the start-up of every `wormsim --pty` (0.73 -> 1.45 s).
        from sim.scenario import main as scenario_main  # noqa: PLC0415 - start-up time

        return scenario_main(arguments[1:])
    args = build_parser().parse_args(arguments)
    if not args.pty:
        return _error("nothing to do: give --pty to serve the simulator on a pseudo-terminal")
    if args.lockstep is not None and args.wire_time:
        return _error("--lockstep and --wire-time exclude each other (lockstep time is virtual)")
    if args.report is not None and args.lockstep is None:
        return _error("--report needs --lockstep")
    try:
        course = Course(
            wall_width_mm=args.wall_width_mm,
            grip_friction=args.friction,
            narrowings=tuple(args.narrowing),
        )
    except ValueError as exc:
        return _error(f"bad course: {exc}")
    world: World | None = None
    if args.world is not None:
        try:
            world = load_world(args.world)
            check_world(world, args.segments, range(1, 4 * args.segments + 1), source=args.world)
        except ConfigError as exc:
            return _error(str(exc))
    try:
        robot = SimRobot(
            RobotParams(n_segments=args.segments, course=course),
            clock=None if args.lockstep is not None else MonotonicClock(),
            seed=args.seed,
            wire_time=args.wire_time,
            baud=args.baud,
            echo=args.echo,
            lockstep_s=args.lockstep,
            world=world,
        )
    except ValueError as exc:
        return _error(str(exc))
    if args.faults is not None:
        try:
            faults = load_scenario(args.faults)
            check_targets(faults, robot.n_segments, {s.servo_id for s in robot.servos})
        except ConfigError as exc:
            return _error(str(exc))
        for fault in faults:
            robot.inject(fault)
    report = None
    if args.report is not None:
        try:
            report = open(args.report, "w", encoding="utf-8")  # noqa: SIM115 - lives as long as the server
        except OSError as exc:
            return _error(f"cannot write the report {args.report}: {exc}")
    control = None
    try:
        if args.control is not None:
            try:
                control = SimControlServer(robot, args.control)
            except ConfigError as exc:
                return _error(str(exc))
        return serve_pty(robot, report, control)
    finally:
        if control is not None:
            control.close()
        if report is not None:
            report.close()


class _PtyServer:
    """One robot behind the master side of a pseudo-terminal."""

    def __init__(
        self, robot: SimRobot, master: int, report: TextIO | None = None, slave: int | None = None
    ) -> None:
        self.robot = robot
        self.master = master
        self.slave = slave
        self.report = report
        self._reported_s = -1.0
        self._late: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self.overrun_bytes = 0

    def on_readable(self) -> None:
        try:
            data = os.read(self.master, _READ_CHUNK)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:  # no slave side open just now
                time.sleep(0.01)
                return
            raise
        if not data:
            return
        if self.slave is not None:
            baud = tty_baud(self.slave)  # as the client set it: its bytes went at that speed
            if baud is not None and baud != self.robot.line_baud:
                self.robot.line_baud = baud
        start = time.monotonic()
        for delay, chunk in self.robot.process(data):
            if delay <= 0.0 and not self._late:
                self._send(chunk)
            else:
                self._seq += 1
                heapq.heappush(self._late, (start + delay, self._seq, chunk))
        if self.report is not None and self.robot.elapsed_s != self._reported_s:
            self._reported_s = self.robot.elapsed_s
            x_mm = self.robot.true_position_mm
            extra = "".join(f', "{k}": {ids}' for k, ids in self.robot.faults_showing().items())
            self.report.write(f'{{"t_s": {self._reported_s:.6f}, "x_mm": {x_mm:.4f}{extra}}}\n')
            self.report.flush()

    def send_due(self) -> None:
        now = time.monotonic()
        while self._late and self._late[0][0] <= now:
            self._send(heapq.heappop(self._late)[2])

    def wait_s(self) -> float | None:
        if not self._late:
            return None
        return max(0.0, self._late[0][0] - time.monotonic())

    def _send(self, data: bytes) -> None:
        """Into the terminal; what the client's full input buffer cannot take is lost."""
        try:
            written = os.write(self.master, data)
        except BlockingIOError:
            written = 0
        self.overrun_bytes += len(data) - written


#: Linux: the termios2 ioctl and the flag of a speed given as a number (pyserial's names).
_TCGETS2 = 0x802C542A
_BOTHER = 0o010000
_SPEEDS: dict[int, int] = {
    getattr(termios, name): int(name[1:])
    for name in dir(termios)
    if name[:1] == "B" and name[1:].isdigit() and name != "B0"
}


def tty_baud(fd: int) -> int | None:
    """The output speed of the terminal ``fd`` in baud (None when it cannot be told).

    A standard rate is a ``B...`` code of termios; any other (14400, 28800, 76800, 153600 for
    Futaba's rates) is set with ``BOTHER`` and read back with the termios2 ioctl, as pyserial
    sets it."""
    try:
        speed = termios.tcgetattr(fd)[5]
    except termios.error:
        return None
    rate = _SPEEDS.get(speed)
    if rate is not None or speed != _BOTHER:
        return rate
    buf = array.array("I", [0] * 64)
    try:
        fcntl.ioctl(fd, _TCGETS2, buf)
    except OSError:
        return None
    return int(buf[10]) or None  # c_ospeed


def serve_pty(
    robot: SimRobot, report: TextIO | None = None, control: SimControlServer | None = None
) -> int:
    """Open a pseudo-terminal, print its path, answer on it until SIGTERM/SIGINT; exit 0.

    ``control``: a control socket served in the same loop, its requests before the terminal's
    bytes when both are waiting (a daemon waits for a control reply before its next packet).
    """
    master, slave = os.openpty()
    # Raw on the slave: no echo, no line editing, no CR/LF translation, 8 bit clean. The slave
    # stays open here too, so the master never reads EIO between two clients.
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.set_blocking(master, False)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    stopping: list[int] = []

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        stopping.append(signum)

    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    server = _PtyServer(robot, master, report, slave)
    print(path, flush=True)
    ids = [sid for segment in robot.servo_ids for sid in segment]
    print(
        f"{PROG}: {robot.n_segments} segments (servo IDs {min(ids)}..{max(ids)}) on {path}",
        file=sys.stderr,
        flush=True,
    )
    try:
        while not stopping:
            control_fds = control.fds() if control is not None else []
            readable, _, _ = select.select([master, wake_r, *control_fds], [], [], server.wait_s())
            if control is not None:
                for fd in readable:
                    if fd in control_fds:
                        control.on_readable(fd)
            if wake_r in readable:
                try:
                    while os.read(wake_r, 512):
                        pass
                except BlockingIOError:
                    pass
            if master in readable:
                server.on_readable()
            server.send_due()
    finally:
        signal.set_wakeup_fd(-1)
        for fd in (master, slave, wake_r, wake_w):
            os.close(fd)
    name = signal.Signals(stopping[0]).name
    print(f"{PROG}: stopped by {name}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
