"""How ``wormctl`` shows the daemon's replies to a person: ``status`` as tables and lines,
telemetry events as one line each, any other result as ``key: value`` lines.

Every function takes the reply's JSON as it came (any field may be missing or null, and fields
it does not know are shown at the end), so that an older or newer daemon is still readable.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from typing import Any, Final


def _cell(value: Any, digits: int = 1) -> str:
    """One value for a table or a line: numbers rounded, missing as '-'."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}f}" if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return value or "-"
    return json.dumps(value, separators=(",", ":"))


def _get(obj: Any, key: str) -> Any:
    return obj.get(key) if isinstance(obj, dict) else None


def _dicts(obj: Any) -> list[dict[str, Any]]:
    return [item for item in obj if isinstance(item, dict)] if isinstance(obj, list) else []


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)).rstrip()]
    lines += [
        "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in rows
    ]
    return lines


def _pairs(obj: Any, known: Sequence[tuple[str, str, int]]) -> str:
    """``label value`` pairs: the known keys in order (with their units), then any others."""
    if not isinstance(obj, dict):
        return "-"
    parts = [f"{label} {_cell(obj.get(key), digits)}" for key, label, digits in known]
    names = {key for key, _label, _digits in known}
    parts += [f"{key} {_cell(value)}" for key, value in obj.items() if key not in names]
    return ", ".join(parts)


_STATUS_KEYS: Final = frozenset(
    {
        "state",
        "reason",
        "estop",
        "segments",
        "working_segments",
        "gait",
        "odometry_mm",
        "sim",
        "loop",
        "bus",
        "failures",
        "learning",
        "resumes",
        "commissioning",
        "line",
        "profile",
        "torque_left_off",
    }
)


#: The logs status bounds (the newest entries), each beside ``<key>_total`` and ``<key>_dropped``.
_STATUS_LOGS: Final = ("failures", "resumes", "refinements", "step_faults")


_STATUS_COUNT_KEYS: Final = frozenset(
    f"{key}_{count}" for key in _STATUS_LOGS for count in ("total", "dropped")
)


#: The bus's link fields: shown on their own line while it is lost, not among the counters.
_BUS_LINK_KEYS: Final = frozenset(
    {
        "port",
        "lost",
        "lost_since_s",
        "lost_for_s",
        "lost_error",
        "reconnect_attempts",
        "reconnect_error",
        "reconnect_interval_s",
        "losses",
    }
)


def _bus_lost_line(bus: Any) -> str | None:
    """``BUS LOST ...`` while the daemon has lost its port, else None."""
    if _get(bus, "lost") is not True:
        return None
    text = (
        f"BUS LOST: {_cell(_get(bus, 'port'))} for {_cell(_get(bus, 'lost_for_s'))} s "
        f"({_cell(_get(bus, 'lost_error'))}); the servos hold their last goals, walking waits; "
        f"reopening every {_cell(_get(bus, 'reconnect_interval_s'))} s, "
        f"{_cell(_get(bus, 'reconnect_attempts'))} attempts so far"
    )
    last = _get(bus, "reconnect_error")
    return f"{text} (last: {_cell(last)})" if last else text


def _left_out_line(status: Any) -> str | None:
    """``older entries left out of status: failures 13 of 33, ...`` when a log dropped some."""
    parts = []
    for key in _STATUS_LOGS:
        dropped, total = _get(status, f"{key}_dropped"), _get(status, f"{key}_total")
        if isinstance(dropped, int) and not isinstance(dropped, bool) and dropped > 0:
            parts.append(f"{key} {dropped} of {_cell(total)}")
    if not parts:
        return None
    return f"older entries left out of status (the newest are shown): {', '.join(parts)}"


