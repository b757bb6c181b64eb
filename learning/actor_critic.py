"""Tabular Actor-Critic with a normal-distribution policy per state: the paper's low-memory learner.

``train_actor_critic(mdp, config, progress, settings, initial) -> TrainResult`` learns a gait on
a ``learning.mdp.GaitMDP``: one-step Actor-Critic (Sutton and Barto ch. 13.5) with a Gaussian
policy (ch. 13.7), Kimura and Kobayashi's normal-distribution form that the paper builds on.

* Critic: a table V(s), TD error ``delta = r + gamma V(s') - V(s)``. The paper's repeat penalty:
  an action equal to the current state (standing still) gets ``delta = -1``.
* Actor, two forms (``config.algorithm``, ``FORMS``): ``"actor-critic"``, the paper's, one mean
  and one deviation per state over the joint action index (memory "states x 2" plus the critic);
  ``"actor-critic-factored"``, a mean and a deviation per working segment per state over its level
  index (memory "states x 2 x k" plus the critic). Means and deviations move by the standard
  Gaussian policy-gradient updates driven by delta; the deviation is clipped under a schedule
  that falls from ``sigma_init`` to ``sigma_min`` by ``SCHEDULE_END`` of the trials.
* A sample becomes an action index by rounding, with the axis ends handled as ``BOUNDARIES``
  says (``BOUNDARY``: reflect for the joint form, wrap for the factored form).
* Before a state acts it may copy the actor of a much better neighbouring state (one segment one
  level away; ``imitate_margin``, ``IMITATE_MAX_SPACING_DEG``): a departure from the paper.
* Rewards: ``mm_per_step`` pays the tail's displacement / ``config.reward_scale_mm``;
  ``mm_per_s`` pays ``(displacement - rho * duration) / reward_scale_mm`` with rho the best mm/s
  of a greedy cycle so far (Dinkelbach), updated every ``RHO_EVERY_TRIALS`` trials.
* ``config.parallel_episodes`` = P episodes run in lockstep on the same tables; a state shared by
  several in one step gets the mean of their updates. P = 1 is the paper's sequential form.
  ``config.trials`` episodes of ``config.steps`` steps in all, from the all-contracted state 0.

``ActorCriticSettings`` holds the learner's numbers (``from_config`` derives them from the
config). ``initial`` (a warm start, ``learning.warm``) gives the starting ``mean`` and ``value``
tables. Outcomes come from the MDP's dense tables (k <= 4) or an ``OutcomeCache``; the tables
are float64 unless that exceeds ``TABLE_BUDGET_BYTES``, then compact (float32 means and values,
float16 deviations). The greedy gait is read off the means by ``learning.policy``. Every run is
reproducible bit for bit from ``config.seed``.

docs/learning.md explains the updates and why each device is there; EXPERIMENTS.md has the
figures.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from learning.mdp import GaitMDP
from learning.policy import START_STATE, greedy_gait
from learning.runs import RHO_EVERY_TRIALS, Progress, TrainConfig, TrainResult
from wormcore.batch import transition_batch

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
AnyArray = npt.NDArray[Any]

#: The two actor forms, as ``config.algorithm`` names them.
FORMS = ("actor-critic", "actor-critic-factored")
#: How a sample beyond the ends of the action axis becomes an index (see the module docstring).
BOUNDARIES = ("wrap", "reflect", "clip")
#: Storage of the tables: float64, compact (float32 mean/value, float16 sigma), or by budget.
STORAGES = ("float64", "compact", "auto")

#: The actor's mean step as a fraction of ``config.alpha`` (the critic's step).
ACTOR_STEP_RATIO = 0.3
#: The actor's deviation step as a fraction of ``config.alpha``.
SIGMA_STEP_RATIO = 0.01
#: The TD error the paper sets when an action repeats the previous one (here: a = s).
REPEAT_PENALTY = -1.0
#: Default smallest deviation, in index units.
DEFAULT_SIGMA_MIN = 0.3
#: Fraction of the trials by which the deviation ceiling has come down to sigma_min.
SCHEDULE_END = 0.3
#: Default value margins (reward units) for copying a neighbour's actor, per form.
IMITATE_MARGIN = {"actor-critic": 1.5, "actor-critic-factored": 3.0}
#: Neighbour copying is on by default only when adjacent levels are at most this far apart.
IMITATE_MAX_SPACING_DEG = 25.0
#: Default boundary mapping per form.
BOUNDARY = {"actor-critic": "reflect", "actor-critic-factored": "wrap"}
#: Above this many bytes of float64 tables, ``storage="auto"`` stores them compactly.
TABLE_BUDGET_BYTES = 2_000_000


@dataclass(frozen=True)
class ActorCriticSettings:
    """The learner's numbers; ``from_config`` derives them from a ``TrainConfig``."""

    critic_step: float
    actor_step: float
    sigma_step: float
    sigma_init: float
    sigma_min: float
    schedule_end: float = SCHEDULE_END
    imitate_margin: float = 0.0
    boundary: str = "wrap"
    storage: str = "auto"
    max_actor_step: float = 1.0
    repeat_penalty: float = REPEAT_PENALTY
    rho_every_trials: int = RHO_EVERY_TRIALS

    @classmethod
    def from_config(
        cls, config: TrainConfig, mdp: GaitMDP, **overrides: Any
    ) -> ActorCriticSettings:
        """Settings for ``config`` on ``mdp``; keyword arguments replace single fields."""
        _check_form(config.algorithm)
        span = float(axis_size(config.algorithm, mdp) - 1)
        values: dict[str, Any] = {
            "critic_step": config.alpha,
            "actor_step": config.alpha * ACTOR_STEP_RATIO,
            "sigma_step": config.alpha * SIGMA_STEP_RATIO,
            "sigma_init": span / 2.0 if config.sigma_init is None else float(config.sigma_init),
            "sigma_min": DEFAULT_SIGMA_MIN if config.sigma_min is None else float(config.sigma_min),
            "imitate_margin": IMITATE_MARGIN[config.algorithm]
            if level_spacing_deg(mdp) <= IMITATE_MAX_SPACING_DEG
            else 0.0,
            "boundary": BOUNDARY[config.algorithm],
        }
        unknown = set(overrides) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown actor-critic settings: {', '.join(sorted(unknown))}")
        values.update(overrides)
        settings = cls(**values)
        settings.validate()
        return settings

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first setting that is out of range."""
        for name in ("critic_step", "actor_step", "sigma_step", "max_actor_step"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {value}")
        if not (math.isfinite(self.sigma_min) and self.sigma_min > 0.0):
            raise ValueError(f"sigma_min must be a positive number, got {self.sigma_min}")
        if not (math.isfinite(self.sigma_init) and self.sigma_init >= self.sigma_min):
            raise ValueError(
                f"sigma_init must be a number >= sigma_min ({self.sigma_min}), got "
                f"{self.sigma_init}"
            )
        if not 0.0 < self.schedule_end <= 1.0:
            raise ValueError(f"schedule_end must be in (0, 1], got {self.schedule_end}")
        if not (math.isfinite(self.imitate_margin) and self.imitate_margin >= 0.0):
            raise ValueError(f"imitate_margin must be >= 0, got {self.imitate_margin}")
        if self.boundary not in BOUNDARIES:
            raise ValueError(
                f"unknown boundary {self.boundary!r}: expected one of {', '.join(BOUNDARIES)}"
            )
        if self.storage not in STORAGES:
            raise ValueError(
                f"unknown storage {self.storage!r}: expected one of {', '.join(STORAGES)}"
            )
        if self.rho_every_trials < 1:
            raise ValueError(f"rho_every_trials must be at least 1, got {self.rho_every_trials}")

    def sigma_ceiling(self, trial: int, trials: int) -> float:
        """The deviation ceiling at the start of ``trial`` (0-based) of ``trials``."""
        fraction = trial / (trials * self.schedule_end)
        if fraction >= 1.0:
            return self.sigma_min
        return float(self.sigma_init * (self.sigma_min / self.sigma_init) ** fraction)


def _check_form(algorithm: str) -> None:
    if algorithm not in FORMS:
        raise ValueError(
            f"algorithm {algorithm!r} is not an actor-critic form: expected one of "
            f"{', '.join(FORMS)}"
        )


def level_spacing_deg(mdp: GaitMDP) -> float:
    """The largest gap between adjacent angle levels of ``mdp``."""
    levels = np.sort(np.asarray(mdp.levels_deg))
    return float(np.max(np.diff(levels)))


def axis_size(algorithm: str, mdp: GaitMDP) -> int:
    """Number of indices on the policy's action axis: joint actions, or levels of one segment."""
    _check_form(algorithm)
    return mdp.n_actions if algorithm == "actor-critic" else mdp.n_levels


