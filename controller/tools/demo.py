"""``make demo``: wormd on the simulated robot, walking, losing a segment, walking on; a report.

Everything is the product as a user runs it: ``wormd --sim`` in its own process (the in-process
simulated six-segment robot behind the real bus code, with the line's wire time modelled), and
``wormctl`` commands over the daemon's socket: ``walk``, a few ``status`` reads while it crawls,
then ``fault inject`` kills a middle segment's servos (the simulator's fault injection): the
daemon detects it, makes the segment passive, learns a gait over the five that work and walks on;
then ``stop`` (finish the step, hold by gripping) and SIGTERM for the daemon's safe stop, and a
table of the figures. The demo exits 0 when the daemon started, the robot crawled forward before
and after the fault, and the daemon stopped cleanly.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from controller.tools.wormctl import request_sync, wait_for_daemon
from wormcore.cliutil import OneLineParser

STARTUP_TIMEOUT_S = 30.0


def _wormctl(socket: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "controller.tools.wormctl", "--socket", str(socket), *args],
        capture_output=True,
        text=True,
        check=False,
        timeout=30,
    )


def _status(socket: Path) -> dict[str, Any]:
    # polled in this process (the client library wormctl uses): a new Python process for every
    # poll would take the CPU the daemon and its learning worker need
    reply = request_sync(socket, "status", timeout_s=5.0)
    if not reply.get("ok"):
        raise RuntimeError(f"status failed: {reply.get('error')}")
    result: dict[str, Any] = reply["result"]
    return result


def _watch_walk(socket: Path, seconds: float) -> tuple[dict[str, Any], dict[str, Any], float]:
    """Walk for ``seconds``, a line every two; returns the first and last status and the time."""
    first = _status(socket)
    started_at = time.monotonic()
    while (elapsed := time.monotonic() - started_at) < seconds:
        time.sleep(min(2.0, seconds - elapsed))
        now = _status(socket)
        gait = now["gait"] or {"name": "-", "step": 0}
        print(
            f"  {time.monotonic() - started_at:4.1f} s: {now['state']:8s} "
            f"gait {gait['name']}, step {gait['step']:3d}, "
            f"odometry {now['odometry_mm']:7.1f} mm, true position "
            f"{now['sim']['true_position_mm']:7.1f} mm"
        )
    return first, _status(socket), time.monotonic() - started_at


def _speed(first: dict[str, Any], last: dict[str, Any], elapsed_s: float) -> float:
    moved = last["sim"]["true_position_mm"] - first["sim"]["true_position_mm"]
    return moved / elapsed_s if elapsed_s > 0 else 0.0


def run(seconds: float, gait: str | None, fault_segment: int | None) -> int:
    workdir = Path(tempfile.mkdtemp(prefix="wormd-demo-", dir="/tmp"))
    socket = workdir / "wormd.sock"
    log_path = workdir / "wormd.log"
    command = [
        sys.executable,
        "-m",
        "controller.daemon.main",
        "--sim",
        "--socket",
        str(socket),
        "--state-dir",
        str(workdir / "state"),
    ]
    print(f"$ wormd --sim --socket {socket}")
    figures: dict[str, Any] = {}
    with log_path.open("w") as log_file:
        daemon = subprocess.Popen(
            command, stdout=log_file, stderr=subprocess.STDOUT, text=True, env=dict(os.environ)
        )
        try:
            wait_for_daemon(socket, daemon, STARTUP_TIMEOUT_S)
            walk_args = ["walk"] + ([gait] if gait else [])
            print(f"$ wormctl {' '.join(walk_args)}")
            done = _wormctl(socket, *walk_args)
            print(done.stdout.rstrip() or done.stderr.rstrip())
            if done.returncode != 0:
                return 1
            start, before, elapsed = _watch_walk(socket, seconds)
            figures["speed_before_mm_per_s"] = _speed(start, before, elapsed)
            end = before
            if fault_segment is not None:
                print(f"$ wormctl fault inject {fault_segment} dead --segment")
                injected = _wormctl(
                    socket, "fault", "inject", str(fault_segment), "dead", "--segment"
                )
                print(injected.stdout.rstrip() or injected.stderr.rstrip())
                injected_at = time.monotonic()
                walking_again = None
                detected = None
                while time.monotonic() - injected_at < 90.0:
                    now = _status(socket)
                    if detected is None and now["failures"]:
                        detected = now["failures"][0]
                        print(
                            f"  detected: segment {detected['segment']}: {detected['reason']}"
                            f" ({detected['cycle'] - before['loop']['cycles']} cycles after the"
                            " last status before the fault)"
                        )
                    if detected is not None and now["state"] == "walking":
                        walking_again = time.monotonic() - injected_at
                        break
                    time.sleep(0.2)
                if walking_again is None:
                    print("  the robot did not walk on within 90 s")
                    return 1
                resume = (now["resumes"] or [{}])[-1]
                kept = resume.get("kept")
                if resume.get("reference"):
                    kept = f"{kept}, {resume['reference']}"
                learned, kept_mm = resume.get("learned_mm_per_step"), resume.get("kept_mm_per_step")
                figures_text = (
                    ""
                    if learned is None or kept_mm is None
                    else f"; in the model the learner's own gait makes {learned:.2f} mm/step, "
                    f"the kept one {kept_mm:.2f}"
                )
                print(
                    f"  walking again after {walking_again:.1f} s with {now['gait']['name']} "
                    f"(kept: {kept}{figures_text})"
                )
                figures.update(
                    segment=detected["segment"] if detected else None,
                    kind=detected["kind"] if detected else None,
                    walking_again_s=walking_again,
                )
                after_start, end, elapsed_after = _watch_walk(socket, seconds)
                figures["speed_after_mm_per_s"] = _speed(after_start, end, elapsed_after)
            print("$ wormctl stop")
            print(_wormctl(socket, "stop").stdout.rstrip())
            time.sleep(1.0)
            print("$ wormctl status")
            print(_wormctl(socket, "status").stdout.rstrip())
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
    loop = end["loop"]
    print()
    print(f"{'walked (true position)':34s} {distance:8.1f} mm")
    error = f"{100 * (odometry - distance) / distance:+.1f} %" if distance else "-"
    print(f"{'odometry said':34s} {odometry:8.1f} mm ({error})")
    print(f"{'speed before the fault':34s} {figures['speed_before_mm_per_s']:8.1f} mm/s")
    if "speed_after_mm_per_s" in figures:
        print(f"{'failure detected':34s} segment {figures['segment']} ({figures['kind']})")
        print(f"{'from the fault to walking again':34s} {figures['walking_again_s']:8.1f} s")
        print(f"{'speed on five segments':34s} {figures['speed_after_mm_per_s']:8.1f} mm/s")
    print(
        f"{'loop':34s} period {1000 * loop['period_s']:.1f} ms, p50 {loop['cycle_p50_ms']:.1f} ms, "
        f"p99 {loop['cycle_p99_ms']:.1f} ms, {loop['overruns']} overruns in {loop['cycles']} cycles"
    )
    print(
        f"{'bus':34s} {end['bus']['timeouts']} timeouts, {end['bus']['checksum_errors']} "
        "checksum errors"
    )
    ok = status == 0 and distance > 0
    if fault_segment is not None:
        ok = ok and figures.get("speed_after_mm_per_s", 0.0) > 0
    if ok and not os.environ.get("WORMD_DEMO_KEEP"):
        shutil.rmtree(workdir, ignore_errors=True)
        print(f"wormd stopped with exit status {status}")
    else:  # kept for a look: the daemon's JSON log lines
        print(f"wormd stopped with exit status {status} (its log, kept: {log_path})")
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    parser: argparse.ArgumentParser = OneLineParser(
        prog="demo", description=__doc__.splitlines()[0] if __doc__ else None
    )
    parser.add_argument("--seconds", type=float, default=8.0, help="how long to walk (default 8)")
    parser.add_argument("--gait", help="the gait to walk (default: the daemon's)")
    parser.add_argument(
        "--fault-segment",
        type=int,
        default=2,
        help="the segment whose servos die part way (default 2; -1: no fault)",
    )
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error("--seconds must be positive")
    print("wormd demo: the simulated six-segment robot in its 250 mm channel")
    try:
        return run(args.seconds, args.gait, None if args.fault_segment < 0 else args.fault_segment)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
