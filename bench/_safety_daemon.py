"""bench/safety.py's ways of running wormd: in this process on a simulated robot it can read,
as a process of its own (``wormd --sim``, or on a ``wormsim --pty`` terminal), and the helpers
around them (torque read back on a bus of the bench's own, ``wormd-safe-stop`` run as systemd
runs it, a process's peak RSS).

Nothing here imports from ``tests/``: these are the few helpers the bench needs, written again.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import os
import resource
import select
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Iterator, Mapping
from pathlib import Path
from typing import Any

import yaml

from controller.bus import requests
from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialOptions, SerialTransport
from controller.daemon import main as daemon
from controller.daemon.config import Config, config_from_mapping
from controller.daemon.sdnotify import Notifier
from controller.tools.wormctl import request
from sim.clock import MonotonicClock
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from wormcore import protocol as proto
from wormcore.params import RobotParams, ServoSpec

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
#: The stall torque of the robot's servos (what a press is a fraction of).
STALL_NM = ServoSpec().max_torque_nm
#: The default robot's servo IDs (six segments of four).
SERVO_IDS = tuple(range(1, 25))
ON, OFF = int(proto.TorqueMode.ON), int(proto.TorqueMode.OFF)
_TORQUE = proto.REGISTER["torque_enable"]
#: What a child's environment must not inherit (systemd's, and what moves the socket).
_SCRUBBED = (
    "SERVICE_RESULT",
    "EXIT_CODE",
    "EXIT_STATUS",
    "JOURNAL_STREAM",
    "RUNTIME_DIRECTORY",
    "WORMD_SOCKET",
    "NOTIFY_SOCKET",
    "WATCHDOG_USEC",
    "WATCHDOG_PID",
)
#: systemd's variables for ExecStopPost= after SIGKILL and after the watchdog's SIGABRT.
KILLED = {"SERVICE_RESULT": "signal", "EXIT_CODE": "killed", "EXIT_STATUS": "KILL"}
WATCHDOG = {"SERVICE_RESULT": "watchdog", "EXIT_CODE": "dumped", "EXIT_STATUS": "ABRT"}
#: The unit's UMask= (systemd/wormd.service).
UNIT_UMASK = 0o007


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def child_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in _SCRUBBED}
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra or {})
    return env


def console(name: str, module: str) -> list[str]:
    """The installed console script ``name``, else ``python -m module``."""
    script = BIN / name
    return [str(script)] if script.exists() else [sys.executable, "-m", module]


# ------------------------------------------------------------------------- in this process


def sections(socket_path: Path, state_dir: Path, port: str, **extra: Any) -> dict[str, Any]:
    """A config mapping: the deployment's defaults but for the socket, the state directory, the
    port and ``extra`` (sections merged key by key); logs only warnings, as JSON."""
    data: dict[str, Any] = {
        "bus": {"port": port},
        "socket": {"path": str(socket_path)},
        "logging": {"level": "warning", "format": "json"},
        "state_dir": str(state_dir),
    }
    for key, value in extra.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    return data


def sim_robot(config: Config) -> SimRobot:
    """The simulated robot ``config``'s ``sim://`` port asks for (wire time, baud, seed), on the
    wall clock, for the bench to register and read."""
    return SimRobot(
        RobotParams(n_segments=config.robot.segments, course=config.sim.course),
        clock=MonotonicClock(),
        seed=config.sim.seed,
        wire_time=config.sim.wire_time,
        baud=config.bus.baud,
        echo=config.bus.echo,
    )


async def call(path: Path, cmd: str, **args: Any) -> Any:
    reply = await request(path, cmd, args or None)
    if not reply.get("ok"):
        raise RuntimeError(f"{cmd} refused: {reply}")
    return reply["result"]


def _handler_installed() -> bool:
    """The daemon's SIGTERM handler is in place (asyncio's, once ``_drive`` set it)."""
    return signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, signal.SIG_IGN, None)


async def wait_ready(path: Path, task: asyncio.Task[int], timeout_s: float = 30.0) -> None:
    """Until the daemon in ``task`` answers status with its loop running and its SIGTERM
    handler set."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        if task.done():
            raise RuntimeError(f"wormd ended while starting: {task.result()}")
        if os.path.exists(path):  # noqa: ASYNC240 - a stat, no I/O worth a thread
            with contextlib.suppress(OSError, RuntimeError):
                reply = await request(path, "status", timeout_s=2.0)
                running = reply.get("ok") and reply["result"]["loop"]["cycles"] >= 1
                if running and _handler_installed():
                    return
        await asyncio.sleep(0.05)
    raise RuntimeError(f"wormd did not start within {timeout_s:g} s")


async def sigterm(task: asyncio.Task[int], timeout_s: float = 15.0) -> int:
    """SIGTERM to this process, which the daemon's handler turns into its safe stop; its exit
    status."""
    if not task.done():
        if not _handler_installed():
            raise RuntimeError("the daemon's SIGTERM handler is not set: not sending SIGTERM")
        os.kill(os.getpid(), signal.SIGTERM)
    return await asyncio.wait_for(task, timeout_s)


@contextlib.asynccontextmanager
async def in_process(
    data: dict[str, Any], notifier: Notifier | None = None
) -> AsyncIterator[tuple[Path, asyncio.Task[int], SimRobot, Config]]:
    """wormd (``controller.daemon.main.run``) in this event loop on a simulated robot that this
    process reads; at the end SIGTERM (the daemon's safe stop) if it still runs."""
    config = config_from_mapping(data)
    name = config.bus.port.removeprefix("sim://")
    robot = sim_robot(config)
    register_robot(name, robot)
    task = asyncio.create_task(daemon.run(config, notifier or Notifier(None)))
    path = Path(str(config.socket.path))
    try:
        await wait_ready(path, task)
        yield path, task, robot, config
    finally:
        try:
            if not task.done():
                await sigterm(task)
        finally:
            unregister(name)


