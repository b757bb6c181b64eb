"""Reference gaits as cycles of segment-angle vectors, and a helper to walk them on the model.

A gait (``Gait``) is a cycle of steps; each step is the angle vector (tail first, degrees) that
every segment is driven to, one transition per step. Two references come from the paper:

* ``two_motion_gait``: the 6-segment gait the paper's Actor-Critic found. Head and tail alternate
  100/80 deg in opposition (both above the 250 mm wall's contact angle of 73.74 deg: they only
  change how hard they press), the centre segments alternate 100/0 together (contract and grip /
  elongate and release). The phase matters: with step A = (tail 80, centre 100, head 100) and
  step B = (tail 100, centre 0, head 80), during A -> B the centre elongates while the tail presses
  harder (100 deg) than the head (80 deg), so the tail anchors and the head is pushed forward;
  during B -> A the centre contracts while the head presses harder, so the head anchors and the
  tail is pulled forward. The opposite phase walks backward (checked in the tests).
* ``regressive_wave``: n phases; in phase j the two adjacent segments m = (n-1-j) mod n and
  (m-1) mod n grip at 100 deg and all others are at 0 (long and thin): the gripping pair travels
  from head to tail, opposite to the motion, as in an earthworm. In each transition the segment
  that stays gripped anchors; the one behind it starts to grip, contracting and pulling the tail
  forward, the one ahead releases, elongating and pushing the head forward. The last phase grips
  tail and head (the pair wraps around), so in the two transitions around it the tail stays put.
  This definition moves forward as it stands (checked in the tests).

"All contracted" in the paper's sense, its initial state, is all 0 deg in this model: the links
straight, the segments long and thin, clear of the walls. The gaits' speeds on the model are in
EXPERIMENTS.md ("Reference figures").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from wormcore.kinematics import Body
from wormcore.params import RobotParams

GRIP_DEG = 100.0
"""Angle of a gripping segment in the reference gaits."""
LIGHT_GRIP_DEG = 80.0
"""The lighter grip of the two-motion gait's head and tail."""
RELEASED_DEG = 0.0
"""Angle of a released (long, thin) segment."""


@dataclass(frozen=True)
class Gait:
    """A named cycle of angle vectors (tail first, degrees)."""

    name: str
    steps: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        if not self.steps:
            raise ValueError(f"gait {self.name!r} has no steps")
        if len({len(step) for step in self.steps}) != 1:
            raise ValueError(f"gait {self.name!r}: steps of different lengths")
        if not self.steps[0]:
            raise ValueError(f"gait {self.name!r}: steps have no segments")

    @property
    def n_segments(self) -> int:
        """Number of segments the gait drives."""
        return len(self.steps[0])

    def as_array(self) -> npt.NDArray[np.float64]:
        """The steps as an array of shape (n_steps, n_segments)."""
        return np.array(self.steps, dtype=np.float64)


def two_motion_gait(n: int = 6) -> Gait:
    """The paper's two-motion gait: head and tail 80/100 in opposition, centre 100/0 together."""
    if n < 3:
        raise ValueError(f"the two-motion gait needs at least 3 segments, got {n}")
    centre = n - 2
    step_a = (LIGHT_GRIP_DEG, *([GRIP_DEG] * centre), GRIP_DEG)
    step_b = (GRIP_DEG, *([RELEASED_DEG] * centre), LIGHT_GRIP_DEG)
    return Gait(f"two-motion-{n}", (step_a, step_b))


def regressive_wave(n: int = 6) -> Gait:
    """Regressive wave: a pair of adjacent gripping segments travelling from head to tail."""
    if n < 3:
        raise ValueError(f"a regressive wave needs at least 3 segments, got {n}")
    steps = []
    for j in range(n):
        m = (n - 1 - j) % n
        gripping = {m, (m - 1) % n}
        steps.append(tuple(GRIP_DEG if i in gripping else RELEASED_DEG for i in range(n)))
    return Gait(f"regressive-wave-{n}", tuple(steps))


def reversed(gait: Gait) -> Gait:  # shadows builtins.reversed inside this module only
    """The gait with its steps in reverse order (a regressive wave becomes a progressive one)."""
    return Gait(f"{gait.name}-reversed", gait.steps[::-1])


def walk(
    params: RobotParams,
    gait: Gait,
    n_cycles: int,
    start: npt.ArrayLike | None = None,
) -> npt.NDArray[np.float64]:
    """Tail position after each step of ``n_cycles`` cycles, starting from ``start`` (all 0).

    Returns an array of ``n_cycles * len(gait.steps) + 1`` positions in mm; element 0 is the
    starting tail position (0), element s the position after the s-th step.
    """
    body = Body(params, angles_deg=start)
    positions = [body.tail_x_mm]
    for _ in range(n_cycles):
        for step in gait.steps:
            body.transition(step)
            positions.append(body.tail_x_mm)
    return np.array(positions, dtype=np.float64)


def mm_per_step(
    params: RobotParams, gait: Gait, n_cycles: int = 4, warmup_cycles: int = 1
) -> float:
    """Mean steady-state progress per step, after ``warmup_cycles`` cycles from the start."""
    if n_cycles <= warmup_cycles:
        raise ValueError("n_cycles must exceed warmup_cycles")
    positions = walk(params, gait, n_cycles)
    first = warmup_cycles * len(gait.steps)
    return float((positions[-1] - positions[first]) / (len(positions) - 1 - first))
