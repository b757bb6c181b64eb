"""bench/bringup.py's runs: one world's bring-up through the daemon, its fault runs, the line's
period, and the simulated robot that watches every torque-on.

Each run is wormd (``controller.daemon.main.run``) in this event loop, ``loop.clock: lockstep``,
on a :class:`WatchedRobot` registered under the port's ``sim://`` name (the way
``tests/controller/daemon/test_commissioning.py`` runs it): the same cycles on any machine, as
fast as the host goes, with the simulator's ground truth at hand. The period runs are the
exception: the real clock, the wire time modelled, so that the line self-check measures.

Nothing here imports from ``tests/``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
import shutil
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench import _safety_daemon as wd
from controller.daemon import main as daemon
from controller.daemon.config import Config, config_from_mapping, control_period_s
from controller.daemon.sdnotify import Notifier
from controller.tools.wormctl import request
from sim.clock import ManualClock, MonotonicClock
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from sim.world import World
from wormcore.kinematics import contact_angle_deg
from wormcore.params import RobotParams
from wormcore.protocol import TorqueMode

log = wd.log

#: How long one commissioning command may take (s of wall time): a press calibration drives
#: every segment out to the wall and back, cycle by cycle.
JOB_TIMEOUT_S = 600.0
#: How often status is polled while the daemon walks (s of wall time): a suspect reason stays
#: for ``health.window_cycles`` (50) clean cycles, far longer than this at any host speed.
POLL_S = 0.02
#: The fault runs: the fault goes in as the daemon begins this gait step (0: the first) ...
FAULT_STEP = 4
#: ... and it must be named, in its segment, within this many gait steps after.
DETECT_WINDOW_STEPS = 8
#: After the faulted segment is named, the run goes on this many cycles (other verdicts the
#: same fault brings about, misattributed, come then or never).
AFTER_DETECT_CYCLES = 10
#: A fault run gives up after this many gait steps' worth of this (s of simulated time) each:
#: a step ends by ``gait.step_timeout_s`` (2 s) at the latest.
MAX_STEP_S = 4.0
#: The bus counters a walk's record keeps (status ``bus``: what the walk added to them).
BUS_COUNTERS = ("requests", "failures", "timeouts", "retries", "checksum_errors", "echo_errors")
#: A walk that takes longer than this (s of wall time) is an error of its world (a daemon
#: that stalls); 60 s of walking at 3 ms of adapter latency takes about 70.
WALK_WALL_LIMIT_S = 900.0
#: After the estop, arm and walk: cycles walked before the stop.
REARM_WALK_CYCLES = 20


def rounded(value: float | None, digits: int = 3) -> float | None:
    return None if value is None or not math.isfinite(value) else round(float(value), digits)


# ------------------------------------------------------------------------- the watched robot


class _CycleClock(ManualClock):
    """The lockstep clock, which tells its robot when a control cycle begins (the host's goal
    packet advances it, before those goals act)."""

    def __init__(self) -> None:
        super().__init__()
        self.on_advance: Callable[[], None] | None = None

    def advance(self, dt_s: float) -> float:
        now = super().advance(dt_s)
        if self.on_advance is not None:
            self.on_advance()
        return now


@dataclass
class TorqueOn:
    """One torque-on the simulator saw: the servos whose torque went from off to on, their
    shafts then (``before``), and one period later with the goals as the torque-on left them
    (``after``: the daemon's next goal packet begins the next period)."""

    phase: str
    before: dict[int, float]
    after: dict[int, float] | None = None

    def largest(self) -> tuple[float, int | None]:
        """The largest move of a shaft (deg) and its servo."""
        after = self.after
        if after is None or not self.before:
            return 0.0, None
        sid = max(self.before, key=lambda s: abs(after[s] - self.before[s]))
        return abs(after[sid] - self.before[sid]), sid

    def as_dict(self) -> dict[str, Any]:
        jump, servo = self.largest()
        return {
            "phase": self.phase,
            "servos": len(self.before),
            "jump_deg": round(jump, 3),
            "jump_servo": servo,
        }


class WatchedRobot(SimRobot):
    """A lockstep :class:`SimRobot` that records every torque-on (:class:`TorqueOn`): which
    servos turned on and how far each shaft moved in the period after (the goals as the
    torque-on left them acting alone: the daemon's next goal packet ends it), from the
    simulator's own positions. ``phase`` names what the bench is doing; each record takes it.
    The physics are the robot's own: the period's motion is integrated as the clock moves, as
    the robot itself does a moment later, before the new goals act."""

    def __init__(self, params: RobotParams, *, lockstep_s: float, world: World, seed: int) -> None:
        clock = _CycleClock()
        super().__init__(params, clock=clock, lockstep_s=lockstep_s, world=world, seed=seed)
        clock.on_advance = self._cycle_began
        self.phase = "start"
        self.torque_ons: list[TorqueOn] = []
        self._open: TorqueOn | None = None  # waiting for the next period

    def positions(self, indices: Sequence[int] | None = None) -> dict[int, float]:
        chosen = range(len(self.servos)) if indices is None else indices
        return {self.servos[i].servo_id: self.servos[i].position_deg for i in chosen}

    def _process(self, data: bytes) -> list[tuple[float, bytes]]:
        before = [s.torque_mode for s in self.servos]
        out = super()._process(data)
        turned = [
            i
            for i, s in enumerate(self.servos)
            if before[i] is TorqueMode.OFF and s.torque_mode is not TorqueMode.OFF
        ]
        if turned:
            if self._open is None:  # one record for every torque-on write of the same cycle
                self._open = TorqueOn(self.phase, {})
                self.torque_ons.append(self._open)
            for sid, position in self.positions(turned).items():
                self._open.before.setdefault(sid, position)
        return out

    def _cycle_began(self) -> None:
        record, self._open = self._open, None
        if record is None:
            return
        self._advance_to(self.clock.now())  # the torque-on's goals acted for one period
        record.after = self.positions([self._index[sid] for sid in record.before])

    @property
    def _index(self) -> dict[int, int]:
        return {s.servo_id: i for i, s in enumerate(self.servos)}


# ------------------------------------------------------------------------- the daemon


def config_data(socket_path: Path, state_dir: Path, name: str, **extra: Any) -> dict[str, Any]:
    """The deployment's defaults (115200 baud, the period from the line) in lockstep, but for
    the socket, the state directory and the port; warnings and worse logged."""
    return wd.sections(
        socket_path,
        state_dir,
        f"sim://{name}",
        logging={"level": "warning", "format": "json"},
        **{"loop": {"clock": "lockstep"}} | extra,
    )


@contextlib.asynccontextmanager
async def daemon_on(
    robot: SimRobot, data: dict[str, Any]
) -> AsyncIterator[tuple[Path, asyncio.Task[int], Config]]:
    """wormd in this event loop on ``robot`` (registered under the port's name); SIGTERM (its
    safe stop) at the end if it still runs."""
    config = config_from_mapping(data)
    name = config.bus.port.removeprefix("sim://")
    register_robot(name, robot)
    task = asyncio.create_task(daemon.run(config, Notifier(None)))
    path = Path(str(config.socket.path))
    try:
        await wd.wait_ready(path, task)
        yield path, task, config
    finally:
        try:
            if not task.done():
                await wd.sigterm(task)
        finally:
            unregister(name)


class RefusedError(RuntimeError):
    """A command the bench needed was refused."""


async def call(path: Path, cmd: str, timeout_s: float = 30.0, **args: Any) -> dict[str, Any]:
    reply = await request(path, cmd, args or None, timeout_s=timeout_s)
    if not reply.get("ok"):
        error = reply.get("error") or {}
        raise RefusedError(f"{cmd} refused: {error.get('message', reply)}")
    result: dict[str, Any] = reply["result"]
    return result


async def wait_state(path: Path, states: Sequence[str], timeout_s: float = 120.0) -> dict[str, Any]:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while True:
        status = await call(path, "status")
        if status["state"] in states or loop.time() > end:
            return status
        await asyncio.sleep(POLL_S)


# ------------------------------------------------------------------------- verdicts


_NUMBER = re.compile(r"-?\d+(\.\d+)?")


def reason_kind(reason: str) -> str:
    """A suspect reason without its numbers (the same complaint counts once per segment)."""
    return _NUMBER.sub("#", reason)


@dataclass
class Verdicts:
    """What the daemon said of its segments while walking: failures, and suspect reasons not
    in ``expected`` (substrings a world expects, e.g. no wall within reach)."""

    expected: tuple[str, ...] = ()
    failures: list[dict[str, Any]] = field(default_factory=list)
    suspects: dict[tuple[int, str], str] = field(default_factory=dict)  # (segment, kind): first
    expected_seen: set[str] = field(default_factory=set)

    def observe(self, status: Mapping[str, Any]) -> None:
        for segment in status["segments"]:
            reason = segment.get("reason")
            if segment["health"] == "suspect" and reason:
                if any(e in reason for e in self.expected):
                    self.expected_seen.add(reason_kind(reason))
                    continue
                self.suspects.setdefault((segment["index"], reason_kind(reason)), reason)
        known = {(f["segment"], f["cycle"]) for f in self.failures}
        for failure in status.get("failures") or []:
            if (failure["segment"], failure["cycle"]) not in known:
                self.failures.append(failure)

    @property
    def count(self) -> int:
        return len(self.failures) + len(self.suspects)

    def as_dict(self) -> dict[str, Any]:
        return {
            "count": self.count,
            "failures": [
                {k: f[k] for k in ("segment", "servos", "kind", "reason", "cycle", "step")}
                for f in self.failures
            ],
            "suspect": [
                {"segment": k, "reason": first}
                for (k, _kind), first in sorted(self.suspects.items())
            ],
            "expected_notes": sorted(self.expected_seen),
        }


# ------------------------------------------------------------------------- one world


@dataclass(frozen=True)
class FaultSpec:
    """One fault of the fault runs (``fault`` command arguments but ``at_step``) and the
    segment it must be named in."""

    name: str
    args: Mapping[str, Any]
    segment: int


@dataclass(frozen=True)
class WorldSpec:
    """One world of the matrix: what differs (``knobs``, for the report), why it is there, the
    simulator's world, how the links lie when the bench powers the robot (``bent_deg``: every
    segment at that angle, as the power went off; None: the simulator's rest pose), the suspect
    reasons it may expect, the faults it can show at all, and the echo the line check must find."""

    name: str
    why: str
    knobs: Mapping[str, Any]
    world: World
    bent_deg: float | None = None
    expected_reasons: tuple[str, ...] = ()
    faults_undetectable: Mapping[str, str] = field(default_factory=dict)  # fault: why

    @property
    def adapter_echoes(self) -> bool:
        return bool(self.world.echo)


@dataclass(frozen=True)
class Settings:
    walk_s: float
    faults: tuple[FaultSpec, ...]
    seed: int = 0


def make_robot(spec: WorldSpec, period_s: float, seed: int, phase: str = "start") -> WatchedRobot:
    robot = WatchedRobot(RobotParams(), lockstep_s=period_s, world=spec.world, seed=seed)
    robot.phase = phase
    if spec.bent_deg is not None:
        robot.straighten(spec.bent_deg)  # the links as the power went off
    return robot


def period_of(data: dict[str, Any]) -> float:
    return control_period_s(config_from_mapping(data))


def line_ok(line: Mapping[str, Any] | None, spec: WorldSpec, n_servos: int) -> bool:
    """The self-check saw every servo answer, the adapter's echo as it is, and no diagnosis."""
    return (
        line is not None
        and line["answered"] == n_servos
        and line["echo_found"] is spec.adapter_echoes
        and line["diagnosis"] is None
    )


async def _walk_watching(
    path: Path,
    verdicts: Verdicts,
    cycles: int,
    *,
    stop_when: Callable[[dict[str, Any]], bool] | None = None,
) -> tuple[dict[str, Any], int]:
    """Walk (already asked) until the loop has run ``cycles`` more cycles, or the walk ends, or
    ``stop_when``; every status observed. Returns the last status and the cycles walked."""
    status = await call(path, "status")
    start = status["loop"]["cycles"]
    loop = asyncio.get_running_loop()
    give_up = loop.time() + WALK_WALL_LIMIT_S
    while True:
        await asyncio.sleep(POLL_S)
        status = await call(path, "status")
        verdicts.observe(status)
        walked = status["loop"]["cycles"] - start
        if walked >= cycles or status["state"] not in ("walking", "relearning"):
            return status, walked
        if loop.time() > give_up:
            raise RuntimeError(
                f"the walk made {walked} of {cycles} cycles in {WALK_WALL_LIMIT_S:g} s of wall "
                f"time (state {status['state']}: {status.get('reason')})"
            )
        if stop_when is not None and stop_when(status):
            return status, walked


def _calibration_error(profile: Mapping[str, Any], spec: WorldSpec) -> dict[str, Any]:
    """The profile against the world's truth: each servo's offset against its zero error, each
    segment's contact against the wall's contact angle."""
    offsets = [
        abs(s["offset_deg"] - spec.world.servo_world(s["servo_id"]).zero_offset_deg)
        for s in profile["servos"]
    ]
    course = spec.world.course
    width = course.wall_width_mm if course is not None else RobotParams().course.wall_width_mm
    true_contact = float(contact_angle_deg(width))
    contacts = [s.get("contact_deg") for s in profile["segments"]]
    if math.isfinite(true_contact):
        errors = [abs(c - true_contact) for c in contacts if c is not None]
        contact_error = max(errors) if len(errors) == len(contacts) else None
    else:
        contact_error = 0.0 if all(c is None for c in contacts) else None
    return {
        "offset_error_deg_max": rounded(max(offsets), 2),
        "contact_deg_true": rounded(true_contact, 2),
        "contact_deg_calibrated": [rounded(c, 2) for c in contacts],
        "contact_error_deg_max": rounded(contact_error, 2),
    }


async def commission(
    path: Path,
    robot: WatchedRobot,
    spec: WorldSpec,
    record: dict[str, Any],
    say: Callable[[str], None],
) -> None:
    """The commissioning sequence, as a person runs it with wormctl; figures into ``record``."""
    robot.phase = "commissioning"
    await call(path, "commission", action="enter")
    scan = await call(path, "scan", timeout_s=JOB_TIMEOUT_S)
    record["scan_found_all"] = bool(scan["found_all"])
    record["scan_missing"] = scan.get("missing", [])
    say(f"scan: found_all {scan['found_all']}, missing {scan.get('missing')}")
    await call(path, "calibrate", what="zero", stage="limp")
    placed = robot.straighten()  # the person's hands hold the links straight
    await call(path, "calibrate", what="zero", timeout_s=JOB_TIMEOUT_S)
    record["straightened_segments"] = len(placed)
    say(f"calibrate zero: {len(placed)} segments held straight")
    press = await call(path, "calibrate", what="press", timeout_s=JOB_TIMEOUT_S)
    profile = (await call(path, "profile"))["profile"]
    record["calibration"] = _calibration_error(profile, spec)
    say(
        f"calibrate press: {len(press.get('segments', []))} segments, contact "
        f"{record['calibration']['contact_deg_calibrated']} (true "
        f"{record['calibration']['contact_deg_true']})"
    )
    test = await call(path, "selftest", timeout_s=JOB_TIMEOUT_S)
    record["selftest_passed"] = bool(test["passed"])
    record["selftest_failed_segments"] = [
        {"segment": s["segment"], "reasons": s.get("reasons")}
        for s in test.get("segments", [])
        if not s.get("passed")
    ]
    say(f"selftest: passed {test['passed']}")
    robot.phase = "commission done"
    done = await call(path, "commission", action="done")
    record["commission_done_state"] = done["state"]
    say(f"commission done: {done['state']}")


async def healthy_walk(
    path: Path, robot: WatchedRobot, spec: WorldSpec, walk_s: float, period_s: float
) -> dict[str, Any]:
    """Walk ``walk_s`` of simulated time with no fault: every verdict is a false one."""
    robot.phase = "walk"
    verdicts = Verdicts(spec.expected_reasons)
    before_mm = robot.true_position_mm
    before_bus = (await call(path, "status"))["bus"]
    await call(path, "walk")
    status, walked = await _walk_watching(path, verdicts, math.ceil(walk_s / period_s))
    ended = status["state"]
    await call(path, "stop")
    final = await wait_state(path, ("holding", "idle", "immobile", "estop"))
    verdicts.observe(final)
    after_bus = final["bus"]
    return {
        "walked_s": round(walked * period_s, 2),
        "ended_in": ended,
        "ended_reason": status.get("reason"),
        "distance_mm": round(robot.true_position_mm - before_mm, 1),
        "false_verdicts": verdicts.as_dict(),
        "bus": {key: after_bus[key] - before_bus[key] for key in BUS_COUNTERS},
    }


async def rearm_and_walk(path: Path, robot: WatchedRobot) -> dict[str, Any]:
    """estop, arm, walk a little: the torque-on of the walk after an estop. Failures the walk
    latched are cleared after the arm (``health clear``), so that an immobile robot walks
    again too: the torque-on is what is measured here, not the verdicts."""
    await call(path, "estop")
    await call(path, "arm")
    cleared = (await call(path, "health", action="clear")).get("cleared", [])
    robot.phase = "walk after estop"
    await call(path, "walk")
    await _walk_watching(path, Verdicts(), REARM_WALK_CYCLES)
    await call(path, "stop")
    await wait_state(path, ("holding", "idle", "immobile", "estop"))
    return {"failures_cleared": cleared}


async def run_world(
    spec: WorldSpec, settings: Settings, workdir: Path, say: Callable[[str], None]
) -> dict[str, Any]:
    """One world: bring-up, the healthy walk, the torque-on after an estop, then each fault in a
    fresh run from the profile bring-up wrote. A step that fails ends the world with ``error``
    (the figures it did not reach stay null)."""
    started = time.monotonic()
    record: dict[str, Any] = {
        "name": spec.name,
        "why": spec.why,
        "knobs": dict(spec.knobs),
        "line": None,
        "line_check_ok": None,
        "scan_found_all": None,
        "selftest_passed": None,
        "walk": None,
        "faults": {},
        "torque_on": [],
        "error": None,
    }
    state = workdir / "state"
    data = config_data(workdir / "wormd.sock", state, f"bb-{spec.name}")
    period = period_of(data)
    record["period_s"] = round(period, 6)
    robot = make_robot(spec, period, settings.seed)
    n_servos = len(robot.servos)
    try:
        async with daemon_on(robot, data) as (path, _task, _config):
            status = await call(path, "status")
            record["line"] = status["line"]
            record["line_check_ok"] = line_ok(status["line"], spec, n_servos)
            line = status["line"] or {}
            say(
                f"line check: {line.get('answered')} answered, echo found "
                f"{line.get('echo_found')} (configured {line.get('echo_configured')}), "
                f"diagnosis {line.get('diagnosis')}"
            )
            await commission(path, robot, spec, record, say)
            record["walk"] = await healthy_walk(path, robot, spec, settings.walk_s, period)
            walk = record["walk"]
            say(
                f"walked {walk['walked_s']} s, {walk['distance_mm']} mm, false verdicts "
                f"{walk['false_verdicts']['count']} (ended {walk['ended_in']})"
            )
            try:
                record["rearm"] = await rearm_and_walk(path, robot)
                say(f"estop, arm, walk: torque on again ({record['rearm']})")
            except RefusedError as exc:  # the torque-on after an estop is not measured
                record["rearm"] = {"error": str(exc)}
                say(f"estop, arm, walk: {exc}")
    except (RefusedError, RuntimeError, OSError) as exc:
        record["error"] = f"{type(exc).__name__}: {exc}"
        say(f"error: {record['error']}")
    if record.get("commission_done_state") is not None:  # a profile to start from
        for fault in settings.faults:
            outcome: dict[str, Any] = {"expected": fault.name not in spec.faults_undetectable}
            if not outcome["expected"]:
                outcome["why_not"] = spec.faults_undetectable[fault.name]
            outcome |= await fault_run(
                spec,
                settings,
                fault,
                state / "profile.yaml",
                workdir / fault.name,
                period,
                robot.torque_ons,
            )
            record["faults"][fault.name] = outcome
            say(f"fault {fault.name}: {_fault_line(outcome)}")
    record["torque_on"] = [t.as_dict() for t in robot.torque_ons]
    record["duration_s"] = round(time.monotonic() - started, 1)
    return record


def _fault_line(result: Mapping[str, Any]) -> str:
    if result.get("detected"):
        return (
            f"named in segment {result['segment']} after {result['latency_cycles']} cycles, "
            f"{result['latency_steps']} steps ({result['kind']})"
        )
    if result.get("error"):
        return f"not run: {result['error']}"
    if result.get("injected") is False:
        return f"not injected: {result['why_not_injected']}"
    named = [f"segment {f['segment']} {f['kind']}" for f in result.get("failures", [])]
    suspect = [s["reason"] for s in suspect_in_segment(result)]
    return (
        f"not named in segment {result.get('segment')} within {DETECT_WINDOW_STEPS} steps "
        f"(verdicts: {', '.join(named) or 'none'}"
        + (f"; suspect there: {'; '.join(suspect)}" if suspect else "")
        + ")"
    )


def suspect_in_segment(result: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The suspect reasons a fault run saw in the fault's own segment."""
    return [s for s in result.get("suspect", []) if s["segment"] == result.get("segment")]


async def fault_run(
    spec: WorldSpec,
    settings: Settings,
    fault: FaultSpec,
    profile: Path,
    workdir: Path,
    period_s: float,
    torque_ons: list[TorqueOn],
) -> dict[str, Any]:
    """A fresh daemon and robot in the same world, the profile bring-up wrote in its state
    directory: walk, the fault at gait step FAULT_STEP, until it is named in its segment (and
    AFTER_DETECT_CYCLES more) or DETECT_WINDOW_STEPS steps pass. Relearning is off: the first
    verdicts are the figures, not what the daemon does after them."""
    state = workdir / "state"
    state.mkdir(parents=True)
    if profile.exists():  # noqa: ASYNC240 - a stat between runs, nothing else runs
        shutil.copy2(profile, state / "profile.yaml")
    data = config_data(
        workdir / "wormd.sock", state, f"bf-{spec.name}-{fault.name}", relearn={"enabled": False}
    )
    robot = make_robot(spec, period_s, settings.seed, phase="start (fault run)")
    verdicts = Verdicts(spec.expected_reasons)
    result: dict[str, Any] = {"segment": fault.segment, "detected": False}
    try:
        async with daemon_on(robot, data) as (path, _task, _config):
            await call(path, "fault", action="inject", at_step=FAULT_STEP, **fault.args)
            robot.phase = "walk (fault run)"
            await call(path, "walk")
            named_at: list[int] = []

            def enough(status: dict[str, Any]) -> bool:
                gait = status.get("gait") or {}
                if gait.get("step", 0) >= FAULT_STEP + DETECT_WINDOW_STEPS:
                    return True
                named = [f for f in verdicts.failures if f["segment"] == fault.segment]
                if named and not named_at:
                    named_at.append(status["loop"]["cycles"])
                return bool(named_at) and status["loop"]["cycles"] >= named_at[0] + (
                    AFTER_DETECT_CYCLES
                )

            limit = math.ceil((FAULT_STEP + DETECT_WINDOW_STEPS + 2) * MAX_STEP_S / period_s)
            status, _walked = await _walk_watching(path, verdicts, limit, stop_when=enough)
            if status["state"] not in ("walking", "relearning"):  # a verdict stopped it
                await asyncio.sleep(POLL_S)
                status = await call(path, "status")
                verdicts.observe(status)
    except (RefusedError, RuntimeError, OSError) as exc:
        result["error"] = f"{type(exc).__name__}: {exc}"
    torque_ons.extend(robot.torque_ons)
    return result | judge_fault(fault, verdicts, status if "error" not in result else None)


def judge_fault(
    fault: FaultSpec, verdicts: Verdicts, status: Mapping[str, Any] | None
) -> dict[str, Any]:
    """From a fault run's verdicts and last status: named in its segment after the onset and
    within the window (its latency in cycles and gait steps from the cycle its step began), and
    the verdicts misattributed (another segment, or before the onset)."""
    if status is None:
        return {"failures": verdicts.as_dict()["failures"], "misattributed": []}
    step_faults = status.get("step_faults") or []
    onset = next((f.get("cycle") for f in step_faults if f.get("state") == "injected"), None)
    step_ends = status.get("step_end_cycles") or []
    failures = verdicts.as_dict()["failures"]
    misattributed = [
        f for f in failures if f["segment"] != fault.segment or onset is None or f["cycle"] < onset
    ]
    own = [f for f in failures if f not in misattributed]
    out: dict[str, Any] = {
        "onset_cycle": onset,
        "failures": failures,
        "misattributed": misattributed,
        "suspect": verdicts.as_dict()["suspect"],
    }
    if onset is None:  # the walk stopped before the fault's step (a verdict stopped it)
        stopped = f"the walk stopped before gait step {FAULT_STEP}: {status.get('reason')}"
        return out | {"detected": False, "injected": False, "why_not_injected": stopped}
    out["injected"] = True
    if not own:
        return out | {"detected": False}
    first = own[0]
    steps = sum(1 for c in step_ends if onset < c <= first["cycle"])
    within = steps <= DETECT_WINDOW_STEPS
    return out | {
        "detected": within,
        "kind": first["kind"],
        "reason": first["reason"],
        "latency_cycles": first["cycle"] - onset,
        "latency_steps": steps,
    }


# ------------------------------------------------------------------------- the line's period


async def period_start(baud: int, workdir: Path, world: World | None = None) -> dict[str, Any]:
    """wormd started on the real clock, the wire time modelled at ``baud``, the period from the
    line (``loop.period_s`` null): what the self-check measured and set (status ``line``)."""
    name = f"bp-{baud}-{workdir.name}"
    data = wd.sections(
        workdir / "wormd.sock",
        workdir / "state",
        f"sim://{name}",
        bus={"baud": baud},
        sim={"wire_time": True},
        logging={"level": "warning", "format": "json"},
    )
    config = config_from_mapping(data)
    robot = SimRobot(
        RobotParams(n_segments=config.robot.segments),
        clock=MonotonicClock(),
        wire_time=True,
        baud=baud,
        world=world,
    )
    async with daemon_on(robot, data) as (path, _task, _config):
        status = await call(path, "status")
    line = status["line"]
    return {
        "period_s": line["period_s"],
        "cycle_ms": line["cycle_ms"],
        "wire_cycle_ms": line["wire_cycle_ms"],
        "transaction_ms": line["transaction_ms"],
        "loop_period_s": status["loop"]["period_s"],
    }
