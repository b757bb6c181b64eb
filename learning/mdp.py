"""The gait MDP of the paper, over the segments that still work.

State and action are the same kind of thing: the angle levels of the k working segments (the
paper's {0, 20, 40, 60, 80, 100} deg), so there are L^k of each (L = 6 levels). Taking action a in
state s commands the segments to the levels a; the next state is a. The transition is
deterministic on a uniform course, and its outcome comes from the kinematic model
(``wormcore.batch``): the tail's displacement (mm, positive toward the target) and the time the
servos need (s).

Failed segments are passive bodies: limp at their resting angle, never pressing, with their
length and their rolling drag. They are not part of the state.

Indexing: working segment j (0 = the rearmost working one) is base-L digit j of the state, so
``state = sum_j level_j * L**j``. Level l is ``levels_deg[l]``.

Outcomes are cached: densely (every pair, computed in one batch) when L^k x L^k is small, as for
k <= 4, otherwise in a sparse table filled on demand, a batch of misses at a time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from wormcore.batch import transition_batch
from wormcore.gaits import Gait
from wormcore.params import PAPER_LEVELS_DEG, RobotParams

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

#: Largest state-action table computed densely (6^4 x 6^4 = 1.68 million pairs).
DENSE_PAIRS_LIMIT = 1 << 21


@dataclass(frozen=True)
class Outcome:
    """Result of one transition."""

    displacement_mm: float
    duration_s: float


class GaitMDP:
    """The deterministic gait MDP for one robot, course and set of working segments."""

    def __init__(
        self,
        params: RobotParams | None = None,
        working: Sequence[int] | None = None,
        levels_deg: Sequence[float] = PAPER_LEVELS_DEG,
        rest_deg: float = 0.0,
        workers: int = 1,
        dense: bool | None = None,
    ) -> None:
        """``dense``: compute every transition up front (None: when there are at most
        DENSE_PAIRS_LIMIT); False makes a learner compute only the ones it visits, which is
        quicker for a short run on four segments (the table alone takes ~8 s there)."""
        self.params = params or RobotParams()
        n = self.params.n_segments
        self.working: tuple[int, ...] = tuple(range(n)) if working is None else tuple(working)
        if not self.working:
            raise ValueError("at least one segment must work")
        if len(set(self.working)) != len(self.working) or any(not 0 <= i < n for i in self.working):
            raise ValueError(
                f"working segments must be distinct indices 0..{n - 1}, got {list(self.working)}"
            )
        self.working = tuple(sorted(self.working))
        self.levels_deg: tuple[float, ...] = tuple(float(x) for x in levels_deg)
        if len(self.levels_deg) < 2:
            raise ValueError("need at least two angle levels")
        self.rest_deg = float(rest_deg)
        self.workers = workers
        self.k = len(self.working)
        self.n_levels = len(self.levels_deg)
        self.n_states = self.n_levels**self.k
        self.n_actions = self.n_states
        self.limp = np.ones(n, dtype=np.bool_)
        self.limp[list(self.working)] = False
        self._powers = self.n_levels ** np.arange(self.k, dtype=np.int64)
        self._level_array = np.array(self.levels_deg)
        fits = self.n_states * self.n_states <= DENSE_PAIRS_LIMIT
        if dense and not fits:
            raise ValueError(
                f"{self.k} working segments make {self.n_states}^2 pairs: too many for dense tables"
            )
        self._dense = fits if dense is None else dense
        self._disp: FloatArray | None = None
        self._dur: FloatArray | None = None
        self._sparse: dict[int, tuple[float, float]] = {}
        self.computed_transitions = 0  # how many the kinematic model has been asked for

    @property
    def is_dense(self) -> bool:
        """Whether the outcomes come from tables computed in full."""
        return self._dense

    # ------------------------------------------------------------------------------- indexing

    @property
    def working_mask(self) -> tuple[bool, ...]:
        return tuple(not x for x in self.limp.tolist())

    def levels_of(self, state: int) -> tuple[int, ...]:
        """The level index of each working segment (rearmost first) in ``state``."""
        if not 0 <= state < self.n_states:
            raise ValueError(f"state {state} outside 0..{self.n_states - 1}")
        return tuple(int(d) for d in self.levels_array(np.array([state]))[0])

    def state_of(self, levels: Sequence[int]) -> int:
        if len(levels) != self.k or any(not 0 <= x < self.n_levels for x in levels):
            raise ValueError(
                f"expected {self.k} level indices in 0..{self.n_levels - 1}, got {list(levels)}"
            )
        return int(np.dot(np.asarray(levels, dtype=np.int64), self._powers))

    def levels_array(self, states: npt.ArrayLike) -> IntArray:
        """(B, k) level indices of a batch of states."""
        s = np.asarray(states, dtype=np.int64)
        digits: IntArray = (s[:, None] // self._powers[None, :]) % self.n_levels
        return digits

    def angles_deg(self, states: npt.ArrayLike) -> FloatArray:
        """(B, n) segment angles of a batch of states, failed segments at their rest angle."""
        s = np.asarray(states, dtype=np.int64)
        angles = np.full((s.shape[0], self.params.n_segments), self.rest_deg)
        angles[:, list(self.working)] = self._level_array[self.levels_array(s)]
        return angles

    def state_of_angles(self, angles_deg: Sequence[float]) -> int:
        """The state whose working segments are at ``angles_deg`` (full n-vector, on levels)."""
        if len(angles_deg) != self.params.n_segments:
            raise ValueError(f"expected {self.params.n_segments} angles, got {len(angles_deg)}")
        levels = []
        for i in self.working:
            matches = [li for li, x in enumerate(self.levels_deg) if abs(x - angles_deg[i]) < 1e-6]
            if not matches:
                raise ValueError(
                    f"segment {i} angle {angles_deg[i]} is not one of the levels {self.levels_deg}"
                )
            levels.append(matches[0])
        return self.state_of(levels)

    # ------------------------------------------------------------------------------- outcomes

    def outcomes(
        self, states: npt.ArrayLike, actions: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Displacement (mm) and duration (s) of each transition ``states[i] -> actions[i]``."""
        s = np.asarray(states, dtype=np.int64).ravel()
        a = np.asarray(actions, dtype=np.int64).ravel()
        if s.shape != a.shape:
            raise ValueError("states and actions must have the same length")
        if self._dense:
            disp, dur = self.tables()
            return disp[s, a], dur[s, a]
        keys = s * self.n_states + a
        out_d = np.empty(len(keys))
        out_t = np.empty(len(keys))
        missing: dict[int, list[int]] = {}
        cache = self._sparse
        for i, key in enumerate(keys.tolist()):
            hit = cache.get(key)
            if hit is None:
                missing.setdefault(key, []).append(i)
            else:
                out_d[i], out_t[i] = hit
        if missing:
            miss_keys = np.fromiter(missing, dtype=np.int64, count=len(missing))
            disp, dur = self._compute(miss_keys // self.n_states, miss_keys % self.n_states)
            for key, d, t in zip(miss_keys.tolist(), disp.tolist(), dur.tolist(), strict=True):
                cache[key] = (d, t)
                for i in missing[key]:
                    out_d[i], out_t[i] = d, t
        return out_d, out_t

    def outcome(self, state: int, action: int) -> Outcome:
        d, t = self.outcomes([state], [action])
        return Outcome(float(d[0]), float(t[0]))

    def tables(self) -> tuple[FloatArray, FloatArray]:
        """Dense (states x actions) displacement and duration tables (small k only)."""
        if not self._dense:
            raise ValueError(
                f"{self.k} working segments make {self.n_states}^2 pairs: too many for a dense "
                "table; use outcomes() on the pairs needed"
            )
        if self._disp is None or self._dur is None:
            s, a = np.divmod(
                np.arange(self.n_states * self.n_states, dtype=np.int64), self.n_states
            )
            disp, dur = self._compute(s, a)
            self._disp = disp.reshape(self.n_states, self.n_states)
            self._dur = dur.reshape(self.n_states, self.n_states)
        return self._disp, self._dur

    def _compute(self, states: IntArray, actions: IntArray) -> tuple[FloatArray, FloatArray]:
        self.computed_transitions += len(states)
        disp, dur = transition_batch(
            self.angles_deg(states),
            self.angles_deg(actions),
            self.params,
            limp=self.limp,
            workers=self.workers,
        )
        return disp, dur

    # ------------------------------------------------------------------------------- gaits

    def gait_states(self, gait: Gait) -> list[int]:
        """A gait's steps as states. The gait gives either every segment's angle (n values,
        failed segments ignored) or only the working segments' (k values)."""
        states = []
        for step in gait.steps:
            angles = step
            if len(step) == self.k and self.k != self.params.n_segments:
                full = [self.rest_deg] * self.params.n_segments
                for j, i in enumerate(self.working):
                    full[i] = step[j]
                angles = tuple(full)
            states.append(self.state_of_angles(angles))
        return states

    def cycle_speed(self, cycle: Sequence[int]) -> tuple[float, float]:
        """(mm per step, mm per second) of repeating the states ``cycle`` forever."""
        if not cycle:
            raise ValueError("an empty cycle has no speed")
        s = np.asarray(cycle, dtype=np.int64)
        disp, dur = self.outcomes(s, np.roll(s, -1))
        total_s = float(dur.sum())
        per_s = float(disp.sum()) / total_s if total_s > 0 else 0.0
        return float(disp.mean()), per_s

    def describe_state(self, state: int) -> tuple[float, ...]:
        """The full n-vector of angles of ``state``."""
        return tuple(float(x) for x in self.angles_deg([state])[0])
