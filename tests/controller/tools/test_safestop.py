"""``wormd-safe-stop``: after wormd is gone (killed, aborted, stopped), torque off, read back.

The product as systemd runs it: the simulator in a process of its own behind a pseudo-terminal
(``wormsim --pty``), wormd driving it and walking, then wormd ended the way the test is about,
then the helper as a process with the variables systemd gives an ``ExecStopPost=`` command.
Every servo's ``torque_enable`` is read back by the test itself (a bus of its own on the tty)
before the helper runs (what wormd left) and after it has exited (what the helper did).
"""

from __future__ import annotations

import asyncio
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import cast

import pytest

from controller.bus import requests
from controller.bus.bus import Bus, BusConfig
from controller.bus.transport import SerialOptions, SerialTransport
from controller.daemon.latch import EstopLatch, latch_path
from controller.daemon.logs import reset_logging
from controller.tools import safestop
from controller.tools.safestop import CLEAN_EXIT, Outcome, decide
from controller.tools.wormctl import request_sync, wait_for_daemon
from tests.processes import Processes
from tests.profiles import install_sim_profile
from wormcore import protocol as proto
from wormcore.cliutil import VERSION

#: The default robot's servos: six segments of four (wormsim --segments 6 answers on the same).
SERVO_IDS = tuple(range(1, 25))
ON, OFF = int(proto.TorqueMode.ON), int(proto.TorqueMode.OFF)
_TORQUE = proto.REGISTER["torque_enable"]
#: The installed console script (``pip install -e .``), else the module.
SAFE_STOP = Path(sys.executable).with_name("wormd-safe-stop")
#: What a test's environment must not inherit: systemd's, and what moves the socket.
_SCRUBBED = (*safestop.SYSTEMD_VARIABLES, "JOURNAL_STREAM", "RUNTIME_DIRECTORY", "WORMD_SOCKET")

KILLED = {"SERVICE_RESULT": "signal", "EXIT_CODE": "killed", "EXIT_STATUS": "KILL"}
WATCHDOG = {"SERVICE_RESULT": "watchdog", "EXIT_CODE": "dumped", "EXIT_STATUS": "ABRT"}


@pytest.fixture
def short_dir() -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix="ss", dir="/tmp"))  # a socket path must be short
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(autouse=True)
def _logging_reset() -> Iterator[None]:
    yield
    reset_logging()  # main() in this process configures logging


# ------------------------------------------------------------------------- helpers


