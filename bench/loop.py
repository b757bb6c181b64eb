"""How well the control loop keeps its deadlines: the daemon walking the simulated robot.

Run from the repository root: ``.venv/bin/python bench/loop.py [--seconds S] [--watchers N]``.
Prints ONE JSON object on stdout (progress on stderr). Two runs of the real daemon
(``controller.daemon.main.run``, in this process, its socket in a temporary directory), each walking
the two-motion gait:

1. **50 Hz** (``loop.period_s`` 0.02) on the in-process simulator answering at once (no wire
   time), with ``--watchers`` clients (default 10) reading the telemetry stream at 10 Hz the
   whole time: ``cycle_p50_ms``, ``cycle_p99_ms``, ``jitter_p99_ms`` (how late a cycle starts
   after its deadline), ``cpu_ms_per_cycle`` (the loop thread's CPU time; the simulated servos
   answer in the same thread, so it includes theirs), overruns, and the telemetry lines the
   watchers received. Target: jitter p99 at most 2 ms, with the watchers.
2. **Wire time** at 115200 baud (the simulator holds every reply for its wire time), the period
   computed by the daemon from the read plan (``loop.period_margin``). Two figures of the
   achieved loop rate (cycles per second):

   * ``wire_rate_fraction`` (named ``wire_fraction`` before; the same figure): against the
     wire-limited rate, 1 / the line time of one cycle (the goal packet and every read,
     averaged over the cycles with and without the round-robin health read:
     ``controller.daemon.config.cycle_wire_time_s(config, mean=True)``), i.e. the wire time x the
     cycles per second. 1.0 would be a line never idle. The period policy caps it: the period
     is the longest cycle's wire time x (1 + ``loop.period_margin``), 1.1 by default, so a loop
     that keeps every deadline reaches about 0.90 and no more.
   * ``wire_period_fraction``: against the configured period, 1 / ``period_s``: 1.0 when the
     loop keeps up with its period, less for every overrun (each costs a whole period).

   ``wire_rate_fraction_cap`` is that cap, the wire time over the period. Target:
   ``wire_rate_fraction`` at least 0.95 (above the cap at the default margin: EXPERIMENTS.md,
   section 7); ``wire_period_fraction`` shows how well the loop keeps the period it has.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.daemon import main as daemon
from controller.daemon.config import config_from_mapping, cycle_wire_time_s
from controller.daemon.logs import configure_logging
from controller.daemon.sdnotify import Notifier
from controller.tools.wormctl import Connection, request


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


async def _watch(path: Path, counts: list[int], index: int, stop: asyncio.Event) -> None:
    async with await Connection.open(path) as connection:
        reply = await connection.call("watch", {"hz": 10.0})
        if not reply.get("ok"):
            raise RuntimeError(f"watch refused: {reply}")
        while not stop.is_set():
            try:
                await asyncio.wait_for(connection.next_event(), 1.0)
            except TimeoutError:
                continue
            counts[index] += 1


async def run_daemon(sections: dict[str, Any], seconds: float, watchers: int) -> dict[str, Any]:
    workdir = Path(tempfile.mkdtemp(prefix="wormd-bench-", dir="/tmp"))
    path = workdir / "wormd.sock"
    data = {"socket": {"path": str(path)}, "logging": {"level": "warning"}} | sections
    config = config_from_mapping(data)
    # What wormd's main does before it runs: without it structlog prints every event, debug
    # included, on stdout (where this bench's JSON goes) and the loop pays for rendering them.
    configure_logging(config.logging.level, config.logging.format)
    task = asyncio.create_task(daemon.run(config, Notifier(None)))
    stop = asyncio.Event()
    counts = [0] * watchers
    watch_tasks: list[asyncio.Task[None]] = []
    try:
        for _ in range(300):
            if task.done():
                task.result()
            if path.exists() and (await request(path, "status"))["ok"]:
                break
            await asyncio.sleep(0.05)
        watch_tasks = [asyncio.create_task(_watch(path, counts, i, stop)) for i in range(watchers)]
        reply = await request(path, "walk")
        if not reply["ok"]:
            raise RuntimeError(f"walk refused: {reply}")
        first = (await request(path, "status"))["result"]
        started = time.perf_counter()
        await asyncio.sleep(seconds)
        last = (await request(path, "status"))["result"]
        elapsed = time.perf_counter() - started
    finally:
        stop.set()
        for watch in watch_tasks:
            watch.cancel()
        await asyncio.gather(*watch_tasks, return_exceptions=True)
        if not task.done():
            task.get_loop().call_soon(_request_shutdown)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(task, 15)
        shutil.rmtree(workdir, ignore_errors=True)
    loop_stats = last["loop"]
    cycles = loop_stats["cycles"] - first["loop"]["cycles"]
    return {
        "config": config,
        "elapsed_s": elapsed,
        "cycles": cycles,
        "loop": loop_stats,
        "watch_events": counts,
        "distance_mm": last["sim"]["true_position_mm"] - first["sim"]["true_position_mm"],
        "bus_timeouts": last["bus"]["timeouts"],
    }


def _request_shutdown() -> None:

    os.kill(os.getpid(), signal.SIGTERM)  # what systemd does: the daemon's own handler stops it


async def main_async(seconds: float, watchers: int) -> dict[str, Any]:
    log(f"[50 Hz] {seconds:.0f} s walking, {watchers} watchers, no wire time")
    fast = await run_daemon(
        {
            "bus": {"port": "sim://bench-fast"},
            "sim": {"wire_time": False},
            "loop": {"period_s": 0.02},
        },
        seconds,
        watchers,
    )
    log(f"[50 Hz] {json.dumps(fast['loop'])}")
    log(f"[wire] {seconds:.0f} s walking at 115200 baud with wire time")
    wired = await run_daemon(
        {"bus": {"port": "sim://bench-wire", "baud": 115200}, "sim": {"wire_time": True}},
        seconds,
        0,
    )
    wire_s = cycle_wire_time_s(wired["config"], mean=True)  # what the loop reads, on average
    log(f"[wire] {json.dumps(wired['loop'])}")
    return summarise(fast, wired, wire_s, watchers, seconds)


def rate_hz(cycles: int, elapsed_s: float) -> float:
    """Cycles per second over a run."""
    if elapsed_s <= 0:
        raise ValueError(f"a run must last, got {elapsed_s} s")
    return cycles / elapsed_s


def wire_fractions(
    cycles: int, elapsed_s: float, wire_s: float, period_s: float
) -> dict[str, float]:
    """The achieved rate against the wire-limited rate (1 / ``wire_s``) and the configured one
    (1 / ``period_s``), and the most the first can be while the loop keeps its period."""
    if wire_s <= 0 or period_s <= 0:
        raise ValueError(f"wire time and period must be positive, got {wire_s}, {period_s}")
    achieved = rate_hz(cycles, elapsed_s)
    return {
        "wire_rate_fraction": achieved * wire_s,
        "wire_period_fraction": achieved * period_s,
        "wire_rate_fraction_cap": wire_s / period_s,
    }


def summarise(
    fast: dict[str, Any], wired: dict[str, Any], wire_s: float, watchers: int, seconds: float
) -> dict[str, Any]:
    """The reported figures of the two runs (each as ``run_daemon`` returns it; ``config`` is not
    needed) and the wired run's mean cycle wire time ``wire_s``."""
    fast_loop = fast["loop"]
    wired_loop = wired["loop"]
    achieved_hz = rate_hz(wired["cycles"], wired["elapsed_s"])
    fractions = wire_fractions(wired["cycles"], wired["elapsed_s"], wire_s, wired_loop["period_s"])
    return {
        "cycle_p50_ms": fast_loop["cycle_p50_ms"],
        "cycle_p99_ms": fast_loop["cycle_p99_ms"],
        "jitter_p99_ms": fast_loop["jitter_p99_ms"],
        "cpu_ms_per_cycle": fast_loop["cpu_ms_per_cycle"],
        "period_ms": 1000 * fast_loop["period_s"],
        "overruns": fast_loop["overruns"],
        "cycles": fast["cycles"],
        "achieved_hz": rate_hz(fast["cycles"], fast["elapsed_s"]),
        "watchers": watchers,
        "watch_events_min": min(fast["watch_events"]) if watchers else None,
        "watch_events_expected": int(10 * seconds) if watchers else None,
        "distance_mm": fast["distance_mm"],
        **fractions,
        "wire_cycle_s": wire_s,
        "wire_period_s": wired_loop["period_s"],
        "wire_achieved_hz": achieved_hz,
        "wire_limited_hz": 1.0 / wire_s,
        "wire_cycle_p50_ms": wired_loop["cycle_p50_ms"],
        "wire_cycle_p99_ms": wired_loop["cycle_p99_ms"],
        "wire_overruns": wired_loop["overruns"],
        "wire_cycles": wired["cycles"],
        "wire_distance_mm": wired["distance_mm"],
        "wire_bus_timeouts": wired["bus_timeouts"],
        "seconds": seconds,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0] if __doc__ else None)
    parser.add_argument("--seconds", type=float, default=20.0, help="per run (default 20)")
    parser.add_argument("--watchers", type=int, default=10, help="telemetry clients (default 10)")
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.watchers < 0:
        parser.error("--seconds must be positive and --watchers at least 0")
    print(json.dumps(asyncio.run(main_async(args.seconds, args.watchers))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
