"""Reference gaits as MDP cycles: the paper's figures, and never faster than the optimum."""

from __future__ import annotations

import pytest

from learning.baselines import baselines, evaluate_gait, regressive, two_motion
from learning.mdp import GaitMDP
from learning.optimum import optimum
from wormcore.gaits import Gait, two_motion_gait
from wormcore.params import RobotParams

#: Four segments over every level but 20 deg: 625 x 625 outcomes (~5 s of kinematics, against
#: ~20 s for the full 1296 x 1296 table). The levels hold both baselines and both exact optima
#: of the full four-segment MDP (EXPERIMENTS.md: 20.15 mm/step, 239.7 mm/s), so the optimum over
#: them is the full one.
FOUR_LEVELS_DEG = (0.0, 40.0, 60.0, 80.0, 100.0)


def test_six_segment_figures():
    six = GaitMDP()
    two, wave = baselines(six)
    assert (two.name, wave.name) == ("two-motion", "regressive-wave")
    assert two.mm_per_step == pytest.approx(39.4, abs=0.2)
    assert wave.mm_per_step == pytest.approx(13.3, abs=0.2)
    assert two.mm_per_s == pytest.approx(278.0, rel=0.02)
    assert wave.mm_per_s == pytest.approx(94.0, rel=0.02)
    assert len(two.cycle) == 2 and len(wave.cycle) == 6
    # About the same distance per cycle, in two steps instead of six (the paper's point).
    assert two.mm_per_step * 2 == pytest.approx(wave.mm_per_step * 6, rel=0.05)


def test_the_gaits_are_laid_onto_the_working_segments():
    mdp = GaitMDP(RobotParams(n_segments=6), working=(0, 1, 3, 4, 5))
    two = two_motion(mdp)
    assert two.gait.steps == two_motion_gait(5).steps
    # Segment 2 has failed: it rests at 0 deg; the working ones carry the 5-segment gait.
    assert [mdp.describe_state(s) for s in two.cycle] == [
        (80.0, 100.0, 0.0, 100.0, 100.0, 100.0),
        (100.0, 0.0, 0.0, 0.0, 0.0, 80.0),
    ]
    wave = regressive(mdp)
    assert len(wave.cycle) == 5
    assert [mdp.describe_state(s)[2] for s in wave.cycle] == [0.0] * 5
    assert two.mm_per_step > 0 and wave.mm_per_step > 0


def test_any_gait_is_scored_by_the_mdp_evaluator():
    three = GaitMDP(RobotParams(n_segments=3))
    gait = Gait("custom", ((100.0, 0.0, 80.0), (80.0, 80.0, 100.0)))
    scored = evaluate_gait(three, gait)
    assert scored.name == "custom"
    assert (scored.mm_per_step, scored.mm_per_s) == three.cycle_speed(list(scored.cycle))


def _check_optimum_bounds_baselines(mdp: GaitMDP) -> None:
    per_step = optimum(mdp, "mm_per_step")
    per_s = optimum(mdp, "mm_per_s")
    for baseline in baselines(mdp):
        assert baseline.mm_per_step <= per_step.mm_per_step + 1e-9, baseline.name
        assert baseline.mm_per_s <= per_s.mm_per_s + 1e-9, baseline.name
    assert per_s.mm_per_s >= per_step.mm_per_s - 1e-9


@pytest.mark.parametrize(
    ("n_segments", "working"),
    [(3, None), (4, (0, 1, 3)), (6, (0, 2, 5))],
    ids=["3-of-3", "3-of-4", "3-of-6"],
)
def test_the_optimum_is_never_below_a_baseline_for_three_working(n_segments, working):
    _check_optimum_bounds_baselines(GaitMDP(RobotParams(n_segments=n_segments), working))


def test_the_optimum_is_never_below_a_baseline_for_four_segments():
    mdp = GaitMDP(RobotParams(n_segments=4), levels_deg=FOUR_LEVELS_DEG)
    _check_optimum_bounds_baselines(mdp)
    per_step = optimum(mdp, "mm_per_step")
    per_s = optimum(mdp, "mm_per_s")
    # The full four-segment MDP's exact optima, found over these levels; and strictly better
    # than the two-motion gait (19.70 mm/step, 139.1 mm/s), so not a baseline handed back.
    assert per_step.mm_per_step == pytest.approx(20.147, abs=0.001)
    assert per_s.mm_per_s == pytest.approx(239.74, abs=0.01)
    two, wave = baselines(mdp)
    assert two.mm_per_step == pytest.approx(19.703, abs=0.001)
    assert wave.mm_per_step == pytest.approx(9.996, abs=0.001)
    # The same cycles scored on the MDP over all six levels (outcomes computed as visited, no
    # table): the same speeds, so the smaller graph's edges are the full MDP's.
    full = GaitMDP(RobotParams(n_segments=4), dense=False)
    for found in (per_step, per_s):
        angles = [mdp.describe_state(s) for s in found.cycle]
        again = full.cycle_speed([full.state_of_angles(a) for a in angles])
        assert again == pytest.approx((found.mm_per_step, found.mm_per_s), rel=1e-9)
