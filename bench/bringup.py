"""The bring-up figures (issue 14): commissioning, walking and faults in worlds unlike the model.

Run from the repository root: ``.venv/bin/python bench/bringup.py [--quick] [--only NAME,...]``.
Prints ONE JSON object on stdout (a line per world step on stderr); exit status 0 when it ran
(a target missed is a figure, not an error).

**How.** Each world is a simulated robot (``sim.world.World``) that differs from the onboard
model the daemon judges it by. wormd runs in this process (``controller.daemon.main.run``) with
the deployment's defaults (115200 baud, the period computed from the line: 65.7 ms) but
``loop.clock: lockstep``, on a simulated robot registered under its ``sim://`` port, as
``tests/controller/daemon/test_commissioning.py`` does. Lockstep, not ``wormd --sim`` on the real
clock: the robot's time is the daemon's cycle count times its period, so every world gives the
same cycles on any machine, as fast as the host runs (60 s of walking in seconds, not a minute
per world), and the bench reads the simulator's ground truth (the shafts' positions) directly.
The reply latency is real time even so (the adapter holds each reply back), so a 3 ms world
runs slower. Per world, through the socket as ``wormctl`` would:

1. start: the line self-check (status ``line``: every servo answered, the adapter's echo found
   as it is: ``line_check_ok``);
2. ``commission``, ``scan`` (``scan_found_all``), ``calibrate zero`` (stage ``limp``, then the
   simulator's ``straighten()`` as the person's hands, then the measurement), ``calibrate
   press``, ``selftest`` (``selftest_passed``), ``commission --done``; ``calibration``: the
   profile against the world's truth (each offset against the servo's zero error, each contact
   against the wall's contact angle);
3. ``walk`` for ``--walk-s`` (60) s of simulated time with no fault: every failure, and every
   suspect reason but those the world expects, is a false verdict (``walk.false_verdicts``:
   counted once per segment and kind of reason, numbers aside; status polled every 20 ms, a
   suspect reason stays 50 cycles);
4. ``estop``, ``arm``, ``walk``: the torque-on after an estop;
5. each fault (``FAULTS``: a weak servo at 30 % torque, a dead servo, a broken link), each in a
   FRESH run: a new robot in the same world and a new daemon whose state directory holds the
   profile step 2 wrote, relearning off, the fault injected as gait step ``FAULT_STEP`` (4)
   begins (the ``fault`` command's ``at_step``). Fresh rather than the same run after a clear:
   every fault then meets the robot as bring-up left it, whatever the fault before did to it
   (a latched verdict, a relearned gait, a segment left limp, evidence a clear resets), and a
   fault run is what a deployment is: a daemon started on the profile. A fault is ``detected``
   when a failure names its segment within ``DETECT_WINDOW_STEPS`` (8) gait steps of its onset;
   its latency in cycles (dead) and gait steps (weak, broken link) from the cycle its step
   began. A failure naming another segment, or before the onset, is misattributed. A world
   where a fault cannot show (no wall within reach: nothing presses, so neither a weak servo
   nor a broken link has any effect) runs it anyway but does not count it as missed.

**Torque-on.** The simulated robot records every torque-on it sees (servos whose torque goes
from off to on): each shaft's position then, and one period later with the goals as the
torque-on left them, when the daemon's next goal packet begins the next period (the jump,
ground truth from the simulator). ``torque_on_jump_deg_max`` is the largest jump at the daemon's
own torque-ons: at start (the bring-up run's, ``start``, and every fault run's), at ``commission
--done`` and at the walk after the estop (and any other, e.g. a segment's after ``health
clear``); the procedures' own (calibrate, selftest: ``commissioning``) are listed apart
(``torque_on_jump_deg_max_procedures``).

**The line's period.** Two short starts per baud (115200, 460800) on the default world on the
real clock with the wire time modelled and ``loop.period_s`` null: status ``line``
``period_s`` (the period the self-check set), ``cycle_ms`` (the cycle it measured),
``wire_cycle_ms`` (the wire time of a cycle); the larger of the two starts' figures, both listed
in ``starts``. ``period_115200_latency_3ms``: the same at 115200 with 3 ms of adapter latency.

The keys: ``worlds`` (each: name, why, knobs, and its figures), ``wall_widths_mm``,
``scan_found_all``, ``selftest_passed`` (count, of, all), ``line_check_ok`` (count, of, all),
``false_verdicts`` (total, target, per world), ``missed`` (total, target, which, and
``shown_suspect``: those whose segment the daemon showed suspect), ``misattributed`` (total,
which), ``detect_cycles_max`` (dead), ``detect_steps_max`` (weak, broken link), ``late``
(detections over those), ``torque_on_jump_deg_max``,
``period_115200``, ``period_460800``, ``targets`` (each: target, value, met),
``targets_met`` / ``targets_run``, ``errors`` (worlds a step of which failed), ``quick``,
``settings``, ``duration_s``.

``--quick``: three worlds (default, echo, the combined stiff one), 8 s walks, one start per
baud: for ``tests/bench/test_bringup_bench.py``.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import random
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

# Run as a script, this folder comes first on sys.path and its sim.py would shadow the package.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import _bringup_run as run
from bench._bringup_run import FaultSpec, Settings, WorldSpec
from controller.daemon.logs import configure_logging
from sim.world import ServoWorld, World
from wormcore.kinematics import DEFAULT_GEOMETRY, contact_angle_deg
from wormcore.layout import default_servo_ids
from wormcore.params import Course, ServoSpec

log = run.log

#: The faults of the fault runs, each in a middle segment of its own (a servo of segment 2, one
#: of segment 3, a link of segment 1): the ends of the robot press differently in the
#: two-motion gait, and a verdict naming a neighbour is then misattributed, not a lucky hit.
FAULTS: tuple[FaultSpec, ...] = (
    FaultSpec("weak", {"kind": "weak", "servo": 10, "factor": 0.3}, segment=2),
    FaultSpec("dead", {"kind": "dead", "servo": 15}, segment=3),
    FaultSpec("broken_link", {"kind": "broken_link", "servo": 6}, segment=1),
)
#: Each figure's target: (the comparison, the bound).
TARGETS: dict[str, tuple[str, float]] = {
    "scan_found_all": ("==", 1),
    "selftest_passed_all": ("==", 1),
    "line_check_ok_all": ("==", 1),
    "false_verdicts": ("<=", 0),
    "missed": ("<=", 0),
    "misattributed": ("<=", 0),
    "torque_on_jump_deg_max": ("<=", 1.0),
    "detect_cycles_max": ("<=", 3),
    "detect_steps_max": ("<=", 2),
}
#: Suspect reasons a world without a wall within reach may give (any wording that says so).
NO_WALL_NOTES = ("no wall", "no grip", "out of reach", "within reach")
#: Contact angles of the wall worlds (deg): the narrowest the issue names, and a wide one.
WALL_60_DEG, WALL_90_DEG = 60.0, 90.0
#: How far beyond the widest wall the segments can reach the out-of-reach wall is (mm).
BEYOND_REACH_MM = 20.0
SEED = 0
#: The interpreter's thread switch interval in the bench (s; Python's default is 0.005).
SWITCH_INTERVAL_S = 0.0005


# ------------------------------------------------------------------------- the worlds


def width_for_contact_mm(angle_deg: float) -> float:
    """The wall width whose contact angle is ``angle_deg`` (``wormcore.kinematics``, bisected)."""
    low, high = (
        2.0 * DEFAULT_GEOMETRY.axis_offset_mm,
        2.0 * (DEFAULT_GEOMETRY.axis_offset_mm + DEFAULT_GEOMETRY.link_length_mm),
    )
    for _ in range(60):
        mid = 0.5 * (low + high)
        if float(contact_angle_deg(mid)) < angle_deg:
            low = mid
        else:
            high = mid
    return round(0.5 * (low + high), 2)


def out_of_reach_mm() -> float:
    """A wall width beyond the segments' reach at their largest angle, by BEYOND_REACH_MM."""
    low, high = 2.0 * DEFAULT_GEOMETRY.axis_offset_mm, 4.0 * DEFAULT_GEOMETRY.axis_offset_mm
    for _ in range(60):
        mid = 0.5 * (low + high)
        if math.isinf(float(contact_angle_deg(mid))):
            high = mid
        else:
            low = mid
    return round(high + BEYOND_REACH_MM, 1)