def torques(robot: SimRobot) -> list[int]:
    return [int(s.torque_mode) for s in robot.servo_states()]


def hardest_press(robot: SimRobot) -> float:
    """The largest |torque| any servo exerts, as a fraction of stall."""
    return max(abs(s.torque_nm) for s in robot.servo_states()) / STALL_NM


def settle(robot: SimRobot, seconds: float = 1.0) -> None:
    """Let the simulated servos act on the last goals they were sent, with no daemon."""
    robot.advance_to(robot.clock.now() + seconds)


# ------------------------------------------------------------------------- processes


def _no_core_dump() -> None:
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # a SIGABRT leaves no core file


#: Capabilities that let root write a directory whose mode says it may not (capability(7)):
#: CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH and CAP_FOWNER.
_DAC_CAPS = (1, 2, 3)
_PR_CAPBSET_DROP = 24


def _without_dac_caps() -> None:
    """In the child before exec: no core file, and, as root, the DAC capabilities dropped from
    the bounding set, so that the exec'd wormd has none of them (as the unit's User=wormd has
    none): a directory of mode 0555 is then read-only to it as it is to wormd."""
    _no_core_dump()
    if os.geteuid() != 0:
        return
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in _DAC_CAPS:
        if libc.prctl(_PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            os.write(2, f"bench: prctl(PR_CAPBSET_DROP, {cap}) failed\n".encode())
            os._exit(126)


def write_config(path: Path, data: Mapping[str, Any]) -> Path:
    path.write_text(yaml.safe_dump(dict(data), sort_keys=False))
    return path


class Wormd:
    """``wormd`` as a process of its own, its output in ``log_path``."""

    def __init__(
        self,
        args: list[str],
        log_path: Path,
        *,
        env: Mapping[str, str] | None = None,
        umask: int = -1,
        drop_dac_caps: bool = False,
    ) -> None:
        self.log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "controller.daemon.main", *args],
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=child_env(env),
            cwd=REPO,
            umask=umask,
            preexec_fn=_without_dac_caps if drop_dac_caps else _no_core_dump,  # noqa: PLW1509
        )
        self.pid = self.proc.pid

    def wait_ready(self, socket_path: Path, timeout_s: float) -> float | None:
        """Seconds until the daemon answered status (with its loop running), or None if it
        did not within ``timeout_s`` or exited first."""
        started = time.monotonic()
        while time.monotonic() - started < timeout_s:
            if self.proc.poll() is not None:
                return None
            if socket_path.exists():
                with contextlib.suppress(OSError, RuntimeError):
                    reply = asyncio.run(request(socket_path, "status", timeout_s=2.0))
                    if reply.get("ok") and reply["result"]["loop"]["cycles"] >= 1:
                        return time.monotonic() - started
            time.sleep(0.05)
        return None

    def peak_rss_bytes(self) -> int | None:
        """VmHWM of the process (its peak resident set), from /proc; None if it is gone."""
        try:
            text = Path(f"/proc/{self.pid}/status").read_text()
        except OSError:
            return None
        for line in text.splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
        return None

    def end(self, signum: int = signal.SIGTERM, timeout_s: float = 20.0) -> int | None:
        """Send ``signum`` (to this process only) and wait; the exit status (negative: the
        signal that ended it), or None if it had to be SIGKILLed after ``timeout_s``."""
        status: int | None
        if self.proc.poll() is None:
            self.proc.send_signal(signum)
        try:
            status = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            status = None
        self._log.close()
        return status

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


class Wormsim:
    """``wormsim --pty`` as a process of its own; ``tty`` is its terminal."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [*console("wormsim", "sim.cli"), "--pty", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            env=child_env(),
            cwd=REPO,
        )
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], 10.0)
        if not ready:
            self.close()
            raise RuntimeError("wormsim printed no tty path in time")
        self.tty = self.proc.stdout.readline().strip()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


@contextlib.contextmanager
def wormsim(*args: str) -> Iterator[Wormsim]:
    sim = Wormsim(*args)
    try:
        yield sim
    finally:
        sim.close()


def read_torque(tty: str, servo_ids: tuple[int, ...] = SERVO_IDS) -> dict[int, int | None]:
    """Every servo's torque_enable, read on a bus of the bench's own (None: no answer)."""

    async def read() -> dict[int, int | None]:
        transport = SerialTransport.open(tty, SerialOptions(low_latency=False))
        bus = Bus(transport, BusConfig(retries=3))
        try:
            transport.discard_input()
            values: dict[int, int | None] = {}
            for servo_id in servo_ids:
                values[servo_id] = None
                for _ in range(3):
                    done = await bus.transact(
                        requests.read_memory(servo_id, _TORQUE.address, _TORQUE.size)
                    )
                    if done.ok and done.values is not None:
                        values[servo_id] = int(done.values["torque_enable"])
                        break
            return values
        finally:
            bus.close()

    return asyncio.run(read())


def safe_stop(*args: str, env: Mapping[str, str]) -> subprocess.CompletedProcess[str]:
    """``wormd-safe-stop ARGS`` as systemd runs the unit's ExecStopPost=: a process of its own
    with systemd's variables ``env``."""
    return subprocess.run(
        [*console("wormd-safe-stop", "controller.tools.safestop"), *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=child_env(env),
        cwd=REPO,
        check=False,
    )