def table_dtypes(algorithm: str, mdp: GaitMDP, storage: str = "auto") -> dict[str, np.dtype[Any]]:
    """The dtypes of the ``mean``, ``sigma`` and ``value`` tables for ``storage``."""
    if storage not in STORAGES:
        raise ValueError(f"unknown storage {storage!r}: expected one of {', '.join(STORAGES)}")
    wide = {name: np.dtype(np.float64) for name in ("mean", "sigma", "value")}
    if storage == "auto":
        storage = (
            "compact"
            if table_bytes(algorithm, mdp, "float64") > TABLE_BUDGET_BYTES
            else ("float64")
        )
    if storage == "float64":
        return wide
    return {
        "mean": np.dtype(np.float32),
        "sigma": np.dtype(np.float16),
        "value": np.dtype(np.float32),
    }


def table_bytes(algorithm: str, mdp: GaitMDP, storage: str = "float64") -> int:
    """Bytes of the actor and critic tables.

    States x (2 + 1) values for the paper's form, states x (2k + 1) for the factored one, at the
    item sizes of ``storage``.
    """
    _check_form(algorithm)
    n_states = int(mdp.n_states)
    if storage == "float64":
        return (2 + 1 if algorithm == "actor-critic" else 2 * mdp.k + 1) * n_states * 8
    dtypes = table_dtypes(algorithm, mdp, storage)
    per_segment = 1 if algorithm == "actor-critic" else mdp.k
    per_state = per_segment * (dtypes["mean"].itemsize + dtypes["sigma"].itemsize)
    return (per_state + dtypes["value"].itemsize) * n_states


