"""``make demo``: start wormd on the simulated robot, walk it through wormctl, report, stop.

Everything is the product as a user runs it: ``wormd --sim`` in its own process (the in-process
simulated six-segment robot behind the real bus code, with the line's wire time modelled), and
``wormctl`` commands over the daemon's socket: ``walk``, a few ``status`` reads while it crawls,
``stop`` (finish the step, hold by gripping), then SIGTERM for the daemon's safe stop. The demo
exits 0 when the daemon started, the robot crawled forward, and the daemon stopped cleanly.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from controller.cliutil import OneLineParser
from controller.wormctl import request_sync

STARTUP_TIMEOUT_S = 30.0


def _wormctl(socket: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "controller.wormctl", "--socket", str(socket), *args],
        capture_output=True,
        text=True,
        check=False,
        timeout=30,
    )


def _status(socket: Path) -> dict[str, Any]:
    done = _wormctl(socket, "status", "--json")
    if done.returncode != 0:
        raise RuntimeError(f"wormctl status failed: {done.stderr.strip() or done.stdout.strip()}")
    reply: dict[str, Any] = json.loads(done.stdout)
    return reply["result"]  # type: ignore[no-any-return]


def _wait_for_daemon(socket: Path, daemon: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while time.monotonic() < deadline:
        if daemon.poll() is not None:
            raise RuntimeError(f"wormd exited with status {daemon.returncode} while starting")
        if socket.exists():
            try:
                if request_sync(socket, "status", timeout_s=2.0).get("ok"):
                    return
            except OSError:
                pass
        time.sleep(0.1)
    raise RuntimeError(f"wormd did not answer on {socket} within {STARTUP_TIMEOUT_S:.0f} s")


def run(seconds: float, gait: str | None) -> int:
    workdir = Path(tempfile.mkdtemp(prefix="wormd-demo-", dir="/tmp"))
    socket = workdir / "wormd.sock"
    log_path = workdir / "wormd.log"
    command = [
        sys.executable,
        "-m",
        "controller.daemon",
        "--sim",
        "--socket",
        str(socket),
        "--state-dir",
        str(workdir / "state"),
    ]
    print(f"$ wormd --sim --socket {socket}")
    with log_path.open("w") as log_file:
        daemon = subprocess.Popen(
            command, stdout=log_file, stderr=subprocess.STDOUT, text=True, env=dict(os.environ)
        )
        try:
            _wait_for_daemon(socket, daemon)
            walk_args = ["walk"] + ([gait] if gait else [])
            print(f"$ wormctl {' '.join(walk_args)}")
            done = _wormctl(socket, *walk_args)
            print(done.stdout.rstrip() or done.stderr.rstrip())
            if done.returncode != 0:
                return 1
            start = _status(socket)
            started_at = time.monotonic()
            while (elapsed := time.monotonic() - started_at) < seconds:
                time.sleep(min(2.0, seconds - elapsed))
                now = _status(socket)
                print(
                    f"  {time.monotonic() - started_at:4.1f} s: step {now['gait']['step']:3d}, "
                    f"odometry {now['odometry_mm']:7.1f} mm, "
                    f"true position {now['sim']['true_position_mm']:7.1f} mm"
                )
            print("$ wormctl stop")
            print(_wormctl(socket, "stop").stdout.rstrip())
            time.sleep(1.0)
            print("$ wormctl status")
            shown = _wormctl(socket, "status")
            print(shown.stdout.rstrip())
            end = _status(socket)
        finally:
            if daemon.poll() is None:
                daemon.send_signal(signal.SIGTERM)
            try:
                status = daemon.wait(timeout=15)
            except subprocess.TimeoutExpired:
                daemon.kill()
                status = daemon.wait()
    distance = end["sim"]["true_position_mm"] - start["sim"]["true_position_mm"]
    odometry = end["odometry_mm"] - start["odometry_mm"]
    elapsed_s = seconds + 1.0
    loop = end["loop"]
    print(
        f"\nwalked {distance:.1f} mm in {elapsed_s:.0f} s ({distance / elapsed_s:.1f} mm/s, "
        f"{end['gait']['step']} steps); odometry said {odometry:.1f} mm "
        f"({100 * (odometry - distance) / distance:+.1f} %)"
        if distance
        else "\nthe robot did not move"
    )
    print(
        f"loop: period {1000 * loop['period_s']:.1f} ms, cycle p50 {loop['cycle_p50_ms']:.1f} ms, "
        f"p99 {loop['cycle_p99_ms']:.1f} ms, overruns {loop['overruns']} of {loop['cycles']} "
        f"cycles; bus: {end['bus']['timeouts']} timeouts, "
        f"{end['bus']['checksum_errors']} checksum errors"
    )
    print(f"wormd stopped with exit status {status} (its log: {log_path})")
    ok = status == 0 and distance > 0
    if ok:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    parser: argparse.ArgumentParser = OneLineParser(
        prog="demo", description=__doc__.splitlines()[0] if __doc__ else None
    )
    parser.add_argument("--seconds", type=float, default=8.0, help="how long to walk (default 8)")
    parser.add_argument("--gait", help="the gait to walk (default: the daemon's)")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error("--seconds must be positive")
    print("wormd demo: the simulated six-segment robot in its 250 mm channel")
    try:
        return run(args.seconds, args.gait)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
