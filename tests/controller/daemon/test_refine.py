"""Online refinement (controller.daemon.refine) against worlds the model is wrong or right about.

The "robot" here is the kinematic model of another course: each step the refiner asks for is
scored by that world's exact transition (the measured distance and time), so the tests see what
the refiner does with evidence, without the bus.
"""

from __future__ import annotations

import functools
import itertools
from typing import Any

import numpy as np
import pytest

from controller.daemon.config import RefineConfig, config_from_mapping
from controller.daemon.refine import Refiner
from learning.learners import train
from learning.mdp import GaitMDP
from learning.optimum import optimum
from learning.runs import TrainConfig
from wormcore.errors import ConfigError
from wormcore.gaits import Gait, regressive_wave, two_motion_gait
from wormcore.params import Course, RobotParams

pytestmark = pytest.mark.timeout(120)

WORKING = (0, 1, 2)


@functools.cache
def model_policy() -> tuple[dict[str, np.ndarray], tuple[int, ...]]:
    """Tables and greedy gait learned in the nominal model (250 mm), three working segments."""
    mdp = GaitMDP(RobotParams(), WORKING)
    config = TrainConfig(
        algorithm="actor-critic-factored",
        trials=3000,
        steps=40,
        alpha=0.4,
        gamma=0.7,
        parallel_episodes=64,
    )
    result = train(mdp, config)
    return result.arrays, tuple(result.greedy_cycle)


@functools.cache
def world(width_mm: float) -> GaitMDP:
    return GaitMDP(RobotParams(course=Course(wall_width_mm=width_mm)), WORKING)


def gait_of(mdp: GaitMDP, cycle) -> Gait:
    return Gait("learned-012", tuple(mdp.describe_state(s) for s in cycle))


def walk(refiner: Refiner, truth: GaitMDP, steps: int) -> tuple[float, list[dict[str, Any]]]:
    """Walk ``steps`` steps in ``truth``; (mean mm/s over the walk, the switches)."""
    previous = None
    distance_mm = time_s = 0.0
    switches = []
    for _ in range(steps):
        state = truth.state_of_angles(refiner.next_step())
        if previous is None:
            moved, took = 0.0, 0.2
        else:
            outcome = truth.outcome(previous, state)
            moved, took = outcome.displacement_mm, outcome.duration_s
        distance_mm += moved
        time_s += took
        switch = refiner.measured(moved, took)
        if switch is not None:
            switches.append(switch | {"cycle": list(refiner.cycle)})
        previous = state
    return distance_mm / time_s, switches


def test_a_wrong_model_is_corrected_by_measured_steps():
    arrays, cycle = model_policy()
    narrow = world(230.0)
    start_speed = narrow.cycle_speed(list(cycle))[1]
    model = GaitMDP(RobotParams(), WORKING)
    refiner = Refiner(RobotParams(), WORKING, gait_of(model, cycle), arrays, RefineConfig())
    _mean, switches = walk(refiner, narrow, 1500)
    assert switches, "the refiner never found a faster gait in the narrower pipe"
    speeds = [start_speed] + [narrow.cycle_speed(s["cycle"])[1] for s in switches]
    # every switch was to a gait that is really faster there (measured, not modelled)
    assert all(b > a for a, b in itertools.pairwise(speeds)), speeds
    assert speeds[-1] > 1.25 * start_speed
    assert refiner.gait.name == "refined-012"
    assert refiner.as_dict()["switches"] == len(switches)


def test_a_right_model_keeps_its_optimal_gait():
    model = GaitMDP(RobotParams(), WORKING)
    best = optimum(model, "mm_per_s")
    arrays, _ = model_policy()
    refiner = Refiner(
        RobotParams(),
        WORKING,
        gait_of(model, best.cycle),
        arrays,
        RefineConfig(),
        seed=3,
        references=(two_motion_gait(3), regressive_wave(3)),
    )
    _mean, switches = walk(refiner, model, 800)
    assert switches == []
    assert refiner.excursions > 10  # it did explore; nothing it found was faster
    assert refiner.trials >= 2  # the two reference gaits were tried (and measured slower)
    assert refiner.last_trial is not None and not refiner.last_trial["kept"]
    assert refiner.walking_mm_per_s() == pytest.approx(best.mm_per_s, rel=1e-6)


def test_without_exploring_only_the_critic_learns():
    arrays, cycle = model_policy()
    model = GaitMDP(RobotParams(), WORKING)
    refiner = Refiner(
        RobotParams(),
        WORKING,
        gait_of(model, cycle),
        arrays,
        RefineConfig(explore_steps=0),
    )
    before = {name: table.copy() for name, table in refiner.tables.items()}
    _mean, switches = walk(refiner, world(230.0), 200)
    assert switches == [] and refiner.excursions == 0 and refiner.trials == 0
    assert refiner.updates == 199  # every step but the first (its start state is unknown)
    assert not np.array_equal(before["value"], refiner.tables["value"])
    np.testing.assert_array_equal(before["mean"], refiner.tables["mean"])


def test_bad_tables_and_gaits_are_refused():
    arrays, cycle = model_policy()
    model = GaitMDP(RobotParams(), WORKING)
    with pytest.raises(ValueError, match="expected tables of shapes"):
        Refiner(
            RobotParams(),
            WORKING,
            gait_of(model, cycle),
            {"mean": arrays["mean"][:10], "value": arrays["value"]},
            RefineConfig(),
        )
    off_levels = Gait("odd", ((33.0,) * 6, (0.0,) * 6))
    with pytest.raises(ValueError, match="not one of the levels"):
        Refiner(RobotParams(), WORKING, off_levels, arrays, RefineConfig())
    with pytest.raises(ConfigError, match=r"refine\.trial_steps"):
        config_from_mapping({"refine": {"trial_steps": 1}})
