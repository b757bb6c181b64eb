"""bench/safety.py: its report from synthetic section results, its hostile files, and a smoke run.

The report's verdicts are worked out by hand from section results the bench could get (a try
left walking, a path that left torque on, a skipped hog run, a latency over two periods, a file
loaded that should not be); the hostile files are checked to be what they claim (the control
loads, the value-hostile ones are refused for their values and not for a checksum the bench got
wrong, a bomb under the caps loads, so the real one is refused for its size alone); and
``bench/safety.py --quick`` runs end to end and prints one JSON object with every key.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import pytest

from bench import _safety_daemon as wd
from bench import _safety_files as files
from bench import safety
from learning.store import MAX_FILE_BYTES, MAX_MEMBER_BYTES, PolicyFileError, load

REPO = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------------- synthetic sections


def race(walking_after: int = 0, tries: int = 50) -> dict[str, Any]:
    left = [{"try": i, "estop_first": False, "seen": []} for i in range(walking_after)]
    return {
        "tries": tries,
        "walking_after": walking_after,
        "left_walking": left,
        "both_ok": 25,
        "estop_refused": 0,
    }


def path_record(torque_on: bool = False) -> dict[str, Any]:
    return {
        "exit_status": 0,
        "servos": 24,
        "servos_not_off": 3 if torque_on else 0,
        "torque_on": torque_on,
    }


def exits(torque_on: tuple[bool, ...] = (False,) * 4, hold_press: float = 0.3) -> dict[str, Any]:
    names = ("sigterm_walking", "exception_in_loop", "sigkill_execstoppost", "watchdog_abort")
    hold = {
        "exit_status": 0,
        "walking_press_fraction": 0.8,
        "press_fraction_after_1s": hold_press,
        "servos": 24,
        "servos_not_off": 24,
        "torque_on": True,
    }
    return {
        "paths": {n: path_record(on) for n, on in zip(names, torque_on, strict=True)},
        "hold": hold,
    }


def lockout(ok: bool = True) -> dict[str, Any]:
    return {"ok": ok, "idle_clients": 64, "probe_status_error": "busy" if ok else None}


def latency(open_p99: float = 10.0, fresh_p99: float = 15.0, failed: int = 0) -> dict[str, Any]:
    flooded = {
        "failed": failed,
        "open_p99_ms": open_p99,
        "fresh_p99_ms": fresh_p99,
        "open_max_ms": open_p99 + 1,
        "fresh_max_ms": fresh_p99 + 1,
    }
    return {"period_ms": 65.0, "flooded": flooded, "idle": dict(flooded), "flood": []}


def watchdog(gap: float = 1.3) -> dict[str, Any]:
    return {
        "gap_s_max": gap,
        "pings": 11,
        "ping_interval_s": 1.25,
        "overrun_fraction": 1.0,
        "overruns": 70,
        "cycles": 70,
        "period_ms": 65.0,
        "cycle_p99_ms": 150.0,
        "bus_timeouts": 0,
    }


def hostile(
    rejected: dict[str, bool] | None = None, rss: int = 60 << 20, empty_rss: int = 58 << 20
) -> dict[str, Any]:
    rejected = rejected or {}
    kinds = {kind: {"rejected": rejected.get(kind, True)} for kind in files.KINDS}
    return {
        "kinds": kinds,
        "together": {"peak_rss_bytes": rss, "control_listed": True},
        "empty": {
            "peak_rss_bytes": empty_rss,
            "learned_file_mode": "0640",
            "latch_file_mode": "0640",
            "learn": {"state": "done"},
        },
    }


def report(**sections: Any) -> dict[str, Any]:
    given: dict[str, Any] = {
        "race_result": race(),
        "exit_result": exits(),
        "lockout_result": lockout(),
        "latency_result": latency(),
        "hog_result": {"false_verdicts": 0, "bus_losses": 0},
        "watchdog_result": watchdog(),
        "files_result": hostile(),
        "quick": False,
    } | sections
    return safety.summarise(**given)


def met(out: dict[str, Any]) -> dict[str, bool | None]:
    return {key: target["met"] for key, target in out["targets"].items()}


# ------------------------------------------------------------------------- the report


def test_a_robot_that_passes_everything_meets_every_target() -> None:
    out = report()
    assert all(met(out).values()), out["targets"]
    assert out["targets_met"] == out["targets_run"] == len(out["targets"])
    assert out["estop_race_walking_after"] == 0 and out["exits_with_torque_on"] == 0
    assert out["hostile_gait_files_rejected"] == f"{len(files.KINDS)} of {len(files.KINDS)}"
    assert out["daemon_rss_extra_bytes_with_hostile_files"] == 2 << 20


def test_one_try_left_walking_misses_the_race_target() -> None:
    out = report(race_result=race(walking_after=1))
    assert out["estop_race_walking_after"] == 1
    assert met(out)["estop_race_walking_after"] is False
    assert len(out["estop_race_left_walking"]) == 1


def test_each_path_that_left_torque_on_counts() -> None:
    out = report(exit_result=exits((False, True, False, True)))
    assert out["exits_with_torque_on"] == 2 and out["exits_run"] == 4
    assert met(out)["exits_with_torque_on"] is False


def test_a_heavy_hold_misses_its_target() -> None:
    out = report(exit_result=exits(hold_press=0.75))
    assert out["sigterm_hold_press_max_fraction"] == 0.75
    assert met(out)["sigterm_hold_press_max_fraction"] is False


def test_the_latency_is_the_worse_p99_against_two_periods() -> None:
    out = report(latency_result=latency(open_p99=12.0, fresh_p99=131.0))
    assert out["estop_latency_ms_p99"] == 131.0
    assert out["control_period_ms"] == 65.0
    assert met(out)["estop_latency_ms_p99"] is False  # 131 > 2 x 65
    assert met(report(latency_result=latency(open_p99=129.0, fresh_p99=130.0)))[
        "estop_latency_ms_p99"
    ]
    # an estop that was not carried out fails it, however fast the others were
    assert met(report(latency_result=latency(failed=1)))["estop_latency_ms_p99"] is False


def test_a_skipped_hog_run_is_not_judged() -> None:
    out = report(hog_result=None)
    assert out["false_verdicts_under_cpu_hog"] is None
    assert met(out)["false_verdicts_under_cpu_hog"] is None
    assert met(out)["bus_losses_under_cpu_hog"] is None
    assert out["targets_run"] == len(out["targets"]) - 2
    assert met(report(hog_result={"false_verdicts": 2}))["false_verdicts_under_cpu_hog"] is False
    lost = met(report(hog_result={"false_verdicts": 0, "bus_losses": 1}))
    assert lost["bus_losses_under_cpu_hog"] is False and lost["false_verdicts_under_cpu_hog"]
    # a hog run that broke (no verdicts) does not pass
    assert met(report(hog_result={"false_verdicts": None}))["false_verdicts_under_cpu_hog"] is False


def test_the_watchdog_gap_must_stay_under_half_the_timeout() -> None:
    assert met(report(watchdog_result=watchdog(2.49)))["watchdog_gap_s_max"] is True
    assert met(report(watchdog_result=watchdog(2.5)))["watchdog_gap_s_max"] is False


def test_a_hostile_file_loaded_and_the_memory_it_took_miss_their_targets() -> None:
    out = report(
        files_result=hostile({"zip_bomb_split": False}, rss=1400 << 20, empty_rss=58 << 20)
    )
    n = len(files.KINDS)
    assert out["hostile_gait_files_rejected"] == f"{n - 1} of {n}"
    assert out["hostile_gait_files_rejected_issue_kinds"] == f"{n - 1} of {n - 1}"
    assert met(out)["hostile_gait_files_rejected"] is False
    assert out["daemon_rss_extra_bytes_with_hostile_files"] == 1342 << 20
    assert met(out)["daemon_peak_rss_bytes_with_hostile_files"] is False
    bounded = report(files_result=hostile(rss=(58 << 20) + MAX_FILE_BYTES))
    assert met(bounded)["daemon_peak_rss_bytes_with_hostile_files"] is True


def test_a_group_writable_learned_file_misses_its_target() -> None:
    loose = hostile()
    loose["empty"]["learned_file_mode"] = "0660"
    assert met(report(files_result=loose))["learned_file_mode"] is False


# ------------------------------------------------------------------------- the hostile files


@pytest.fixture
def dirs(tmp_path: Path) -> tuple[Path, Path]:
    state, scratch = tmp_path / "state", tmp_path / "scratch"
    state.mkdir()
    scratch.mkdir()
    return state, scratch


def test_the_benchs_writer_makes_the_format(dirs: tuple[Path, Path]) -> None:
    state, scratch = dirs
    control = files.control_gait(state / files.CONTROL_NAME, scratch)
    stored = load(control)
    assert stored.kind == "gait" and stored.working == (0, 1, 2, 3, 4)


@pytest.mark.parametrize(
    ("kind", "says"),
    [("nan_levels", "must be finite"), ("huge_levels", "angle levels beyond a turn")],
)
def test_value_hostile_files_are_refused_for_their_values(
    dirs: tuple[Path, Path], kind: str, says: str
) -> None:
    state, scratch = dirs
    path = files.build(kind, state, scratch, 0)
    with pytest.raises(PolicyFileError, match=says):  # not "checksum does not match"
        load(path)


def test_a_bomb_under_the_caps_loads_so_the_real_one_is_refused_for_its_size_alone(
    dirs: tuple[Path, Path],
) -> None:
    state, scratch = dirs
    files.valid_gait(scratch / "source.npz")
    small = files.bomb(scratch / "source.npz", state / "small.npz", 8 << 20, 4)
    stored = load(small)  # the checksum over the streamed zeros is right
    assert stored.trial_rewards.shape == ((8 << 20) // 4 // 8,)
    big = files.bomb(scratch / "source.npz", state / "big.npz", MAX_MEMBER_BYTES + (1 << 20), 1)
    assert big.stat().st_size < 1 << 20  # deflated zeros
    with pytest.raises(PolicyFileError, match="would decompress to"):
        load(big)


def test_the_split_bomb_stays_under_both_caps() -> None:
    total = files.split_bomb_bytes(files.FULL_BOMB_BYTES)
    assert total // 4 < MAX_MEMBER_BYTES and total < 16 * MAX_FILE_BYTES
    assert total > 0.99 * files.FULL_BOMB_BYTES  # still the issue's ~1 GB
    assert files.split_bomb_bytes(64 << 20) == 64 << 20


def test_every_kind_builds_under_its_own_name(dirs: tuple[Path, Path]) -> None:
    state, scratch = dirs
    for kind in files.KINDS:
        path = files.build(kind, state, scratch, 1 << 20)
        assert path.name == files.FILE_NAMES[kind] and path.parent == state
    assert (state / files.FILE_NAMES["fifo"]).is_fifo()
    assert (state / files.FILE_NAMES["symlink"]).is_symlink()
    with zipfile.ZipFile(state / files.FILE_NAMES["zip_bomb_split"]) as archive:
        assert len([i for i in archive.infolist() if i.file_size >= 1 << 18]) == 4


# ------------------------------------------------------------------------- the smoke run


@pytest.mark.timeout(150)
def test_the_quick_run_prints_one_json_object_with_every_key() -> None:
    done = subprocess.run(
        [sys.executable, str(REPO / "bench" / "safety.py"), "--quick"],
        capture_output=True,
        text=True,
        timeout=140,
        cwd=REPO,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert len(lines) == 1, done.stdout[-2000:]
    out = json.loads(lines[0])
    for key in (
        "estop_race_walking_after",
        "exits_with_torque_on",
        "estop_under_lockout_ok",
        "estop_latency_ms_p99",
        "control_period_ms",
        "false_verdicts_under_cpu_hog",
        "watchdog_gap_s_max",
        "hostile_gait_files_rejected",
        "daemon_peak_rss_bytes_with_hostile_files",
        "daemon_peak_rss_bytes_empty_state_dir",
        "learned_file_mode",
        "sigterm_hold_press_max_fraction",
        "targets",
    ):
        assert key in out, key
    assert out["quick"] is True and out["false_verdicts_under_cpu_hog"] is None
    assert out["estop_race_tries"] == 6 and out["exits_run"] == 2
    assert out["lockout"]["idle_clients"] == 64
    assert out["hostile_all_in_one"]["control_listed"] is True  # the start read the directory
    assert set(out["hostile_files"]) == set(files.KINDS)
    assert isinstance(out["daemon_peak_rss_bytes_with_hostile_files"], int)
    assert out["watchdog_pings"] >= 1 and out["control_period_ms"] > 0
    assert "[race]" in done.stderr  # progress goes to stderr


@pytest.mark.timeout(90)
def test_wormd_on_a_pty_walks_with_its_profile_and_the_helper_turns_torque_off() -> None:
    # the run --quick skips: wormd on a wormsim --pty terminal (a real port to it: it walks only
    # with the robot's profile, made by the real calibrations), SIGKILLed, then the helper
    record = safety.exit_killed(signal.SIGKILL, wd.KILLED)
    assert record["exit_status"] == -signal.SIGKILL
    assert record["torque_on_before_helper"] == 24  # it walked: what wormd left on
    assert record["helper_exit_status"] == 0 and record["torque_on"] is False
    assert record["servos_not_off"] == 0
