"""bench/bus.py's figures from synthetic measurements, and the wire time it divides by."""

from __future__ import annotations

from typing import Any

import pytest

from bench import bus
from controller.bus.bus import BusConfig


def figures(**overrides: Any) -> dict[str, float | int]:
    measured: dict[str, Any] = {
        "cpu_s": 4.0,
        "sim_cpu_s": 3.0,
        "wall_s": 5.0,
        "cycles": 2000,
        "wire_s": 0.08,
        "servos": 24,
        "failed_reads": 0,
        "walked_mm": 321.0,
        "baud": 115200,
    } | overrides
    return bus.summarise(**measured)


def test_cpu_against_wire_per_cycle() -> None:
    out = figures()
    assert out["cpu_s_per_cycle"] == pytest.approx(0.002)  # 4 s over 2000 cycles
    assert out["sim_cpu_s_per_cycle"] == pytest.approx(0.0015)
    assert out["bus_cpu_s_per_cycle"] == pytest.approx(0.0005)  # the rest
    assert out["ratio"] == pytest.approx(0.025)  # 2 ms of CPU per 80 ms of line: within 0.05
    assert out["bus_ratio"] == pytest.approx(0.00625)
    assert out["wall_s_per_cycle"] == pytest.approx(0.0025)
    assert out["wire_s_per_cycle"] == 0.08
    assert (out["cycles"], out["servos"], out["failed_reads"], out["baud"]) == (2000, 24, 0, 115200)
    assert out["walked_mm"] == 321.0


def test_a_slow_bus_misses_the_target() -> None:
    out = figures(cpu_s=10.0, sim_cpu_s=1.0)  # 5 ms a cycle, 4.5 of them outside the simulator
    assert out["ratio"] == pytest.approx(0.0625)
    assert out["ratio"] > 0.05
    assert out["bus_ratio"] == pytest.approx(0.05625)


def test_failed_reads_are_reported() -> None:
    assert figures(failed_reads=7)["failed_reads"] == 7


def test_impossible_measurements_are_refused() -> None:
    with pytest.raises(ValueError, match="cycles"):
        figures(cycles=0)
    with pytest.raises(ValueError, match="not part of"):
        figures(sim_cpu_s=5.0)  # more than the whole process spent


def test_the_wire_time_is_the_bytes_on_the_line() -> None:
    # The docstring's sum: 24 reads of 8 + 26 bytes and one 80-byte goal packet, 10 bits a byte
    # at 115200 baud, and 24 return delays of 100 us.
    plan = bus.cycle_plan()
    expected = ((8 + 26) * 24 + 80) * 10 / 115200 + 24 * 100e-6
    assert plan.wire_time_s(BusConfig(baud=115200)) == pytest.approx(expected, rel=1e-12)
    assert len(plan.servo_ids) == 24
