"""Warm starts: the factored Actor-Critic's tables for a new working set, from what is known.

When a segment fails the daemon relearns over the segments left, starting from what it knows:

* ``project_policy``: a policy learned for a larger working set (the one the robot walked with
  before this failure) is projected onto the smaller one. A state of the new set stands for the
  old states that agree with it on the segments that still work, one per level of the newly
  failed segments; its actor means (for the segments that still work) and its critic value are
  taken from the one of them the old critic valued most (ties: the failed segments at their rest
  level).
* ``gait_policy``: a gait without tables (a reference gait, or one kept because it beat the
  learner) becomes a policy: every state heads for the successor of the gait state nearest to
  it (fewest level changes, ties to the earlier gait step, ``nearest_gait_steps``), so from
  anywhere the greedy walk joins the gait's cycle. Critic values start at zero.

Either way the learner then starts with a narrow deviation (``WARM_SIGMA_INIT`` levels instead of
half the axis), so it searches around the known gait instead of re-exploring the whole space.
Choosing among the candidates (and keeping the best) is the daemon's, ``controller.daemon.learn``.
docs/learning.md says why the projection takes the most valued state.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from learning.mdp import GaitMDP

AnyArray = npt.NDArray[Any]
IntArray = npt.NDArray[np.int64]

#: The deviation (level indices) a warm-started learner starts from.
WARM_SIGMA_INIT = 1.0


def _rest_level(mdp: GaitMDP) -> int:
    """Index of the level nearest to the rest angle (where a limp segment sits)."""
    levels = np.asarray(mdp.levels_deg)
    return int(np.argmin(np.abs(levels - mdp.rest_deg)))


def project_policy(
    old: GaitMDP, arrays: Mapping[str, AnyArray], new: GaitMDP
) -> dict[str, AnyArray]:
    """Factored tables (``mean`` (S, k), ``value`` (S,)) for ``new`` from ``old``'s ``arrays``.

    ``new`` must work a subset of ``old``'s segments, with the same levels and robot.
    """
    missing = set(new.working) - set(old.working)
    if missing:
        raise ValueError(
            f"cannot project a policy for segments {list(old.working)} onto "
            f"{list(new.working)}: segments {sorted(missing)} were not in it"
        )
    if tuple(old.levels_deg) != tuple(new.levels_deg) or old.params != new.params:
        raise ValueError("cannot project a policy learned for other levels or another robot")
    mean = np.asarray(arrays["mean"], dtype=np.float64)
    value = np.asarray(arrays["value"], dtype=np.float64)
    if mean.shape != (old.n_states, old.k) or value.shape != (old.n_states,):
        raise ValueError(
            f"expected factored tables of shapes ({old.n_states}, {old.k}) and "
            f"({old.n_states},), got {mean.shape} and {value.shape}"
        )
    states = np.arange(new.n_states, dtype=np.int64)
    new_levels = new.levels_array(states)
    columns = [old.working.index(segment) for segment in new.working]
    failed = [j for j, segment in enumerate(old.working) if segment not in new.working]
    powers = old.n_levels ** np.arange(old.k, dtype=np.int64)
    # the failed segments' level combinations, all at rest first (argmax takes the first best)
    rest = _rest_level(old)
    combos = np.array(
        list(itertools.product(range(old.n_levels), repeat=len(failed))), dtype=np.int64
    ).reshape(old.n_levels ** len(failed), len(failed))
    at_rest = (combos == rest).all(axis=1)
    combos = np.concatenate((combos[at_rest], combos[~at_rest]))
    old_levels = np.empty((new.n_states, len(combos), old.k), dtype=np.int64)
    old_levels[:, :, columns] = new_levels[:, None, :]
    old_levels[:, :, failed] = combos[None, :, :]
    candidates = old_levels @ powers  # (S_new, combinations)
    best = np.argmax(value[candidates], axis=1)
    old_states = candidates[states, best]
    return {
        "mean": mean[old_states][:, columns].copy(),
        "value": value[old_states].copy(),
    }


def nearest_gait_steps(
    mdp: GaitMDP, states: Sequence[int] | IntArray, cycle: Sequence[int]
) -> IntArray:
    """For each of ``states``, the index in the gait ``cycle`` of the gait state nearest to it,
    in level steps summed over the segments (ties: the earlier gait step)."""
    if not len(cycle):
        raise ValueError("an empty gait has no nearest step")
    gait_levels = mdp.levels_array(np.asarray(cycle, dtype=np.int64))  # (C, k)
    levels = mdp.levels_array(np.asarray(states, dtype=np.int64))  # (N, k)
    distance = np.abs(levels[:, None, :] - gait_levels[None, :, :]).sum(axis=2)  # (N, C)
    nearest: IntArray = np.argmin(distance, axis=1).astype(np.int64)
    return nearest


def gait_policy(mdp: GaitMDP, cycle: Sequence[int]) -> dict[str, AnyArray]:
    """Factored tables for ``mdp`` that follow the gait ``cycle`` (states of ``mdp``): from any
    state, to the successor of the gait state nearest to it."""
    if not cycle:
        raise ValueError("an empty gait gives no policy")
    gait = np.asarray(cycle, dtype=np.int64)
    successors = mdp.levels_array(np.roll(gait, -1)).astype(np.float64)
    nearest = nearest_gait_steps(mdp, np.arange(mdp.n_states, dtype=np.int64), cycle)
    return {
        "mean": successors[nearest],
        "value": np.zeros(mdp.n_states),
    }


def follow_cycle(mdp: GaitMDP, mean: AnyArray, cycle: Sequence[int]) -> None:
    """Set the actor means (``mean``, (S, k), in place) of ``cycle``'s states to their successors
    in it, so that the tables walk ``cycle`` once on it (a gait kept over the learned one, or a
    gait switched to while refining)."""
    states = np.asarray(cycle, dtype=np.int64)
    mean[states] = mdp.levels_array(np.roll(states, -1))
