"""The line self-check at start, against simulated lines unlike the config: an echoing adapter,
servos at another baud rate, servos without power, a period without headroom."""

from __future__ import annotations

import asyncio
import itertools
import os
from collections.abc import Iterator
from typing import Any

import pytest

from controller.bus.bus import Bus
from controller.bus.transport import SerialOptions, SerialTransport
from controller.daemon.config import Config, config_from_mapping, control_period_s
from controller.daemon.linecheck import LineCheck, LineCheckError, apply, check_line
from sim.faults import Fault, FaultKind
from sim.protocol_sim import register_robot, unregister
from sim.robot import SimRobot
from sim.world import World
from wormcore.params import RobotParams

_names = itertools.count()


def _config(**bus: Any) -> Config:
    loop = bus.pop("loop", {})
    return config_from_mapping(
        {"robot": {"segments": 3}, "bus": {"port": "sim://x", **bus}, "loop": loop}
    )


@pytest.fixture
def line() -> Iterator[Any]:
    names: list[str] = []

    def make(config: Config, robot: SimRobot) -> Bus:
        name = f"linecheck-{os.getpid()}-{next(_names)}"
        names.append(name)
        register_robot(name, robot)
        transport = SerialTransport.open(f"sim://{name}", SerialOptions(baud=config.bus.baud))
        return Bus(transport, config.bus.bus_config())

    yield make
    for name in names:
        unregister(name)


def _check(bus: Bus, config: Config) -> LineCheck:
    async def go() -> LineCheck:
        try:
            return await check_line(bus, config)
        finally:
            bus.close()

    return asyncio.run(go())


def _robot(**kwargs: Any) -> SimRobot:
    return SimRobot(RobotParams(n_segments=3), wire_time=True, **kwargs)


def test_a_healthy_line_answers_and_measures_its_cycle(line):
    config = _config()
    check = _check(line(config, _robot()), config)
    assert check.answered == list(range(1, 13)) and check.silent == []
    assert check.echo_found is False and not check.echo_mismatch
    assert check.diagnosis is None
    assert check.cycle_s is not None and check.transaction_s is not None
    # the measured cycle is at least its wire time (a faster one would be a fake)
    assert check.cycle_s >= 0.95 * check.wire_cycle_s
    applied = apply(check, config)
    assert control_period_s(applied) >= control_period_s(config)
    assert check.period_s == control_period_s(applied)


def test_an_echoing_adapter_is_found_whatever_bus_echo_says(line):
    config = _config(echo=False)
    bus = line(config, _robot(world=World(echo=True)))
    check = _check(bus, config)
    assert check.echo_found is True and check.echo_mismatch
    assert check.answered == list(range(1, 13))  # not "no power": the ACKs follow the echo
    assert bus.config.echo is True
    assert apply(check, config).bus.echo is True


def test_echo_configured_on_an_adapter_that_does_not_echo(line):
    config = _config(echo=True)
    bus = line(config, _robot(world=World(echo=False)))
    check = _check(bus, config)
    assert check.echo_found is False and check.echo_mismatch
    assert bus.config.echo is False
    assert check.answered == list(range(1, 13))


def test_servos_at_another_baud_rate_are_a_wrong_baud(line):
    config = _config(baud=115200)
    check = _check(line(config, _robot(world=World(servo_baud=460800))), config)
    assert check.answered == []
    assert check.other_baud == 460800
    assert check.diagnosis is not None
    assert "answer at 460800 baud" in check.diagnosis and "bus.baud: 460800" in check.diagnosis


def test_servos_without_power_behind_an_echoing_adapter(line):
    config = _config(echo=True)
    check = _check(line(config, _robot(world=World(echo=True, powered=False))), config)
    assert check.answered == [] and check.other_baud is None
    assert check.echo_found is True
    assert check.diagnosis is not None and "the adapter works" in check.diagnosis
    assert "power" in check.diagnosis


def test_nothing_at_all_comes_back(line):
    config = _config()
    robot = _robot()
    for sid in range(1, 13):
        robot.inject(Fault(kind=FaultKind.DEAD, servo=sid))
    check = _check(line(config, robot), config)
    assert check.answered == [] and check.echo_found is None
    assert check.diagnosis is not None and "nothing comes back" in check.diagnosis


def test_an_explicit_period_without_headroom_is_refused(line):
    """The wire time allows 0.04 s (the config loads); the adapter's 2 ms per reply does not."""
    config = _config(loop={"period_s": 0.04, "period_margin": 0.1})
    check = _check(line(config, _robot(world=World(reply_latency_s=0.002))), config)
    assert check.cycle_s is not None and check.cycle_s > check.wire_cycle_s + 12 * 0.0015
    with pytest.raises(LineCheckError, match=r"loop.period_s: 0.04 s leaves no headroom"):
        apply(check, config)


def test_reply_latency_lengthens_the_computed_period(line):
    config = _config()
    check = _check(line(config, _robot(world=World(reply_latency_s=0.002))), config)
    assert check.cycle_s is not None
    assert control_period_s(apply(check, config)) >= 1.1 * (check.wire_cycle_s + 12 * 0.0015)


def test_an_explicit_period_with_headroom_is_kept(line):
    config = _config(loop={"period_s": 0.5})
    check = _check(line(config, _robot()), config)
    assert control_period_s(apply(check, config)) == 0.5


def test_two_servos_on_one_id_are_garbled_not_silent(line):
    config = _config()
    ids = ((1, 2, 3, 4), (5, 6, 7, 7), (9, 10, 11, 12))  # servo 8 answers to 7 too; 8 is missing
    check = _check(line(config, _robot(world=World(servo_ids=ids))), config)
    assert check.garbled == [7]
    assert check.silent == [8]
    assert 7 not in check.answered and len(check.answered) == 10
    assert check.as_dict()["garbled"] == [7] and check.diagnosis is None


def test_a_line_of_garbled_answers_says_so(line):
    config = _config()
    ids = ((1, 1, 1, 1), (2, 2, 2, 2), (3, 3, 3, 3))  # every configured ID but 1-3 missing
    check = _check(line(config, _robot(world=World(servo_ids=ids))), config)
    assert check.answered == [] and check.garbled == [1, 2, 3]
    assert check.silent == list(range(4, 13))
    assert check.diagnosis is not None
    assert check.diagnosis.startswith("servos 1, 2, 3 answer garbled, the others not at all")
    assert "wormctl scan" in check.diagnosis