def wall_widths_mm() -> dict[str, float]:
    return {
        "60_deg": width_for_contact_mm(WALL_60_DEG),
        "74_deg": Course().wall_width_mm,  # the paper's 250 mm (73.7 deg): the default world
        "90_deg": width_for_contact_mm(WALL_90_DEG),
        "out_of_reach": out_of_reach_mm(),
    }


def _servo_ids() -> list[int]:
    return [sid for segment in default_servo_ids(6) for sid in segment]


def seeded_offsets(seed: int, extreme_deg: float = 8.0) -> dict[int, float]:
    """Per servo a zero error uniform in +-``extreme_deg``, scaled so that the largest is
    exactly that (the extreme is in the world, whatever the draw)."""
    rng = random.Random(seed)
    drawn = {sid: rng.uniform(-1.0, 1.0) for sid in _servo_ids()}
    scale = extreme_deg / max(abs(v) for v in drawn.values())
    return {sid: round(v * scale, 2) for sid, v in drawn.items()}


def seeded_gains(seed: int, low: float, high: float) -> dict[int, float]:
    """Per servo a current gain log-uniform in low..high, the two extremes on two servos."""
    rng = random.Random(seed)
    ids = _servo_ids()
    gains = {sid: math.exp(rng.uniform(math.log(low), math.log(high))) for sid in ids}
    first, second = rng.sample(ids, 2)
    gains[first], gains[second] = low, high
    return {sid: round(g, 3) for sid, g in gains.items()}


