"""``wormsim --pty``: the simulator in its own process, behind a real pseudo-terminal."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pytest
import serial

from tests.processes import wormsim_command
from wormcore import protocol as p


@pytest.mark.timeout(20)
def test_serves_the_protocol_on_a_pty(processes):
    proc, path = processes.wormsim("--pty", "--segments", "2")
    assert path.startswith("/dev/")
    assert os.path.exists(path)
    with serial.Serial(path, 115200, timeout=1) as port:
        port.write(bytes.fromhex("FA AF 01 09 24 01 01 01 2D"))  # torque on + read 42..59
        reply = p.decode_reply(port.read(26))
        assert reply.servo_id == 1
        state = p.decode_present(reply)
        assert state.current_ma == 45
        assert 9.0 < state.voltage_v <= 9.6
        port.write(p.read_block(8, p.ReplySelect.RAM))
        fields = p.decode_reply(port.read(38)).fields()
        assert fields["torque_enable"] == p.TorqueMode.OFF  # only servo 1 was switched on
        port.write(p.read_block(9, p.ReplySelect.PRESENT))  # 2 segments: no servo 9
        assert port.read(26) == b""
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=5)
    assert proc.returncode == 0
    assert out == ""  # nothing but the path on stdout
    assert "Traceback" not in err


@pytest.mark.timeout(20)
def test_sigint_stops_cleanly_and_faults_apply(processes, tmp_path: Path):
    scenario = tmp_path / "faults.yaml"
    scenario.write_text("faults:\n  - {kind: dead, servo: 2}\n")
    proc, path = processes.wormsim("--pty", "--segments", "1", "--faults", str(scenario), "--echo")
    with serial.Serial(path, 115200, timeout=0.3) as port:
        request = p.read_block(2, p.ReplySelect.PRESENT)
        port.write(request)
        assert port.read(100) == request  # the echo, and no reply from the dead servo
    proc.send_signal(signal.SIGINT)
    proc.communicate(timeout=5)
    assert proc.returncode == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--pty", "--faults", "{missing}"], "cannot read the fault scenario"),
        (["--pty", "--faults", "{bad}"], "faults[0].sigma_ma: expected a number >= 0"),
        (["--pty", "--segments", "0"], "--segments: expected a positive integer"),
        (["--pty", "--colour"], "unrecognized arguments: --colour"),
        ([], "give --pty"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(tmp_path: Path, args, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text("faults:\n  - {kind: noisy_current, servo: 1, sigma_ma: x}\n")
    args = [a.format(missing=tmp_path / "missing.yaml", bad=bad) for a in args]
    result = subprocess.run(
        wormsim_command(*args), capture_output=True, text=True, timeout=10, check=False
    )
    assert result.returncode == 2
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert message in lines[0]
    assert lines[0].startswith("wormsim: ")
