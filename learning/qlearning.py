"""Tabular Q-learning with Boltzmann selection: the paper's baseline, and its memory wall.

``train_q(mdp, config, progress)`` returns a ``learning.runs.TrainResult``. The table is
``n_states x n_actions`` float64 (6^k x 6^k for k working segments: for six segments
2,176,782,336 entries). ``check_memory_budget`` computes the bytes before anything is allocated
and raises ``MemoryBudgetError``, naming the bytes needed, when they exceed the budget
(``DEFAULT_MEMORY_BUDGET_BYTES``, 1 GiB, unless told otherwise). The paper's settings are
``PAPER_ALPHA`` and ``PAPER_GAMMA``.

One step from state s (an episode starts in the all-contracted state 0):

* choose action a with probability proportional to ``exp(Q(s, a) / T)`` (``config.temperature``);
* the next state is a, the reward ``r = displacement_mm / config.reward_scale_mm`` (objective
  ``mm_per_step``), or for ``mm_per_s`` the Actor-Critic's parametric form
  ``(displacement_mm - rho duration_s) / reward_scale_mm``, with rho the best mm/s of any greedy
  cycle read off the table so far (every ``RHO_EVERY_TRIALS`` trials; 0 at first);
* TD error ``delta = r + gamma max_a' Q(a, a') - Q(s, a)``, except that an action equal to the
  current state (it repeats the previous action: the robot stands still) gets ``delta = -1``, the
  paper's penalty; then ``Q(s, a) += alpha delta``. The last step of an episode bootstraps too:
  the episode length is a time limit, not an end of the task.

The summed reward of each trial (Figure 7) is the sum of r (with the rho of that trial), without
the penalty. With ``config.parallel_episodes`` = B > 1, B episodes run in lockstep: each step
draws the B actions from the same table, then writes the B updates (where two episodes update
the same pair, the later episode's update is kept). Every run is reproducible bit for bit from
``config.seed``. docs/learning.md says how the steps are made cheap.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from learning.mdp import GaitMDP
from learning.policy import START_STATE, greedy_gait
from learning.runs import RHO_EVERY_TRIALS, Progress, TrainConfig, TrainResult
from wormcore.errors import WormdError

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: The paper's Q-learning hyper-parameters for three segments.
PAPER_ALPHA = 0.7
PAPER_GAMMA = 0.4
#: Default memory budget of the Q-table: 1 GiB.
DEFAULT_MEMORY_BUDGET_BYTES = 1 << 30
#: The TD error given to an action that repeats the previous one (the paper's penalty).
REPEAT_TD_ERROR = -1.0
#: Bytes of one Q-table entry (float64).
ENTRY_BYTES = 8
#: Episodes whose Gumbel noise is drawn in one batch (sequential runs).
_NOISE_BLOCK_EPISODES = 64


class MemoryBudgetError(WormdError, MemoryError):
    """A table that would not fit in the memory budget: nothing was allocated."""


def format_bytes(n_bytes: int) -> str:
    """``17,414,258,688 bytes (17.4 GB, 16.2 GiB)``: exact, decimal and binary units."""
    if n_bytes >= 10**9:
        decimal, binary = f"{n_bytes / 1e9:.1f} GB", f"{n_bytes / 2**30:.1f} GiB"
    elif n_bytes >= 10**6:
        decimal, binary = f"{n_bytes / 1e6:.1f} MB", f"{n_bytes / 2**20:.1f} MiB"
    else:
        decimal, binary = f"{n_bytes / 1e3:.1f} kB", f"{n_bytes / 2**10:.1f} KiB"
    return f"{n_bytes:,} bytes ({decimal}, {binary})"


def q_table_bytes(mdp: GaitMDP) -> int:
    """Bytes of the Q-table of ``mdp``: n_states x n_actions float64 entries."""
    return int(mdp.n_states) * int(mdp.n_actions) * ENTRY_BYTES


def check_memory_budget(
    mdp: GaitMDP, memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES
) -> int:
    """The Q-table's bytes; raises ``MemoryBudgetError`` if they exceed the budget."""
    if memory_budget_bytes < 0:
        raise ValueError(f"the memory budget must be >= 0 bytes, got {memory_budget_bytes}")
    needed = q_table_bytes(mdp)
    if needed > memory_budget_bytes:
        entries = needed // ENTRY_BYTES
        raise MemoryBudgetError(
            f"Q-learning over {mdp.k} working segments needs a {mdp.n_states:,} x "
            f"{mdp.n_actions:,} Q-table: {entries:,} entries x {ENTRY_BYTES} bytes = "
            f"{format_bytes(needed)}, over the memory budget of "
            f"{format_bytes(memory_budget_bytes)}; use actor-critic (memory: states x 2) or "
            "raise the budget"
        )
    return needed


