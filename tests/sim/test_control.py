"""The simulator's control socket (``wormsim --pty --control PATH``, ``sim.control``)."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import serial

from sim.clock import ManualClock
from sim.control import (
    SimControlClient,
    SimControlError,
    SimControlRefusedError,
    reply_to_line,
)
from sim.faults import Fault, FaultKind
from sim.robot import SimRobot
from tests.processes import wormsim_command
from wormcore import protocol as p
from wormcore.layout import DEFAULT_CALIBRATION
from wormcore.params import RobotParams
from wormcore.wire import MAX_LINE_BYTES

# ---------------------------------------------------------------------------------------------
# The requests, on a robot in this process


def make_robot() -> tuple[SimRobot, ManualClock]:
    clock = ManualClock()
    return SimRobot(RobotParams(n_segments=2), clock=clock), clock


def ask(robot: SimRobot, request: object) -> dict[str, Any]:
    line = request if isinstance(request, bytes) else json.dumps(request).encode()
    reply = reply_to_line(robot, line)
    json.dumps(reply)  # every reply is JSON
    return reply


def test_inject_clear_and_list():
    robot, clock = make_robot()
    clock.set(2.0)
    fault = {"kind": "weak", "servo": 3, "factor": 0.5, "duration_s": 4}
    reply = ask(robot, {"id": "a", "cmd": "inject", "fault": fault})
    assert reply == {
        "id": "a",
        "ok": True,
        "result": {"injected": "weak on servo 3 (factor=0.5) for 4 s", "at_s": 2.0},
    }
    assert robot.active_faults() == [Fault(FaultKind.WEAK, servo=3, value=0.5, duration_s=4.0)]
    later = ask(
        robot, {"id": 2, "cmd": "inject", "fault": {"kind": "dead", "segment": 1, "at_s": 9}}
    )
    assert later["result"]["at_s"] == 9.0
    listed = ask(robot, {"id": 3, "cmd": "faults"})["result"]
    assert listed["t_s"] == 2.0
    assert [f["kind"] for f in listed["active"]] == ["weak"]
    assert listed["pending"] == [{"kind": "dead", "segment": 1, "at_s": 9.0}]
    clock.set(6.0)  # the weak fault's four seconds are over
    assert ask(robot, {"cmd": "faults"})["result"]["active"] == []
    assert ask(robot, {"id": 4, "cmd": "clear", "segment": 1}) == {
        "id": 4,
        "ok": True,
        "result": {"cleared": 1},
    }
    ask(robot, {"cmd": "inject", "fault": {"kind": "line_drop", "probability": 0.5}})
    assert ask(robot, {"cmd": "clear", "line": True})["result"] == {"cleared": 1}
    assert robot.active_faults() == [] and robot.pending_faults() == []


def _drive_both(robot: SimRobot, clock: ManualClock, angle_deg: float) -> None:
    """Torque on, both segments driven to ``angle_deg`` (servo degrees as the layout maps)."""
    robot.handle(p.write_register(p.BROADCAST_ID, "torque_enable", p.TorqueMode.ON))
    goals = {
        sid: calibration.servo_deg(angle_deg)
        for segment in robot.servo_ids
        for sid, calibration in zip(segment, DEFAULT_CALIBRATION, strict=True)
    }
    robot.handle(p.goal_positions(goals))
    clock.advance(2.0)
    robot.advance_to(clock.now())


def test_straighten_puts_the_limp_segments_straight_and_leaves_the_driven_ones():
    robot, clock = make_robot()
    _drive_both(robot, clock, 40.0)
    assert robot.segment_angles_deg == pytest.approx((40.0, 40.0), abs=0.5)
    for sid in robot.servo_ids[1]:  # segment 1 limp, as calibrate zero's first stage leaves it
        robot.handle(p.write_register(sid, "torque_enable", p.TorqueMode.OFF))
    reply = ask(robot, {"id": 5, "cmd": "straighten"})
    assert reply == {"id": 5, "ok": True, "result": {"placed": [1], "t_s": 2.0}}
    assert robot.segment_angles_deg == pytest.approx((40.0, 0.0), abs=0.5)
    # the servos read where the hands put the links
    for sid, calibration in zip(robot.servo_ids[1], DEFAULT_CALIBRATION, strict=True):
        state = p.decode_present(
            p.decode_reply(robot.handle(p.read_block(sid, p.ReplySelect.PRESENT)))
        )
        assert state.position_deg == pytest.approx(calibration.servo_deg(0.0), abs=0.5)
    assert ask(robot, {"cmd": "straighten", "angle_deg": 20})["result"]["placed"] == [1]
    assert robot.segment_angles_deg[1] == pytest.approx(20.0, abs=0.5)
    assert robot.clock_s == 2.0  # hands do not move the clock


@pytest.mark.parametrize(
    ("line", "code", "message"),
    [
        (b"not json", "bad_request", "not JSON"),
        (b"\xff\xfe", "bad_request", "not JSON"),
        (b"[1, 2]", "bad_request", "a request is a JSON object"),
        (b'{"id": 7, "cmd": "explode"}', "unknown_command", "unknown command 'explode'"),
        (b'{"id": 7}', "unknown_command", "unknown command None"),
        (b'{"id": 7, "cmd": "inject"}', "bad_fault", "fault: expected a mapping"),
        (
            b'{"id": 7, "cmd": "inject", "fault": {"kind": "melt", "servo": 1}}',
            "bad_fault",
            "fault.kind: unknown fault kind 'melt'",
        ),
        (
            b'{"id": 7, "cmd": "inject", "fault": {"kind": "dead", "servo": 1, "duration_s": 0}}',
            "bad_fault",
            "fault.duration_s: expected a duration in seconds > 0, got 0",
        ),
        (
            b'{"id": 7, "cmd": "inject", "fault": {"kind": "dead", "servo": 99}}',
            "bad_fault",
            "no servo with ID 99",
        ),
        (
            b'{"id": 7, "cmd": "inject", "fault": {"kind": "dead", "segment": 2}}',
            "bad_fault",
            "no segment 2",
        ),
        (b'{"id": 7, "cmd": "inject", "fault": {}, "at": 1}', "bad_request", "unknown key 'at'"),
        (b'{"id": 7, "cmd": "clear", "servo": "3"}', "bad_request", "servo: expected an integer"),
        (b'{"id": 7, "cmd": "clear", "servo": true}', "bad_request", "servo: expected an integer"),
        (b'{"id": 7, "cmd": "clear", "servo": 42}', "bad_request", "no servo with ID 42"),
        (b'{"id": 7, "cmd": "clear", "line": 1}', "bad_request", "line: expected true or false"),
        (b'{"id": 7, "cmd": "clear", "servo": 1, "segment": 0}', "bad_request", "not both"),
        (
            b'{"id": 7, "cmd": "straighten", "angle_deg": "flat"}',
            "bad_request",
            "angle_deg: expected a number of degrees, got 'flat'",
        ),
        (b'{"id": 7, "cmd": "straighten", "angle_deg": NaN}', "bad_request", "got nan"),
        (b'{"id": 7, "cmd": "straighten", "segment": 1}', "bad_request", "unknown key 'segment'"),
        (b'{"id": 7, "cmd": "bend"}', "unknown_command", "(commands: inject, clear, faults, st"),
    ],
)
def test_a_bad_request_gets_an_error_and_changes_nothing(line, code, message):
    robot, _ = make_robot()
    robot.inject(Fault(FaultKind.STUCK, servo=2))
    reply = ask(robot, line)
    assert reply["ok"] is False
    assert reply["error"]["code"] == code
    assert message in reply["error"]["message"]
    assert "\n" not in reply["error"]["message"]
    if b'"id": 7' in line:
        assert reply["id"] == 7
    assert robot.active_faults() == [Fault(FaultKind.STUCK, servo=2)]


# ---------------------------------------------------------------------------------------------
# The socket of a wormsim --pty process


@pytest.fixture
def short_dir() -> Iterator[Path]:
    path = Path(tempfile.mkdtemp(prefix="sc", dir="/tmp"))  # a socket path must be short
    yield path
    shutil.rmtree(path, ignore_errors=True)


class LineClient:
    """A plain blocking client: one JSON line out, one back."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(5.0)
        self.sock.connect(str(path))
        self.file = self.sock.makefile("rwb")

    def send(self, line: bytes) -> dict[str, Any]:
        self.file.write(line + b"\n")
        self.file.flush()
        answer = self.file.readline()
        assert answer.endswith(b"\n"), answer
        reply: dict[str, Any] = json.loads(answer)
        return reply

    def ask(self, **request: Any) -> dict[str, Any]:
        return self.send(json.dumps(request).encode())

    def close(self) -> None:
        self.file.close()
        self.sock.close()


