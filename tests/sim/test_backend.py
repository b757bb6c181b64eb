"""The simulator as the daemon's ``sim://`` transport backend, and its two fault injectors."""

from __future__ import annotations

import itertools
import os
import re
import select
import shutil
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from controller.bus.backends import (
    BACKENDS,
    Backend,
    BackendContext,
    FaultInjector,
    backend_for,
    scheme_of,
)
from sim import protocol_sim
from sim.backend import LocalFaultInjector, RemoteFaultInjector, SimBackend
from sim.control import SimControlError, SimControlServer
from sim.faults import Fault, FaultKind
from sim.robot import SimRobot
from wormcore import protocol as p
from wormcore.errors import ConfigError, WormdError
from wormcore.layout import default_servo_ids
from wormcore.params import RobotParams

_names = itertools.count()
PING = p.read_block(1, p.ReplySelect.PRESENT)


@pytest.fixture
def short_dir() -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix="sb", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def name() -> Iterator[str]:
    """A robot name of this test's own; whatever is left registered under it is let go."""
    robot_name = f"backend-{os.getpid()}-{next(_names)}"
    yield robot_name
    protocol_sim.unregister(robot_name)


def context(segments: int = 2, **options: Any) -> BackendContext:
    return BackendContext(
        baud=115200,
        echo=False,
        world=RobotParams(n_segments=segments),
        servo_ids=default_servo_ids(segments),
        options={"seed": 0, "wire_time": False, "faults": None, **options},
    )


def write_faults(directory: Path, text: str) -> str:
    path = directory / "faults.yaml"
    path.write_text(text)
    return str(path)


# ---------------------------------------------------------------------------------------------
# The registry


def test_the_sim_scheme_is_the_simulators_backend():
    assert BACKENDS["sim"] == "sim.backend:SimBackend"
    backend = backend_for("sim")
    assert isinstance(backend, SimBackend) and isinstance(backend, Backend)
    typed: Backend = SimBackend()  # mypy checks the shape
    assert isinstance(typed, Backend)


def test_an_unknown_scheme_is_a_config_error_naming_the_known_ones():
    with pytest.raises(ConfigError) as caught:
        backend_for("can")
    message = str(caught.value)
    assert "no transport backend for can:// ports" in message
    assert "known: sim://" in message and "/dev/ttyUSB0" in message


def test_the_scheme_of_a_port():
    assert scheme_of("sim://wormd?segments=2") == "sim"
    assert scheme_of("loop://") == "loop"
    assert scheme_of("/dev/ttyUSB0") is None
    assert scheme_of("/dev/serial/by-id/usb-FTDI://x") is None


# ---------------------------------------------------------------------------------------------
# check: the port's URL against the config (the config's errors)


def test_a_sound_url_has_no_problems(short_dir):
    backend = SimBackend()
    assert backend.check("sim://wormd", context()) == []
    assert backend.check("sim://wormd?segments=2&seed=0&baud=115200&echo=0", context()) == []
    faults = write_faults(short_dir, "faults:\n- {kind: dead, servo: 3}\n")
    assert backend.check("sim://wormd", context(faults=faults)) == []


def test_check_names_the_key_and_says_why(short_dir):
    backend = SimBackend()
    (bad,) = backend.check("sim://wormd?legs=4", context())
    assert (bad.key, bad.message) == (
        "bus.port",
        "sim://wormd: unknown option 'legs'; known options: "
        "segments, seed, wire_time, baud, echo, faults",
    )
    (twice,) = backend.check("sim://wormd?segments=4&echo=0", context())
    assert (twice.key, twice.message) == (
        "bus.port",
        "sim://wormd?segments=4&echo=0 asks for segments=4, but robot.segments is 2; "
        "give it in one place",
    )
    (wire,) = backend.check("sim://wormd?wire_time=1", context())
    assert wire.message.startswith("sim://wormd?wire_time=1 asks for wire_time=true, but ")
    assert "sim.wire_time is false" in wire.message
    moved = BackendContext(
        baud=115200,
        echo=False,
        world=RobotParams(n_segments=2),
        servo_ids=((1, 2, 3, 4), (5, 6, 7, 9)),
        options={"seed": 0, "wire_time": False, "faults": None},
    )
    (ids,) = backend.check("sim://wormd", moved)
    assert ids.key == "robot.servo_ids"
    assert ids.message == (
        "the simulator's servos have IDs 4k+1..4k+4 (1..8); with bus.port sim://wormd leave "
        "robot.servo_ids null"
    )
    faults = write_faults(short_dir, "faults:\n- {kind: dead, servo: 30}\n")
    (fault,) = backend.check("sim://wormd", context(faults=faults))
    assert fault.key == "sim.faults" and "no servo with ID 30 on this robot" in fault.message
    missing = backend.check("sim://wormd", context(faults=str(short_dir / "none.yaml")))
    assert [problem.key for problem in missing] == ["sim.faults"]


# ---------------------------------------------------------------------------------------------
# open, reopen, release


def ping(port: Any) -> bytes:
    port.write(PING)
    for _ in range(100):
        ready, _, _ = select.select([port.fileno()], [], [], 0.05)
        if ready:
            return bytes(port.read(256))
    raise AssertionError("the simulated servo did not answer")


