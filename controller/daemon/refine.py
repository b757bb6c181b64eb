"""Online refinement: the Actor-Critic keeps learning from measured steps while the robot walks.

A relearned gait comes from the onboard kinematic model, and the model can be wrong about the
world (a narrower pipe, other friction). After resuming, the daemon therefore keeps the learned
tables (the critic V and the factored actor's means and deviations over the working segments)
and updates them from what the robot measures: every finished step is a transition from the state
the previous step commanded to the one this step commanded, and its reward is the distance the
odometer measured over it (from the measured grips and angles, ``controller.robot.odometry``),
in the learner's units (``reward_scale_mm``). The updates are the learner's own one-step
Actor-Critic updates (``learning.actor_critic.td_errors`` and ``apply_update``): one numpy call
per finished step, run in the control loop between cycles.

Walking the gait alone teaches the critic but not the actor (the gait's steps are the actor's
means, so they carry no policy gradient). So every ``explore_every_steps`` gait steps the robot
takes ``explore_steps`` exploring steps, sampled from the actor's normal distributions with a
deviation of ``sigma_levels`` levels; a sample that did better than the critic expected pulls the
actor's mean toward itself. After each excursion the greedy cycle of the tables, followed from
where the robot is, is the candidate gait. When it differs from the walking gait (and was not
tried before), the robot walks it for whole laps, at least ``trial_steps`` steps, and compares
its measured speed (mm/s) with the walking gait's: only a candidate faster by ``switch_margin``
becomes the walking gait; otherwise the robot goes back to its gait. So the gait changes only on
measured evidence, and a wrong model costs at most the excursions and one trial.

A gait's measured speed is taken per transition, not over a run of steps: each transition keeps
its last ``EDGE_MEMORY`` measurements, and a cycle's speed is the sum of its transitions' mean
distances over the sum of their mean durations (defined once each was measured). A window of
consecutive steps would weigh a cycle's transitions unevenly whenever it does not hold whole laps
or an excursion broke into it.

Nothing here touches the bus or the clock: the relearn supervisor
(:class:`~controller.daemon.relearn.RelearnSupervisor`) asks :meth:`Refiner.next_step` for the
targets of the next step and reports each finished step (mm, s) with :meth:`Refiner.measured`.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.daemon.config import REFINE_SIGMA_MIN_LEVELS, RefineConfig
from controller.daemon.learn import DEFAULT_ALPHA, DEFAULT_GAMMA
from learning.actor_critic import (
    ACTOR_STEP_RATIO,
    SIGMA_STEP_RATIO,
    ActorCriticSettings,
    apply_update,
    td_errors,
)
from learning.mdp import GaitMDP
from learning.policy import follow
from learning.runs import DEFAULT_REWARD_SCALE_MM
from learning.warm import follow_cycle, nearest_gait_steps
from wormcore.gaits import Gait
from wormcore.params import RobotParams

AnyArray = npt.NDArray[Any]

#: Measurements kept per transition (the latest; the world may change along the way).
EDGE_MEMORY = 3


def _canonical(cycle: Sequence[int]) -> tuple[int, ...]:
    """A cycle's states rotated to start at its smallest (one key per cycle)."""
    start = min(range(len(cycle)), key=lambda i: cycle[i])
    return tuple(cycle[start:]) + tuple(cycle[:start])


