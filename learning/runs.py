"""What a training run takes and what it gives back, shared by every learner.

A learner is a function ``(mdp, config, progress) -> TrainResult``. ``progress`` (optional) is
called with the number of trials finished so far, for a progress bar. Every learner is
reproducible bit for bit from ``config.seed``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

ALGORITHMS = ("actor-critic", "actor-critic-factored", "q-learning")
OBJECTIVES = ("mm_per_step", "mm_per_s")
#: A step's reward is its progress divided by this (keeps the tables' values near 1).
DEFAULT_REWARD_SCALE_MM = 10.0

Progress = Callable[[int], None]

#: For the mm-per-second objective, the learners raise rho (the speed the reward is measured
#: against) from their greedy gait every this many trials.
RHO_EVERY_TRIALS = 100


def recommended_parallel_episodes(working_segments: int) -> int:
    """The lockstep width (episodes run side by side) that suits ``working_segments``.

    Up to four working segments the tables are small and 8 episodes side by side learn as well as
    the paper's sequential trials (``bench/learning.py``); from five on, one step of a learner
    costs mostly numpy call overhead, so a wide lockstep (1024) is what makes the paper's
    six-segment budget finish in under a minute instead of many.
    """
    if working_segments < 1:
        raise ValueError(f"working_segments must be at least 1, got {working_segments}")
    return 8 if working_segments <= 4 else 1024


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (the paper's names: alpha, gamma)."""

    algorithm: str = "actor-critic"
    trials: int = 3000
    steps: int = 40
    alpha: float = 0.6
    gamma: float = 0.9
    seed: int = 0
    objective: str = "mm_per_step"
    sigma_init: float | None = None  # None: the learner's default (wide: near-uniform actions)
    sigma_min: float | None = None  # None: the learner's default
    temperature: float = 1.0  # Boltzmann selection (Q-learning)
    reward_scale_mm: float = DEFAULT_REWARD_SCALE_MM  # reward = progress / reward_scale_mm
    parallel_episodes: int = 1  # episodes run in lockstep (1 = the paper's sequential trials)

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(
                f"unknown algorithm {self.algorithm!r}: expected one of {', '.join(ALGORITHMS)}"
            )
        if self.objective not in OBJECTIVES:
            raise ValueError(
                f"unknown objective {self.objective!r}: expected one of {', '.join(OBJECTIVES)}"
            )
        if self.trials < 1 or self.steps < 1:
            raise ValueError(
                f"trials and steps must be at least 1, got {self.trials}, {self.steps}"
            )
        if not 0.0 < self.alpha <= 1.0:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if self.temperature <= 0.0 or self.reward_scale_mm <= 0.0:
            raise ValueError("temperature and reward_scale_mm must be positive")
        if self.parallel_episodes < 1:
            raise ValueError(f"parallel_episodes must be at least 1, got {self.parallel_episodes}")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainResult:
    """A trained policy, its learning curve and its greedy gait."""

    config: TrainConfig
    arrays: dict[str, npt.NDArray[Any]]  # the learner's tables, e.g. {"mean": ..., "sigma": ...}
    trial_rewards: npt.NDArray[np.float64]  # summed reward of each trial (Figures 7 and 8)
    greedy_cycle: list[int]  # the greedy gait, a cycle of states
    greedy_path: list[int]  # the greedy episode from the start state, `steps` states long
    wall_s: float
    table_bytes: int
    extra: dict[str, Any] = field(default_factory=dict)
