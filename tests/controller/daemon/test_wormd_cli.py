"""The ``wormd`` command line: bad configs and arguments, and the daemon on a real tty."""

from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
import time
from pathlib import Path

import pytest

from controller.bus.transport import open_serial
from controller.daemon import main as daemon
from controller.tools.wormctl import request_sync, wait_for_daemon
from tests.profiles import install_sim_profile


@pytest.fixture
def short_dir():
    path = Path(tempfile.mkdtemp(prefix="wc", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


def test_a_bad_config_is_one_line_and_exit_status_2(tmp_path, capsys):
    config = tmp_path / "wormd.yaml"
    config.write_text("grip:\n  treshold_ma: 300\n")
    assert daemon.main(["--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wormd: ")
    assert "grip.treshold_ma" in err and "current_threshold_ma" in err


def test_an_unknown_default_gait_is_a_config_error(short_dir, capsys):
    config = short_dir / "wormd.yaml"
    config.write_text("gait:\n  default: moonwalk\n")
    status = daemon.main(
        [
            "--config",
            str(config),
            "--sim",
            "--socket",
            str(short_dir / "s.sock"),
            "--state-dir",
            str(short_dir / "state"),
        ]
    )
    assert status == 2
    err = capsys.readouterr().err
    assert "config key gait.default: unknown gait 'moonwalk'" in err and "two-motion" in err


def test_a_missing_config_file(tmp_path, capsys):
    assert daemon.main(["--config", str(tmp_path / "nope.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("wormd: ") and "nope.yaml" in err and err.count("\n") == 1


def test_sim_and_port_exclude_each_other(capsys):
    with pytest.raises(SystemExit) as exc:
        daemon.main(["--sim", "--port", "/dev/ttyUSB0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not allowed with" in err


def test_a_port_that_does_not_exist_is_one_line_and_exit_1(short_dir, capsys):
    status = daemon.main(
        [
            "--port",
            "/dev/ttyNOPE9",
            "--socket",
            str(short_dir / "s.sock"),
            "--state-dir",
            str(short_dir / "state"),
        ]
    )
    assert status == 1
    err = capsys.readouterr().err
    assert "wormd: cannot open serial port '/dev/ttyNOPE9'" in err
    assert not (short_dir / "s.sock").exists()  # the socket went with it


@pytest.mark.timeout(90)
def test_wormd_drives_the_simulator_on_a_pseudo_terminal(short_dir, processes):
    """The product as on the robot: wormd on a tty, the servos in another process."""
    _sim, tty = processes.wormsim("--pty", "--segments", "6")
    assert tty.startswith("/dev/pts/"), tty
    socket_path = short_dir / "wormd.sock"
    install_sim_profile(short_dir / "state")  # a real tty: walk needs the robot's profile
    wormd = processes.wormd(
        "--port", tty, "--socket", str(socket_path), "--state-dir", str(short_dir / "state")
    )
    wait_for_daemon(socket_path, wormd, 20.0)
    for _ in range(100):  # a few cycles, so that every servo has been read since start
        status = request_sync(socket_path, "status")["result"]
        if status["loop"]["cycles"] >= 5:
            break
        time.sleep(0.05)
    assert status["sim"] is None  # a real tty: the daemon cannot see the true position
    # every servo has answered (a reply may miss its timeout now and then on a busy machine)
    assert all(s["position_deg"] is not None for seg in status["segments"] for s in seg["servos"])
    refused = request_sync(socket_path, "fault", {"action": "inject", "servo": 3, "kind": "dead"})
    assert refused["ok"] is False and refused["error"]["code"] == "not_sim"
    assert request_sync(socket_path, "walk")["ok"]
    time.sleep(2.0)
    status = request_sync(socket_path, "status")["result"]
    assert status["odometry_mm"] > 50.0 and status["gait"]["step"] >= 2
    assert status["bus"]["checksum_errors"] == 0
    assert status["bus"]["failures"] <= 0.01 * status["bus"]["requests"]
    wormd.send_signal(signal.SIGTERM)
    out, _ = wormd.communicate(timeout=20)
    assert wormd.returncode == 0, out
    lines = [json.loads(line.split(">", 1)[1]) for line in out.splitlines() if line[:1] == "<"]
    assert any(rec["event"] == "ready" for rec in lines)  # JSON lines off a terminal
    assert any(rec["event"] == "loop" for rec in lines)  # the summary line per second


def test_a_port_another_program_drives_is_exit_1_naming_it(short_dir, capsys):
    master, slave = os.openpty()
    device = os.ttyname(slave)
    holder = open_serial(device)  # as a first wormd would hold it
    try:
        status = daemon.main(
            [
                "--port",
                device,
                "--socket",
                str(short_dir / "s.sock"),
                "--state-dir",
                str(short_dir / "state"),
            ]
        )
    finally:
        holder.close()
        os.close(master)
        os.close(slave)
    assert status == 1
    err = capsys.readouterr().err
    assert f"is in use by pid {os.getpid()} (" in err and "only one program" in err