def sample_to_index(x: FloatArray, n: int, boundary: str = "wrap") -> IntArray:
    """Round real samples to indices 0..n-1, mapping samples beyond the ends by ``boundary``.

    ``"wrap"``: round, then modulo n; ``"reflect"``: fold ``x + 0.5`` with period 2n onto [0, n)
    (a reflecting wall half an index beyond each end), then floor; ``"clip"``: round, then clip.
    """
    if boundary == "wrap":
        wrapped: IntArray = np.mod(np.rint(x).astype(np.int64), n)
        return wrapped
    if boundary == "reflect":
        y = np.mod(x + 0.5, 2.0 * n)
        y = np.where(y >= n, 2.0 * n - y, y)
        reflected: IntArray = np.minimum(y.astype(np.int64), n - 1)
        return reflected
    if boundary == "clip":
        clipped: IntArray = np.clip(np.rint(x), 0, n - 1).astype(np.int64)
        return clipped
    raise ValueError(f"unknown boundary {boundary!r}: expected one of {', '.join(BOUNDARIES)}")


# ------------------------------------------------------------------------------ outcome lookup

_EMPTY = -1
_HASH_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: 2^64 / golden ratio
#: Probe chains this short are finished in plain Python (cheaper than more numpy calls).
_SCALAR_TAIL = 8