def test_open_builds_the_robot_reopen_finds_it_release_lets_it_go(short_dir, name):
    backend = SimBackend()
    url = f"sim://{name}"
    faults = write_faults(short_dir, "faults:\n- {kind: weak, servo: 5, factor: 0.5}\n")
    port = backend.open(url, context(seed=3, faults=faults))
    try:
        robot = protocol_sim.get_robot(name)
        assert robot.n_segments == 2 and robot.seed == 3 and not robot.wire_time
        assert [f.to_dict() for f in robot.active_faults()] == [
            {"kind": "weak", "servo": 5, "factor": 0.5}
        ]
        assert ping(port).startswith(p.REPLY_HEADER)
        port.close()
        port = backend.open(url, context(seed=3, faults=faults))  # after a loss: the same robot
        assert protocol_sim.get_robot(name) is robot
        assert ping(port).startswith(p.REPLY_HEADER)
        injector = backend.injector(url)
        assert isinstance(injector, LocalFaultInjector) and injector.robot is robot
    finally:
        port.close()
    backend.release(url)
    assert not protocol_sim.is_registered(name)
    backend.release(url)  # idempotent


def test_a_robot_registered_already_is_used_and_kept(name):
    robot = SimRobot(RobotParams(n_segments=2))
    protocol_sim.register_robot(name, robot)
    backend = SimBackend()
    url = f"sim://{name}"
    assert backend.injector(f"sim://{name}-nobody") is None
    port = backend.open(url, context())
    try:
        assert backend.injector(url) is not None
        assert ping(port)
    finally:
        port.close()
    backend.release(url)  # not the backend's to let go
    assert protocol_sim.get_robot(name) is robot


# ---------------------------------------------------------------------------------------------
# The injectors


IDS = frozenset(range(1, 9))


async def test_the_local_injector_parses_injects_and_clears():
    robot = SimRobot(RobotParams(n_segments=2))
    injector: FaultInjector = LocalFaultInjector(robot)  # mypy checks the shape
    assert not injector.forwards and "factor" in injector.parameters
    fault = injector.parse({"kind": "weak", "servo": 3, "factor": 0.5}, 2, IDS)
    assert fault.describe() == "weak on servo 3 (factor=0.5)"
    assert (fault.servo, fault.segment) == (3, None)
    at_s = await injector.inject(fault)
    assert at_s is not None and at_s >= 0.0
    assert robot.active_faults() == [Fault(FaultKind.WEAK, servo=3, value=0.5)]
    assert await injector.clear(3, None) == 1 and robot.active_faults() == []
    assert injector.true_position_mm() == robot.true_position_mm
    with pytest.raises(ValueError, match=r"^no servo with ID 99"):
        await injector.clear(99, None)
    await injector.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            {"kind": "melt", "servo": 1},
            f"unknown fault kind 'melt' (kinds: {', '.join(k.value for k in FaultKind)})",
        ),
        (
            {"kind": "dead", "servo": 1, "factor": 0.5},
            "a dead fault takes no parameter, got factor",
        ),
        (
            {"kind": "weak", "servo": 1, "sigma_ma": 3},
            "a weak fault takes factor, got sigma_ma",
        ),
        ({"kind": "dead", "servo": 99}, "servo: no servo with ID 99 on this robot (IDs: 1, 2, "),
        ({"kind": "dead", "segment": 1, "duration_s": 0}, "duration_s: expected a duration"),
    ],
)
def test_parse_says_what_is_wrong(args, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}"):
        LocalFaultInjector(SimRobot(RobotParams(n_segments=2))).parse(args, 2, IDS)


@pytest.fixture
def serving(short_dir) -> Iterator[tuple[SimRobot, Path]]:
    """A SimControlServer on a temporary socket, served from a thread."""
    robot = SimRobot(RobotParams(n_segments=2))
    path = short_dir / "sim.sock"
    server = SimControlServer(robot, path)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            ready, _, _ = select.select(server.fds(), [], [], 0.02)
            for fd in ready:
                server.on_readable(fd)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield robot, path
    finally:
        stop.set()
        thread.join(5)
        server.close()


async def test_the_remote_injector_goes_through_the_control_socket(serving):
    robot, path = serving
    injector: FaultInjector = SimBackend().remote_injector(str(path))  # mypy checks the shape
    assert isinstance(injector, RemoteFaultInjector) and injector.forwards
    try:
        fault = injector.parse({"kind": "stuck", "segment": 1, "duration_s": 30}, 2, IDS)
        at_s = await injector.inject(fault)
        assert isinstance(at_s, float) and at_s >= 0.0
        assert [f.to_dict() for f in robot.active_faults()] == [
            {"kind": "stuck", "segment": 1, "duration_s": 30.0}
        ]
        assert injector.true_position_mm() is None  # a separate simulator's robot is not seen
        with pytest.raises(ValueError, match=r"^the simulator refused: no servo with ID 99"):
            await injector.clear(99, None)
        wrong = injector.parse({"kind": "dead", "servo": 12}, 3, range(1, 13))  # not its robot
        with pytest.raises(ValueError, match=r"^the simulator refused: fault: "):
            await injector.inject(wrong)
        assert await injector.clear(None, 1) == 1 and robot.active_faults() == []
    finally:
        await injector.close()


async def test_an_unreachable_simulator_is_a_wormd_error(short_dir):
    nowhere = short_dir / "nowhere.sock"
    injector = RemoteFaultInjector(nowhere)
    fault = injector.parse({"kind": "dead", "servo": 3}, 2, IDS)
    for attempt in (injector.inject(fault), injector.clear(None, None)):
        with pytest.raises(WormdError) as caught:
            await attempt
        assert isinstance(caught.value, SimControlError)
        assert not isinstance(caught.value, ValueError)
        assert str(caught.value).startswith(f"no simulator control socket at {nowhere}")
    await injector.close()
