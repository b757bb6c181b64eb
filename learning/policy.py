"""Reading a gait off a learned table: the greedy action of every state, and the cycle it walks.

The greedy action of the paper's Actor-Critic is the mean of the state's normal distribution,
rounded to the nearest action index; of the factored form, each working segment's mean rounded to
the nearest level; of Q-learning, the arg-max of the state's row. Following greedy actions from
the all-contracted start (state 0) must end in a cycle, because the next state is the action: that
cycle is the learned gait.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from learning.mdp import GaitMDP

IntArray = npt.NDArray[np.int64]

START_STATE = 0  # every segment at level 0: the paper's all-contracted start


def greedy_actions(algorithm: str, arrays: dict[str, npt.NDArray[Any]], mdp: GaitMDP) -> IntArray:
    """The greedy action of every state, shape (n_states,)."""
    if algorithm == "actor-critic":
        mean = np.asarray(arrays["mean"], dtype=np.float64)
        if mean.shape != (mdp.n_states,):
            raise ValueError(f"actor mean has shape {mean.shape}, expected ({mdp.n_states},)")
        return np.clip(np.rint(mean), 0, mdp.n_actions - 1).astype(np.int64)
    if algorithm == "actor-critic-factored":
        mean = np.asarray(arrays["mean"], dtype=np.float64)
        if mean.shape != (mdp.n_states, mdp.k):
            raise ValueError(
                f"factored actor mean has shape {mean.shape}, expected ({mdp.n_states}, {mdp.k})"
            )
        levels = np.clip(np.rint(mean), 0, mdp.n_levels - 1).astype(np.int64)
        actions: IntArray = levels @ (mdp.n_levels ** np.arange(mdp.k, dtype=np.int64))
        return actions
    if algorithm == "q-learning":
        q = np.asarray(arrays["q"])
        if q.shape != (mdp.n_states, mdp.n_actions):
            raise ValueError(f"Q table has shape {q.shape}, expected {(mdp.n_states,) * 2}")
        best: IntArray = np.argmax(q, axis=1).astype(np.int64)
        return best
    raise ValueError(f"unknown algorithm {algorithm!r}")


def follow(
    next_state: IntArray, steps: int, start: int = START_STATE
) -> tuple[list[int], list[int]]:
    """(path, cycle): the first ``steps`` states visited from ``start``, and the cycle the walk
    ends in (it always ends in one: there are finitely many states)."""
    walk = [start]
    seen = {start: 0}
    state = start
    while True:
        state = int(next_state[state])
        if state in seen:
            cycle = walk[seen[state] :]
            break
        seen[state] = len(walk)
        walk.append(state)
    path = [start]
    state = start
    while len(path) < steps:
        state = int(next_state[state])
        path.append(state)
    return path[:steps], cycle


def greedy_gait(
    algorithm: str, arrays: dict[str, npt.NDArray[Any]], mdp: GaitMDP, steps: int
) -> tuple[list[int], list[int]]:
    """(greedy episode of ``steps`` states from the start, greedy cycle)."""
    return follow(greedy_actions(algorithm, arrays, mdp), steps)