def answers(port: serial.Serial, servo_id: int) -> bool:
    port.reset_input_buffer()
    port.write(p.read_block(servo_id, p.ReplySelect.PRESENT))
    return len(port.read(26)) == 26


@pytest.mark.timeout(30)
def test_inject_and_clear_through_the_socket_of_a_running_simulator(processes, short_dir):
    control = short_dir / "sim.sock"
    proc, tty = processes.wormsim("--pty", "--segments", "1", "--control", str(control))
    client = LineClient(control)
    with serial.Serial(tty, 115200, timeout=0.3) as port:
        assert answers(port, 1)
        reply = client.ask(id=1, cmd="inject", fault={"kind": "dead", "servo": 1})
        assert reply["ok"] and reply["id"] == 1 and reply["result"]["injected"] == "dead on servo 1"
        assert not answers(port, 1) and answers(port, 2)
        # garbage gets an error, and the connection and the simulator carry on
        assert client.send(b"}{ garbage")["error"]["code"] == "bad_request"
        assert (
            client.send(b'{"cmd": "inject", "fault": {"kind": "dead", "servo": 50}}')["error"][
                "code"
            ]
            == "bad_fault"
        )
        assert client.ask(id=2, cmd="clear", servo=1) == {
            "id": 2,
            "ok": True,
            "result": {"cleared": 1},
        }
        assert answers(port, 1)
        # the hands: the servos have no torque at power-on, so every segment is placed
        straightened = client.ask(id=3, cmd="straighten")
        assert straightened["ok"] and straightened["result"]["placed"] == [0]
        # a line beyond the limit: an error, that connection closed, the simulator serving on
        client.file.write(b"x" * (MAX_LINE_BYTES + 10))
        client.file.flush()
        closing = json.loads(client.file.readline())
        assert "longer than" in closing["error"]["message"]
        assert client.file.readline() == b""  # closed
        client.close()
        again = LineClient(control)
        assert again.ask(cmd="faults")["result"]["active"] == []
        again.close()
        assert answers(port, 1)
    proc.send_signal(signal.SIGTERM)
    _out, err = proc.communicate(timeout=5)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert not control.exists()  # the socket file goes with the simulator


