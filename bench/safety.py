"""The safety figures (issue 13): estop, every way out, the socket's limits, the watchdog, files.

Run from the repository root: ``.venv/bin/python bench/safety.py [--quick] [--skip-hog]``. Prints
ONE JSON object on stdout (progress on stderr). The daemon runs with the deployment's defaults
(the in-process simulated robot at 115200 baud with its wire time, the period computed from the
line) unless a section says otherwise: in this process where the bench reads the simulated
servos directly (``robot.servo_states()``), else as a process of its own (``wormd --sim``, or
``wormd --port`` on a ``wormsim --pty`` terminal, whose servos the bench reads on a bus of its
own once wormd has let go of the port). The keys:

**Estop against walk** (in this process; 50 tries, ``--quick`` 6). Each try: ``arm``, ``walk``,
wait until the daemon says ``walking`` and every simulated servo has torque on, wait 0 to 3/4 of
a period more (the phase moves by a quarter period a try), then ``walk`` and ``estop`` sent at
the same moment on two open connections (``asyncio.gather``; which is written first alternates),
then read at once and again three periods later.

* ``estop_race_walking_after``: the tries after which, at either reading, the daemon said
  ``walking`` or any simulated servo had torque on. Target 0.
* ``estop_race_tries``; ``estop_race_both_ok``: the tries where both the walk and the estop were
  answered ok (the walk came first; information only: the estop still wins);
  ``estop_race_estop_refused``: tries whose estop was not answered ok (should be 0).

**Every way out** (``exits``: per path, how it ended, its exit status, the torque read back).
Each path starts from walking with a segment pressing (some servo over 70 % of stall,
``wormcore.params.ServoSpec().max_torque_nm``).

* ``sigterm_walking``: SIGTERM with ``safety.on_shutdown: relax`` (the torque-off safe stop), in
  this process; the torque read from the simulated servos after the exit (also
  ``walking_press_fraction`` at the SIGTERM, ``gripping_segments_before``: the segments the
  daemon's status said grip just before it, and ``press_fraction_after_1s``).
* ``exception_in_loop``: ``Runtime._advance`` made to raise (a bug in the loop; the daemon must
  switch torque off and exit 1), ``on_shutdown: hold``, in this process.
* ``sigkill_execstoppost``: ``wormd`` on a ``wormsim --pty`` terminal (``on_shutdown: hold``;
  in its state directory the profile the real calibrations made of that robot,
  ``bench._profiles``: on a real port wormd walks only with one) SIGKILLed, then
  ``wormd-safe-stop`` run as the unit's ExecStopPost= with systemd's variables
  (``SERVICE_RESULT=signal EXIT_CODE=killed EXIT_STATUS=KILL``); torque read back on the
  terminal before the helper (``torque_on_before_helper``: what wormd left) and after it.
* ``watchdog_abort``: the same with SIGABRT, the signal systemd's watchdog sends
  (``SERVICE_RESULT=watchdog EXIT_CODE=dumped EXIT_STATUS=ABRT``).
  Each path's record: ``exit_status`` (negative: the signal), ``servos``, ``servos_not_off``
  and ``torque_on`` (read back after the exit, and after the helper where there is one).
* ``exits_with_torque_on``: the paths above after which any servo did not read back torque off
  (a servo that did not answer counts: its torque is not known to be off). Target 0.
  ``--quick`` skips the two ``wormsim --pty`` paths (``exits_run`` says how many ran).
* ``sigterm_hold_press_max_fraction``: SIGTERM with ``on_shutdown: hold`` while a segment
  presses, the simulator then left alone for 1 s (``robot.advance_to``): the largest
  |torque_nm| of any servo over stall (the light hold; target below 0.6, the figure
  ``tests/controller/daemon/test_safe_exits.py`` holds it to); ``sigterm_walking_press_fraction``:
  the same figure just before the SIGTERM (the walking press, for comparison);
  ``sigterm_hold_exit_status`` and ``sigterm_hold_torque_on`` (hold keeps torque on: true).

**The socket's limits** (in this process, ``socket.max_clients`` 64 and
``socket.max_clients_per_uid`` 64, so that 64 idle connections of this one user fill the
daemon's whole limit rather than the per-user cap; walking).

* ``estop_under_lockout_ok``: with 64 idle connections open, a 65th connection's ``status`` is
  refused ``busy`` (the lockout is real) and a 66th connection's ``estop`` is answered ok with
  state ``estop``, after which every simulated servo reads torque off (at once and 0.1 s later).
  Target true. ``lockout``: the connections opened, the probe's error code, the estop's reply
  state, its latency (ms, connect to reply) and the torque read back.

**Estop latency under a flood** (``wormd --sim`` in its own process; two flooding clients, each
a process of its own (``bench._safety_flood``): one sends ``status`` requests and one junk lines
that are not JSON, each with 8 in flight at a time, as fast as the daemon answers). Each sample:
``arm``, ``walk``, 0.25 s of walking, then ``estop`` timed from the request's write to its reply
(``perf_counter``), either on a connection that is already open or on a fresh one (the time then
includes connecting and the hello); the samples alternate. 30 of each (``--quick`` 4); 10 of each
before the flooders start (``estop_latency_idle``, for comparison; ``--quick`` 2).

* ``estop_latency_ms_p99``: the larger of the two p99s under the flood (numpy's linearly
  interpolated 99th percentile, in ms); target at most 2 control periods (``control_period_ms``,
  the daemon's computed period, from status). ``estop_latency_ms_p99_open_connection``,
  ``estop_latency_ms_p99_fresh_connection``, their maxima ``..._max_...``, and
  ``estop_latency_failed``: estops not answered ok with state ``estop`` and torque ``off``.
* ``flood``: what each flooder sent and got answered, and its rate (replies/s).

**Starvation** (``sim.hog.run_with_cpu_hog``: ``scenarios/healthy-10000-cycles.yaml``, the
fault harness's lockstep run of 10000 healthy cycles with noisy currents, beside a busy loop per
CPU). Skipped by ``--quick`` and ``--skip-hog`` (the value is then null and not judged).

* ``false_verdicts_under_cpu_hog``: failures the daemon latched there (no servo is faulty);
  ``bus_losses_under_cpu_hog``: times it declared the whole line lost there (none is).
  Target 0. ``cpu_hog``: the run's pass, verdicts, cycles, wall time, load and log counts.

**The watchdog** (``wormd --sim`` in its own process with ``NOTIFY_SOCKET`` a datagram socket the
bench reads and ``WATCHDOG_USEC=5000000``, the unit's WatchdogSec=5; the in-process simulator
with its wire time and a ``slow`` fault of 3 ms on every servo (``sim.faults``: every reply
comes 3 ms later than the line would bring it), ``loop.period_s`` null: the period computed
from the line, without the 3 ms; walking for 15 s, ``--quick`` 3).

* ``watchdog_gap_s_max``: the longest time between two ``WATCHDOG=1`` datagrams (received by the
  bench, ``time.monotonic``), from READY=1 (the first gap is READY=1 to the first ping) to the
  SIGTERM. Target below ``watchdog_sec`` / 2. ``watchdog_sec`` (5), ``watchdog_pings``,
  ``watchdog_ping_interval_s`` (the daemon's: a quarter of WatchdogSec),
  ``watchdog_overrun_fraction`` (status ``loop.overrun_fraction`` at the end, over its window)
  and ``watchdog_overruns`` / ``watchdog_cycles`` (the whole run), ``watchdog_period_ms``,
  ``watchdog_cycle_p99_ms``, ``watchdog_bus_timeouts``; ``watchdog``: those and status
  ``loop.overrunning`` (the daemon's own words on its overruns).

**Hostile gait files** (``bench._safety_files``; each a ``wormd --sim`` process of its own with
``--state-dir``; ``--quick`` runs only the start with all of them, with bombs of 272 MiB (one
member, just over the per-member cap) and 64 MiB (split) instead of 1 GiB). A start whose state
directory is read-only runs wormd without root's DAC capabilities when the bench is root, so
that mode 0555 binds it as it binds the unit's User=wormd (``bench._safety_daemon``).

* ``hostile_gait_files_rejected``: "k of n": the kinds (``_safety_files.KINDS``) for which,
  alone in a fresh state directory, (a) no gait of that file's name is listed by ``gaits``, (b)
  the daemon answered status within 30 s of its start (it neither hung nor crashed), and (c) the
  file is named in status ``gait_files_ignored`` (or in the daemon's log). Target: all.
  ``hostile_gait_files_rejected_count``, ``hostile_gait_files_kinds``;
  ``hostile_gait_files_rejected_issue_kinds``: the same "k of n" without ``zip_bomb_split``
  (the bench's own variant of the issue's bomb); and ``hostile_files``: per kind what was built
  (size on disk, decompressed), (a) ``listed_as_gait``, (c) ``reported`` and the ``error``
  reported, and its ``start`` ((b) ``started``, ``ready_s``, the daemon's ``peak_rss_bytes``
  and ``exit_status``).
* ``hostile_all_in_one``: one start with every kind in its state directory, plus a control file
  (a valid gait written by the bench's own writer, which must be listed, so that the start did
  read the directory): the same checks per file, and ``control_listed``.
* ``daemon_peak_rss_bytes_with_hostile_files``: VmHWM (``/proc/<pid>/status``) of the daemon of
  that start, read once it answered; ``daemon_peak_rss_bytes_empty_state_dir``: the same for a
  start with an empty state directory. Target ("bounded"): the first at most the second plus
  ``learning.store.MAX_FILE_BYTES`` (64 MiB: no more than the largest file the loader reads at
  all), ``daemon_rss_extra_bytes_with_hostile_files`` the difference.
* ``learned_file_mode``: the permission bits of the gait file a ``learn`` run of that empty-state
  daemon wrote (``learned-012345.npz``), the daemon run with the unit's ``UMask=0007``; target
  "0640" (``learning.store.FILE_MODE``: the group reads, nobody but the daemon writes);
  ``latch_file_mode``: the estop latch file's, after an estop (target "0640" too).

``targets``: each judged key's target, value and whether it is met (null: not run);
``targets_met`` / ``targets_run``; ``quick``; ``wall_s``.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import suppress
from pathlib import Path
from typing import Any

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from bench import _safety_daemon as wd
from bench import _safety_files as files
from bench._profiles import install_sim_profile
from controller.daemon.logs import configure_logging
from controller.daemon.runtime import Runtime
from controller.tools.wormctl import Connection, request
from learning.store import FILE_MODE, MAX_FILE_BYTES
from sim.hog import run_with_cpu_hog

log = wd.log
SCENARIO = wd.REPO / "scenarios" / "healthy-10000-cycles.yaml"
#: A servo over this fraction of stall: a segment presses.
PRESS_FRACTION = 0.7
#: What the light hold must stay below (test_safe_exits.py's bound).
HOLD_PRESS_TARGET = 0.6
WATCHDOG_USEC = 5_000_000
SLOW_DELAY_S = 0.003
START_TIMEOUT_S = 30.0


def tmpdir(prefix: str) -> Path:
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))  # a socket path must be short


def rounded(value: float | None, digits: int = 3) -> float | None:
    return None if value is None else round(float(value), digits)


def p99(values: list[float]) -> float | None:
    return float(np.percentile(values, 99)) if values else None


async def until(check: Callable[[], Any], timeout_s: float, every_s: float = 0.01) -> bool:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        if await check():
            return True
        await asyncio.sleep(every_s)
    return False


# ------------------------------------------------------------------------- estop against walk


async def race(tries: int) -> dict[str, Any]:
    work = tmpdir("bsr")
    data = wd.sections(work / "wormd.sock", work / "state", "sim://bench-safety-race")
    left: list[dict[str, Any]] = []
    both_ok = estop_refused = 0
    try:
        async with wd.in_process(data) as (path, _task, robot, _config):
            period = (await wd.call(path, "status"))["loop"]["period_s"]
            walker, stopper = await Connection.open(path), await Connection.open(path)
            try:
                for attempt in range(tries):
                    if not (await stopper.call("arm"))["ok"]:
                        raise RuntimeError("arm refused")
                    if not (await walker.call("walk"))["ok"]:
                        raise RuntimeError("walk refused")

                    async def walking() -> bool:
                        status = (await stopper.call("status"))["result"]
                        return bool(
                            status["state"] == "walking" and min(wd.torques(robot)) == wd.ON
                        )

                    if not await until(walking, 5.0):
                        raise RuntimeError(f"try {attempt}: not walking with torque on")
                    await asyncio.sleep((attempt % 4) * period / 4)
                    walk = walker.call("walk")
                    estop = stopper.call("estop")
                    estop_first = attempt % 2 == 1
                    replies = await asyncio.gather(
                        *((estop, walk) if estop_first else (walk, estop))
                    )
                    estop_reply, walk_reply = replies if estop_first else replies[::-1]
                    both_ok += bool(walk_reply["ok"] and estop_reply["ok"])
                    estop_refused += not estop_reply["ok"]
                    seen = []
                    for wait_s in (0.0, 3 * period):
                        await asyncio.sleep(wait_s)
                        status = (await stopper.call("status"))["result"]
                        on = sum(t != wd.OFF for t in wd.torques(robot))
                        seen.append({"state": status["state"], "servos_torque_on": on})
                    if any(s["state"] == "walking" or s["servos_torque_on"] for s in seen):
                        left.append({"try": attempt, "estop_first": estop_first, "seen": seen})
            finally:
                await walker.close()
                await stopper.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "tries": tries,
        "walking_after": len(left),
        "left_walking": left,
        "both_ok": both_ok,
        "estop_refused": estop_refused,
    }


# ------------------------------------------------------------------------- every way out


async def walk_until_pressing(path: Path, robot: Any, timeout_s: float = 10.0) -> float:
    """Walk until some servo presses at over PRESS_FRACTION of stall; the press."""
    await wd.call(path, "walk")
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while loop.time() < end:
        press = wd.hardest_press(robot)
        if press > PRESS_FRACTION:
            return press
        await asyncio.sleep(0.005)
    raise RuntimeError(f"no servo pressed over {PRESS_FRACTION:.0%} of stall in {timeout_s} s")


def torque_record(values: list[int | None]) -> dict[str, Any]:
    on = sum(v != wd.OFF for v in values)
    return {"servos": len(values), "servos_not_off": on, "torque_on": on > 0}


async def exit_sigterm(on_shutdown: str) -> dict[str, Any]:
    work = tmpdir("bse")
    data = wd.sections(
        work / "wormd.sock",
        work / "state",
        f"sim://bench-safety-term-{on_shutdown}",
        safety={"on_shutdown": on_shutdown},
    )
    try:
        async with wd.in_process(data) as (path, task, robot, _config):
            press = await walk_until_pressing(path, robot)
            before = await wd.call(path, "status")
            status = await wd.sigterm(task)
            record = torque_record(list(wd.torques(robot)))
            wd.settle(robot)
            held = wd.hardest_press(robot)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {
        "how": f"SIGTERM while pressing, safety.on_shutdown: {on_shutdown}",
        "exit_status": status,
        "walking_press_fraction": round(press, 3),
        "gripping_segments_before": [s["index"] for s in before["segments"] if s["gripping"]],
        "press_fraction_after_1s": round(held, 3),
        **record,
    }


async def exit_exception() -> dict[str, Any]:
    work = tmpdir("bsx")
    data = wd.sections(
        work / "wormd.sock",
        work / "state",
        "sim://bench-safety-crash",
        safety={"on_shutdown": "hold"},
    )
    original = Runtime._advance
    armed = threading.Event()

    def advance(
        self: Runtime,
        now_s: float,
        angles: list[float],
        grips: list[bool],
        currents: list[list[float]],
    ) -> None:
        if armed.is_set():
            raise ValueError("cannot convert float NaN to integer")  # a bug, as once seen
        original(self, now_s, angles, grips, currents)

    Runtime._advance = advance  # type: ignore[method-assign]
    try:
        async with wd.in_process(data) as (path, task, robot, _config):
            await walk_until_pressing(path, robot)
            armed.set()
            status = await asyncio.wait_for(task, 15)
            record = torque_record(list(wd.torques(robot)))
    finally:
        Runtime._advance = original  # type: ignore[method-assign]
        shutil.rmtree(work, ignore_errors=True)
    return {
        "how": "an exception raised in the loop (Runtime._advance), safety.on_shutdown: hold",
        "exit_status": status,
        **record,
    }


def exit_killed(signum: int, environment: dict[str, str]) -> dict[str, Any]:
    """wormd on a wormsim --pty terminal, walking, ended by ``signum``; then the helper."""
    work = tmpdir("bsk")
    socket_path = work / "wormd.sock"
    config = wd.write_config(work / "wormd.yaml", {"safety": {"on_shutdown": "hold"}})
    # a real terminal: walk needs the robot's profile (the real calibrations, bench._profiles)
    install_sim_profile(work / "state", segments=6)
    try:
        with wd.wormsim("--segments", "6") as sim:
            daemon = wd.Wormd(
                [
                    "--config",
                    str(config),
                    "--port",
                    sim.tty,
                    "--socket",
                    str(socket_path),
                    "--state-dir",
                    str(work / "state"),
                ],
                work / "wormd.log",
            )
            try:
                if daemon.wait_ready(socket_path, START_TIMEOUT_S) is None:
                    raise RuntimeError(f"wormd did not start: {daemon.log_text()[-2000:]}")
                asyncio.run(_walk_a_step(socket_path))
            finally:
                status = daemon.end(signum)
            before = wd.read_torque(sim.tty)
            done = wd.safe_stop("--port", sim.tty, "--socket", str(socket_path), env=environment)
            after = wd.read_torque(sim.tty)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    said = done.stderr.strip().splitlines()
    return {
        "how": f"signal {signal.Signals(signum).name} while walking (safety.on_shutdown: hold), "
        "then wormd-safe-stop with " + " ".join(f"{k}={v}" for k, v in environment.items()),
        "exit_status": status,
        "torque_on_before_helper": sum(v != wd.OFF for v in before.values()),
        "helper_exit_status": done.returncode,
        "helper_said": said[-1] if said else "",
        **torque_record(list(after.values())),
    }


async def _walk_a_step(socket_path: Path) -> None:
    await wd.call(socket_path, "walk")

    async def stepping() -> bool:
        status = await wd.call(socket_path, "status")
        return bool(status["gait"] and status["gait"]["step"] >= 1)

    if not await until(stepping, 10.0, 0.05):
        raise RuntimeError("wormd did not start walking")


def exits(quick: bool) -> dict[str, Any]:
    paths: dict[str, Any] = {}
    log("[exits] SIGTERM while walking, on_shutdown relax")
    paths["sigterm_walking"] = asyncio.run(exit_sigterm("relax"))
    log("[exits] an exception in the loop")
    paths["exception_in_loop"] = asyncio.run(exit_exception())
    if not quick:
        log("[exits] SIGKILL, then wormd-safe-stop")
        paths["sigkill_execstoppost"] = exit_killed(signal.SIGKILL, wd.KILLED)
        log("[exits] SIGABRT (the watchdog's), then wormd-safe-stop")
        paths["watchdog_abort"] = exit_killed(signal.SIGABRT, wd.WATCHDOG)
    log("[exits] SIGTERM while pressing, on_shutdown hold")
    hold = asyncio.run(exit_sigterm("hold"))
    return {"paths": paths, "hold": hold}


# ------------------------------------------------------------------------- the socket's limits


async def lockout(clients: int = 64) -> dict[str, Any]:
    work = tmpdir("bsl")
    data = wd.sections(
        work / "wormd.sock",
        work / "state",
        "sim://bench-safety-lockout",
        socket={"max_clients": clients, "max_clients_per_uid": clients},
    )
    opened: list[Connection] = []
    try:
        async with wd.in_process(data) as (path, _task, robot, _config):
            await walk_until_pressing(path, robot)
            try:
                for _ in range(clients):
                    opened.append(await Connection.open(path))
                probe = await request(path, "status")
                started = time.perf_counter()
                reply = await request(path, "estop")
                latency_ms = 1000 * (time.perf_counter() - started)
                at_once = torque_record(list(wd.torques(robot)))
                await asyncio.sleep(0.1)
                later = torque_record(list(wd.torques(robot)))
                still = sum([(await c.call("status"))["ok"] for c in opened[:3]])
            finally:
                for connection in opened:
                    with suppress(OSError):
                        await connection.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    probe_code = None if probe.get("ok") else probe["error"]["code"]
    estop_state = reply["result"]["state"] if reply.get("ok") else None
    ok = (
        len(opened) == clients
        and probe_code == "busy"
        and estop_state == "estop"
        and not at_once["torque_on"]
        and not later["torque_on"]
    )
    return {
        "ok": ok,
        "idle_clients": len(opened),
        "max_clients": clients,
        "max_clients_per_uid": clients,
        "probe_status_error": probe_code,
        "estop_reply_state": estop_state,
        "estop_latency_ms": round(latency_ms, 2),
        "servos_not_off_at_once": at_once["servos_not_off"],
        "servos_not_off_after_0.1s": later["servos_not_off"],
        "idle_clients_still_served": still,
    }


# ------------------------------------------------------------------------- estop latency


async def _estop_samples(path: Path, count: int) -> dict[str, Any]:
    """``count`` estops on an open connection and ``count`` on fresh ones, alternating."""
    times: dict[str, list[float]] = {"open": [], "fresh": []}
    failed = 0
    async with await Connection.open(path) as connection:
        for index in range(2 * count):
            for cmd in ("arm", "walk"):
                reply = await connection.call(cmd)
                if not reply["ok"]:
                    raise RuntimeError(f"{cmd} refused: {reply}")
            await asyncio.sleep(0.25)
            mode = "open" if index % 2 == 0 else "fresh"
            started = time.perf_counter()
            if mode == "open":
                reply = await connection.call("estop")
            else:
                async with await Connection.open(path) as fresh:
                    reply = await fresh.call("estop")
            times[mode].append(1000 * (time.perf_counter() - started))
            status = (await connection.call("status"))["result"]
            good = reply["ok"] and reply["result"]["state"] == "estop"
            failed += not (good and status["torque"] == "off")
    return {"times_ms": times, "failed": failed}


def _latency_figures(samples: dict[str, Any]) -> dict[str, Any]:
    times = samples["times_ms"]
    out: dict[str, Any] = {"failed": samples["failed"]}
    for mode in ("open", "fresh"):
        values = times[mode]
        out[f"{mode}_samples"] = len(values)
        out[f"{mode}_p50_ms"] = rounded(float(np.percentile(values, 50)) if values else None, 2)
        out[f"{mode}_p99_ms"] = rounded(p99(values), 2)
        out[f"{mode}_max_ms"] = rounded(max(values) if values else None, 2)
    return out


def latency(count: int, idle_count: int) -> dict[str, Any]:
    work = tmpdir("bsf")
    socket_path = work / "wormd.sock"
    config = wd.write_config(work / "wormd.yaml", {"logging": {"level": "warning"}})
    daemon = wd.Wormd(
        [
            "--config",
            str(config),
            "--sim",
            "--socket",
            str(socket_path),
            "--state-dir",
            str(work / "state"),
        ],
        work / "wormd.log",
    )
    flooders: list[subprocess.Popen[str]] = []
    try:
        if daemon.wait_ready(socket_path, START_TIMEOUT_S) is None:
            raise RuntimeError(f"wormd did not start: {daemon.log_text()[-2000:]}")
        log(f"[latency] {idle_count} + {idle_count} estops without a flood")
        idle = asyncio.run(_estop_samples(socket_path, idle_count))
        for kind in ("status", "junk"):
            flooders.append(
                subprocess.Popen(
                    [sys.executable, "-m", "bench._safety_flood", str(socket_path), kind],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    cwd=wd.REPO,
                    env=wd.child_env(),
                )
            )
        for flooder in flooders:
            assert flooder.stderr is not None
            line = flooder.stderr.readline()
            if "connected" not in line:
                raise RuntimeError(f"a flooder did not connect: {line}")
        time.sleep(0.5)
        log(f"[latency] {count} + {count} estops beside two flooding clients")
        flooded = asyncio.run(_estop_samples(socket_path, count))
        status = asyncio.run(wd.call(socket_path, "status"))
    finally:
        floods = []
        for flooder in flooders:
            if flooder.poll() is None:
                flooder.send_signal(signal.SIGTERM)
            try:
                out, _ = flooder.communicate(timeout=10)
                floods.append(json.loads(out.strip().splitlines()[-1]))
            except (subprocess.TimeoutExpired, ValueError, IndexError):
                flooder.kill()
                flooder.communicate(timeout=5)
                floods.append({"error": "no report"})
        exit_status = daemon.end()
        shutil.rmtree(work, ignore_errors=True)
    for flood in floods:
        seconds = flood.get("seconds") or 0
        flood["replies_per_s"] = round(flood["replies"] / seconds, 1) if seconds else None
    return {
        "period_ms": 1000 * status["loop"]["period_s"],
        "idle": _latency_figures(idle),
        "flooded": _latency_figures(flooded),
        "flood": floods,
        "exit_status": exit_status,
    }


# ------------------------------------------------------------------------- the watchdog


def watchdog(seconds: float) -> dict[str, Any]:
    work = tmpdir("bsw")
    socket_path = work / "wormd.sock"
    notify_path = work / "notify"
    faults = wd.write_config(
        work / "slow.yaml",
        {"faults": [{"kind": "slow", "segment": k, "delay_s": SLOW_DELAY_S} for k in range(6)]},
    )
    config = wd.write_config(
        work / "wormd.yaml",
        {
            "loop": {"period_s": None},
            "sim": {"wire_time": True, "faults": str(faults)},
            "logging": {"level": "warning"},
        },
    )
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind(str(notify_path))
    receiver.settimeout(0.1)
    got: list[tuple[float, str]] = []
    stop = threading.Event()

    def receive() -> None:
        while not stop.is_set():
            try:
                data = receiver.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            got.append((time.monotonic(), data.decode(errors="replace")))

    thread = threading.Thread(target=receive, name="notify", daemon=True)
    thread.start()
    daemon = wd.Wormd(
        [
            "--config",
            str(config),
            "--sim",
            "--socket",
            str(socket_path),
            "--state-dir",
            str(work / "state"),
        ],
        work / "wormd.log",
        env={"NOTIFY_SOCKET": str(notify_path), "WATCHDOG_USEC": str(WATCHDOG_USEC)},
    )
    try:
        if daemon.wait_ready(socket_path, START_TIMEOUT_S) is None:
            raise RuntimeError(f"wormd did not start: {daemon.log_text()[-2000:]}")
        asyncio.run(wd.call(socket_path, "walk"))
        time.sleep(seconds)
        status = asyncio.run(wd.call(socket_path, "status"))
        ended_at = time.monotonic()
    finally:
        exit_status = daemon.end()
        stop.set()
        thread.join(5)
        receiver.close()
        shutil.rmtree(work, ignore_errors=True)
    ready = [t for t, m in got if "READY=1" in m.split("\n")]
    pings = [t for t, m in got if m == "WATCHDOG=1" and t <= ended_at]
    marks = ready[:1] + [t for t in pings if not ready or t >= ready[0]]
    gaps = [b - a for a, b in itertools.pairwise(marks)]
    if marks:
        gaps.append(ended_at - marks[-1])  # the time since the last ping, at the end
    loop = status["loop"]
    return {
        "gap_s_max": rounded(max(gaps) if gaps else None),
        "pings": len(pings),
        "ready_seen": bool(ready),
        "ping_interval_s": WATCHDOG_USEC / 4 / 1e6,
        "overrun_fraction": loop["overrun_fraction"],
        "overruns": loop["overruns"],
        "cycles": loop["cycles"],
        "period_ms": round(1000 * loop["period_s"], 3),
        "cycle_p99_ms": loop["cycle_p99_ms"],
        "overrunning": loop.get("overrunning"),
        "wire_time_ms": loop.get("wire_time_ms"),
        "bus_timeouts": status["bus"]["timeouts"],
        "state": status["state"],
        "seconds": seconds,
        "exit_status": exit_status,
    }


# ------------------------------------------------------------------------- hostile gait files


def _start_on(state: Path, work: Path, *, drop_dac_caps: bool, umask: int = -1) -> wd.Wormd:
    return wd.Wormd(
        [
            "--config",
            str(wd.write_config(work / "wormd.yaml", {"logging": {"format": "json"}})),
            "--sim",
            "--socket",
            str(work / "wormd.sock"),
            "--state-dir",
            str(state),
        ],
        work / "wormd.log",
        umask=umask,
        drop_dac_caps=drop_dac_caps,
    )


def _judge_start(daemon: wd.Wormd, work: Path, names: list[str]) -> dict[str, Any]:
    """Start, look, stop: for each file name, (a) not listed, (c) reported; and (b) for all."""
    socket_path = work / "wormd.sock"
    ready_s = daemon.wait_ready(socket_path, START_TIMEOUT_S)
    out: dict[str, Any] = {"started": ready_s is not None, "ready_s": rounded(ready_s, 2)}
    listed: set[str] = set()
    ignored: list[dict[str, str]] = []
    if ready_s is not None:
        out["peak_rss_bytes"] = daemon.peak_rss_bytes()
        status = asyncio.run(wd.call(socket_path, "status"))
        gaits = asyncio.run(wd.call(socket_path, "gaits"))
        listed = {g["name"] for g in gaits["gaits"]}
        ignored = status["gait_files_ignored"]
    else:
        out["peak_rss_bytes"] = daemon.peak_rss_bytes()
    out["exit_status"] = daemon.end()
    text = daemon.log_text()
    per_file = {}
    for name in names:
        stem = name.removesuffix(".npz")
        errors = [entry["error"] for entry in ignored if Path(entry["file"]).name == name]
        per_file[name] = {
            "listed_as_gait": stem in listed,
            "reported": bool(errors) or name in text,
            "error": errors[0] if errors else None,
        }
    out["files"] = per_file
    out["gaits_listed"] = sorted(listed)
    if ready_s is None:
        out["log_tail"] = text[-1500:]
    return out


def _rejected(start: dict[str, Any], name: str) -> bool:
    got = start["files"][name]
    return bool(start["started"] and not got["listed_as_gait"] and got["reported"])


def hostile(quick: bool) -> dict[str, Any]:
    bomb_bytes = (272 << 20) if quick else files.FULL_BOMB_BYTES
    split_bytes = (64 << 20) if quick else files.FULL_BOMB_BYTES
    pool = tmpdir("bsp")
    scratch = pool / "scratch"
    built = pool / "built"
    scratch.mkdir()
    built.mkdir()
    kinds = list(files.KINDS)
    made: dict[str, dict[str, Any]] = {}
    try:
        log(f"[files] building the hostile files (bombs of {bomb_bytes >> 20} MiB)")
        files.control_gait(built / files.CONTROL_NAME, scratch)
        for kind in ("nan_levels", "huge_levels", "zip_bomb", "zip_bomb_split"):
            size = split_bytes if kind == "zip_bomb_split" else bomb_bytes
            made[kind] = files.describe(files.build(kind, built, scratch, size))

        def fill(state: Path, chosen: list[str], control: bool) -> None:
            state.mkdir()
            if control:
                shutil.copy(built / files.CONTROL_NAME, state / files.CONTROL_NAME)
            for kind in chosen:
                name = files.FILE_NAMES[kind]
                if (built / name).exists():
                    shutil.copy(built / name, state / name)
                else:
                    files.build(kind, state, scratch, bomb_bytes)
                    made.setdefault(kind, {"file": name})
            if "stale_tmp_readonly" in chosen:
                files.make_read_only(state)

        per_kind: dict[str, Any] = {}
        if not quick:
            for kind in kinds:
                work = tmpdir("bsh")
                state = work / "state"
                try:
                    fill(state, [kind], control=False)
                    daemon = _start_on(state, work, drop_dac_caps=kind == "stale_tmp_readonly")
                    start = _judge_start(daemon, work, [files.FILE_NAMES[kind]])
                finally:
                    files.make_writable(state)
                    shutil.rmtree(work, ignore_errors=True)
                name = files.FILE_NAMES[kind]
                per_kind[kind] = {
                    "built": made.get(kind, {"file": name}),
                    "rejected": _rejected(start, name),
                    "start": {k: v for k, v in start.items() if k != "files"},
                    **start["files"][name],
                }
                log(f"[files] {kind}: {'rejected' if per_kind[kind]['rejected'] else 'NOT'}")
        log("[files] one start with every kind (and a control gait)")
        work = tmpdir("bsa")
        state = work / "state"
        try:
            fill(state, kinds, control=True)
            names = [files.FILE_NAMES[k] for k in kinds] + [files.CONTROL_NAME]
            daemon = _start_on(state, work, drop_dac_caps=True)
            together = _judge_start(daemon, work, names)
        finally:
            files.make_writable(state)
            shutil.rmtree(work, ignore_errors=True)
        together["control_listed"] = together["files"][files.CONTROL_NAME]["listed_as_gait"]
        together["rejected"] = {kind: _rejected(together, files.FILE_NAMES[kind]) for kind in kinds}
        log("[files] a start with an empty state directory, a learn run, an estop")
        empty = empty_start()
    finally:
        shutil.rmtree(pool, ignore_errors=True)
    if quick:
        for kind in kinds:
            name = files.FILE_NAMES[kind]
            per_kind[kind] = {
                "built": made.get(kind, {"file": name}),
                "rejected": together["rejected"][kind],
                "from": "the start with every kind (--quick)",
                **together["files"][name],
            }
    return {"kinds": per_kind, "together": together, "empty": empty}


def _mode(path: Path) -> str | None:
    try:
        return f"{stat.S_IMODE(os.stat(path).st_mode):04o}"
    except OSError:
        return None


def empty_start() -> dict[str, Any]:
    """A daemon on an empty state directory with the unit's umask: its peak RSS once it
    answered, then a short learn run (the file it writes) and an estop (the latch file)."""
    work = tmpdir("bsm")
    state = work / "state"
    state.mkdir()
    socket_path = work / "wormd.sock"
    daemon = _start_on(state, work, drop_dac_caps=False, umask=wd.UNIT_UMASK)
    out: dict[str, Any] = {}
    try:
        ready_s = daemon.wait_ready(socket_path, START_TIMEOUT_S)
        if ready_s is None:
            raise RuntimeError(f"wormd did not start: {daemon.log_text()[-2000:]}")
        out["ready_s"] = round(ready_s, 2)
        out["peak_rss_bytes"] = daemon.peak_rss_bytes()
        out["learn"] = asyncio.run(_learn(socket_path))
        out["learned_file_mode"] = _mode(state / "learned-012345.npz")
        asyncio.run(wd.call(socket_path, "estop"))
        out["latch_file_mode"] = _mode(work / "estop")
    finally:
        out["exit_status"] = daemon.end()
        shutil.rmtree(work, ignore_errors=True)
    return out


async def _learn(socket_path: Path) -> dict[str, Any]:
    await wd.call(socket_path, "learn", trials=200, steps=20, budget_s=60)
    learning: dict[str, Any] = {}

    async def done() -> bool:
        nonlocal learning
        learning = (await wd.call(socket_path, "status"))["learning"]
        return bool(learning["state"] != "running")

    await until(done, 90.0, 0.2)
    return {k: learning.get(k) for k in ("state", "gait", "trials_done", "message")}


# ------------------------------------------------------------------------- starvation


def cpu_hog() -> dict[str, Any]:
    out = run_with_cpu_hog(SCENARIO)
    return {k: v for k, v in out.items() if k != "result"}


# ------------------------------------------------------------------------- the report


def _target(value: Any, target: str, met: bool | None) -> dict[str, Any]:
    return {"target": target, "value": value, "met": met}


def summarise(
    race_result: dict[str, Any],
    exit_result: dict[str, Any],
    lockout_result: dict[str, Any],
    latency_result: dict[str, Any],
    hog_result: dict[str, Any] | None,
    watchdog_result: dict[str, Any],
    files_result: dict[str, Any],
    quick: bool,
) -> dict[str, Any]:
    """The report from each section's result (as the functions above return them)."""
    paths = exit_result["paths"]
    hold = exit_result["hold"]
    flooded = latency_result["flooded"]
    period_ms = float(latency_result["period_ms"])
    p99s = [flooded["open_p99_ms"], flooded["fresh_p99_ms"]]
    estop_p99 = None if None in p99s else max(p99s)
    kinds = files_result["kinds"]
    rejected = sum(bool(k["rejected"]) for k in kinds.values())
    rejected_issue = sum(bool(kinds[k]["rejected"]) for k in files.ISSUE_KINDS if k in kinds)
    together = files_result["together"]
    empty = files_result["empty"]
    rss_hostile = together.get("peak_rss_bytes")
    rss_empty = empty.get("peak_rss_bytes")
    rss_extra = None if rss_hostile is None or rss_empty is None else rss_hostile - rss_empty
    false_verdicts = None if hog_result is None else hog_result["false_verdicts"]
    bus_losses = None if hog_result is None else hog_result.get("bus_losses")
    gap = watchdog_result["gap_s_max"]
    watchdog_sec = WATCHDOG_USEC / 1e6
    report: dict[str, Any] = {
        "estop_race_walking_after": race_result["walking_after"],
        "estop_race_tries": race_result["tries"],
        "estop_race_both_ok": race_result["both_ok"],
        "estop_race_estop_refused": race_result["estop_refused"],
        "estop_race_left_walking": race_result["left_walking"],
        "exits_with_torque_on": sum(bool(p["torque_on"]) for p in paths.values()),
        "exits_run": len(paths),
        "exits": paths,
        "sigterm_hold_press_max_fraction": hold["press_fraction_after_1s"],
        "sigterm_walking_press_fraction": hold["walking_press_fraction"],
        "sigterm_hold_exit_status": hold["exit_status"],
        "sigterm_hold_torque_on": hold["servos_not_off"] == hold["servos"],
        "estop_under_lockout_ok": lockout_result["ok"],
        "lockout": lockout_result,
        "estop_latency_ms_p99": rounded(estop_p99, 2),
        "estop_latency_ms_p99_open_connection": flooded["open_p99_ms"],
        "estop_latency_ms_p99_fresh_connection": flooded["fresh_p99_ms"],
        "estop_latency_ms_max_open_connection": flooded["open_max_ms"],
        "estop_latency_ms_max_fresh_connection": flooded["fresh_max_ms"],
        "estop_latency_failed": flooded["failed"],
        "estop_latency_flooded": flooded,
        "estop_latency_idle": latency_result["idle"],
        "control_period_ms": round(period_ms, 3),
        "flood": latency_result["flood"],
        "false_verdicts_under_cpu_hog": false_verdicts,
        "bus_losses_under_cpu_hog": bus_losses,
        "cpu_hog": hog_result,
        "watchdog_gap_s_max": gap,
        "watchdog_sec": watchdog_sec,
        "watchdog_pings": watchdog_result["pings"],
        "watchdog_ping_interval_s": watchdog_result["ping_interval_s"],
        "watchdog_overrun_fraction": watchdog_result["overrun_fraction"],
        "watchdog_overruns": watchdog_result["overruns"],
        "watchdog_cycles": watchdog_result["cycles"],
        "watchdog_period_ms": watchdog_result["period_ms"],
        "watchdog_cycle_p99_ms": watchdog_result["cycle_p99_ms"],
        "watchdog_bus_timeouts": watchdog_result["bus_timeouts"],
        "watchdog": watchdog_result,
        "hostile_gait_files_rejected": f"{rejected} of {len(kinds)}",
        "hostile_gait_files_rejected_count": rejected,
        "hostile_gait_files_rejected_issue_kinds": f"{rejected_issue} of {len(files.ISSUE_KINDS)}",
        "hostile_gait_files_kinds": len(kinds),
        "hostile_files": kinds,
        "hostile_all_in_one": together,
        "daemon_peak_rss_bytes_with_hostile_files": rss_hostile,
        "daemon_peak_rss_bytes_empty_state_dir": rss_empty,
        "daemon_rss_extra_bytes_with_hostile_files": rss_extra,
        "learned_file_mode": empty.get("learned_file_mode"),
        "latch_file_mode": empty.get("latch_file_mode"),
        "learn_run": empty.get("learn"),
    }
    bound = 2 * period_ms
    report["targets"] = {
        "estop_race_walking_after": _target(
            race_result["walking_after"], "<= 0", race_result["walking_after"] <= 0
        ),
        "exits_with_torque_on": _target(
            report["exits_with_torque_on"], "<= 0", report["exits_with_torque_on"] <= 0
        ),
        "sigterm_hold_press_max_fraction": _target(
            hold["press_fraction_after_1s"],
            f"< {HOLD_PRESS_TARGET:g}",
            hold["press_fraction_after_1s"] < HOLD_PRESS_TARGET,
        ),
        "estop_under_lockout_ok": _target(lockout_result["ok"], "true", bool(lockout_result["ok"])),
        "estop_latency_ms_p99": _target(
            report["estop_latency_ms_p99"],
            f"<= {bound:.1f} (2 control periods)",
            None if estop_p99 is None else estop_p99 <= bound and flooded["failed"] == 0,
        ),
        "false_verdicts_under_cpu_hog": _target(
            false_verdicts,
            "<= 0",
            None if hog_result is None else false_verdicts is not None and false_verdicts <= 0,
        ),
        # a false bus loss holds the robot, and the harness still calls the run passed
        "bus_losses_under_cpu_hog": _target(
            bus_losses,
            "<= 0",
            None if hog_result is None else bus_losses is not None and bus_losses <= 0,
        ),
        "watchdog_gap_s_max": _target(
            gap,
            f"< {watchdog_sec / 2:g} (WatchdogSec / 2)",
            gap is not None and gap < watchdog_sec / 2,
        ),
        "hostile_gait_files_rejected": _target(
            report["hostile_gait_files_rejected"],
            f"{len(kinds)} of {len(kinds)}",
            rejected == len(kinds),
        ),
        "daemon_peak_rss_bytes_with_hostile_files": _target(
            rss_hostile,
            f"<= the empty start's + {MAX_FILE_BYTES} (learning.store.MAX_FILE_BYTES)",
            None if rss_extra is None else rss_extra <= MAX_FILE_BYTES,
        ),
        "learned_file_mode": _target(
            report["learned_file_mode"],
            f"{FILE_MODE:04o}",
            report["learned_file_mode"] == f"{FILE_MODE:04o}",
        ),
        "latch_file_mode": _target(
            report["latch_file_mode"], "0640", report["latch_file_mode"] == "0640"
        ),
    }
    judged = [t for t in report["targets"].values() if t["met"] is not None]
    report["targets_met"] = sum(bool(t["met"]) for t in judged)
    report["targets_run"] = len(judged)
    report["quick"] = quick
    return report