class OutcomeCache:
    """Displacement (mm) and duration (s) of transitions, each computed once by the kinematics.

    For an MDP with dense tables (k <= 4) this is a plain index into ``mdp.tables()``. Otherwise
    it is an open-addressing hash table with linear probing in three numpy arrays, keyed by
    ``state * n_states + action``, with vectorised lookups and inserts, so a lockstep step of
    hundreds of episodes costs a few numpy calls, not a Python loop; it doubles when half full.
    ``requested`` counts the transitions asked for and ``computed`` those the kinematic model had
    to compute (each distinct one once).
    """

    def __init__(self, mdp: GaitMDP, capacity_log2: int = 16) -> None:
        self.mdp = mdp
        self.requested = 0
        self.computed = 0
        self.dense = mdp.is_dense
        self._disp_table: FloatArray | None = None
        self._dur_table: FloatArray | None = None
        self._bits = capacity_log2
        self._keys: IntArray = np.full(1 << capacity_log2, _EMPTY, dtype=np.int64)
        self._disp: FloatArray = np.zeros(1 << capacity_log2)
        self._dur: FloatArray = np.zeros(1 << capacity_log2)
        self.size = 0

    @property
    def hit_rate(self) -> float | None:
        """Fraction of the requested transitions served without the kinematic model (sparse
        cache only; None for dense tables, which are computed in full up front)."""
        if self.dense or self.requested == 0:
            return None
        return 1.0 - self.computed / self.requested

    @property
    def nbytes(self) -> int:
        """Memory of the hash table's arrays (0 when the MDP's dense tables serve)."""
        if self.dense:
            return 0
        return int(self._keys.nbytes + self._disp.nbytes + self._dur.nbytes)

    def outcomes(self, states: IntArray, actions: IntArray) -> tuple[FloatArray, FloatArray]:
        """Displacement (mm) and duration (s) of each transition ``states[i] -> actions[i]``."""
        self.requested += len(states)
        if self.dense:
            if self._disp_table is None or self._dur_table is None:
                self._disp_table, self._dur_table = self.mdp.tables()
            return self._disp_table[states, actions], self._dur_table[states, actions]
        keys = states * self.mdp.n_states + actions
        slots, found = self._find(keys)
        disp = self._disp[slots]
        dur = self._dur[slots]
        if not found.all():
            missing = np.flatnonzero(~found)
            new_keys, inverse = np.unique(keys[missing], return_inverse=True)
            new_states, new_actions = np.divmod(new_keys, self.mdp.n_states)
            new_disp, new_dur = transition_batch(
                self.mdp.angles_deg(new_states),
                self.mdp.angles_deg(new_actions),
                self.mdp.params,
                limp=self.mdp.limp,
                workers=self.mdp.workers,
            )
            self.computed += len(new_keys)
            self._insert(new_keys, new_disp, new_dur)
            disp[missing] = new_disp[inverse]
            dur[missing] = new_dur[inverse]
        return disp, dur

    def _home_slots(self, keys: IntArray) -> IntArray:
        hashed = keys.astype(np.uint64) * _HASH_MULTIPLIER
        slots: IntArray = (hashed >> np.uint64(64 - self._bits)).astype(np.int64)
        return slots

    def _find(self, keys: IntArray) -> tuple[IntArray, BoolArray]:
        """(slot, found) of each key: its slot if present, else the empty slot ending its probe."""
        mask = (1 << self._bits) - 1
        slots = self._home_slots(keys)
        found = np.zeros(len(keys), dtype=np.bool_)
        pending = np.arange(len(keys))
        while pending.size > _SCALAR_TAIL:
            stored = self._keys[slots[pending]]
            hit = stored == keys[pending]
            found[pending[hit]] = True
            pending = pending[~hit & (stored != _EMPTY)]
            slots[pending] = (slots[pending] + 1) & mask
        table = self._keys
        for i in pending.tolist():
            key = int(keys[i])
            slot = int(slots[i])
            while True:
                stored_key = int(table[slot])
                if stored_key == key:
                    found[i] = True
                    break
                if stored_key == _EMPTY:
                    break
                slot = (slot + 1) & mask
            slots[i] = slot
        return slots, found

    def _insert(self, keys: IntArray, disp: FloatArray, dur: FloatArray) -> None:
        """Insert distinct keys that are not in the table yet."""
        if 2 * (self.size + len(keys)) > len(self._keys):
            self._grow(self.size + len(keys))
        mask = (1 << self._bits) - 1
        slots = self._home_slots(keys)
        pending = np.arange(len(keys))
        while pending.size:
            free = np.flatnonzero(self._keys[slots[pending]] == _EMPTY)
            claim = pending[free]
            self._keys[slots[claim]] = keys[claim]  # two keys on one slot: the last one gets it
            claimed = self._keys[slots[claim]] == keys[claim]
            won = claim[claimed]
            self._disp[slots[won]] = disp[won]
            self._dur[slots[won]] = dur[won]
            settled = np.zeros(len(pending), dtype=np.bool_)
            settled[free[claimed]] = True
            pending = pending[~settled]
            slots[pending] = (slots[pending] + 1) & mask
        self.size += len(keys)

    def _grow(self, needed: int) -> None:
        bits = self._bits
        while (1 << bits) < 2 * needed:
            bits += 1
        used = self._keys != _EMPTY
        keys, disp, dur = self._keys[used], self._disp[used], self._dur[used]
        self._bits = bits
        self._keys = np.full(1 << bits, _EMPTY, dtype=np.int64)
        self._disp = np.zeros(1 << bits)
        self._dur = np.zeros(1 << bits)
        self.size = 0
        self._insert(keys, disp, dur)