@pytest.mark.timeout(30)
def test_a_timed_fault_from_the_fault_file_clears_itself(processes, short_dir):
    faults = short_dir / "faults.yaml"
    faults.write_text("faults:\n  - {kind: dead, servo: 2, duration_s: 0.5}\n")
    control = short_dir / "sim.sock"
    _proc, tty = processes.wormsim(
        "--pty", "--segments", "1", "--faults", str(faults), "--control", str(control)
    )
    client = LineClient(control)
    with serial.Serial(tty, 115200, timeout=0.3) as port:
        active = client.ask(cmd="faults")["result"]["active"]
        assert active == [{"kind": "dead", "servo": 2, "duration_s": 0.5}]
        started = time.monotonic()
        assert not answers(port, 2)
        time.sleep(max(0.0, 0.7 - (time.monotonic() - started)))
        assert answers(port, 2)
        assert client.ask(cmd="faults")["result"]["active"] == []
    client.close()


@pytest.mark.timeout(30)
def test_the_daemons_client(processes, short_dir):
    control = short_dir / "sim.sock"
    processes.wormsim("--pty", "--segments", "1", "--control", str(control))

    async def session() -> None:
        client = SimControlClient(control, timeout_s=2.0)
        result = await client.request("inject", fault={"kind": "stuck", "servo": 3})
        assert result["injected"] == "stuck on servo 3"
        with pytest.raises(SimControlRefusedError) as refused:
            await client.request("inject", fault={"kind": "stuck", "servo": 30})
        assert refused.value.code == "bad_fault" and "no servo with ID 30" in str(refused.value)
        assert (await client.request("clear"))["cleared"] == 1  # the same connection, still up
        await client.close()

    asyncio.run(session())


def test_the_daemons_client_says_clearly_when_nobody_answers(short_dir):
    missing = short_dir / "nobody.sock"
    stale = short_dir / "stale.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(stale))  # a socket file nobody listens on (a killed simulator's)
    listener.close()
    silent = short_dir / "silent.sock"
    mute = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mute.bind(str(silent))
    mute.listen(1)  # accepts (the kernel does), never answers

    async def session() -> list[str]:
        messages = []
        for path, timeout_s in ((missing, 2.0), (stale, 2.0), (silent, 0.2)):
            client = SimControlClient(path, timeout_s=timeout_s)
            with pytest.raises(SimControlError) as caught:
                await client.request("faults")
            assert not isinstance(caught.value, SimControlRefusedError)
            messages.append(str(caught.value))
            await client.close()
        return messages

    try:
        no_socket, refused, no_answer = asyncio.run(session())
    finally:
        mute.close()
    assert no_socket.startswith(f"no simulator control socket at {missing}")
    assert "wormsim --pty --control" in no_socket
    assert no_socket.count("\n") == 0
    assert refused.startswith(f"cannot talk to the simulator on {stale}")
    assert no_answer == f"the simulator did not answer on {silent} within 0.2 s"


@pytest.mark.timeout(30)
def test_the_control_path_must_be_free(processes, short_dir):
    regular = short_dir / "file"
    regular.write_text("mine\n")
    result = subprocess.run(
        wormsim_command("--pty", "--control", str(regular)),
        capture_output=True,
        text=True,
        timeout=10,
        check=False,
    )
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.strip() == (
        f"wormsim: control socket {regular}: a file that is not a socket is in the way"
    )
    assert regular.read_text() == "mine\n"
    # a stale socket (its simulator was killed) is replaced; a live one is not
    control = short_dir / "sim.sock"
    leftover = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    leftover.bind(str(control))
    leftover.close()
    _proc, _tty = processes.wormsim("--pty", "--segments", "1", "--control", str(control))
    first = LineClient(control)
    assert first.ask(cmd="faults")["ok"]
    second = subprocess.run(
        wormsim_command("--pty", "--control", str(control)),
        capture_output=True,
        text=True,
        timeout=10,
        check=False,
    )
    assert second.returncode == 2
    assert "another simulator serves it already" in second.stderr
    assert os.path.exists(control)
    assert first.ask(cmd="faults")["ok"]  # the first one is unharmed
    first.close()