def train_q(
    mdp: GaitMDP,
    config: TrainConfig,
    progress: Progress | None = None,
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET_BYTES,
) -> TrainResult:
    """Train a Q-table on ``mdp`` (see the module docstring); refuses over the memory budget."""
    table_bytes = check_memory_budget(mdp, memory_budget_bytes)
    started = time.perf_counter()
    rewards = _Rewards(mdp, config)
    q = np.zeros((mdp.n_states, mdp.n_actions))
    rng = np.random.default_rng(config.seed)
    if config.parallel_episodes == 1:
        trial_rewards = _run_sequential(q, rewards, config, rng, progress)
    else:
        trial_rewards = _run_lockstep(q, rewards, config, rng, progress)
    path, cycle = greedy_gait("q-learning", {"q": q}, mdp, config.steps)
    extra: dict[str, Any] = {
        "memory_budget_bytes": memory_budget_bytes,
        "temperature": config.temperature,
    }
    if rewards.per_second:
        extra["rho_mm_per_s"] = rewards.rho
    return TrainResult(
        config=config,
        arrays={"q": q},
        trial_rewards=trial_rewards,
        greedy_cycle=cycle,
        greedy_path=path,
        wall_s=time.perf_counter() - started,
        table_bytes=table_bytes,
        extra=extra,
    )


class _Rewards:
    """The reward of each transition: a dense table for small k, else ``mdp.outcomes``."""

    def __init__(self, mdp: GaitMDP, config: TrainConfig) -> None:
        self.mdp = mdp
        self.scale_mm = config.reward_scale_mm
        self.per_second = config.objective == "mm_per_s"
        self.rho = 0.0  # mm/s (mm_per_s only): the rate the reward is measured against
        self._disp: FloatArray | None = None
        self._dur: FloatArray | None = None
        self.table: FloatArray | None = None
        try:
            self._disp, self._dur = mdp.tables()
        except ValueError:  # too many pairs for a dense table
            return
        self.table = self._reward(self._disp, self._dur)

    def _reward(self, disp: FloatArray, dur: FloatArray) -> FloatArray:
        if self.per_second and self.rho:
            disp = disp - self.rho * dur
        return disp / self.scale_mm

    def batch(self, states: IntArray, actions: IntArray) -> FloatArray:
        """Rewards of the transitions ``states[i] -> actions[i]``."""
        if self.table is not None:
            return self.table[states, actions]
        disp, dur = self.mdp.outcomes(states, actions)
        return self._reward(disp, dur)

    def raise_rate(self, q: FloatArray) -> bool:
        """mm_per_s: set rho to the greedy cycle's mm/s if that is higher. True if it changed."""
        # A walk of n_states + 1 steps surely contains its cycle (``follow`` reads the cycle off
        # the walk it records, so a shorter walk can cut it short).
        _path, cycle = greedy_gait("q-learning", {"q": q}, self.mdp, self.mdp.n_states + 1)
        if len(cycle) < 2:
            return False
        rate = self.mdp.cycle_speed(cycle)[1]
        if rate <= self.rho:
            return False
        self.rho = rate
        if self._disp is not None and self._dur is not None:
            self.table = self._reward(self._disp, self._dur)
        return True


