"""Kinematic model of the peristaltic robot in its channel: pure functions and the scalar Body.

The model
=========

Frame and geometry. Segment 0 is the tail, segment n-1 the head; the course is a channel along
+x. Each segment is a symmetric planar link mechanism (links A-B and B-C of length L on each side)
whose one controlled quantity is the exterior angle theta at the passive joint B, in degrees
(0 = links straight: long and thin; 100 = short and wide). Then

* axial length       ``segment_length_mm(theta) = 2 L cos(theta/2)``
* radial reach of B  ``radial_reach_mm(theta)   = r0 + L sin(theta/2)``
* in the body frame (tail end at 0) segment 0 occupies [0, len_0], then a joint of constant
  length Ld, then segment 1, and so on; the retentive portion (joint B) and the ball casters sit at
  the segment's centre ``centre_i = sum_{j<i} (len_j + Ld) + len_i / 2`` (``body_centres_mm``).

Wall contact. The reach equals half the wall width w at the contact angle
``theta_c = 2 asin((w/2 - r0) / L)`` (``contact_angle_deg``; 73.74 deg for the paper's 250 mm
wall; 0 when w/2 <= r0, the segment touching already; +inf when even the largest mechanical angle
does not reach the wall). Each segment has a FREE angle phi, what its servos command, and an
ACTUAL angle ``theta = clip(min(phi, theta_c), min_angle, max_angle)``: the wall stops the links.
An UNWALLED segment (a broken link: its mechanism no longer braces against the wall) is not
stopped, ``theta = clip(phi, min_angle, max_angle)`` (as if ``theta_c = +inf``), and never presses.

Pressing force. When phi > theta_c the segment presses on the walls. Each of its 4 servos turns by
half the segment angle, so it has a position error ``e = (phi - theta_c) / 2`` servo-degrees and
exerts ``tau = min(stiffness * e, torque_cap)`` (a compliant position loop saturating at the
torque cap, by default the servo's maximum torque). By virtual work (a change d theta of the
segment angle moves B radially by ``(L/2) cos(theta/2) d theta`` on each side while the servos turn
by d theta / 2) the total radial force on the walls, both sides together, is
``F = sum_servos(tau) / (L cos(theta_c / 2))`` with L in metres (``pressing_force_n``). A
servo-level caller may give the summed torque of each segment instead (``pressing_torques_nm``).

Friction weights. A pressing segment resists sliding along the wall with ``w = mu * F`` (mu = the
O-ring's grip friction); any other segment with the small ``rolling_drag_n`` of its casters. A limp
segment (torque off, failed) never presses: weight ``rolling_drag_n``, and its free angle stays
where it is (``friction_weights_n``).

Motion. Quasi-static Coulomb friction: over a sub-step the actual angles change from theta to
theta'; segment i moves in the body frame by ``db_i = centre_i(theta') - centre_i(theta)`` and in
the world by ``dtail + db_i``. The tail displacement is the one that minimises the friction work
``sum_i w_i |dtail + db_i|``, i.e. ``dtail = -weighted_median(db, w)``, with the weights evaluated
at the END of the sub-step (after the move).

The weighted median's tie rule. It matters, because equal weights with an even count are common.
Sort the values, take the cumulative weights c and the total W, eps = 1e-9 W
(``MEDIAN_TIE_EPS``); lower = first index with c >= W/2 - eps, upper = first index with
c > W/2 + eps; the median is (v[lower] + v[upper]) / 2. It minimises ``sum_i w_i |x - v_i|`` and,
where a whole interval does, is its midpoint. Weights must be >= 0; where they are all 0 the plain
(equal-weight) median is returned. Two implementations follow this rule: ``weighted_median`` /
``weighted_median_columns`` (vectorised) and ``weighted_median_scalar`` (one short list of
floats); the tests check they agree.

Sub-stepping. A transition from free angles a to b moves every segment's free angle toward its goal
at the same angular speed (the servo speed limit), so small changes finish first. It lasts
``max_i |b_i - a_i| / 2 / speed_deg_per_s`` seconds (the servos turn by half the segment angle) and
is split into ``K = max(1, ceil(max_i |b_i - a_i| / substep_deg))`` equal time sub-steps; at
sub-step k the free angle of segment i is ``a_i + sign(b_i - a_i) min(|b_i - a_i|, k/K max_j |b_j -
a_j|)`` (exactly b_i once it has arrived). The contact angles are evaluated at each segment's world
x at the start of each sub-step, so a segment that crawls into a narrower section grips earlier.

Accuracy. The scheme is first order in ``substep_deg`` (weights are taken at the end of each
sub-step, so a segment that starts to press mid-sub-step anchors for all of it); the measured
error of the default is in EXPERIMENTS.md ("Other measurements").

Implementations
===============

The module-level functions are vectorised (numpy, any shape): the reference formulas, used by the
batch model in ``wormcore.batch`` (``weighted_median_columns``, ``pressing_force_n``,
``contact_angle_deg``, ...). ``Body`` is the scalar model of one robot: the same formulas, in the
same order, on plain Python floats (cheap enough for the servo simulator, ``sim.robot``, which
takes a sub-step every 5 ms tick; docs/learning.md says why it is not numpy). Body takes its
contact angles from ``contact_angle_deg`` itself (one call per wall width, cached); the tests
check its friction weights against ``friction_weights_n``, its sub-steps against a brute-force
minimisation of the friction work, and its transitions against ``wormcore.batch`` (to 1e-9 mm).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, overload

import numpy as np
import numpy.typing as npt

from wormcore.layout import SERVOS_PER_SEGMENT
from wormcore.params import Geometry, RobotParams, ServoSpec

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

DEFAULT_GEOMETRY = Geometry()

#: Relative tolerance of the weighted median's tie rule (eps = MEDIAN_TIE_EPS * total weight).
MEDIAN_TIE_EPS = 1e-9

_HALF_RAD_PER_DEG = math.pi / 360.0
_LARGEST_PAIRWISE = 16
_EXCLUDED = 1e300


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


@overload
def segment_length_mm(theta_deg: float, geometry: Geometry = ...) -> float: ...
@overload
def segment_length_mm(theta_deg: FloatArray, geometry: Geometry = ...) -> FloatArray: ...
def segment_length_mm(
    theta_deg: float | FloatArray, geometry: Geometry = DEFAULT_GEOMETRY
) -> float | FloatArray:
    """Axial length of a segment at exterior angle theta: ``2 L cos(theta/2)``."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    length: FloatArray = (2.0 * geometry.link_length_mm) * np.cos(theta * _HALF_RAD_PER_DEG)
    return float(length) if length.ndim == 0 else length