def _servos(
    offsets: Mapping[int, float] | None = None, gains: Mapping[int, float] | None = None
) -> dict[int, ServoWorld]:
    out = {}
    for sid in _servo_ids():
        out[sid] = ServoWorld(
            current_gain=(gains or {}).get(sid, 1.0),
            zero_offset_deg=(offsets or {}).get(sid, 0.0),
        )
    return out


def design(seed: int = SEED) -> list[WorldSpec]:
    """The designed set: the default world, each knob at its extremes with the others at
    default, and two combined worlds (the weakest evidence together; the strongest, with every
    trap of the line and the power-on at once)."""
    spec = ServoSpec()
    walls = wall_widths_mm()
    offsets = seeded_offsets(seed)
    spread = seeded_gains(seed + 1, 0.4, 2.5)
    mild = seeded_gains(seed + 2, 0.8, 1.25)
    no_wall = {
        "weak": "no wall within reach: nothing presses, a weak servo changes nothing",
        "broken_link": "no wall within reach: nothing presses, a broken link changes nothing",
    }

    def stiff(factor: float) -> ServoSpec:
        return dataclasses.replace(spec, stiffness_nm_per_deg=spec.stiffness_nm_per_deg * factor)

    def idle(ma: float) -> ServoSpec:
        return dataclasses.replace(spec, idle_current_ma=ma)

    def wall(width: float) -> Course:
        return Course(wall_width_mm=width)

    return [
        WorldSpec("default", "the onboard model itself: the reference", {}, World()),
        WorldSpec(
            "press-current-x0.4",
            "the current per degree of press 0.4x the model (the servo's position loop softer)",
            {"stiffness_factor": 0.4},
            World(servo=stiff(0.4)),
        ),
        WorldSpec(
            "press-current-x2.5",
            "the current per degree of press 2.5x the model (a stiffer position loop)",
            {"stiffness_factor": 2.5},
            World(servo=stiff(2.5)),
        ),
        WorldSpec(
            "gain-spread",
            "each servo's current reads 0.4x to 2.5x (seeded, log-uniform): siblings disagree "
            "on every press, as uncalibrated current sensing does",
            {"current_gain": "0.4..2.5 per servo", "seed": seed + 1},
            World(servos=_servos(gains=spread)),
        ),
        WorldSpec(
            "idle-20mA",
            "idle current 20 mA (model: 45)",
            {"idle_current_ma": 20},
            World(servo=idle(20)),
        ),
        WorldSpec(
            "idle-150mA",
            "idle current 150 mA, as much as the model's moving current",
            {"idle_current_ma": 150},
            World(servo=idle(150)),
        ),
        WorldSpec(
            "zero-offsets-8deg",
            "every servo's zero off by up to 8 servo deg (seeded): what calibrate zero measures",
            {"zero_offset_deg": "+-8 per servo", "seed": seed},
            World(servos=_servos(offsets=offsets)),
        ),
        WorldSpec(
            "wall-60deg",
            "a narrower pipe: contact at 60 deg (model: 73.7)",
            {"wall_width_mm": walls["60_deg"], "contact_deg": WALL_60_DEG},
            World(course=wall(walls["60_deg"])),
        ),
        WorldSpec(
            "wall-90deg",
            "a wider pipe: contact at 90 deg",
            {"wall_width_mm": walls["90_deg"], "contact_deg": WALL_90_DEG},
            World(course=wall(walls["90_deg"])),
        ),
        WorldSpec(
            "wall-out-of-reach",
            "a section wider than the segments reach: no grip here, no segment failed",
            {"wall_width_mm": walls["out_of_reach"], "contact_deg": None},
            World(course=wall(walls["out_of_reach"])),
            expected_reasons=NO_WALL_NOTES,
            faults_undetectable=no_wall,
        ),
        WorldSpec(
            "latency-0.1ms",
            "the adapter holds every reply 0.1 ms",
            {"reply_latency_ms": 0.1},
            World(reply_latency_s=0.0001),
        ),
        WorldSpec(
            "latency-3ms",
            "the adapter holds every reply 3 ms (a USB adapter's latency timer)",
            {"reply_latency_ms": 3.0},
            World(reply_latency_s=0.003),
        ),
        WorldSpec(
            "echo",
            "the adapter echoes the host's bytes; the config says bus.echo false: the line "
            "check must find it",
            {"adapter_echo": True, "bus.echo": False},
            World(echo=True),
        ),
        WorldSpec(
            "power-on-goal-zero",
            "the goal registers hold 0 at power-on, the links bent 30 deg as the power went "
            "off: a blind torque-on jumps ~15 servo deg",
            {"power_on_goal": "zero", "bent_deg": 30.0},
            World(power_on_goal="zero"),
            bent_deg=30.0,
        ),
        WorldSpec(
            "combined-soft",
            "the weakest evidence together: press current 0.4x, idle 150 mA, offsets up to "
            "8 deg, contact at 60 deg, 3 ms latency",
            {
                "stiffness_factor": 0.4,
                "idle_current_ma": 150,
                "zero_offset_deg": "+-8 per servo",
                "wall_width_mm": walls["60_deg"],
                "reply_latency_ms": 3.0,
            },
            World(
                servo=dataclasses.replace(stiff(0.4), idle_current_ma=150),
                servos=_servos(offsets=offsets),
                course=wall(walls["60_deg"]),
                reply_latency_s=0.003,
            ),
        ),
        WorldSpec(
            "combined-stiff",
            "press current 2.5x, gains 0.8x..1.25x per servo, idle 20 mA, offsets up to 8 "
            "deg, contact at 90 deg, an echoing adapter, goals 0 at power-on with the links "
            "bent",
            {
                "stiffness_factor": 2.5,
                "current_gain": "0.8..1.25 per servo",
                "idle_current_ma": 20,
                "zero_offset_deg": "+-8 per servo",
                "wall_width_mm": walls["90_deg"],
                "adapter_echo": True,
                "power_on_goal": "zero",
                "bent_deg": 30.0,
            },
            World(
                servo=dataclasses.replace(stiff(2.5), idle_current_ma=20),
                servos=_servos(offsets=offsets, gains=mild),
                course=wall(walls["90_deg"]),
                echo=True,
                power_on_goal="zero",
            ),
            bent_deg=30.0,
        ),
    ]