class Refiner:
    """The online Actor-Critic of one working set, and the gait it walks."""

    def __init__(
        self,
        params: RobotParams,
        working: Sequence[int],
        gait: Gait,
        tables: Mapping[str, AnyArray],
        settings: RefineConfig,
        seed: int = 0,
        references: Sequence[Gait] = (),
    ) -> None:
        """``tables``: the factored learner's ``mean`` (S, k) and ``value`` (S,) for ``working``.
        ``references``: known gaits (e.g. the reference gaits over the working segments), each
        tried once as a candidate before the tables' own. Raises ``ValueError`` when ``gait``
        is not on the learner's levels."""
        self.settings = settings
        self.mdp = GaitMDP(params, working, dense=False)  # indexing only: it computes nothing
        mdp = self.mdp
        self.cycle: list[int] = mdp.gait_states(gait)
        shape = (mdp.n_states, mdp.k)
        mean = np.array(tables["mean"], dtype=np.float64)
        value = np.array(tables["value"], dtype=np.float64)
        if mean.shape != shape or value.shape != (mdp.n_states,):
            raise ValueError(
                f"expected tables of shapes {shape} and ({mdp.n_states},), got {mean.shape} "
                f"and {value.shape}"
            )
        self.tables: dict[str, AnyArray] = {
            "mean": mean,
            "sigma": np.full(shape, settings.sigma_levels),
            "value": value,
        }
        self._set_cycle(self.cycle)
        self.ac = ActorCriticSettings(
            critic_step=DEFAULT_ALPHA,  # the relearning runs' step size
            actor_step=DEFAULT_ALPHA * ACTOR_STEP_RATIO,
            sigma_step=DEFAULT_ALPHA * SIGMA_STEP_RATIO,
            sigma_init=settings.sigma_levels,
            sigma_min=REFINE_SIGMA_MIN_LEVELS,
            boundary="clip",
        )
        self.rng = np.random.default_rng(seed)
        self.base_name = gait.name.removeprefix("refined-")
        self.gait = gait
        self.mode = "walk"  # walk, explore, trial
        self.state: int | None = None  # the state the last commanded step ends in
        self._planned: tuple[int | None, int, AnyArray, str] | None = None
        self._since_explore = 0
        self._explore_left = 0
        self._trial: list[int] = []  # the candidate's cycle while a trial runs
        self._trial_path: collections.deque[int] = collections.deque()
        self._trial_left = 0  # in-cycle steps the trial still has to walk
        self.edges: dict[tuple[int, int], collections.deque[tuple[float, float]]] = {}
        self.rejected: set[tuple[int, ...]] = set()
        self._references = [mdp.gait_states(reference) for reference in references]
        self.steps_measured = 0
        self.updates = 0
        self.excursions = 0
        self.trials = 0
        # the newest switches (the last one is saved with the tables), and how many there were
        self.switches: collections.deque[dict[str, Any]] = collections.deque(maxlen=20)
        self.switch_count = 0
        self.last_trial: dict[str, Any] | None = None
        self.config: Any = None  # the learner's TrainConfig, kept for saving the tables

    # ---------------------------------------------------------------------------- the plan

    def _set_cycle(self, cycle: Sequence[int]) -> None:
        """The actor's means on the walking gait's states are its steps (the gait is what the
        robot knows to be good; the learner starts from it)."""
        follow_cycle(self.mdp, self.tables["mean"], cycle)

    def _angles(self, state: int) -> tuple[float, ...]:
        return tuple(float(a) for a in self.mdp.angles_deg([state])[0])

    def _gait_next(self) -> int:
        """The walking gait's next state: the successor of the gait state nearest to here."""
        cycle = self.cycle
        if self.state is None:
            return cycle[0]
        if self.state in cycle:
            return cycle[(cycle.index(self.state) + 1) % len(cycle)]
        nearest = int(nearest_gait_steps(self.mdp, [self.state], cycle)[0])
        return cycle[(nearest + 1) % len(cycle)]

    def next_step(self) -> tuple[float, ...]:
        """The angles (every segment, failed ones at rest) the next step goes to."""
        s = self.settings
        kind = "gait"
        x: AnyArray
        due = (
            self._since_explore >= s.explore_every_steps
            and self.cycle_mm_per_s(self.cycle) is not None
        )
        if self.mode == "walk" and self.state is not None and s.explore_steps > 0 and due:
            self.mode, self._explore_left, self._since_explore = "explore", s.explore_steps, 0
            self.excursions += 1
        if self.mode == "explore" and self._explore_left > 0 and self.state is not None:
            mean = self.tables["mean"][self.state]
            x = mean + self.tables["sigma"][self.state] * self.rng.standard_normal(self.mdp.k)
            levels = np.clip(np.rint(x), 0, self.mdp.n_levels - 1).astype(np.int64)
            target = self.mdp.state_of([int(v) for v in levels])
            kind = "explore"
            self._explore_left -= 1  # at 0: the excursion's last step; measured() decides
        elif self.mode == "trial" and self._trial_path:
            target = self._trial_path.popleft()
            kind = "trial" if target in self._trial and self.state in self._trial else "approach"
            x = self.mdp.levels_array([target])[0].astype(np.float64)
        else:
            target = self._gait_next()
            x = self.mdp.levels_array([target])[0].astype(np.float64)
        self._planned = (self.state, target, x, kind)
        self.state = target
        return self._angles(target)

    # ---------------------------------------------------------------------------- evidence

    def measured(self, displacement_mm: float, duration_s: float) -> dict[str, Any] | None:
        """The step ``next_step`` planned last has ended, having moved ``displacement_mm`` in
        ``duration_s``. Returns a switch record when the walking gait changed."""
        if self._planned is None:
            return None
        origin, target, x, kind = self._planned
        self._planned = None
        self.steps_measured += 1
        if origin is not None:
            self._update(origin, target, x, displacement_mm)
        if origin is not None:
            memory = self.edges.setdefault((origin, target), collections.deque(maxlen=EDGE_MEMORY))
            memory.append((displacement_mm, duration_s))
        if kind == "gait":
            self._since_explore += 1
        elif kind == "trial":
            self._trial_left -= 1
        switch = None
        if self.mode == "trial" and self._trial_left <= 0:
            switch = self._judge()
        elif self.mode == "trial" and not self._trial_path:
            self._trial_path.extend(self._trial[(self._trial.index(target) + 1) :])
            self._trial_path.extend(self._trial[: self._trial.index(target) + 1])
        if self.mode == "explore" and self._explore_left <= 0:
            self._propose()
        return switch

    def _update(self, origin: int, target: int, x: AnyArray, displacement_mm: float) -> None:
        states = np.array([origin], dtype=np.int64)
        actions = np.array([target], dtype=np.int64)
        # the relearning runs' discount and reward units (controller.daemon.learn), so the critic
        # the
        # tables came with stays in its own scale
        rewards = np.array([displacement_mm / DEFAULT_REWARD_SCALE_MM])
        delta = td_errors(states, actions, rewards, self.tables["value"], DEFAULT_GAMMA)
        apply_update(
            states,
            np.asarray(x, dtype=np.float64)[None, :],
            delta,
            self.tables,
            self.ac,
            self.settings.sigma_levels,
            float(self.mdp.n_levels - 1),
        )
        self.updates += 1

    def _is_new(self, cycle: Sequence[int]) -> bool:
        key = _canonical(cycle)
        return len(cycle) >= 2 and key != _canonical(self.cycle) and key not in self.rejected

    def _propose(self) -> None:
        """After an excursion: try the tables' greedy cycle from here if it is new, else the
        next known gait not tried yet."""
        self.mode = "walk"
        if self.state is None:
            return
        levels = np.clip(np.rint(self.tables["mean"]), 0, self.mdp.n_levels - 1).astype(np.int64)
        greedy = levels @ (self.mdp.n_levels ** np.arange(self.mdp.k, dtype=np.int64))
        _path, cycle = follow(greedy, 1, start=self.state)
        if self._is_new(cycle):
            path, _ = follow(greedy, self.mdp.n_states + 1, start=self.state)
            entry = next(i for i, state in enumerate(path) if state in cycle)
            approach, joined = path[1 : entry + 1], path[entry]
        else:
            reference = next((r for r in self._references if self._is_new(r)), None)
            if reference is None:
                return
            self._references.remove(reference)
            cycle = reference
            joined = cycle[int(nearest_gait_steps(self.mdp, [self.state], cycle)[0])]
            approach = [] if joined == self.state else [joined]
        at = cycle.index(joined)  # the approach ends on the cycle, then whole laps of it
        self._trial = list(cycle)
        self._trial_path = collections.deque(approach + cycle[at + 1 :] + cycle[: at + 1])
        laps = -(-self.settings.trial_steps // len(cycle))
        self._trial_left = laps * len(cycle)
        self.mode = "trial"
        self.trials += 1

    def _judge(self) -> dict[str, Any] | None:
        """A trial has its steps: keep the candidate only if it measured faster."""
        self.mode = "walk"
        candidate = self._trial
        trial_speed = self.cycle_mm_per_s(candidate) or 0.0
        walk_speed = self.cycle_mm_per_s(self.cycle) or 0.0
        better = trial_speed > 0.0 and trial_speed > walk_speed * (
            1.0 + self.settings.switch_margin
        )
        self.last_trial = {
            "cycle_deg": [list(self._angles(state)) for state in candidate],
            "mm_per_s": round(trial_speed, 1),
            "walking_mm_per_s": round(walk_speed, 1),
            "kept": better,
        }
        self._trial_path.clear()
        if not better:
            self.rejected.add(_canonical(candidate))
            return None
        self.rejected.add(_canonical(self.cycle))
        self.cycle = list(candidate)
        self._set_cycle(self.cycle)
        self.gait = Gait(
            f"refined-{self.base_name.removeprefix('learned-')}",
            tuple(self._angles(state) for state in self.cycle),
        )
        record = {
            "gait": self.gait.name,
            "steps_deg": [list(step) for step in self.gait.steps],
            "mm_per_s": round(trial_speed, 1),
            "was_mm_per_s": round(walk_speed, 1),
            "steps_measured": self.steps_measured,
        }
        self.switches.append(record)
        self.switch_count += 1
        return record

    # ---------------------------------------------------------------------------- reports

    def cycle_mm_per_s(self, cycle: Sequence[int]) -> float | None:
        """A cycle's measured speed (None until each of its transitions was measured)."""
        distance_mm = time_s = 0.0
        for origin, target in zip(cycle, [*cycle[1:], cycle[0]], strict=True):
            memory = self.edges.get((origin, target))
            if not memory:
                return None
            distance_mm += sum(m for m, _ in memory) / len(memory)
            time_s += sum(d for _, d in memory) / len(memory)
        return distance_mm / time_s if time_s > 0 else None

    def walking_mm_per_s(self) -> float | None:
        """The walking gait's measured speed (None until each of its steps was measured)."""
        return self.cycle_mm_per_s(self.cycle)

    def as_dict(self) -> dict[str, Any]:
        speed = self.walking_mm_per_s()
        return {
            "mode": self.mode,
            "gait": self.gait.name,
            "steps_measured": self.steps_measured,
            "updates": self.updates,
            "excursions": self.excursions,
            "trials": self.trials,
            "switches": self.switch_count,
            "walking_mm_per_s": None if speed is None else round(speed, 1),
            "last_trial": self.last_trial,
        }

    def arrays(self) -> dict[str, AnyArray]:
        """The refined tables (copies), for saving."""
        return {name: array.copy() for name, array in self.tables.items()}
