"""``wormd``: the daemon that runs the robot.

    wormd [--config FILE] [--sim | --port DEVICE] [--socket PATH] [--state-dir DIR]

Start-up, in this order, so that nothing touches the servos before the daemon knows it is the
only one and its config is sound:

1. the config (``controller.daemon.config``; a bad one: one line on stderr, exit status 2);
2. logging (``controller.daemon.logs``: JSON lines for journald, or readable on a terminal);
3. the socket (``controller.daemon.server``): a second daemon on the same socket stops here, exit 1;
4. the bus: the serial port, or a port of a transport backend's URL scheme
   (``controller.bus.backends``; ``sim://``: the in-process simulated robot, which the simulator
   builds from the ``robot`` and ``sim`` sections of the config), and the fault injector of the
   simulator if there is one (the backend's, or a separate simulator's ``sim.control_socket``);
5. the line self-check (``controller.daemon.linecheck``): the adapter's echo, which servos
   answer (and, if none, why: another baud rate, no power, noise), and the measured cycle, which
   sets the period (an explicit ``loop.period_s`` without headroom: exit status 2);
6. the runtime (``controller.daemon.runtime``): torque on, every servo read, then the control loop;
   READY=1 to systemd once the loop has run its first cycle. An estop latch file in the runtime
   directory (the socket's, ``estop``; see ``controller.daemon.latch``): torque off instead,
   state ``estop`` until ``wormctl arm``.

Every way out leaves the servos in a safe state:

- SIGTERM (or SIGINT): STOPPING=1, the loop ends after its cycle, the safe stop of
  ``safety.on_shutdown`` is sent (hold: the light hold, every segment stops where it stands and
  the gripping ones keep a light press, torque on; relax: torque off; an estopped daemon: torque
  off whatever it says), the socket is removed, exit 0.
- An unexpected exception in the start or the loop (a bug): torque off on every servo, best
  effort, the traceback logged once, exit 1 (systemd restarts the daemon).
- SIGKILL, a watchdog abort (SIGABRT), a crash of the interpreter: nothing runs here; the unit's
  ``ExecStopPost=wormd-safe-stop`` opens the port after the process is gone and turns torque
  off (``controller.tools.safestop``).

A port that cannot be opened at start ends the daemon with exit 1. A port lost later (the adapter
unplugged) does not: the runtime holds, reopens it every ``bus.reconnect_interval_s`` and
reports it (status, STATUS=), and only after ``bus.lost_exit_s`` (if > 0) does the daemon give
up with exit 1, for systemd to restart it.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import signal
import sys
from pathlib import Path
from typing import Any

import structlog

from controller.bus.backends import BACKENDS, Backend, FaultInjector, backend_for, scheme_of
from controller.bus.bus import Bus
from controller.bus.transport import Opener, SerialOptions, SerialTransport
from controller.daemon.config import Config, backend_context, load_config, with_overrides
from controller.daemon.latch import EstopLatch, latch_path
from controller.daemon.linecheck import apply as apply_line_check
from controller.daemon.linecheck import check_line
from controller.daemon.logs import configure_logging
from controller.daemon.paths import default_socket_path
from controller.daemon.runtime import Runtime
from controller.daemon.sdnotify import Notifier
from controller.daemon.server import ControlServer, Roles
from wormcore.cliutil import EXIT_USAGE, VERSION, OneLineParser
from wormcore.errors import BusLostError, ConfigError, WormdError
from wormcore.wire import CommandError, ErrorCode

log = structlog.get_logger("wormd")

EXIT_FAILURE = 1


def parse_args(argv: list[str] | None) -> Any:
    parser = OneLineParser(
        prog="wormd", description="The onboard runtime of the peristaltic crawling robot."
    )
    parser.add_argument("--config", metavar="FILE", help="YAML config (default: built-in)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--sim", action="store_true", help="drive the in-process simulated robot")
    where.add_argument("--port", metavar="DEVICE", help="serial device of the RS485 adapter")
    parser.add_argument("--socket", metavar="PATH", help="the command socket's path")
    parser.add_argument("--state-dir", metavar="DIR", help="where learned gaits are kept")
    parser.add_version()
    return parser.parse_args(argv)


def socket_path(config: Config) -> Path:
    return Path(config.socket.path) if config.socket.path else default_socket_path()


async def run(config: Config, notifier: Notifier | None = None) -> int:
    """Run the daemon until SIGTERM/SIGINT; returns the exit status."""
    notifier = notifier if notifier is not None else Notifier.from_environment()
    loop = asyncio.get_running_loop()
    runtime: Runtime | None = None

    async def handle(cmd: str, args: dict[str, Any]) -> Any:
        if runtime is None:
            raise CommandError(ErrorCode.REFUSED, "wormd is starting; try again in a moment")
        return await runtime.handle(cmd, args)

    path = socket_path(config)
    server = ControlServer(
        path,
        handle,
        Runtime.COMMANDS,
        hello=lambda: {
            "daemon": "wormd",
            "daemon_version": VERSION,
            "pid": os.getpid(),
            "state": runtime.state.value if runtime is not None else "starting",
            "segments": config.robot.segments,
            "sim": config.bus.is_sim,
        },
        mode=config.socket.mode,
        max_clients=config.socket.max_clients,
        watch_queue_lines=config.socket.watch_queue_lines,
        max_clients_per_uid=config.socket.max_clients_per_uid,
        idle_timeout_s=config.socket.idle_timeout_s,
        roles=Roles(
            operator_group=config.socket.operator_group,
            observer_group=config.socket.observer_group,
        ),
    )
    await server.start()
    transport = None
    bus: Bus | None = None
    port = config.bus.port
    backend: Backend | None = None
    injector: FaultInjector | None = None
    try:
        options = SerialOptions(
            baud=config.bus.baud, rs485=config.bus.rs485, low_latency=config.bus.low_latency
        )
        opener: Opener | None = None
        scheme = scheme_of(port)
        if scheme is not None and scheme in BACKENDS:  # sim://; else a device path, or a URL
            backend = backend_for(scheme)  # that pyserial opens itself (loop://, socket://)
            opener = functools.partial(backend.open, port, backend_context(config, scheme))
        transport = SerialTransport.open(port, options, opener)
        if backend is not None:
            injector = backend.injector(port)
        elif config.sim.control_socket:  # a separate simulator on the port's terminal
            injector = backend_for("sim").remote_injector(config.sim.control_socket)
        bus = Bus(
            transport,
            config.bus.bus_config(),
            reopen=lambda: SerialTransport.open(port, options, opener),  # after a loss, in a thread
        )
        line = await check_line(bus, config)
        config = apply_line_check(line, config)  # the period measured, the echo as found
        log.info("line_check", **line.as_dict())
        runtime = Runtime(
            config,
            bus,
            line_check=line,
            notifier=notifier,
            publish=server.publish,
            injector=injector,
            latch=EstopLatch(latch_path(path.parent)),  # the runtime directory: /run/wormd
        )
        try:
            await _drive(runtime, config, notifier, loop, path)
        except BusLostError:
            raise  # lost for bus.lost_exit_s: nothing can be sent (the servos hold their goals)
        except Exception as exc:  # a bug, or a fault no one foresaw: stop the robot, then exit
            stopped = await runtime.emergency_stop(f"{type(exc).__name__}: {exc}")
            with contextlib.suppress(Exception):  # and the learning worker, if one runs
                await asyncio.wait_for(runtime.relearn.shutdown(), 5.0)
            if isinstance(exc, WormdError):
                raise  # one line on stderr, from main()
            log.exception("control_loop_failed", torque_off=stopped)
            print(
                f"wormd: internal error, stopping ({type(exc).__name__}: {exc}); "
                f"torque {'off on every servo' if stopped else 'NOT confirmed off'}; "
                "the traceback is in the log",
                file=sys.stderr,
            )
            return EXIT_FAILURE
        notifier.stopping()
        await runtime.shutdown()
        return 0
    finally:
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(signum)
        await server.close()
        if bus is not None:
            bus.close()  # the port it has now (reopened ones replace the first)
        elif transport is not None:
            transport.close()
        if injector is not None:
            await injector.close()
        if backend is not None:
            backend.release(port)  # the robot it made, if it made one


async def _drive(
    runtime: Runtime,
    config: Config,
    notifier: Notifier,
    loop: asyncio.AbstractEventLoop,
    path: Path,
) -> None:
    """Take the servos over, then run the loop until SIGTERM/SIGINT (READY=1 after its first
    cycle); raises what the take-over or the loop raised."""
    await runtime.start()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, runtime.request_shutdown)
    loop_task = asyncio.create_task(runtime.run(), name="control-loop")
    ready = asyncio.create_task(runtime.ready.wait())
    await asyncio.wait({loop_task, ready}, return_when=asyncio.FIRST_COMPLETED)
    if runtime.ready.is_set():
        notifier.ready(
            runtime.latch.status_text()
            if runtime.latch.latched
            else f"walking ready: {config.robot.segments} segments on {config.bus.port}"
        )
        log.info(
            "ready",
            port=config.bus.port,
            socket=str(path),
            period_s=round(runtime.period_s, 4),
            segments=config.robot.segments,
        )
    ready.cancel()
    await loop_task  # until request_shutdown; a port lost for bus.lost_exit_s raises


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        config = with_overrides(
            load_config(args.config),
            port=args.port,
            sim=args.sim,
            socket_path=args.socket,
            state_dir=args.state_dir,
        )
    except ConfigError as exc:
        print(f"wormd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    configure_logging(config.logging.level, config.logging.format)
    try:
        return asyncio.run(run(config))
    except ConfigError as exc:  # found only once the robot's gaits are known
        print(f"wormd: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except WormdError as exc:
        log.error("fatal", error=str(exc))
        print(f"wormd: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