QUICK_WORLDS = ("default", "echo", "combined-stiff")


# ------------------------------------------------------------------------- the report


def meets(value: float | bool | None, op: str, bound: float) -> bool:
    if value is None:
        return False
    number = float(value)
    if op == "==":
        return number == bound
    return number <= bound if op == "<=" else number >= bound


#: The phases of the daemon's own torque-ons that ``torque_on_jump_by_phase`` lists (any
#: other phase but the procedures' counts as the daemon's too).
DAEMON_PHASES = ("start", "start (fault run)", "commission done", "walk after estop")
#: The commissioning procedures' torque-ons (reported apart).
PROCEDURE_PHASE = "commissioning"


def summarise(
    worlds: list[dict[str, Any]],
    periods: Mapping[str, Any],
    faults: Sequence[FaultSpec] = FAULTS,
) -> dict[str, Any]:
    """The report from the worlds' records (``_bringup_run.run_world``, each with a run of every
    fault of ``faults``) and the period starts."""
    report: dict[str, Any] = {"worlds": worlds}

    def every(key: str) -> list[Any]:
        return [w.get(key) for w in worlds]

    report["scan_found_all"] = bool(worlds) and all(v is True for v in every("scan_found_all"))
    passed = sum(v is True for v in every("selftest_passed"))
    report["selftest_passed"] = {"count": passed, "of": len(worlds), "all": passed == len(worlds)}
    line = sum(v is True for v in every("line_check_ok"))
    report["line_check_ok"] = {"count": line, "of": len(worlds), "all": line == len(worlds)}
    per_world: dict[str, int | None] = {}
    for w in worlds:
        walk = w.get("walk")
        per_world[w["name"]] = None if walk is None else walk["false_verdicts"]["count"]
    known = [v for v in per_world.values() if v is not None]
    report["false_verdicts"] = {
        "total": sum(known) if len(known) == len(per_world) else None,
        "target": 0,
        "per_world": per_world,
    }
    missed: list[str] = []
    missed_suspect: list[str] = []  # missed, but the segment was shown suspect
    misattributed: list[str] = []
    late: list[str] = []
    cycles: list[int] = []
    steps: list[int] = []
    missed_kinds: set[str] = set()
    for w in worlds:
        for name, fault in w.get("faults", {}).items():
            where = f"{w['name']}: {name}"
            misattributed += [
                f"{where}: segment {f['segment']} {f['kind']} ({f['reason']})"
                for f in fault.get("misattributed", [])
            ]
            if not fault.get("expected", True):
                continue
            if not fault.get("detected"):
                missed.append(where)
                if fault.get("injected") and run.suspect_in_segment(fault):
                    missed_suspect.append(where)
                missed_kinds.add(name)
                continue
            latency = fault["latency_cycles"] if name == "dead" else fault["latency_steps"]
            (cycles if name == "dead" else steps).append(latency)
            bound = TARGETS["detect_cycles_max" if name == "dead" else "detect_steps_max"][1]
            if latency > bound:
                unit = "cycles" if name == "dead" else "steps"
                late.append(f"{where}: {latency} {unit}")
    # a fault whose run a failed step kept from running is missed as well
    for w in worlds:
        missed += [
            f"{w['name']}: {f.name} (not run: {w['error']})"
            for f in faults
            if f.name not in w.get("faults", {})
        ]
        missed_kinds |= {f.name for f in faults if f.name not in w.get("faults", {})}
    ran = sum(len(w.get("faults", {})) for w in worlds)
    report["missed"] = {
        "total": len(missed),
        "target": 0,
        "which": missed,
        "shown_suspect": missed_suspect,
    }
    report["misattributed"] = {"total": len(misattributed), "target": 0, "which": misattributed}
    # a kind missed anywhere has no finite worst case
    report["detect_cycles_max"] = None if "dead" in missed_kinds or not cycles else max(cycles)
    stepped = {"weak", "broken_link"}
    report["detect_steps_max"] = None if stepped & missed_kinds or not steps else max(steps)
    report["detect_cycles_max_of_detected"] = max(cycles, default=None)
    report["detect_steps_max_of_detected"] = max(steps, default=None)
    report["late"] = late
    report["fault_runs"] = {"ran": ran, "planned": len(faults) * len(worlds)}
    jumps = [t for w in worlds for t in w.get("torque_on", [])]
    own = [t for t in jumps if t["phase"] != PROCEDURE_PHASE]
    procedures = [t for t in jumps if t["phase"] == PROCEDURE_PHASE]
    worst = max(own, key=lambda t: t["jump_deg"], default=None)
    report["torque_on_jump_deg_max"] = None if worst is None else worst["jump_deg"]
    report["torque_on_jump_worst"] = None if worst is None else _where(worlds, worst)
    report["torque_on_jump_by_phase"] = {
        phase: max((t["jump_deg"] for t in own if t["phase"] == phase), default=None)
        for phase in DAEMON_PHASES
    }
    report["torque_on_jump_deg_max_procedures"] = max(
        (t["jump_deg"] for t in procedures), default=None
    )
    report["torque_ons"] = {"daemon": len(own), "procedures": len(procedures)}
    report.update(periods)
    values = {
        "scan_found_all": report["scan_found_all"],
        "selftest_passed_all": report["selftest_passed"]["all"],
        "line_check_ok_all": report["line_check_ok"]["all"],
        "false_verdicts": report["false_verdicts"]["total"],
        "missed": report["missed"]["total"],
        "misattributed": report["misattributed"]["total"],
        "torque_on_jump_deg_max": report["torque_on_jump_deg_max"],
        "detect_cycles_max": report["detect_cycles_max"],
        "detect_steps_max": report["detect_steps_max"],
    }
    report["targets"] = {
        key: {
            "target": f"{op} {'true' if op == '==' else f'{bound:g}'}",
            "value": values[key],
            "met": meets(values[key], op, bound),
        }
        for key, (op, bound) in TARGETS.items()
    }
    report["targets_met"] = sum(t["met"] for t in report["targets"].values())
    report["targets_run"] = len(report["targets"])
    report["errors"] = {w["name"]: w["error"] for w in worlds if w.get("error")}
    return report


