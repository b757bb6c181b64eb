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


def test_the_fast_line_is_reported_beside_the_base_one() -> None:
    base = figures()
    fast = figures(cpu_s=4.4, wire_s=0.02, baud=460800, walked_mm=99.0)
    out = bus.with_fast_line(base, fast)
    assert out["wire_s_per_cycle_460800"] == 0.02
    assert out["ratio_460800"] == pytest.approx(0.11)  # 2.2 ms of CPU per 20 ms of line
    assert out["bus_ratio_460800"] == pytest.approx(0.035)  # 0.7 ms outside the simulator
    # every other figure is the 115200 run's, under the keys it always had
    assert {k: out[k] for k in base} == base
    assert out["walked_mm"] == 321.0 and out["baud"] == 115200


def test_the_fast_line_must_be_the_fast_one() -> None:
    with pytest.raises(ValueError, match="baud"):
        bus.with_fast_line(figures(), figures(baud=230400, wire_s=0.04))
    with pytest.raises(ValueError, match="less wire time"):
        bus.with_fast_line(figures(), figures(baud=460800))


def test_the_fast_wire_time_is_about_a_quarter() -> None:
    plan = bus.cycle_plan()
    base = plan.wire_time_s(BusConfig(baud=bus.BASE_BAUD))
    fast = plan.wire_time_s(BusConfig(baud=bus.FAST_BAUD))
    bytes_on_line = (8 + 26) * 24 + 80
    assert fast == pytest.approx(bytes_on_line * 10 / 460800 + 24 * 100e-6, rel=1e-12)
    assert 0.25 < fast / base < 0.3  # the return delays do not shrink with the baud rate


def test_the_port_handlers_share_is_reported_beside_the_bus_only_rest() -> None:
    out = figures(port_cpu_s=0.2)  # of the 1 s outside the robot, 0.2 s inside the sim:// port
    assert out["bus_cpu_s_per_cycle"] == pytest.approx(0.0005)  # unchanged: port included
    assert out["port_cpu_s_per_cycle"] == pytest.approx(0.0001)
    assert out["bus_only_cpu_s_per_cycle"] == pytest.approx(0.0004)
    assert out["bus_only_ratio"] == pytest.approx(0.005)
    assert figures()["bus_only_cpu_s_per_cycle"] == figures()["bus_cpu_s_per_cycle"]
    fast = figures(cpu_s=4.4, port_cpu_s=0.3, wire_s=0.02, baud=460800)
    assert bus.with_fast_line(figures(), fast)["bus_only_ratio_460800"] == pytest.approx(0.0275)
    with pytest.raises(ValueError, match="port's CPU time"):
        figures(port_cpu_s=1.5)  # more than the 1 s outside the robot
    with pytest.raises(ValueError, match="port's CPU time"):
        figures(port_cpu_s=-0.1)


def test_the_ports_share_is_a_lower_bound() -> None:
    # 1 s inside the port's calls, 0.6 s of it inside the robot, 1000 calls of 50 us of timing,
    # and 0.1 s off the CPU: at most 0.25 s can have been the port's own CPU time.
    assert bus.port_cpu_s(1.0, 1000, 50e-6, 0.6, 0.1) == pytest.approx(0.25)
    assert bus.port_cpu_s(1.0, 1000, 50e-6, 0.6, -0.01) == pytest.approx(0.35)  # clock jitter
    assert bus.port_cpu_s(0.1, 1000, 50e-6, 0.6, 0.0) == 0.0