def safe_stop(*args: str, env: Mapping[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run the helper as systemd would: a process of its own, with ``env`` on top."""
    command = (
        [str(SAFE_STOP), *args]
        if SAFE_STOP.exists()
        else [sys.executable, "-m", "controller.tools.safestop", *args]
    )
    full_env = {k: v for k, v in os.environ.items() if k not in _SCRUBBED}
    full_env.update(env or {})
    return subprocess.run(
        command, capture_output=True, text=True, timeout=30, env=full_env, check=False
    )


def read_torque(tty: str, servo_ids: tuple[int, ...] = SERVO_IDS) -> dict[int, int | None]:
    """Every servo's torque_enable, read on a bus of the test's own (None: no answer)."""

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


def all_(value: int) -> dict[int, int | None]:
    return dict.fromkeys(SERVO_IDS, value)


def _no_core_dump() -> None:
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # SIGABRT: no core file of the test's wormd


def start_wormd(
    processes: Processes, tty: str, short_dir: Path, config: Path | None = None
) -> tuple[subprocess.Popen[str], Path]:
    """wormd on ``tty``, answering on its socket; it and its socket."""
    socket_path = short_dir / "wormd.sock"
    install_sim_profile(short_dir / "state")  # a real tty: walk needs the robot's profile
    args = ["--port", tty, "--socket", str(socket_path), "--state-dir", str(short_dir / "state")]
    if config is not None:
        args = ["--config", str(config), *args]
    wormd = subprocess.Popen(
        [sys.executable, "-m", "controller.daemon.main", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={k: v for k, v in os.environ.items() if k not in _SCRUBBED},
        preexec_fn=_no_core_dump,  # noqa: PLW1509 (no threads in the test process to fear)
    )
    processes.started.append(wormd)  # killed after the test if it still runs
    wait_for_daemon(socket_path, wormd, 20.0)
    return wormd, socket_path


def walk(socket_path: Path) -> None:
    """Walk until a step is under way (the servos are moving, torque on)."""
    assert request_sync(socket_path, "walk")["ok"]
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        status = request_sync(socket_path, "status")["result"]
        if status["gait"]["step"] >= 1:
            return
        time.sleep(0.05)
    pytest.fail(f"wormd did not start walking: {status}")


def end(wormd: subprocess.Popen[str], signum: int) -> int:
    wormd.send_signal(signum)
    try:
        wormd.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        wormd.kill()
        pytest.fail(f"wormd did not end after signal {signum}")
    return wormd.returncode


def hold_config(short_dir: Path) -> Path:
    config = short_dir / "wormd.yaml"
    config.write_text("safety:\n  on_shutdown: hold\n")
    return config


# ------------------------------------------------------------------------- killed, aborted


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("signum", "environment"),
    [(signal.SIGKILL, KILLED), (signal.SIGABRT, WATCHDOG)],
    ids=["sigkill", "watchdog-sigabrt"],
)
def test_wormd_killed_while_walking_leaves_torque_on_and_the_helper_turns_it_off(
    short_dir, processes, signum, environment
):
    _sim, tty = processes.wormsim("--pty", "--segments", "6", must_live=True)
    wormd, socket_path = start_wormd(processes, tty, short_dir, hold_config(short_dir))
    walk(socket_path)
    assert end(wormd, signum) == -signum
    assert read_torque(tty) == all_(ON)  # what the issue is about: nobody switched it off

    done = safe_stop("--port", tty, "--socket", str(socket_path), env=environment)

    assert done.returncode == 0, done.stderr
    assert "wormd-safe-stop: torque off on 24 of 24 servos (read back)" in done.stderr
    said = " ".join(f"{k}={v}" for k, v in environment.items())
    assert f"wormd did not stop cleanly ({said})" in done.stderr
    assert "Traceback" not in done.stderr
    assert read_torque(tty) == all_(OFF)


# ------------------------------------------------------------------------- a clean stop


@pytest.mark.timeout(60)
def test_a_clean_stop_with_hold_is_left_holding(short_dir, processes):
    _sim, tty = processes.wormsim("--pty", "--segments", "6", must_live=True)
    config = hold_config(short_dir)
    wormd, socket_path = start_wormd(processes, tty, short_dir, config)
    walk(socket_path)
    assert end(wormd, signal.SIGTERM) == 0  # the daemon's own safe stop: hold
    assert read_torque(tty) == all_(ON)

    done = safe_stop(
        "--config", str(config), "--port", tty, "--socket", str(socket_path), env=CLEAN_EXIT
    )

    assert done.returncode == 0, done.stderr
    assert "leaving the servos as it left them" in done.stderr
    assert "torque off" not in done.stderr
    assert read_torque(tty) == all_(ON)


@pytest.mark.timeout(60)
def test_a_clean_stop_with_hold_but_the_estop_latched_is_torque_off(short_dir, processes):
    _sim, tty = processes.wormsim("--pty", "--segments", "6", must_live=True)
    config = hold_config(short_dir)
    wormd, socket_path = start_wormd(processes, tty, short_dir, config)
    walk(socket_path)
    assert end(wormd, signal.SIGTERM) == 0
    assert read_torque(tty) == all_(ON)
    latch = EstopLatch(latch_path(socket_path.parent))  # the daemon's latch file, by its rule
    latch.set("estop while stopping (test)")
    assert latch.persisted

    done = safe_stop(
        "--config", str(config), "--port", tty, "--socket", str(socket_path), env=CLEAN_EXIT
    )

    assert done.returncode == 0, done.stderr
    assert "the estop is latched since" in done.stderr
    assert str(latch_path(socket_path.parent)) in done.stderr
    assert "torque off on 24 of 24 servos (read back)" in done.stderr
    assert read_torque(tty) == all_(OFF)


# ------------------------------------------------------------------------- the daemon alive


@pytest.mark.timeout(60)
def test_a_port_the_daemon_still_holds_is_exit_1_naming_it_and_left_alone(short_dir, processes):
    _sim, tty = processes.wormsim("--pty", "--segments", "6", must_live=True)
    wormd, socket_path = start_wormd(processes, tty, short_dir)
    walk(socket_path)

    done = safe_stop("--port", tty, "--socket", str(socket_path), "--mode", "off")

    assert done.returncode == 1, done.stderr
    line = done.stderr.strip().splitlines()[-1]
    assert line.startswith("wormd-safe-stop: torque NOT switched off: serial port"), line
    assert f"is in use by pid {wormd.pid} (" in line or f"; pid {wormd.pid} (" in line, line
    assert "Traceback" not in done.stderr
    assert request_sync(socket_path, "status")["result"]["state"] == "walking"  # undisturbed
    assert end(wormd, signal.SIGKILL) == -signal.SIGKILL
    assert read_torque(tty) == all_(ON)  # the helper wrote nothing


# ------------------------------------------------------------------------- a bad config


@pytest.mark.timeout(60)
def test_a_bad_config_still_switches_torque_off(short_dir, processes):
    _sim, tty = processes.wormsim("--pty", "--segments", "6", must_live=True)
    wormd, socket_path = start_wormd(processes, tty, short_dir)
    walk(socket_path)
    assert end(wormd, signal.SIGKILL) == -signal.SIGKILL
    assert read_torque(tty) == all_(ON)
    bad = short_dir / "bad.yaml"
    bad.write_text("safety:\n  on_shutdwn: hold\n")  # a typo: the config cannot be loaded

    done = safe_stop(
        "--config", str(bad), "--port", tty, "--socket", str(socket_path), env=CLEAN_EXIT
    )

    assert done.returncode == 0, done.stderr
    assert "on_shutdwn" in done.stderr  # the config's error, said
    assert f"using the built-in defaults with --port {tty}" in done.stderr
    assert "the config could not be loaded" in done.stderr
    assert "torque off on 24 of 24 servos (read back)" in done.stderr
    assert read_torque(tty) == all_(OFF)


# ------------------------------------------------------------------------- silent servos


@pytest.mark.timeout(60)
def test_servos_that_do_not_answer_are_named_and_exit_1(processes):
    _sim, tty = processes.wormsim("--pty", "--segments", "5", must_live=True)  # 20 servos

    done = safe_stop("--port", tty)  # the default config: 24

    assert done.returncode == 1, done.stderr
    assert (
        "wormd-safe-stop: torque off on 20 of 24 servos (read back); "
        "no answer from servos 21, 22, 23, 24"
    ) in done.stderr
    assert read_torque(tty, SERVO_IDS[:20]) == dict.fromkeys(SERVO_IDS[:20], OFF)

    # rounds of retries for the silent four take longer than this: it gives up, saying so
    done = safe_stop("--port", tty, "--timeout-s", "0.1")
    assert done.returncode == 1, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("wormd-safe-stop: gave up after 0.1 s: torque off on "), last
    assert "no answer from servos" in last and "24" in last


# ------------------------------------------------------------------------- the rounds


class FakeBus:
    """Servos in memory, for the rounds of torque_off: ``deaf`` servos ignore that many writes
    (the long packet, the broadcast, then their own), ``mute`` ones fail that many reads."""

    def __init__(self, deaf: dict[int, int], mute: dict[int, int]) -> None:
        self.torque = dict.fromkeys(SERVO_IDS, ON)
        self.deaf, self.mute = dict(deaf), dict(mute)
        self.transport = SimpleNamespace(discard_input=lambda: 0)
        self.own_writes: list[int] = []  # servo IDs written to on their own

    def _write(self, servo_id: int, value: int) -> None:
        if self.deaf.get(servo_id, 0) > 0:
            self.deaf[servo_id] -= 1
        else:
            self.torque[servo_id] = value

    async def write_register(self, servo_ids: tuple[int, ...], name: str, value: int) -> None:
        assert name == "torque_enable"
        for servo_id in servo_ids:
            self._write(servo_id, value)

    async def send(self, request: requests.Request) -> None:
        packet = proto.decode_command(request.packet)
        assert isinstance(packet, proto.CommandPacket) and packet.address == _TORQUE.address
        if packet.servo_id == proto.BROADCAST_ID:
            for servo_id in SERVO_IDS:
                self._write(servo_id, packet.data[0])
        else:
            self.own_writes.append(packet.servo_id)
            self._write(packet.servo_id, packet.data[0])

    async def transact(self, request: requests.Request) -> SimpleNamespace:
        servo_id = request.servo_id
        if self.mute.get(servo_id, 0) > 0:
            self.mute[servo_id] -= 1
            return SimpleNamespace(ok=False, values=None)
        return SimpleNamespace(ok=True, values={"torque_enable": float(self.torque[servo_id])})


def test_servos_that_miss_the_first_writes_or_reads_get_them_again_in_later_rounds():
    # 3 misses the long packet and the broadcast, 5 the first two reads, 7 every write
    bus = FakeBus(deaf={3: 2, 7: 99}, mute={5: 2})
    outcome = Outcome(SERVO_IDS)
    asyncio.run(safestop.torque_off(cast(Bus, bus), outcome))
    assert outcome.off == set(SERVO_IDS) - {7}
    assert outcome.still_on == {7: ON} and outcome.silent == []
    assert bus.torque[3] == OFF and bus.torque[5] == OFF
    assert set(bus.own_writes) == {3, 5, 7}  # only those not read back off were written again
    assert bus.own_writes.count(7) == safestop.ROUNDS - 1


def test_a_servo_silent_in_every_round_is_reported_silent():
    bus = FakeBus(deaf={}, mute={9: 99})
    outcome = Outcome(SERVO_IDS)
    asyncio.run(safestop.torque_off(cast(Bus, bus), outcome))
    assert outcome.silent == [9] and not outcome.all_off
    assert "no answer from servo 9" in outcome.summary()


# ------------------------------------------------------------------------- the decision


class _Latch(EstopLatch):
    def __init__(self, latched: bool) -> None:
        super().__init__(None)
        self.latched = latched


@pytest.mark.parametrize(
    ("mode", "on_shutdown", "environment", "latched", "config_error", "off"),
    [
        ("config", "hold", CLEAN_EXIT, False, None, False),  # the one case left alone
        ("off", "hold", CLEAN_EXIT, False, None, True),
        ("config", "relax", CLEAN_EXIT, False, None, True),
        ("config", "hold", CLEAN_EXIT, True, None, True),
        ("config", "hold", CLEAN_EXIT, False, "bad key", True),
        ("config", "hold", {}, False, None, True),  # by hand
        ("config", "hold", KILLED, False, None, True),
        ("config", "hold", WATCHDOG, False, None, True),
        ("config", "hold", {**CLEAN_EXIT, "EXIT_STATUS": "1"}, False, None, True),
        ("config", "hold", {**CLEAN_EXIT, "SERVICE_RESULT": "exit-code"}, False, None, True),
        ("config", "hold", {"SERVICE_RESULT": "success"}, False, None, True),  # never started
        ("config", "hold", {**CLEAN_EXIT, "EXIT_CODE": "dumped"}, False, None, True),
        # SIGTERM before the handler was set: a "success" to systemd, but no safe stop was made
        (
            "config",
            "hold",
            {**CLEAN_EXIT, "EXIT_CODE": "killed", "EXIT_STATUS": "TERM"},
            False,
            None,
            True,
        ),
    ],
)
def test_decide(mode, on_shutdown, environment, latched, config_error, off):
    verdict = decide(mode, on_shutdown, environment, _Latch(latched), config_error)
    assert verdict.torque_off is off, verdict.reason


def test_the_summary_names_silent_servos_and_servos_still_on():
    outcome = Outcome((1, 2, 3, 4), off={1}, still_on={3: 1})
    assert outcome.summary() == (
        "torque off on 1 of 4 servos (read back); no answer from servos 2, 4; "
        "torque not off on servo 3 (reads 1)"
    )
    assert not outcome.all_off


# ------------------------------------------------------------------------- the command line


def test_version(capsys):
    with pytest.raises(SystemExit) as exited:
        safestop.main(["--version"])
    assert exited.value.code == 0
    assert capsys.readouterr().out.strip() == f"wormd-safe-stop {VERSION}"


def test_a_sim_port_is_a_note_and_exit_0(capsys):
    assert safestop.main(["--port", "sim://wormd"]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "in-process simulator" in err


def test_a_bad_config_without_a_port_is_one_line_and_exit_1(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("bus: [1\n")
    assert safestop.main(["--config", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wormd-safe-stop: torque NOT switched off")
    assert "without --port" in err


def test_a_port_that_cannot_be_opened_is_one_line_and_exit_1(tmp_path, capsys):
    status = safestop.main(["--port", str(tmp_path / "ttyNOPE"), "--socket", str(tmp_path / "s")])
    assert status == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("wormd-safe-stop: torque NOT switched off: cannot open serial port")


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "x"])
def test_a_bad_timeout_is_a_usage_error(value, capsys):
    with pytest.raises(SystemExit) as exited:
        safestop.main(["--timeout-s", value])
    assert exited.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--timeout-s" in err


def test_lines_carry_a_priority_prefix_on_the_journals_stream(tmp_path):
    journal = tmp_path / "journal"
    command = [sys.executable, "-m", "controller.tools.safestop", "--port", "sim://wormd"]
    env = {k: v for k, v in os.environ.items() if k not in _SCRUBBED}
    with journal.open("w") as stream:
        st = os.fstat(stream.fileno())
        env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"  # as systemd says where stderr goes
        subprocess.run(command, stderr=stream, env=env, timeout=30, check=True)
    assert journal.read_text().startswith("<6>wormd-safe-stop: sim://wormd is the daemon's")
