"""``make demo``: wormd on the simulated robot, commissioned, walking, losing a segment, walking on.

Everything is the product as a user runs it: ``wormd --sim`` in its own process (the in-process
simulated six-segment robot behind the real bus code, with the line's wire time modelled), and
``wormctl`` commands over the daemon's socket. First the robot is commissioned as the README's
guide does it: ``commission``, ``scan`` (every servo's model and ROM settings), ``calibrate
zero`` (the offsets and signs), ``calibrate press`` (each segment out to the wall and back: the
currents and the contact angles), ``selftest`` (a pass/fail table), ``commission --done``; so
the profile the daemon walks by comes from the same commands as on the robot, not from the
simulator's constants. Each runs with ``--yes`` (nobody is there to confirm; a command whose
input is not a terminal asks nothing anyway) and in the simulator's time, which is the wall's
here: the calibration and the self-test take about a minute together.

``calibrate zero`` asks a person to hold the links straight once torque is off; ``wormd --sim``
has no simulator control socket, so there are no hands. There is no need of them: the simulated
robot starts with every segment straight (0 deg), the daemon holds it so until ``calibrate
zero``, and a segment without torque stays where it is, so the positions read right after torque
goes off are those of straight links (the offsets it prints are 0.00, and the demo fails if the
profile says otherwise). On the robot a person, or a jig, holds them.

Then ``walk``, a few ``status`` reads while it crawls, then ``fault inject`` kills a middle
segment's servos (the simulator's fault injection): the daemon detects it, makes the segment
passive, learns a gait over the five that work and walks on; then ``stop`` (finish the step,
hold by gripping) and SIGTERM for the daemon's safe stop, and a table of the figures. The demo
exits 0 when the daemon started, the scan found every servo, the self-test passed, the robot
crawled forward before and after the fault, and the daemon stopped cleanly. ``--no-commission``
walks at once, without a profile (the in-process simulator needs none), a minute sooner.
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

from controller.tools.wormctl import request_sync, wait_for_daemon
from wormcore.cliutil import OneLineParser

STARTUP_TIMEOUT_S = 30.0
#: wormctl's commissioning commands, in the order of the README's guide.
COMMISSIONING: tuple[tuple[str, ...], ...] = (
    ("commission",),
    ("scan", "--json"),  # its table printed from the reply, and whether it found every servo
    ("calibrate", "zero", "--yes"),
    ("calibrate", "press", "--yes"),
    ("selftest", "--yes"),
    ("commission", "--done"),
)
#: A commissioning command's longest wait (the press calibration: about 30 s of the simulator's
#: time, which is the wall's).
COMMISSION_TIMEOUT_S = 180.0
#: The zero calibration of links that lay straight reads offsets this small (servo degrees).
STRAIGHT_DEG = 0.5


def _wormctl(socket: Path, *args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "controller.tools.wormctl", "--socket", str(socket), *args],
        capture_output=True,
        text=True,
        check=False,
        timeout=timeout_s,
    )


def _commission(socket: Path) -> dict[str, Any] | None:
    """The commissioning commands through wormctl, each printed as it answers; what the demo
    reports of them, or None when one failed (its message printed)."""
    started = time.monotonic()
    for args in COMMISSIONING:
        shown = [a for a in args if a != "--json"]
        print(f"$ wormctl {' '.join(shown)}")
        done = _wormctl(socket, *args, timeout_s=COMMISSION_TIMEOUT_S)
        if done.returncode != 0:
            print((done.stdout + done.stderr).rstrip())
            return None
        if "--json" not in args:
            print(done.stdout.rstrip())
            continue
        scan = json.loads(done.stdout)["result"]
        print(scan["text"].rstrip())
        if not scan["found_all"]:
            print(f"  the scan did not find every servo: missing {scan['missing']}")
            return None
    reply = request_sync(socket, "profile", timeout_s=5.0)
    if not reply.get("ok"):
        print(f"  no profile after commissioning: {reply.get('error')}")
        return None
    profile = reply["result"]["profile"]
    offsets = [abs(float(s["offset_deg"])) for s in profile["servos"]]
    if max(offsets) > STRAIGHT_DEG:
        print(
            f"  calibrate zero read offsets up to {max(offsets):.2f} deg: the simulated links "
            "did not lie straight, so the profile is wrong"
        )
        return None
    return {
        "servos": len(offsets),
        "commissioning_s": time.monotonic() - started,
        "press_calibrated": profile["press_calibrated"],
    }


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


def run(
    seconds: float, gait: str | None, fault_segment: int | None, commission: bool = True
) -> int:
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
            if commission:
                commissioned = _commission(socket)
                if commissioned is None:
                    return 1
                figures.update(commissioned)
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
                        # seconds, not cycles: status's loop.cycles counts the idle cycles
                        # of commissioning, which a verdict's cycle does not
                        print(
                            f"  detected: segment {detected['segment']}: {detected['reason']}"
                            f" (seen {time.monotonic() - injected_at:.1f} s after the injection)"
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
    if "commissioning_s" in figures:
        print(
            f"{'commissioned':34s} {figures['servos']} servos, scan and self-test passed, in "
            f"{figures['commissioning_s']:.1f} s"
        )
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
    parser.add_argument(
        "--no-commission",
        action="store_true",
        help="walk at once, without the minute of commissioning (no profile: the simulator's "
        "servos as the onboard model says)",
    )
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error("--seconds must be positive")
    print("wormd demo: the simulated six-segment robot in its 250 mm channel")
    try:
        fault_segment = None if args.fault_segment < 0 else args.fault_segment
        return run(args.seconds, args.gait, fault_segment, commission=not args.no_commission)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