# ------------------------------------------------------------------------------ the updates


def td_errors(
    states: IntArray,
    actions: IntArray,
    rewards: FloatArray,
    value: AnyArray,
    gamma: float,
    repeat_penalty: float = REPEAT_PENALTY,
) -> FloatArray:
    """TD errors ``r + gamma V(a) - V(s)`` of a batch of steps, ``repeat_penalty`` where a = s."""
    delta: FloatArray = rewards + gamma * value[actions].astype(np.float64) - value[states]
    delta[actions == states] = repeat_penalty
    return delta


def apply_update(
    states: IntArray,
    x: FloatArray,
    delta: FloatArray,
    tables: dict[str, AnyArray],
    settings: ActorCriticSettings,
    sigma_ceiling: float,
    mean_max: float,
) -> IntArray:
    """Apply one lockstep step's critic and actor updates to ``tables`` in place.

    ``states`` (P,) are where the episodes acted, ``x`` their samples ((P,) for the joint form,
    (P, k) for the factored one) and ``delta`` (P,) the TD errors. ``tables`` holds ``mean`` and
    ``sigma`` ((S,) or (S, k)) and ``value`` (S,). A state that appears more than once gets the
    mean of its episodes' updates. Returns the distinct states updated, sorted.
    """
    mean, sigma, value = tables["mean"], tables["sigma"], tables["value"]
    count = len(states)
    width = 1 if x.ndim == 1 else x.shape[1]
    samples = x.reshape(count, width)
    mu = mean[states].reshape(count, width).astype(np.float64)
    sg = sigma[states].reshape(count, width).astype(np.float64)
    limit = settings.max_actor_step
    mean_rate = np.clip(settings.actor_step * delta, -limit, limit)[:, None]
    sigma_rate = np.clip(settings.sigma_step * delta, -limit, limit)[:, None]
    offset = samples - mu
    # One row per episode, [delta, d_mean..., d_sigma...], averaged over the rows of each state.
    rows = np.empty((count, 1 + 2 * width))
    rows[:, 0] = delta
    rows[:, 1 : 1 + width] = mean_rate * offset
    rows[:, 1 + width :] = sigma_rate * (offset * offset - sg * sg) / sg
    order = np.argsort(states, kind="stable")
    ordered = states[order]
    starts = np.flatnonzero(np.concatenate(([True], ordered[1:] != ordered[:-1])))
    unique = ordered[starts]
    sizes = np.diff(np.append(starts, count))
    change = np.add.reduceat(rows[order], starts, axis=0) / sizes[:, None]

    value[unique] += settings.critic_step * change[:, 0]
    shape = mean[unique].shape
    new_mean = mean[unique].reshape(-1, width) + change[:, 1 : 1 + width]
    mean[unique] = np.clip(new_mean, 0.0, mean_max).reshape(shape)
    new_sigma = sigma[unique].reshape(-1, width) + change[:, 1 + width :]
    sigma[unique] = np.clip(new_sigma, settings.sigma_min, sigma_ceiling).reshape(shape)
    return unique


