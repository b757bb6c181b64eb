"""One entry point for every learner, and the speed of a learned gait.

``train(mdp, config, progress)`` runs the learner that ``config.algorithm`` names (one of
``learning.runs.ALGORITHMS``):

* ``"actor-critic"`` and ``"actor-critic-factored"``: ``learning.actor_critic``, with the settings
  it derives from the config;
* ``"q-learning"``: ``learning.qlearning.train_q``.

Every learner returns a ``learning.runs.TrainResult``. ``evaluate(mdp, cycle)`` gives a gait's
speed in both units the project uses (mm per step and mm per second).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from learning.actor_critic import FORMS, train_actor_critic
from learning.mdp import GaitMDP
from learning.qlearning import train_q
from learning.runs import ALGORITHMS, Progress, TrainConfig, TrainResult


def train(
    mdp: GaitMDP,
    config: TrainConfig,
    progress: Progress | None = None,
    initial: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train ``config.algorithm`` on ``mdp``; ``progress`` is called with the trials done.

    ``initial``: a warm start for the factored Actor-Critic (``learning.warm``).
    """
    if initial is not None and config.algorithm != "actor-critic-factored":
        raise ValueError(
            f"a warm start is offered for the factored form only, not {config.algorithm}"
        )
    if config.algorithm in FORMS:
        return train_actor_critic(mdp, config, progress, initial=initial)
    if config.algorithm == "q-learning":
        return train_q(mdp, config, progress)
    raise ValueError(  # TrainConfig validates the name; this guards a newer ALGORITHMS tuple
        f"no learner for algorithm {config.algorithm!r} (known: {', '.join(ALGORITHMS)})"
    )


def evaluate(mdp: GaitMDP, cycle: Sequence[int]) -> dict[str, Any]:
    """The speed of repeating the states ``cycle``: mm per step and mm per second.

    Also the cycle's length and its steps as angle vectors (degrees, tail first).
    """
    states = [int(state) for state in cycle]
    per_step, per_s = mdp.cycle_speed(states)
    return {
        "mm_per_step": per_step,
        "mm_per_s": per_s,
        "cycle_length": len(states),
        "cycle_deg": [list(mdp.describe_state(state)) for state in states],
    }