def _bring_up_lines(status: Any) -> list[str]:
    """The commissioning job under way, the profile, and what the line self-check found."""
    lines: list[str] = []
    job = _get(_get(status, "commissioning"), "job")
    if isinstance(job, dict):
        fraction = job.get("fraction")
        pct = f" {100.0 * fraction:.0f} %" if isinstance(fraction, int | float) else ""
        lines.append(
            f"commissioning: {_cell(job.get('name'))}{pct}: {_cell(job.get('message'))} "
            f"({_cell(job.get('elapsed_s'))} s)"
        )
    profile = _get(status, "profile")
    if isinstance(profile, dict):
        if profile.get("created_at"):
            done = [
                name
                for name, key in (("zero", "zero_calibrated"), ("press", "press_calibrated"))
                if profile.get(key)
            ]
            lines.append(
                f"profile: {_cell(profile.get('path'))}, written {_cell(profile.get('created_at'))}"
                f" (calibrated: {', '.join(done) or 'nothing'})"
            )
        if profile.get("problem"):
            lines.append(f"profile: {_cell(profile.get('problem'))}")
    left_off = _get(status, "torque_left_off")
    if isinstance(left_off, dict) and left_off:
        lines.append(
            "torque left off: "
            + "; ".join(f"servo {sid}: {_cell(why)}" for sid, why in left_off.items())
        )
    line = _get(status, "line")
    if isinstance(line, dict):
        if line.get("diagnosis"):
            lines.append(f"line: {_cell(line.get('diagnosis'))}")
        found, configured = line.get("echo_found"), line.get("echo_configured")
        if isinstance(found, bool) and found != configured:
            said = "true" if configured else "false"
            fix = "true" if found else "false"
            lines.append(
                f"line: the adapter {'echoes' if found else 'does not echo'} (bus.echo is "
                f"{said}): set bus.echo: {fix}"
            )
    return lines


def format_status(status: Any) -> str:
    """The status result for people: segments, servos, then state, motion, loop and bus.

    Any field may be missing or null; fields it does not know are shown at the end.
    """
    lines: list[str] = []
    segments = _dicts(_get(status, "segments"))
    if segments:
        rows = [
            [
                _cell(s.get("index")),
                _cell(s.get("health")),
                _cell(s.get("gripping")),
                _cell(s.get("angle_deg")),
                _cell(s.get("reason")),
            ]
            for s in segments
        ]
        lines += _table(["segment", "health", "gripping", "angle_deg", "reason"], rows)
        servo_rows = [
            [
                _cell(v.get("id")),
                _cell(s.get("index")),
                _cell(v.get("position_deg")),
                _cell(v.get("current_ma"), 0),
                _cell(v.get("temperature_c"), 0),
                _cell(v.get("voltage_v"), 2),
                _cell(v.get("ok")),
            ]
            for s in segments
            for v in _dicts(s.get("servos"))
        ]
        if servo_rows:
            headers = ["servo", "segment", "position_deg", "current_ma", "temperature_c"]
            lines += ["", *_table([*headers, "voltage_v", "ok"], servo_rows)]
        lines.append("")
    working = _get(status, "working_segments")
    working_text = (
        (" ".join(_cell(k) for k in working) or "none") if isinstance(working, list) else "-"
    )
    lines.append(f"state: {_cell(_get(status, 'state'))}   working segments: {working_text}")
    reason = _get(status, "reason")
    if reason:
        lines.append(f"  because: {_cell(reason)}")
    lost_line = _bus_lost_line(_get(status, "bus"))
    if lost_line:
        lines.append(lost_line)
    estop = _get(status, "estop")
    if isinstance(estop, dict) and estop.get("latched"):
        lines.append(
            f"ESTOPPED (latched since {_cell(estop.get('since'))}: {_cell(estop.get('reason'))}):"
            " wormctl arm to re-arm"
        )
    for failure in _dicts(_get(status, "failures")):
        servos = failure.get("servos")
        servo_text = ",".join(_cell(v) for v in servos) if isinstance(servos, list) else "-"
        lines.append(
            f"failed: segment {_cell(failure.get('segment'))} (servos {servo_text}) at cycle "
            f"{_cell(failure.get('cycle'))}, step {_cell(failure.get('step'))}: "
            f"{_cell(failure.get('reason'))}"
        )
    learning = _get(status, "learning")
    if isinstance(learning, dict):
        text = (
            f"learning: {_cell(learning.get('state'))} over segments "
            f"{' '.join(_cell(k) for k in learning.get('working_segments') or [])}, "
            f"{_cell(learning.get('elapsed_s'))} s of {_cell(learning.get('budget_s'))} s, "
            f"{_cell(learning.get('trials_done'))} of {_cell(learning.get('trials'))} trials"
        )
        if learning.get("gait"):
            text += (
                f" -> {_cell(learning.get('gait'))}, {_cell(learning.get('mm_per_step'))} mm/step"
                f" (model; kept: {_cell(learning.get('source'))})"
            )
        lines.append(text)
    for resume in _dicts(_get(status, "resumes")):
        kept = _cell(resume.get("kept"))
        if resume.get("reference"):
            kept += f" {_cell(resume.get('reference'))}"
        text = (
            f"walked on: {_cell(resume.get('gait'))} ({kept}) at cycle {_cell(resume.get('cycle'))}"
        )
        if resume.get("learned_mm_per_step") is not None:
            text += (
                f"; the learner's own gait {_cell(resume.get('learned_mm_per_step'))} mm/step, "
                f"kept {_cell(resume.get('kept_mm_per_step'))} (model)"
            )
        lines.append(text)
    lines += _bring_up_lines(status)
    left_out = _left_out_line(status)
    if left_out:
        lines.append(left_out)
    gait = _get(status, "gait")
    if isinstance(gait, dict):
        lines.append(f"gait: {_cell(gait.get('name'))}, step {_cell(gait.get('step'))}")
    else:
        lines.append(f"gait: {_cell(gait)}")
    odometry = f"odometry: {_cell(_get(status, 'odometry_mm'))} mm"
    true_mm = _get(_get(status, "sim"), "true_position_mm")
    if true_mm is not None:
        odometry += f"   (sim true position: {_cell(true_mm)} mm)"
    lines.append(odometry)
    loop = _get(status, "loop")
    if loop is not None:
        period_s = _get(loop, "period_s")
        loop_view = dict(loop) if isinstance(loop, dict) else loop
        if isinstance(loop_view, dict) and isinstance(period_s, int | float):
            loop_view["period_s"] = period_s * 1000.0  # shown in ms like the cycle times
        known = [
            ("period_s", "period_ms", 1),
            ("cycle_p50_ms", "cycle_p50_ms", 2),
            ("cycle_p99_ms", "cycle_p99_ms", 2),
            ("overruns", "overruns", 0),
        ]
        lines.append(f"loop: {_pairs(loop_view, known)}")
    bus = _get(status, "bus")
    if bus is not None:
        known = [(key, key, 0) for key in ("tx_bytes", "rx_bytes", "timeouts")]
        known += [(key, key, 0) for key in ("checksum_errors", "retries")]
        if isinstance(bus, dict) and "reconnects" in bus:
            known.append(("reconnects", "reconnects", 0))
            bus = {k: v for k, v in bus.items() if k not in _BUS_LINK_KEYS}
        lines.append(f"bus: {_pairs(bus, known)}")
    if isinstance(status, dict):
        shown = _STATUS_KEYS | _STATUS_COUNT_KEYS
        lines += [f"{k}: {_cell(v)}" for k, v in status.items() if k not in shown]
    elif status is not None:
        lines.append(_cell(status))
    return "\n".join(lines)


