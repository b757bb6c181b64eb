"""The reference gaits every learned gait is compared with, as state cycles of a ``GaitMDP``.

* the regressive wave over the k working segments (``wormcore.gaits.regressive_wave(k)``: a pair of
  adjacent gripping segments travelling from head to tail), and
* the paper's two-motion gait over the k working segments (``wormcore.gaits.two_motion_gait(k)``:
  the rearmost and foremost working segments alternate 100/80 deg in opposition, the ones
  between 100/0 together).

With failed segments the gaits are laid onto the working ones in order (rearmost working segment
first); the failed ones stay limp at their rest angle, as everywhere in the MDP. Both are scored
by the evaluator every gait goes through, ``GaitMDP.cycle_speed``: steady-state mm per step and
mm per second of repeating the cycle (EXPERIMENTS.md, "Reference figures", has their speeds).
"""

from __future__ import annotations

from dataclasses import dataclass

from learning.mdp import GaitMDP
from wormcore.gaits import Gait, regressive_wave, two_motion_gait


@dataclass(frozen=True)
class Baseline:
    """A reference gait as a cycle of states of one MDP, with its speed in both units."""

    name: str
    gait: Gait  # the steps over the working segments only (k angles each)
    cycle: tuple[int, ...]
    mm_per_step: float
    mm_per_s: float


def evaluate_gait(mdp: GaitMDP, gait: Gait, name: str | None = None) -> Baseline:
    """Score ``gait`` (k working-segment angles, or all n, per step) on ``mdp``."""
    cycle = mdp.gait_states(gait)
    per_step, per_s = mdp.cycle_speed(cycle)
    return Baseline(name or gait.name, gait, tuple(cycle), per_step, per_s)


def two_motion(mdp: GaitMDP) -> Baseline:
    """The paper's two-motion gait over the working segments of ``mdp``."""
    return evaluate_gait(mdp, two_motion_gait(mdp.k), "two-motion")


def regressive(mdp: GaitMDP) -> Baseline:
    """The regressive wave over the working segments of ``mdp``."""
    return evaluate_gait(mdp, regressive_wave(mdp.k), "regressive-wave")


def baselines(mdp: GaitMDP) -> list[Baseline]:
    """Both reference gaits on ``mdp``: two-motion first, then the regressive wave."""
    return [two_motion(mdp), regressive(mdp)]