def run(quick: bool, skip_hog: bool) -> dict[str, Any]:
    started = time.monotonic()
    tries = 6 if quick else 50
    log(f"[race] {tries} tries of walk and estop at once")
    race_result = asyncio.run(race(tries))
    log(f"[race] left walking after {race_result['walking_after']} of {tries}")
    exit_result = exits(quick)
    log(f"[exits] {json.dumps({k: v['torque_on'] for k, v in exit_result['paths'].items()})}")
    log("[lockout] 64 idle clients, then an estop")
    lockout_result = asyncio.run(lockout())
    log(f"[lockout] ok: {lockout_result['ok']}")
    latency_result = latency(4 if quick else 30, 2 if quick else 10)
    log(f"[latency] {json.dumps(latency_result['flooded'])}")
    seconds = 3.0 if quick else 15.0
    log(f"[watchdog] {seconds:g} s walking, 3 ms slower replies, WatchdogSec=5")
    watchdog_result = watchdog(seconds)
    log(f"[watchdog] gap max {watchdog_result['gap_s_max']} s, {watchdog_result['pings']} pings")
    files_result = hostile(quick)
    hog_result = None
    if not (quick or skip_hog):
        log(f"[hog] {SCENARIO.name} beside a busy loop per CPU (minutes)")
        hog_result = cpu_hog()
        log(f"[hog] false verdicts: {hog_result['false_verdicts']}, {hog_result['wall_s']} s")
    report = summarise(
        race_result,
        exit_result,
        lockout_result,
        latency_result,
        hog_result,
        watchdog_result,
        files_result,
        quick,
    )
    report["wall_s"] = round(time.monotonic() - started, 1)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0] if __doc__ else None)
    parser.add_argument(
        "--quick", action="store_true", help="a smoke run: fewer tries, no hog, small bombs"
    )
    parser.add_argument("--skip-hog", action="store_true", help="skip the CPU-hog run (minutes)")
    args = parser.parse_args(argv)
    # As wormd's main does before it runs: without it structlog prints every event on stdout
    # (where this bench's JSON goes).
    configure_logging("error", "json")
    print(json.dumps(run(args.quick, args.skip_hog)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