def neighbour_states(states: IntArray, mdp: GaitMDP) -> IntArray:
    """(B, 2k) states one level away in one working segment (-1 beyond an end level).

    Column 2j is segment j one level lower, column 2j + 1 one level higher.
    """
    levels = mdp.levels_array(states)
    columns = []
    for j in range(mdp.k):
        stride = mdp.n_levels**j
        for step in (-1, 1):
            inside = (levels[:, j] + step >= 0) & (levels[:, j] + step < mdp.n_levels)
            columns.append(np.where(inside, states + step * stride, -1))
    neighbours: IntArray = np.stack(columns, axis=1)
    return neighbours


def imitate_neighbours(
    algorithm: str, states: IntArray, tables: dict[str, AnyArray], mdp: GaitMDP, margin: float
) -> int:
    """Give each of ``states`` the actor (mean and sigma) of its best neighbour, if that one's V
    beats its own by more than ``margin`` and the neighbour's greedy action is not the state
    itself (copied, that would stand still). See the module docstring. Returns the copies made.
    """
    here = np.unique(states)
    neighbours = neighbour_states(here, mdp)
    value = tables["value"]
    neighbour_value = np.where(neighbours >= 0, value[np.maximum(neighbours, 0)], -np.inf)
    best = np.argmax(neighbour_value, axis=1)  # ties: the first column, deterministically
    rows = np.arange(len(here))
    better = neighbour_value[rows, best] > value[here] + margin
    if not better.any():
        return 0
    target = here[better]
    source = neighbours[rows, best][better]
    moves = greedy_of(algorithm, tables["mean"][source], mdp) != target
    target, source = target[moves], source[moves]
    for name in ("mean", "sigma"):
        tables[name][target] = tables[name][source]
    return len(target)


def greedy_of(algorithm: str, means: AnyArray, mdp: GaitMDP) -> IntArray:
    """The greedy actions of actor means (rows of the ``mean`` table), as ``learning.policy``."""
    if algorithm == "actor-critic":
        joint: IntArray = np.clip(np.rint(means), 0, mdp.n_actions - 1).astype(np.int64)
        return joint
    levels = np.clip(np.rint(means), 0, mdp.n_levels - 1).astype(np.int64)
    factored: IntArray = levels @ (mdp.n_levels ** np.arange(mdp.k, dtype=np.int64))
    return factored


# ------------------------------------------------------------------------------ training