def _scaled_gumbel(
    rng: np.random.Generator, shape: tuple[int, ...], temperature: float
) -> FloatArray:
    """Standard Gumbel noise times ``temperature``, as ``-log(E)`` with E ~ Exp(1) (exactly
    Gumbel-distributed, and three times faster to draw than ``rng.gumbel``)."""
    noise = rng.standard_exponential(size=shape)
    np.log(noise, out=noise)
    noise *= -temperature
    return noise


def _run_sequential(
    q: FloatArray,
    rewards: _Rewards,
    config: TrainConfig,
    rng: np.random.Generator,
    progress: Progress | None,
) -> FloatArray:
    """The paper's trials, one after the other. Returns the summed reward of each trial."""
    n_actions = q.shape[1]
    alpha, gamma, temperature = config.alpha, config.gamma, config.temperature
    table = rewards.table
    row_max = q.max(axis=1).tolist()  # kept equal to q.max(axis=1) as q changes
    trial_rewards = np.empty(config.trials)
    trial = 0
    while trial < config.trials:
        block = min(_NOISE_BLOCK_EPISODES, config.trials - trial)
        noise = _scaled_gumbel(rng, (block, config.steps, n_actions), temperature)
        for episode_noise in noise:
            state = START_STATE
            total = 0.0
            for step_noise in episode_noise:
                row = q[state]
                scores = np.add(step_noise, row, out=step_noise)  # noise used once: in place
                action = int(scores.argmax())
                if table is not None:
                    reward = table.item(state, action)
                else:
                    reward = float(rewards.batch(np.array([state]), np.array([action]))[0])
                total += reward
                old = row.item(action)
                if action == state:
                    new = old + alpha * REPEAT_TD_ERROR
                else:
                    new = old + alpha * (reward + gamma * row_max[action] - old)
                row[action] = new
                best = row_max[state]
                if new > best:
                    row_max[state] = new
                elif old == best and new < best:
                    row_max[state] = float(row.max())
                state = action
            trial_rewards[trial] = total
            trial += 1
            if rewards.per_second and trial % RHO_EVERY_TRIALS == 0 and rewards.raise_rate(q):
                table = rewards.table
            if progress is not None:
                progress(trial)
    return trial_rewards


def _run_lockstep(
    q: FloatArray,
    rewards: _Rewards,
    config: TrainConfig,
    rng: np.random.Generator,
    progress: Progress | None,
) -> FloatArray:
    """``config.parallel_episodes`` episodes at a time, vectorised over the episodes."""
    n_actions = q.shape[1]
    alpha, gamma, temperature = config.alpha, config.gamma, config.temperature
    trial_rewards = np.empty(config.trials)
    trial = 0
    while trial < config.trials:
        batch = min(config.parallel_episodes, config.trials - trial)
        states = np.full(batch, START_STATE, dtype=np.int64)
        totals = np.zeros(batch)
        for _ in range(config.steps):
            scores = _scaled_gumbel(rng, (batch, n_actions), temperature)
            scores += q[states]
            actions = scores.argmax(axis=1).astype(np.int64)
            reward = rewards.batch(states, actions)
            totals += reward
            old = q[states, actions]
            delta = np.where(
                actions == states,
                REPEAT_TD_ERROR,
                reward + gamma * q[actions].max(axis=1) - old,
            )
            q[states, actions] = old + alpha * delta
            states = actions
        trial_rewards[trial : trial + batch] = totals
        if rewards.per_second and (trial + batch) // RHO_EVERY_TRIALS > trial // RHO_EVERY_TRIALS:
            rewards.raise_rate(q)
        trial += batch
        if progress is not None:
            progress(trial)
    return trial_rewards