def _where(worlds: list[dict[str, Any]], record: dict[str, Any]) -> dict[str, Any]:
    name = next(w["name"] for w in worlds if any(t is record for t in w.get("torque_on", [])))
    return {"world": name} | record


def _largest(starts: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    def top(key: str) -> float | None:
        values = [s[key] for s in starts if s.get(key) is not None]
        return max(values) if values else None

    return {
        "period_s": top("period_s"),
        "cycle_ms": top("cycle_ms"),
        "wire_cycle_ms": top("wire_cycle_ms"),
        "starts": list(starts),
    }


async def periods(workdir: Path, starts: int) -> dict[str, Any]:
    """The period the self-check sets at 115200 and 460800 baud (and at 115200 with 3 ms of
    adapter latency), ``starts`` daemon starts each."""
    out: dict[str, Any] = {}
    for key, baud, world in (
        ("period_115200", 115_200, None),
        ("period_460800", 460_800, None),
        ("period_115200_latency_3ms", 115_200, World(reply_latency_s=0.003)),
    ):
        runs = []
        for k in range(starts):
            where = workdir / f"{key}-{k}"
            where.mkdir(parents=True)
            try:
                runs.append(await run.period_start(baud, where, world))
            except (run.RefusedError, RuntimeError, OSError) as exc:
                runs.append({"error": f"{type(exc).__name__}: {exc}"})
        out[key] = _largest(runs)
        log(
            f"{key}: period {out[key]['period_s']} s, cycle {out[key]['cycle_ms']} ms, wire "
            f"{out[key]['wire_cycle_ms']} ms"
        )
    return out


async def bench(
    specs: Sequence[WorldSpec],
    settings: Settings,
    *,
    period_starts: int,
    workdir: Path,
    say: Callable[[str], None] = log,
) -> dict[str, Any]:
    """Every world of ``specs``, then the period starts: the report (without its duration)."""
    worlds = []
    for spec in specs:
        where = workdir / spec.name
        where.mkdir(parents=True)

        def step(message: str, name: str = spec.name) -> None:
            say(f"{name}: {message}")

        worlds.append(await run.run_world(spec, settings, where, step))
    measured = await periods(workdir / "periods", period_starts) if period_starts else {}
    return summarise(worlds, measured, settings.faults)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="three worlds, 8 s walks")
    parser.add_argument("--only", help="comma-separated world names (default: all)")
    parser.add_argument("--walk-s", type=float, default=None, help="healthy walk (s simulated)")
    parser.add_argument("--log", type=Path, help="the daemons' log (default: none kept)")
    parser.add_argument("--list", action="store_true", help="list the worlds and exit")
    args = parser.parse_args(argv)
    specs = design()
    if args.list:
        for spec in specs:
            print(f"{spec.name}: {spec.why}")
        return 0
    if args.quick:
        specs = [s for s in specs if s.name in QUICK_WORLDS]
    if args.only:
        wanted = args.only.split(",")
        unknown = set(wanted) - {s.name for s in specs}
        if unknown:
            parser.error(f"unknown worlds: {', '.join(sorted(unknown))}")
        specs = [s for s in specs if s.name in wanted]
    walk_s = args.walk_s if args.walk_s is not None else (8.0 if args.quick else 60.0)
    settings = Settings(walk_s=walk_s, faults=FAULTS, seed=SEED)
    workdir = Path(tempfile.mkdtemp(prefix="bb", dir="/tmp"))  # socket paths must be short
    log_file = (args.log or workdir / "wormd.log").open("w")
    # the daemons' structlog events go to the log file: stdout carries the JSON alone
    configure_logging("warning", "json", stream=log_file)
    # A held-back reply (a world's latency) comes from the simulator's delivery thread, which
    # shares the interpreter with the daemon: at the default 5 ms switch interval it can wait
    # for the interpreter longer than the bus's timeout margin, a miss no adapter would cause.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    started = time.monotonic()
    try:
        report = asyncio.run(
            bench(specs, settings, period_starts=1 if args.quick else 2, workdir=workdir)
        )
    finally:
        log_file.close()
        shutil.rmtree(workdir, ignore_errors=True)
    report["quick"] = args.quick
    report["wall_widths_mm"] = wall_widths_mm()
    report["settings"] = {
        "baud": 115_200,
        "clock": "lockstep",
        "walk_s": walk_s,
        "fault_step": run.FAULT_STEP,
        "detect_window_steps": run.DETECT_WINDOW_STEPS,
        "faults": [{"name": f.name, **f.args, "segment": f.segment} for f in FAULTS],
        "seed": SEED,
    }
    report["duration_s"] = round(time.monotonic() - started, 1)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
