"""bench/loop.py's figures from synthetic runs: the rate against the wire and against the period.

Each run is what ``run_daemon`` could return (the loop's status counters over a timed walk); the
figures are worked out by hand here.
"""

from __future__ import annotations

from typing import Any

import pytest

from bench import loop

WIRE_S = 0.06  # a cycle's line time
PERIOD_S = 0.066  # the period policy: the wire time x 1.1


def run(
    cycles: int, elapsed_s: float, period_s: float = PERIOD_S, overruns: int = 0, **loop_stats: Any
) -> dict[str, Any]:
    return {
        "elapsed_s": elapsed_s,
        "cycles": cycles,
        "loop": {
            "period_s": period_s,
            "cycle_p50_ms": 3.5,
            "cycle_p99_ms": 5.0,
            "jitter_p99_ms": 0.5,
            "cpu_ms_per_cycle": 3.4,
            "overruns": overruns,
        }
        | loop_stats,
        "watch_events": [199, 200, 198],
        "distance_mm": 1234.5,
        "bus_timeouts": 0,
    }


FAST = run(cycles=1000, elapsed_s=20.0, period_s=0.02)


def summary(wired: dict[str, Any], wire_s: float = WIRE_S) -> dict[str, Any]:
    return loop.summarise(FAST, wired, wire_s, watchers=3, seconds=20.0)


def test_a_loop_at_exactly_the_wire_rate_is_one() -> None:
    # 1000 cycles in 60 s: one every 60 ms, back to back on the line.
    figures = summary(run(cycles=1000, elapsed_s=60.0))
    assert figures["wire_rate_fraction"] == pytest.approx(1.0, rel=1e-12)
    assert figures["wire_period_fraction"] == pytest.approx(1.1, rel=1e-12)  # ahead of its period
    assert figures["wire_achieved_hz"] == pytest.approx(1000 / 60.0)
    assert figures["wire_limited_hz"] == pytest.approx(1 / 0.06)


def test_a_loop_at_half_the_wire_rate_is_one_half() -> None:
    figures = summary(run(cycles=500, elapsed_s=60.0))
    assert figures["wire_rate_fraction"] == pytest.approx(0.5, rel=1e-12)
    assert figures["wire_period_fraction"] == pytest.approx(0.55, rel=1e-12)


def test_a_loop_that_keeps_its_period_reaches_the_cap_and_no_more() -> None:
    # 600 periods of 66 ms in 39.6 s, every one kept.
    figures = summary(run(cycles=600, elapsed_s=39.6))
    assert figures["wire_period_fraction"] == pytest.approx(1.0, rel=1e-12)
    assert figures["wire_rate_fraction"] == pytest.approx(0.06 / 0.066, rel=1e-12)  # 0.909
    assert figures["wire_rate_fraction_cap"] == pytest.approx(0.06 / 0.066, rel=1e-12)
    assert figures["wire_period_s"] == PERIOD_S
    assert figures["wire_cycle_s"] == WIRE_S


def test_overruns_cost_whole_periods() -> None:
    # 600 periods, 60 of them lost to overruns: 540 cycles, 0.9 of the period's rate.
    figures = summary(run(cycles=540, elapsed_s=39.6, overruns=60))
    assert figures["wire_overruns"] == 60
    assert figures["wire_cycles"] == 540
    assert figures["wire_period_fraction"] == pytest.approx(0.9, rel=1e-12)
    assert figures["wire_rate_fraction"] == pytest.approx(0.9 * 0.06 / 0.066, rel=1e-12)
    assert figures["wire_rate_fraction"] < 0.9  # the bench's target is missed


def test_the_fast_run_figures() -> None:
    fast = run(cycles=950, elapsed_s=20.0, period_s=0.02, overruns=7, cycle_p99_ms=6.25)
    figures = loop.summarise(fast, run(cycles=600, elapsed_s=39.6), WIRE_S, 3, 20.0)
    assert figures["achieved_hz"] == pytest.approx(47.5)
    assert figures["cycles"] == 950
    assert figures["overruns"] == 7
    assert figures["period_ms"] == pytest.approx(20.0)
    assert figures["cycle_p99_ms"] == 6.25
    assert figures["watch_events_min"] == 198
    assert figures["watch_events_expected"] == 200  # 10 Hz for 20 s
    assert figures["distance_mm"] == 1234.5
    unwatched = loop.summarise(fast, run(cycles=600, elapsed_s=39.6), WIRE_S, 0, 20.0)
    assert unwatched["watch_events_min"] is None and unwatched["watch_events_expected"] is None


def test_the_printed_keys() -> None:
    figures = summary(run(cycles=600, elapsed_s=39.6))
    assert "wire_fraction" not in figures  # renamed: wire_rate_fraction, the same figure
    assert list(figures) == [
        "cycle_p50_ms",
        "cycle_p99_ms",
        "jitter_p99_ms",
        "cpu_ms_per_cycle",
        "period_ms",
        "overruns",
        "cycles",
        "achieved_hz",
        "watchers",
        "watch_events_min",
        "watch_events_expected",
        "distance_mm",
        "wire_rate_fraction",
        "wire_period_fraction",
        "wire_rate_fraction_cap",
        "wire_cycle_s",
        "wire_period_s",
        "wire_achieved_hz",
        "wire_limited_hz",
        "wire_cycle_p50_ms",
        "wire_cycle_p99_ms",
        "wire_overruns",
        "wire_cycles",
        "wire_distance_mm",
        "wire_bus_timeouts",
        "seconds",
    ]


def test_a_run_that_did_not_last_is_refused() -> None:
    with pytest.raises(ValueError, match="must last"):
        summary(run(cycles=0, elapsed_s=0.0))
    with pytest.raises(ValueError, match="positive"):
        summary(run(cycles=600, elapsed_s=39.6), wire_s=0.0)