@overload
def radial_reach_mm(theta_deg: float, geometry: Geometry = ...) -> float: ...
@overload
def radial_reach_mm(theta_deg: FloatArray, geometry: Geometry = ...) -> FloatArray: ...
def radial_reach_mm(
    theta_deg: float | FloatArray, geometry: Geometry = DEFAULT_GEOMETRY
) -> float | FloatArray:
    """Radial distance of joint B from the body axis: ``r0 + L sin(theta/2)``."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    reach: FloatArray = geometry.axis_offset_mm + geometry.link_length_mm * np.sin(
        theta * _HALF_RAD_PER_DEG
    )
    return float(reach) if reach.ndim == 0 else reach


@overload
def contact_angle_deg(wall_width_mm: float, geometry: Geometry = ...) -> float: ...
@overload
def contact_angle_deg(wall_width_mm: FloatArray, geometry: Geometry = ...) -> FloatArray: ...
def contact_angle_deg(
    wall_width_mm: float | FloatArray, geometry: Geometry = DEFAULT_GEOMETRY
) -> float | FloatArray:
    """Exterior angle at which joint B touches a wall of the given width.

    ``2 asin((w/2 - r0) / L)``; 0 if ``w/2 <= r0`` (touching already); ``+inf`` if the wall is out
    of reach even at ``max_angle_deg``.
    """
    width = np.asarray(wall_width_mm, dtype=np.float64)
    clearance = 0.5 * width - geometry.axis_offset_mm
    reach_at_max = geometry.link_length_mm * math.sin(math.radians(geometry.max_angle_deg) / 2.0)
    ratio = np.clip(clearance / geometry.link_length_mm, 0.0, 1.0)
    angle: FloatArray = 2.0 * np.degrees(np.arcsin(ratio))
    angle = np.where(clearance <= 0.0, 0.0, angle)
    angle = np.where(clearance >= reach_at_max, np.inf, angle)
    return float(angle) if angle.ndim == 0 else angle


def body_centres_mm(
    theta_deg: npt.ArrayLike, geometry: Geometry = DEFAULT_GEOMETRY, axis: int = -1
) -> FloatArray:
    """x of each segment's centre relative to the tail end, along ``axis`` (the segment axis).

    ``centre_i = sum_{j<i} (len_j + Ld) + len_i / 2``, accumulated tail first.
    """
    lengths = np.moveaxis(
        segment_length_mm(np.asarray(theta_deg, dtype=np.float64), geometry), axis, 0
    )
    centres = np.empty_like(lengths)
    prefix: FloatArray | float = 0.0
    for i in range(lengths.shape[0]):
        centres[i] = prefix + 0.5 * lengths[i]
        prefix = prefix + (lengths[i] + geometry.joint_length_mm)
    return np.moveaxis(centres, 0, axis)


# --------------------------------------------------------------------------------------------
# Weighted median
# --------------------------------------------------------------------------------------------


class Scratch:
    """Reusable work buffers, so hot loops do not allocate (and page-fault) large temporaries.

    ``get(name, shape, dtype)`` returns a contiguous array of that shape backed by the buffer
    called ``name``, grown when needed. Its contents are whatever was there before. One Scratch
    per thread.
    """

    def __init__(self) -> None:
        self._buffers: dict[tuple[str, str], npt.NDArray[np.generic]] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: type[np.generic]) -> npt.NDArray[Any]:
        size = math.prod(shape)
        key = (name, np.dtype(dtype).str)
        buffer = self._buffers.get(key)
        if buffer is None or buffer.size < size:
            buffer = np.empty(max(size, 1), dtype=dtype)
            self._buffers[key] = buffer
        return buffer[:size].reshape(shape)


def weighted_median(values: npt.ArrayLike, weights: npt.ArrayLike, axis: int = -1) -> FloatArray:
    """Weighted median of ``values`` along ``axis`` (vectorised over all other axes).

    Follows the tie rule of the module docstring (weights >= 0; all 0: the plain median). Returns
    an array with ``axis`` removed (0-d for 1-d input). See ``weighted_median_columns``; for one
    short list of floats ``weighted_median_scalar`` is much faster.
    """
    v = np.asarray(values, dtype=np.float64)
    w = np.broadcast_to(np.asarray(weights, dtype=np.float64), v.shape)
    v = np.moveaxis(v, axis, 0)
    w = np.moveaxis(w, axis, 0)
    n = v.shape[0]
    if n == 0:
        raise ValueError("weighted_median of an empty axis")
    rest = v.shape[1:]
    columns = math.prod(rest)
    median = weighted_median_columns(
        np.ascontiguousarray(v).reshape(n, columns), np.ascontiguousarray(w).reshape(n, columns)
    )
    return median.reshape(rest)


def weighted_median_columns(
    values: FloatArray, weights: FloatArray, scratch: Scratch | None = None
) -> FloatArray:
    """Weighted median of each column of (n, M) arrays: the tie rule, vectorised.

    Without sorting (for n <= 16): the weight strictly below each value is
    ``less_i = sum_j w_j [v_j < v_i]``; then the tie rule's lower value is the largest value
    with ``less_i < W/2 - eps`` and its upper value the largest with ``less_i <= W/2 + eps``. (The
    sorted cumulative weight before the first index at or past a threshold is below it, and every
    larger value has at least that index's cumulative weight below it.) This is branch-free array
    arithmetic, several times faster in numpy than a per-column argsort. For n > 16 the columns
    are sorted. ``scratch`` supplies reusable buffers; the result is a fresh (M,) array.
    """
    n, columns = values.shape
    work = Scratch() if scratch is None else scratch
    total = work.get("wm_total", (columns,), np.float64)
    np.sum(weights, axis=0, out=total)
    eps = work.get("wm_eps", (columns,), np.float64)
    np.multiply(total, MEDIAN_TIE_EPS, out=eps)
    lower_threshold = work.get("wm_lo", (columns,), np.float64)
    upper_threshold = work.get("wm_hi", (columns,), np.float64)
    np.multiply(total, 0.5, out=lower_threshold)
    np.add(lower_threshold, eps, out=upper_threshold)
    np.subtract(lower_threshold, eps, out=lower_threshold)
    if n > _LARGEST_PAIRWISE:
        median = _sorted_median(values, weights, lower_threshold, upper_threshold)
    else:
        median = _pairwise_median(values, weights, lower_threshold, upper_threshold, work)
    no_weight = total <= 0.0
    if no_weight.any():
        equal = weighted_median_columns(values[:, no_weight], np.ones((n, int(no_weight.sum()))))
        median[no_weight] = equal
    return median


def _pairwise_median(
    values: FloatArray,
    weights: FloatArray,
    lower_threshold: FloatArray,
    upper_threshold: FloatArray,
    work: Scratch,
) -> FloatArray:
    """The tie rule from the weight below each value (see ``weighted_median_columns``)."""
    n, columns = values.shape
    below = work.get("wm_below", (n, n, columns), np.bool_)
    np.less(values[None, :, :], values[:, None, :], out=below)  # below[i, j] = v_j < v_i
    less = work.get("wm_less", (n, columns), np.float64)
    np.einsum("ijm,jm->im", below, weights, out=less)
    excluded = work.get("wm_excluded", (n, columns), np.bool_)
    candidates = work.get("wm_candidates", (n, columns), np.float64)
    # Largest value not excluded: excluded ones are pushed to -1e300 (v + -0.0 is exact).
    np.greater_equal(less, lower_threshold, out=excluded)
    np.multiply(excluded, -_EXCLUDED, out=candidates)
    candidates += values
    lower: FloatArray = candidates.max(axis=0)
    np.greater(less, upper_threshold, out=excluded)
    np.multiply(excluded, -_EXCLUDED, out=candidates)
    candidates += values
    lower += candidates.max(axis=0)
    lower *= 0.5
    return lower


def _sorted_median(
    values: FloatArray,
    weights: FloatArray,
    lower_threshold: FloatArray,
    upper_threshold: FloatArray,
) -> FloatArray:
    """The tie rule by sorting: for many values per column."""
    order = np.argsort(values, axis=0, kind="stable")
    v_sorted = np.take_along_axis(values, order, axis=0)
    cumulative = np.cumsum(np.take_along_axis(weights, order, axis=0), axis=0)
    lower_index = np.argmax(cumulative >= lower_threshold, axis=0)
    upper_index = np.argmax(cumulative > upper_threshold, axis=0)
    columns = np.arange(values.shape[1])
    median: FloatArray = 0.5 * (v_sorted[lower_index, columns] + v_sorted[upper_index, columns])
    return median


def weighted_median_scalar(values: Sequence[float], weights: Sequence[float]) -> float:
    """Weighted median of one short list of floats: the scalar implementation of the tie rule.

    The tie rule of the module docstring, by sorting and one pass over the cumulative weight;
    ``weighted_median`` gives the same value (tested). For the few segments of one body it avoids
    numpy's per-call overhead (EXPERIMENTS.md, section 8, gives the cost).
    """
    n = len(values)
    if n == 0:
        raise ValueError("weighted_median_scalar of an empty list")
    total = 0.0
    for weight in weights:
        total += weight
    if total <= 0.0:
        weights = [1.0] * n
        total = float(n)
    eps = MEDIAN_TIE_EPS * total
    lower_threshold = 0.5 * total - eps
    upper_threshold = 0.5 * total + eps
    order = sorted(range(n), key=values.__getitem__)
    lower = upper = order[-1]  # (only if rounding left every cumulative weight short)
    found_lower = False
    cumulative = 0.0
    for i in order:
        cumulative += weights[i]
        if not found_lower and cumulative >= lower_threshold:
            lower = i
            found_lower = True
        if cumulative > upper_threshold:
            upper = i
            break
    return 0.5 * (values[lower] + values[upper])


# --------------------------------------------------------------------------------------------
# Forces
# --------------------------------------------------------------------------------------------


def pressing_force_n(
    torques_nm: npt.ArrayLike,
    contact_angle_deg: npt.ArrayLike,
    geometry: Geometry = DEFAULT_GEOMETRY,
    *,
    per_servo: bool = False,
) -> FloatArray:
    """Total radial force (both walls together) of a segment pressing at its contact angle.

    Virtual work: ``F = sum_servos(tau) / (L_m cos(theta_c / 2))`` with L in metres. ``torques_nm``
    is the segment's summed servo torque (broadcast against ``contact_angle_deg``) or, with
    ``per_servo=True``, the torques of its servos along the last axis. Negative net torque (pulling
    away) and an unreachable wall (infinite contact angle) give 0. Returns an array (0-d for
    scalars).
    """
    torque = np.asarray(torques_nm, dtype=np.float64)
    if per_servo:
        torque = torque.sum(axis=-1)
    contact = np.asarray(contact_angle_deg, dtype=np.float64)
    reachable = np.isfinite(contact)
    lever_m = (geometry.link_length_mm / 1000.0) * np.cos(
        np.where(reachable, contact, 0.0) * _HALF_RAD_PER_DEG
    )
    force: FloatArray = np.where(reachable, np.maximum(torque, 0.0) / lever_m, 0.0)
    return force


def segment_pressing_torque_nm(
    free_angles_deg: npt.ArrayLike,
    contact_angles_deg: npt.ArrayLike,
    servo: ServoSpec,
    torque_cap_nm: npt.ArrayLike | None = None,
) -> FloatArray:
    """Summed torque of a segment's servos pressing its links on the wall (uniform servos).

    Each servo's position error is ``(phi - theta_c) / 2`` servo-degrees; its torque is
    ``min(stiffness * error, cap)`` (cap per segment, default the servo's maximum torque); 0 where
    the segment does not press.
    """
    free = np.asarray(free_angles_deg, dtype=np.float64)
    contact = np.asarray(contact_angles_deg, dtype=np.float64)
    cap = servo.max_torque_nm if torque_cap_nm is None else np.asarray(torque_cap_nm, np.float64)
    error_deg = np.maximum(free - contact, 0.0) * 0.5
    per_servo = np.minimum(servo.stiffness_nm_per_deg * error_deg, cap)
    torque: FloatArray = np.where(free > contact, SERVOS_PER_SEGMENT * per_servo, 0.0)
    return torque


def friction_weights_n(
    free_angles_deg: npt.ArrayLike,
    contact_angles_deg: npt.ArrayLike,
    params: RobotParams,
    torque_cap_nm: npt.ArrayLike | None = None,
    limp: npt.ArrayLike | None = None,
    pressing_torques_nm: npt.ArrayLike | None = None,
) -> FloatArray:
    """Friction weight (N) of each segment: ``mu F`` when pressing, else the casters' drag.

    A segment presses when its free angle exceeds its contact angle and it is not limp. The force
    comes from ``pressing_torques_nm`` (summed per segment, from a servo-level model) when given,
    else from the uniform-servo formula with ``torque_cap_nm``. All arguments broadcast.
    """
    free = np.asarray(free_angles_deg, dtype=np.float64)
    contact = np.asarray(contact_angles_deg, dtype=np.float64)
    pressing = free > contact
    if limp is not None:
        pressing = pressing & ~np.asarray(limp, dtype=np.bool_)
    if pressing_torques_nm is None:
        torque = segment_pressing_torque_nm(free, contact, params.servo, torque_cap_nm)
    else:
        torque = np.asarray(pressing_torques_nm, dtype=np.float64)
    force = pressing_force_n(torque, contact, params.geometry)
    weights: FloatArray = np.where(
        pressing, params.course.grip_friction * force, params.course.rolling_drag_n
    )
    return weights


# --------------------------------------------------------------------------------------------
# Sub-stepping
# --------------------------------------------------------------------------------------------


def substep_count(max_change_deg: float, substep_deg: float) -> int:
    """Number of equal-time sub-steps of a transition: ``max(1, ceil(max change / substep))``."""
    return max(1, math.ceil(max_change_deg / substep_deg))


def transition_duration_s(max_change_deg: npt.ArrayLike, params: RobotParams) -> FloatArray:
    """Time of a transition: the servos turn by half the largest segment-angle change."""
    duration: FloatArray = (
        np.asarray(max_change_deg, dtype=np.float64) / 2.0 / params.servo.speed_deg_per_s
    )
    return duration


def free_angles_at(
    from_deg: npt.ArrayLike, to_deg: npt.ArrayLike, progress_deg: npt.ArrayLike
) -> FloatArray:
    """Free angles after every segment has moved ``progress_deg`` toward its goal.

    ``a + sign(b - a) min(|b - a|, progress)``, exactly b once arrived; ``progress_deg`` is
    ``max_change * k / K`` at sub-step k of K (computed in that order by the scalar and the batch
    model alike). Arguments broadcast.
    """
    start = np.asarray(from_deg, dtype=np.float64)
    goal = np.asarray(to_deg, dtype=np.float64)
    progress = np.asarray(progress_deg, dtype=np.float64)
    change = goal - start
    free: FloatArray = np.where(
        np.abs(change) <= progress, goal, start + np.sign(change) * progress
    )
    return free


# --------------------------------------------------------------------------------------------
# The scalar body
# --------------------------------------------------------------------------------------------


def _per_segment(values: npt.ArrayLike, n: int, dtype: type[np.generic]) -> list[Any]:
    """``values`` (a scalar or n of them) as a list of n Python numbers; a list of n as it is."""
    if isinstance(values, list) and len(values) == n:
        return values
    array = np.broadcast_to(np.asarray(values, dtype=dtype), (n,))
    items: list[Any] = array.tolist()
    return items


class Body:
    """One robot on its course: tail position, actual and free segment angles (scalar floats).

    ``angles_deg`` given to the constructor are the angles the servos command (the free angles,
    clipped to the mechanical range; default 0 deg, clipped likewise); the actual angles are those
    limited by the walls at the starting position. Where no segment presses the two are equal.

    State: ``tail_x_mm`` (assigning it moves the whole body); read only, ``actual_deg``,
    ``free_deg`` and ``contact_deg``, tuples of floats (the hot-path view, no copies), and
    ``angles_deg``, ``free_angles_deg``, ``contact_angles_deg()`` and ``segment_centres_x_mm()``,
    fresh numpy arrays of the same numbers. Per-segment arguments (free angles, torque caps,
    torques, masks) take any array-like (caps, torques and masks also a scalar for all); plain
    lists of n Python numbers are used as they are, without conversion. ``params`` must not be
    replaced (its constants are cached).
    """

    def __init__(
        self,
        params: RobotParams,
        tail_x_mm: float = 0.0,
        angles_deg: npt.ArrayLike | None = None,
    ) -> None:
        self.params = params
        geometry = params.geometry
        course = params.course
        servo = params.servo
        self._n = params.n_segments
        self._min_deg = geometry.min_angle_deg
        self._max_deg = geometry.max_angle_deg
        self._double_link_mm = 2.0 * geometry.link_length_mm
        self._joint_mm = geometry.joint_length_mm
        self._lever_m = geometry.link_length_mm / 1000.0
        self._stiffness = servo.stiffness_nm_per_deg
        self._max_torque_nm = servo.max_torque_nm
        self._mu = course.grip_friction
        self._drag_n = course.rolling_drag_n
        self._width_at = course.wall_width_at_mm
        self._contact_of_width: dict[float, float] = {}
        self._uniform_contact = (
            (self._contact_at_width(course.wall_width_mm),) * self._n if course.is_uniform else None
        )
        if angles_deg is None:
            free = (self.clip(0.0),) * self._n
        else:
            free = tuple(self._clipped(angles_deg))
        self._tail = float(tail_x_mm)
        self._free = free
        self._set_actual(free)  # contact angles where the free angles put the segments
        contact = self.contact_deg
        self._set_actual(tuple(self.clip(min(f, c)) for f, c in zip(free, contact, strict=True)))

    # ----------------------------------------------------------------------------------------
    # State

    @property
    def tail_x_mm(self) -> float:
        """World x of the tail end."""
        return self._tail

    @tail_x_mm.setter
    def tail_x_mm(self, x_mm: float) -> None:
        self._tail = float(x_mm)
        self._contact = self._uniform_contact

    @property
    def actual_deg(self) -> tuple[float, ...]:
        """Actual angle of each segment (tail first), as limited by the walls."""
        return self._actual

    @property
    def free_deg(self) -> tuple[float, ...]:
        """Free angle of each segment: what its servos command."""
        return self._free

    @property
    def angles_deg(self) -> FloatArray:
        """``actual_deg`` as a numpy array (a copy)."""
        return np.array(self._actual, dtype=np.float64)

    @property
    def free_angles_deg(self) -> FloatArray:
        """``free_deg`` as a numpy array (a copy)."""
        return np.array(self._free, dtype=np.float64)

    @property
    def contact_deg(self) -> tuple[float, ...]:
        """Contact angle of each segment for the wall width at its present world x."""
        contact = self._contact
        if contact is None:
            tail = self._tail
            width_at = self._width_at
            at_width = self._contact_at_width
            contact = tuple(at_width(width_at(tail + c)) for c in self._centres)
            self._contact = contact
        return contact

    def contact_angles_deg(self) -> FloatArray:
        """``contact_deg`` as a numpy array."""
        return np.array(self.contact_deg, dtype=np.float64)

    def segment_centres_x_mm(self) -> FloatArray:
        """World x of each segment's centre (its retentive portion and casters)."""
        tail = self._tail
        return np.array([tail + c for c in self._centres], dtype=np.float64)

    def clip(self, angle_deg: float) -> float:
        """An angle clipped to the mechanical range."""
        low = self._min_deg
        high = self._max_deg
        return low if angle_deg < low else high if angle_deg > high else angle_deg

    def _clipped(self, angles_deg: npt.ArrayLike) -> list[float]:
        n = self._n
        angles: list[Any]
        if isinstance(angles_deg, list) and len(angles_deg) == n:
            angles = angles_deg
        else:
            array = np.asarray(angles_deg, dtype=np.float64)
            if array.shape != (n,):
                raise ValueError(f"expected {n} segment angles, got shape {array.shape}")
            angles = array.tolist()
        low = self._min_deg
        high = self._max_deg
        return [low if a < low else high if a > high else a for a in angles]

    def _contact_at_width(self, width_mm: float) -> float:
        """``contact_angle_deg`` of a wall width, remembered (a course has few widths)."""
        contact = self._contact_of_width.get(width_mm)
        if contact is None:
            contact = float(contact_angle_deg(width_mm, self.params.geometry))
            self._contact_of_width[width_mm] = contact
        return contact

    def _set_actual(self, actual: tuple[float, ...]) -> None:
        self._actual = actual
        self._centres = self._body_centres(actual)
        self._contact = self._uniform_contact

    def _body_centres(self, angles_deg: Sequence[float]) -> list[float]:
        """``body_centres_mm`` on floats, in the same order of operations."""
        double_link = self._double_link_mm
        joint = self._joint_mm
        prefix = 0.0
        centres = []
        for angle in angles_deg:
            length = double_link * math.cos(angle * _HALF_RAD_PER_DEG)
            centres.append(prefix + 0.5 * length)
            prefix = prefix + (length + joint)
        return centres

    # ----------------------------------------------------------------------------------------
    # Forces and motion

    def place(self, segment: int, angle_deg: float) -> None:
        """A hand puts a segment at ``angle_deg`` (clipped to the geometry, and to its wall):
        its free and actual angle both; the tail stays where it is."""
        free = list(self._free)
        free[segment] = self.clip(float(angle_deg))
        self._free = tuple(free)
        self._set_actual(self._free)
        contact = self.contact_deg
        self._set_actual(
            tuple(self.clip(min(f, c)) for f, c in zip(self._free, contact, strict=True))
        )

    def relax(self, segment: int) -> None:
        """A segment nothing drives rests where it is: its free angle becomes its actual angle."""
        free = list(self._free)
        free[segment] = self._actual[segment]
        self._free = tuple(free)

    def weights_n(
        self,
        free_angles_deg: npt.ArrayLike | None = None,
        torque_cap_nm: npt.ArrayLike | None = None,
        limp: npt.ArrayLike | None = None,
        pressing_torques_nm: npt.ArrayLike | None = None,
        unwalled: npt.ArrayLike | None = None,
    ) -> FloatArray:
        """Friction weights at the current position (default: the body's own free angles).

        The arguments are those of ``advance``; nothing moves.
        """
        n = self._n
        free = self._free if free_angles_deg is None else self._clipped(free_angles_deg)
        weights = self._weights(
            free,
            self._walls(None if unwalled is None else _per_segment(unwalled, n, np.bool_)),
            None if torque_cap_nm is None else _per_segment(torque_cap_nm, n, np.float64),
            None if limp is None else _per_segment(limp, n, np.bool_),
            None
            if pressing_torques_nm is None
            else _per_segment(pressing_torques_nm, n, np.float64),
        )
        return np.array(weights, dtype=np.float64)

    def _walls(self, unwalled: Sequence[bool] | None) -> Sequence[float]:
        """Where the walls stop each segment: its contact angle, +inf where unwalled."""
        contact = self.contact_deg
        if unwalled is None or not any(unwalled):
            return contact
        return [math.inf if u else c for u, c in zip(unwalled, contact, strict=True)]

    def _weights(
        self,
        free: Sequence[float],
        walls: Sequence[float],
        caps: Sequence[float] | None,
        limp: Sequence[bool] | None,
        torques: Sequence[float] | None,
    ) -> list[float]:
        """``friction_weights_n`` on floats, in the same order of operations."""
        drag = self._drag_n
        weights = []
        for j in range(self._n):
            wall = walls[j]
            phi = free[j]
            # phi > wall implies a finite wall (a reachable one), so the lever below is > 0.
            if phi > wall and not (limp is not None and limp[j]):
                if torques is None:
                    cap = self._max_torque_nm if caps is None else caps[j]
                    torque = SERVOS_PER_SEGMENT * min(self._stiffness * ((phi - wall) * 0.5), cap)
                else:
                    torque = torques[j]
                lever_m = self._lever_m * math.cos(wall * _HALF_RAD_PER_DEG)
                weights.append(self._mu * (max(torque, 0.0) / lever_m))
            else:
                weights.append(drag)
        return weights

    def advance(
        self,
        free_angles_deg: npt.ArrayLike,
        torque_cap_nm: npt.ArrayLike | None = None,
        limp: npt.ArrayLike | None = None,
        pressing_torques_nm: npt.ArrayLike | None = None,
        unwalled: npt.ArrayLike | None = None,
    ) -> float:
        """One sub-step: the servos now command ``free_angles_deg``; move; return dtail in mm.

        Contact angles come from the positions at the start of the sub-step; the actual angles
        become ``min(free, contact)``; the weights are those after the move. Limp segments keep
        their previous free angle and never press; ``unwalled`` segments (a broken link) are not
        stopped by the wall and never press. ``pressing_torques_nm`` (summed per segment)
        replaces the uniform-servo torque formula for a servo-level caller.
        """
        n = self._n
        return self._advance(
            self._clipped(free_angles_deg),
            None if torque_cap_nm is None else _per_segment(torque_cap_nm, n, np.float64),
            None if limp is None else _per_segment(limp, n, np.bool_),
            None
            if pressing_torques_nm is None
            else _per_segment(pressing_torques_nm, n, np.float64),
            None if unwalled is None else _per_segment(unwalled, n, np.bool_),
        )

    def _advance(
        self,
        free: list[float],
        caps: Sequence[float] | None,
        limp: Sequence[bool] | None,
        torques: Sequence[float] | None,
        unwalled: Sequence[bool] | None,
    ) -> float:
        """``advance`` with its arguments as lists, the free angles already clipped."""
        if limp is not None:
            previous = self._free
            free = [previous[j] if limp[j] else free[j] for j in range(self._n)]
        walls = self._walls(unwalled)
        low = self._min_deg
        high = self._max_deg
        # clip(min(free, wall)), unrolled (this is the simulator's innermost loop).
        actual = tuple(
            [
                low if (a := f if f < w else w) < low else high if a > high else a
                for f, w in zip(free, walls, strict=True)
            ]
        )
        self._free = tuple(free)
        if actual == self._actual:
            return 0.0
        old = self._centres
        centres = self._body_centres(actual)
        moves = [c - o for c, o in zip(centres, old, strict=True)]
        dtail = -weighted_median_scalar(moves, self._weights(free, walls, caps, limp, torques))
        self._tail += dtail
        self._actual = actual
        self._centres = centres
        self._contact = self._uniform_contact
        return dtail

    def transition(
        self,
        target_deg: npt.ArrayLike,
        torque_cap_nm: npt.ArrayLike | None = None,
        limp: npt.ArrayLike | None = None,
        unwalled: npt.ArrayLike | None = None,
    ) -> tuple[float, float]:
        """Move the free angles to ``target_deg`` at the servo speed limit, sub-stepped.

        Returns (tail displacement in mm, duration in s). Limp segments do not move; unwalled
        ones are not stopped by the wall.
        """
        n = self._n
        caps = None if torque_cap_nm is None else _per_segment(torque_cap_nm, n, np.float64)
        limp_list = None if limp is None else _per_segment(limp, n, np.bool_)
        unwalled_list = None if unwalled is None else _per_segment(unwalled, n, np.bool_)
        start = self._free
        target = self._clipped(target_deg)
        if limp_list is not None:
            target = [a if held else b for a, b, held in zip(start, target, limp_list, strict=True)]
        max_change = max(abs(b - a) for a, b in zip(start, target, strict=True))
        n_substeps = substep_count(max_change, self.params.substep_deg)
        displacement = 0.0
        for k in range(1, n_substeps + 1):
            # free_angles_at on floats: a + sign(b - a) min(|b - a|, progress), b once arrived.
            progress = max_change * k / n_substeps
            free = [
                b if abs(b - a) <= progress else a + progress if b > a else a - progress
                for a, b in zip(start, target, strict=True)
            ]
            displacement += self._advance(free, caps, limp_list, None, unwalled_list)
        return displacement, float(transition_duration_s(max_change, self.params))