def train_actor_critic(
    mdp: GaitMDP,
    config: TrainConfig,
    progress: Progress | None = None,
    settings: ActorCriticSettings | None = None,
    initial: Mapping[str, AnyArray] | None = None,
) -> TrainResult:
    """Train the paper's (or the factored) Actor-Critic on ``mdp`` as ``config`` says.

    ``settings`` overrides what ``ActorCriticSettings.from_config(config, mdp)`` would choose.
    ``initial`` (a warm start, ``learning.warm``) gives the starting ``mean`` and ``value``
    tables instead of random means and zero values; the deviations start at ``sigma_init``.
    """
    _check_form(config.algorithm)
    if settings is None:
        settings = ActorCriticSettings.from_config(config, mdp)
    else:
        settings.validate()
    started = time.perf_counter()
    factored = config.algorithm == "actor-critic-factored"
    n_axis = axis_size(config.algorithm, mdp)
    mean_max = float(n_axis - 1)
    rng = np.random.default_rng(config.seed)
    dtypes = table_dtypes(config.algorithm, mdp, settings.storage)
    shape: tuple[int, ...] = (mdp.n_states, mdp.k) if factored else (mdp.n_states,)
    tables: dict[str, AnyArray] = {
        "mean": rng.uniform(0.0, mean_max, size=shape).astype(dtypes["mean"]),
        "sigma": np.full(shape, settings.sigma_init, dtype=dtypes["sigma"]),
        "value": np.zeros(mdp.n_states, dtype=dtypes["value"]),
    }
    if initial is not None:
        for name, wanted in (("mean", shape), ("value", (mdp.n_states,))):
            given = np.asarray(initial[name])
            if given.shape != wanted:
                raise ValueError(f"initial {name} table has shape {given.shape}, expected {wanted}")
            tables[name][...] = np.clip(given, 0.0, mean_max) if name == "mean" else given
    mean, sigma, value = tables["mean"], tables["sigma"], tables["value"]
    powers = mdp.n_levels ** np.arange(mdp.k, dtype=np.int64)
    cache = OutcomeCache(mdp)

    per_s = config.objective == "mm_per_s"
    rho = 0.0  # mm/s of the best greedy cycle so far (mm/s objective only)
    rho_history: list[list[float]] = []
    next_rho_trial = settings.rho_every_trials
    copies = 0

    trial_rewards = np.zeros(config.trials)
    done = 0
    while done < config.trials:
        width = min(config.parallel_episodes, config.trials - done)
        ceiling = settings.sigma_ceiling(done, config.trials)
        np.minimum(sigma, ceiling, out=sigma)
        states = np.full(width, START_STATE, dtype=np.int64)
        totals = np.zeros(width)
        for _ in range(config.steps):
            if settings.imitate_margin > 0.0:
                copies += imitate_neighbours(
                    config.algorithm, states, tables, mdp, settings.imitate_margin
                )
            if factored:
                noise = rng.standard_normal((width, mdp.k))
                x = mean[states] + sigma[states].astype(np.float64) * noise
                actions = sample_to_index(x, n_axis, settings.boundary) @ powers
            else:
                x = mean[states] + sigma[states].astype(np.float64) * rng.standard_normal(width)
                actions = sample_to_index(x, n_axis, settings.boundary)
            disp, dur = cache.outcomes(states, actions)
            rewards = ((disp - rho * dur) if per_s else disp) / config.reward_scale_mm
            totals += rewards
            delta = td_errors(
                states, actions, rewards, value, config.gamma, settings.repeat_penalty
            )
            apply_update(states, x, delta, tables, settings, ceiling, mean_max)
            states = actions
        trial_rewards[done : done + width] = totals
        done += width
        if per_s and (done >= next_rho_trial or done == config.trials):
            next_rho_trial = done + settings.rho_every_trials
            cycle_rate = greedy_rate(config.algorithm, tables, mdp)
            if cycle_rate > rho:
                rho = cycle_rate
                rho_history.append([done, rho])
        if progress is not None:
            progress(done)

    path, cycle = greedy_gait(config.algorithm, tables, mdp, config.steps)
    wall_s = time.perf_counter() - started
    extra: dict[str, Any] = {
        "settings": asdict(settings),
        "dtypes": {name: str(array.dtype) for name, array in tables.items()},
        "transitions": cache.requested,
        "computed_transitions": cache.computed if not cache.dense else None,
        "cache": "dense" if cache.dense else "hash",
        "cache_hit_rate": cache.hit_rate,
        "cache_entries": cache.size,
        "cache_bytes": cache.nbytes,
        "neighbour_copies": copies,
    }
    if per_s:
        extra["rho_mm_per_s"] = rho
        extra["rho_history"] = rho_history
    return TrainResult(
        config=config,
        arrays=tables,
        trial_rewards=trial_rewards,
        greedy_cycle=cycle,
        greedy_path=path,
        wall_s=wall_s,
        table_bytes=int(sum(array.nbytes for array in tables.values())),
        extra=extra,
    )


def greedy_rate(algorithm: str, tables: dict[str, AnyArray], mdp: GaitMDP) -> float:
    """mm/s of the current greedy cycle (0 if it stands still or goes backward)."""
    _path, cycle = greedy_gait(algorithm, tables, mdp, 1)
    if len(cycle) < 2:
        return 0.0
    return max(0.0, mdp.cycle_speed(cycle)[1])
