"""A scenario run beside CPU hogs: host starvation must not fail a healthy servo.

    python -m sim.hog scenarios/healthy-10000-cycles.yaml [--hogs 2] [--keep]

:func:`run_with_cpu_hog` starts ``hogs`` busy-looping processes (one per core by default, as
``python -c "while True: pass"``), runs one harness scenario (:func:`sim.scenario.run_scenario`:
the daemon and the simulator each in its own process, on the shared lockstep clock) beside them,
stops the hogs (each by its own process, never by name) and returns what the run decided: the
verdicts, the false ones among them, and what the daemon logged of replies it did not count
against a servo (host-late misses and misses a confirming read disproved). A benchmark reports
``false_verdicts_under_cpu_hog`` from it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sim.scenario import load_scenario_file, run_scenario

#: The hog: a Python busy loop (no I/O, no sleep), the program the starvation was seen beside.
HOG_CODE = "while True: pass"
#: The daemon's log events counted in a result (what the read schedule says it did not count).
LOG_EVENTS = (
    "read_misses_host_late",
    "read_miss_disproved",
    "read_miss_confirmed",
    "read_silence_disproved",
    "servo_transaction_failed",
    "segment_failed",
    "bus_lost",
)


@contextlib.contextmanager
def cpu_hogs(count: int) -> Iterator[list[int]]:
    """``count`` busy-looping processes for the duration of the block; yields their pids.

    Each is ended by its own ``Popen`` (SIGKILL to that pid) when the block ends, however it ends.
    """
    if count < 0:
        raise ValueError(f"hogs must be >= 0, got {count}")
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for _ in range(count):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", HOG_CODE],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        yield [p.pid for p in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
        for proc in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)


def count_log_events(log_path: Path, events: tuple[str, ...] = LOG_EVENTS) -> dict[str, int]:
    """How many of each of ``events`` the daemon's JSON log holds (0 for a missing log)."""
    counts = dict.fromkeys(events, 0)
    try:
        lines = log_path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return counts
    for raw in lines:
        line = raw[raw.find("{") :] if raw.startswith("<") else raw  # journald's "<6>" first
        if not line.startswith("{"):
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        event = record.get("event") if isinstance(record, dict) else None
        if event in counts:
            counts[event] += 1
    return counts


def run_with_cpu_hog(
    scenario_path: Path | str,
    hogs: int | None = None,
    *,
    keep: bool = False,
    workdir: Path | None = None,
) -> dict[str, Any]:
    """Run the scenario at ``scenario_path`` beside ``hogs`` busy loops (default: one per CPU).

    Returns ``{"scenario", "hogs", "passed", "false_verdicts", "bus_losses", "verdicts",
    "final_state", "cycles", "wall_s", "load_avg_1min", "log_events", "workdir", "result"}``:

    - ``verdicts``: every latched failure, ``{"segment", "kind", "reason", "cycle", "false"}``;
      ``false`` when it named a segment the scenario's ``expect.detected_segments`` does not
      list (where it lists them; else a segment no fault took effect on), or came before its
      fault; ``false_verdicts``: how many were false (None if the run itself broke);
    - ``bus_losses``: how often the daemon declared the bus lost (no shipped scenario cuts the
      line, so each is a false verdict on the line; a lost bus holds the robot);
    - ``log_events``: the counts of :data:`LOG_EVENTS` in the daemon's log;
    - ``result``: the harness's whole result record (``{"error": ...}`` if the run broke, and
      ``passed`` False); ``workdir`` is kept with ``keep`` or when the run failed.
    """
    path = Path(scenario_path)
    scenario = load_scenario_file(path)
    count = (os.cpu_count() or 1) if hogs is None else hogs
    own_dir = workdir is None
    work = Path(tempfile.mkdtemp(prefix="wsh", dir="/tmp")) if workdir is None else workdir
    started = time.monotonic()
    with cpu_hogs(count):
        try:
            result = run_scenario(scenario, work, work / "state")
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            result = {"scenario": scenario["name"], "passed": False, "error": str(exc)}
        load_1min = os.getloadavg()[0]
    wall_s = time.monotonic() - started
    detections = result.get("detections") or []
    # a verdict is false on a segment the scenario expects none on (where it says), else on one
    # no fault took effect on (the harness's false positive), and before its fault anyway
    expected = scenario["expect"].get("detected_segments")
    allowed = set(result.get("faulted_segments") or []) if expected is None else set(expected)
    verdicts = [
        {
            "segment": d["segment"],
            "kind": d["kind"],
            "reason": d["reason"],
            "cycle": d["cycle"],
            "false": d["segment"] not in allowed or bool(d["early"]),
        }
        for d in detections
    ]
    broke = "error" in result
    passed = bool(result.get("passed"))
    events = count_log_events(work / "wormd.log")
    out = {
        "scenario": scenario["name"],
        "hogs": count,
        "passed": passed,
        "false_verdicts": None if broke else sum(v["false"] for v in verdicts),
        "bus_losses": events["bus_lost"],
        "verdicts": verdicts,
        "final_state": result.get("state"),
        "cycles": result.get("cycles"),
        "wall_s": round(wall_s, 1),
        "load_avg_1min": round(load_1min, 2),
        "log_events": events,
        "workdir": str(work) if keep or not passed or not own_dir else None,
        "result": result,
    }
    if own_dir and passed and not keep:
        shutil.rmtree(work, ignore_errors=True)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run each scenario beside the hogs; print one JSON object per scenario (without the
    harness's whole record); exit 0 when none gave a false verdict or lost the bus and every
    run held."""
    parser = argparse.ArgumentParser(prog="python -m sim.hog", description=__doc__)
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE")
    parser.add_argument("--hogs", type=int, default=None, help="busy loops (default: one a CPU)")
    parser.add_argument("--keep", action="store_true", help="keep each run's directory")
    args = parser.parse_args(argv)
    bad = 0
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # the hogs end with the run
    for path in args.files:
        out = run_with_cpu_hog(path, args.hogs, keep=args.keep)
        print(json.dumps({k: v for k, v in out.items() if k != "result"}), flush=True)
        bad += not out["passed"] or bool(out["false_verdicts"]) or bool(out["bus_losses"])
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
