"""The kinematic model vectorised with numpy over a batch of transitions (the learning model).

``transition_batch(from, to, params)`` returns, for each row, the tail displacement (mm) and the
duration (s) of the transition from the free angles ``from`` to ``to`` (degrees, tail first):
the same numbers as ``wormcore.kinematics.Body(params, angles_deg=from).transition(to)`` (tested
to 1e-9 mm), computed for many rows at once. The physics is documented in
``wormcore.kinematics``; this module reorganises the same computation for speed, reusing its
reference formulas (``pressing_force_n``, ``weighted_median_columns``, ``contact_angle_deg``).

Limitation: the course is taken as uniform, of width ``params.course.wall_width_mm``;
``params.course.narrowings`` are ignored (and so is the robot's position, which on a uniform
course does not matter). Use ``Body`` for a course that changes along x.

Rows whose angles do not change move by exactly 0; with ``workers`` > 1 a large batch is shared
among processes. docs/learning.md says how the work is organised.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np
import numpy.typing as npt

from wormcore.kinematics import (
    BoolArray,
    FloatArray,
    Scratch,
    contact_angle_deg,
    pressing_force_n,
    segment_length_mm,
    transition_duration_s,
    weighted_median_columns,
)
from wormcore.layout import SERVOS_PER_SEGMENT
from wormcore.params import RobotParams

#: Target number of (segment, row, sub-step) elements in one chunk of work.
DEFAULT_CHUNK_ELEMENTS = 1 << 16

_HALF_RAD_PER_DEG = math.pi / 360.0


def transition_batch(
    from_deg: npt.ArrayLike,
    to_deg: npt.ArrayLike,
    params: RobotParams,
    limp: npt.ArrayLike | None = None,
    torque_cap_nm: npt.ArrayLike | None = None,
    *,
    workers: int = 1,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> tuple[FloatArray, FloatArray]:
    """Tail displacement (mm) and duration (s) of each transition ``from_deg[r] -> to_deg[r]``.

    ``from_deg`` and ``to_deg`` are (B, n) free angles; ``limp`` is a bool mask of shape (n,) or
    (B, n) (limp segments keep their angle and never press); ``torque_cap_nm`` a per-servo torque
    cap, scalar, (n,) or (B, n) (default: the servo's maximum torque). Uniform course only (see
    the module docstring).

    ``workers`` > 1 shares a large batch among that many processes: this one and
    ``workers - 1`` persistent helper processes (started on first use, see
    ``shutdown_workers``; as with any use of multiprocessing, a script that calls this must guard
    its entry point with ``if __name__ == "__main__"``). Threads would not do: numpy's small
    array ops hand the GIL back and forth too often to run in parallel. The result does not
    depend on ``workers`` or ``chunk_elements`` beyond the order of summation (~1e-14 mm).
    """
    n = params.n_segments
    geometry = params.geometry
    start = np.asarray(from_deg, dtype=np.float64)
    goal = np.asarray(to_deg, dtype=np.float64)
    if start.ndim != 2 or start.shape[1] != n or goal.shape != start.shape:
        raise ValueError(
            f"from_deg and to_deg must both have shape (B, {n}), got {start.shape}, {goal.shape}"
        )
    start = np.clip(start, geometry.min_angle_deg, geometry.max_angle_deg)
    goal = np.clip(goal, geometry.min_angle_deg, geometry.max_angle_deg)
    limp_mask: BoolArray | None = None
    if limp is not None:
        limp_mask = np.broadcast_to(np.asarray(limp, dtype=np.bool_), start.shape)
        goal = np.where(limp_mask, start, goal)
    cap: FloatArray | None = None
    if torque_cap_nm is not None:  # a negative cap presses with no force, like a zero one
        cap = np.maximum(
            np.broadcast_to(np.asarray(torque_cap_nm, dtype=np.float64), start.shape), 0.0
        )

    max_change = np.max(np.abs(goal - start), axis=1)
    duration = transition_duration_s(max_change, params)
    displacement = np.zeros(start.shape[0], dtype=np.float64)
    # Rows without any change move by exactly 0 (the scalar model's single sub-step is a no-op).
    moving = np.flatnonzero(max_change > 0.0)
    if workers <= 1 or moving.size < PARALLEL_MIN_ROWS:
        parts = [moving]
    else:
        # Deal the rows, sorted by their sub-step count, round-robin: equal work per process.
        order = moving[np.argsort(_substep_counts(max_change[moving], params), kind="stable")]
        parts = [order[w::workers] for w in range(workers)]

    def inputs(rows: npt.NDArray[np.intp]) -> _Part:
        return (
            start[rows],
            goal[rows],
            None if limp_mask is None else limp_mask[rows],
            None if cap is None else cap[rows],
            params,
            chunk_elements,
        )

    futures: list[Future[FloatArray]] = []
    if len(parts) > 1:
        pool = _process_pool(len(parts) - 1)
        futures = [pool.submit(_part_displacement, *inputs(rows)) for rows in parts[1:]]
    displacement[parts[0]] = _part_displacement(*inputs(parts[0]))
    for rows, future in zip(parts[1:], futures, strict=True):
        try:
            displacement[rows] = future.result()
        except BrokenProcessPool:  # a helper died (killed, out of memory): do its share here
            shutdown_workers()
            displacement[rows] = _part_displacement(*inputs(rows))
    return displacement, duration


#: Smallest number of moving rows worth sending to helper processes.
PARALLEL_MIN_ROWS = 4096

_Part = tuple[FloatArray, FloatArray, BoolArray | None, FloatArray | None, RobotParams, int]
_POOLS: dict[int, ProcessPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def _process_pool(size: int) -> ProcessPoolExecutor:
    """The persistent pool of ``size`` helper processes (forkserver where available)."""
    with _POOLS_LOCK:
        pool = _POOLS.get(size)
        if pool is None:
            method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
            context = mp.get_context(method)
            if method == "forkserver":
                context.set_forkserver_preload(["wormcore.batch"])
            pool = ProcessPoolExecutor(max_workers=size, mp_context=context)
            _POOLS[size] = pool
        return pool


def shutdown_workers() -> None:
    """Stop the helper processes of ``transition_batch(..., workers > 1)`` (restart on demand)."""
    with _POOLS_LOCK:
        pools = list(_POOLS.values())
        _POOLS.clear()
    for pool in pools:
        pool.shutdown(wait=True, cancel_futures=True)


def _substep_counts(max_change: FloatArray, params: RobotParams) -> npt.NDArray[np.int64]:
    """K = max(1, ceil(D / substep_deg)) per row, as ``kinematics.substep_count``."""
    counts: npt.NDArray[np.int64] = np.maximum(1, np.ceil(max_change / params.substep_deg)).astype(
        np.int64
    )
    return counts


def _part_displacement(
    start: FloatArray,
    goal: FloatArray,
    limp: BoolArray | None,
    cap: FloatArray | None,
    params: RobotParams,
    chunk_elements: int,
) -> FloatArray:
    """Displacements of some rows (already clipped, limp goals already held), in this process."""
    n = params.n_segments
    max_change = np.max(np.abs(goal - start), axis=1)
    n_substeps = _substep_counts(max_change, params)
    displacement = np.zeros(start.shape[0], dtype=np.float64)
    order = np.argsort(n_substeps, kind="stable")
    bounds = np.flatnonzero(np.diff(n_substeps[order])) + 1
    model = _ChunkModel(params)
    scratch = Scratch()
    for group in np.split(order, bounds):
        if group.size == 0:
            continue
        k_group = int(n_substeps[group[0]])
        chunk_rows = max(1, chunk_elements // (n * (k_group + 1)))
        for first in range(0, group.size, chunk_rows):
            index = group[first : first + chunk_rows]
            displacement[index] = model.displacement(
                start[index].T,
                goal[index].T,
                max_change[index],
                k_group,
                None if limp is None else limp[index].T,
                None if cap is None else cap[index].T,
                scratch,
            )
    return displacement


class _ChunkModel:
    """Constants of the physics for one parameter set, and the per-chunk computation."""

    def __init__(self, params: RobotParams) -> None:
        geometry = params.geometry
        course = params.course
        servo = params.servo
        self.geometry = geometry
        self.contact_deg = float(contact_angle_deg(course.wall_width_mm, geometry))
        # The wall stops the links at the contact angle (never below the mechanical minimum).
        stop_deg = max(self.contact_deg, geometry.min_angle_deg)
        self.stop_length_mm = (
            -math.inf if math.isinf(stop_deg) else float(segment_length_mm(stop_deg, geometry))
        )
        self.reachable = math.isfinite(self.contact_deg)
        force_per_nm = float(pressing_force_n(1.0, self.contact_deg, geometry))
        # Weights in units of the rolling drag: mu F / drag, with
        # F = (servos * per-servo torque) * (force per N m) and per-servo torque
        # = min(stiffness * excess / 2, cap) (a servo turns by half the segment angle).
        self.weight_per_servo_nm = (
            course.grip_friction * SERVOS_PER_SEGMENT * force_per_nm / course.rolling_drag_n
        )
        self.weight_per_excess_deg = 0.5 * servo.stiffness_nm_per_deg * self.weight_per_servo_nm
        self.max_weight = servo.max_torque_nm * self.weight_per_servo_nm
        self.double_link_mm = 2.0 * geometry.link_length_mm

    def displacement(
        self,
        start: FloatArray,
        goal: FloatArray,
        max_change: FloatArray,
        n_substeps: int,
        limp: BoolArray | None,
        cap: FloatArray | None,
        scratch: Scratch,
    ) -> FloatArray:
        """Tail displacement of R rows sharing K sub-steps; angles segment-first, (n, R).

        Arrays are (n, K+1, R): segment, sub-step boundary, row (rows innermost, so that the
        broadcast operands are per-boundary scalars over long contiguous rows).
        """
        n, rows = start.shape
        k1 = n_substeps + 1
        shape = (n, k1, rows)
        change = goal - start
        sign = np.sign(change)[:, None, :]
        size_change = np.abs(change)[:, None, :]
        # Progress p_k = D k / K along the sub-step boundaries (the order of Body.transition).
        k = np.arange(k1, dtype=np.float64)
        if np.all(max_change == max_change[0]):
            progress = (max_change[0] * k / n_substeps)[None, :, None]
        else:
            progress = (max_change[None, :] * k[:, None] / n_substeps)[None, :, :]
        half_progress = progress * _HALF_RAD_PER_DEG
        half_start = start[:, None, :] * _HALF_RAD_PER_DEG
        half_change = size_change * _HALF_RAD_PER_DEG

        # Lengths at every boundary: 2L cos((a + s min(|d|, p)) / 2), clipped by the wall.
        length = scratch.get("length", shape, np.float64)
        sin_part = scratch.get("sin_part", shape, np.float64)
        np.maximum(np.cos(half_change), np.cos(half_progress), out=length)
        np.minimum(np.sin(half_change), np.sin(half_progress), out=sin_part)
        length *= self.double_link_mm * np.cos(half_start)
        sin_part *= self.double_link_mm * np.sin(half_start) * sign
        length -= sin_part
        np.maximum(length, self.stop_length_mm, out=length)

        # Body-frame displacement of each centre per sub-step: sum_{j<i} dlen_j + dlen_i / 2.
        substeps = (n, n_substeps, rows)
        length_change = scratch.get("length_change", substeps, np.float64)
        np.subtract(length[:, 1:], length[:, :-1], out=length_change)
        body_move = scratch.get("body_move", substeps, np.float64)
        np.multiply(length_change, 0.5, out=body_move)
        behind = scratch.get("behind", substeps[1:], np.float64)
        np.copyto(behind, length_change[0])
        for i in range(1, n):
            body_move[i] += behind
            if i < n - 1:
                behind += length_change[i]

        # Friction weights after each sub-step, from the free angles a + s min(|d|, p). (On
        # arrival this is a + (b - a), which can miss b by an ulp where the scalar model uses b.)
        free = scratch.get("free", substeps, np.float64)
        np.minimum(size_change, progress[:, 1:], out=free)
        free *= sign
        free += start[:, None, :]
        # weight = mu F if free > contact else drag, in units of the drag (the weighted median
        # does not change when all weights are scaled). Branch-free, since numpy's masked copy is
        # slow on irregular masks: excess > 0 exactly when free > contact (IEEE subtraction), so
        # weight = clip(a excess, 0, b) + [excess <= 0], exactly (x + 0, 0 + 1).
        weights = scratch.get("weights", substeps, np.float64)
        released = scratch.get("released", substeps, np.float64)
        free -= self.contact_deg
        np.less_equal(free, 0.0, out=released, casting="unsafe")
        if limp is not None:
            np.maximum(released, limp[:, None, :], out=released)
        if self.reachable:
            free *= self.weight_per_excess_deg
            np.clip(
                free,
                0.0,
                self.max_weight if cap is None else cap[:, None, :] * self.weight_per_servo_nm,
                out=weights,
            )
            if limp is not None:
                weights *= ~limp[:, None, :]
            weights += released
        else:
            np.copyto(weights, released)

        columns = rows * n_substeps
        median = weighted_median_columns(
            body_move.reshape(n, columns), weights.reshape(n, columns), scratch
        )
        result: FloatArray = -median.reshape(n_substeps, rows).sum(axis=0)
        return result


def random_level_transitions(
    rng: np.random.Generator,
    batch_size: int,
    n_segments: int,
    levels_deg: tuple[float, ...],
) -> tuple[FloatArray, FloatArray]:
    """Random (from, to) pairs of angle vectors drawn uniformly from ``levels_deg``."""
    levels = np.asarray(levels_deg, dtype=np.float64)
    shape = (batch_size, n_segments)
    return levels[rng.integers(0, levels.size, shape)], levels[rng.integers(0, levels.size, shape)]