def format_result(result: Any) -> str:
    """Any other command's result for people: scalars as they are, mappings as key: value."""
    if result is None:
        return "ok"
    if isinstance(result, dict):
        return "\n".join(f"{key}: {_cell(value)}" for key, value in result.items()) or "ok"
    if isinstance(result, list):
        items = _dicts(result)
        if items and len(items) == len(result):
            headers = list(dict.fromkeys(key for item in items for key in item))
            return "\n".join(_table(headers, [[_cell(i.get(h)) for h in headers] for i in items]))
        return "\n".join(_cell(item) for item in result)
    return _cell(result)


def format_event(event: dict[str, Any]) -> str:
    """One telemetry event as one line: state, gait and step, odometry, speed, sim position."""
    if event.get("event") not in (None, "telemetry"):
        rest = {k: v for k, v in event.items() if k != "event"}
        return f"{event['event']}: {json.dumps(rest, separators=(',', ':'))}"
    parts = [time.strftime("%H:%M:%S")]
    for key in ("t_s", "time_s"):
        if isinstance(event.get(key), int | float):
            parts.append(f"t {_cell(event[key], 2)} s")
            break
    parts.append(_cell(event.get("state")))
    if event.get("bus_lost") is True:
        parts.append("BUS LOST")
    gait = event.get("gait")
    step = _get(gait, "step") if isinstance(gait, dict) else event.get("step")
    if isinstance(gait, dict) and gait.get("name") is not None:
        parts.append(f"gait {_cell(gait.get('name'))}")
    elif isinstance(gait, str):
        parts.append(f"gait {gait}")
    if step is not None:
        parts.append(f"step {_cell(step)}")
    if "odometry_mm" in event:
        parts.append(f"odometry {_cell(event['odometry_mm'])} mm")
    for key, value in event.items():
        if key.startswith("speed") and isinstance(value, int | float):
            unit = key.removeprefix("speed").removeprefix("_").replace("_per_", "/")
            unit = unit.replace("mm_s", "mm/s") if unit.endswith("mm_s") else unit
            parts.append(f"speed {_cell(value, 2)} {unit}".rstrip())
    true_mm = _get(event.get("sim"), "true_position_mm")
    if true_mm is None:
        true_mm = event.get("true_position_mm")
    if true_mm is not None:
        parts.append(f"(sim {_cell(true_mm)} mm)")
    return "  ".join(parts)
