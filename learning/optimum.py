"""The exact best cyclic gait: the maximum-mean cycle of the transition graph.

The course is uniform and every transition deterministic, so a gait that repeats is a cycle in
the complete directed graph whose nodes are the states and whose edge s -> a carries the
transition's displacement. The best speed any policy can sustain in mm per step is the largest
mean edge weight of a cycle. Two exact algorithms find it:

* Howard's policy iteration (the default), with a certificate of optimality when it stops; should
  it not converge within its iteration bound, Karp's algorithm is used instead;
* Karp's algorithm (``method="karp"``), O(V E), much slower.

In mm per second the objective is a ratio (displacement over duration along the cycle),
maximised by Dinkelbach's iteration over max-mean cycles of displacement - rho x duration;
self-loops (standing still) are excluded there, as they take no time.

Dense tables keep this to k <= 4 working segments (1296 states). docs/learning.md describes both
algorithms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from learning.mdp import GaitMDP

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Largest working-segment count the exact optimum is offered for.
MAX_OPTIMUM_SEGMENTS = 4
#: The maximum-mean-cycle algorithms: Howard's policy iteration (default) and Karp's.
METHODS = ("howard", "karp")
#: Improvement threshold of Howard's iteration, relative to the largest absolute edge weight.
HOWARD_RELATIVE_TOLERANCE = 1e-10


@dataclass(frozen=True)
class CycleResult:
    """A best cycle of states with its speed in both units."""

    cycle: tuple[int, ...]
    mm_per_step: float
    mm_per_s: float
    objective: str


def max_mean_cycle(weights: FloatArray, method: str = "howard") -> tuple[float, list[int]]:
    """(mean, cycle) of the maximum-mean cycle of a dense weight matrix (-inf = no edge).

    ``weights[u, v]`` is the weight of edge u -> v. The cycle is returned as its nodes in order
    (the edge from the last back to the first closes it), rotated to start at its smallest node.
    ``method`` is "howard" (policy iteration, fast) or "karp" (Karp's O(V E) algorithm); both
    are exact. Raises ValueError when the graph has no cycle.
    """
    w = _check_weights(weights)
    if method == "howard":
        mean, cycle, _policy = _howard(w)
        return mean, cycle
    if method == "karp":
        return _karp(w)
    raise ValueError(f"unknown method {method!r}: expected one of {', '.join(METHODS)}")


def _check_weights(weights: FloatArray) -> FloatArray:
    w = np.asarray(weights, dtype=np.float64)
    n = w.shape[0] if w.ndim >= 1 else 0
    if w.shape != (n, n) or n == 0:
        raise ValueError(f"weights must be a non-empty square matrix, got shape {w.shape}")
    if np.isnan(w).any() or np.isposinf(w).any():
        raise ValueError("weights must be finite or -inf (no edge)")
    return w


# ----------------------------------------------------------------------------------- Karp


def _karp(w: FloatArray) -> tuple[float, list[int]]:
    n = w.shape[0]
    d = np.empty((n + 1, n))
    back = np.empty((n + 1, n), dtype=np.int32)
    d[0] = 0.0
    back[0] = -1
    for k in range(1, n + 1):
        cand = d[k - 1][:, None] + w  # cand[u, v]: best k-walk to v whose last edge is u -> v
        back[k] = np.argmax(cand, axis=0)
        d[k] = cand[back[k], np.arange(n)]
    with np.errstate(invalid="ignore"):
        ks = np.arange(n)[:, None]
        ratios = (d[n][None, :] - d[:n]) / (n - ks)
        ratios = np.where(np.isfinite(d[:n]), ratios, np.inf)
    worst = ratios.min(axis=0)
    worst = np.where(np.isfinite(d[n]), worst, -np.inf)
    v = int(np.argmax(worst))
    best = float(worst[v])
    if not np.isfinite(best):
        raise ValueError("the graph has no cycle")
    # Walk back n edges from v at level n; some node repeats; keep the best cycle on the walk.
    walk = [v]
    for k in range(n, 0, -1):
        walk.append(int(back[k][walk[-1]]))
    walk.reverse()  # walk[i] is the node after i edges
    last_seen: dict[int, int] = {}
    best_cycle: list[int] = []
    best_mean = -np.inf
    for i, node in enumerate(walk):
        j = last_seen.get(node)
        if j is not None:
            cycle = walk[j:i]
            mean = _cycle_mean(w, cycle)
            if mean > best_mean:
                best_mean, best_cycle = mean, cycle
        last_seen[node] = i
    return best, _rotate_canonical(best_cycle)


# ----------------------------------------------------------------------------------- Howard


def _howard(w: FloatArray, policy: IntArray | None = None) -> tuple[float, list[int], IntArray]:
    """(mean, cycle, final policy) by Howard's policy iteration, from ``policy`` if given.

    ``policy`` (a successor per node, e.g. the last one of a previous, similar problem) is only
    a starting point: entries that are not edges of ``w`` are replaced by each node's heaviest
    edge. The returned policy has the same convention (-1 for nodes on no cycle's walk).
    """
    n = w.shape[0]
    edges = np.isfinite(w)
    # Nodes whose every walk dead-ends lie on no cycle: drop them, repeatedly.
    alive = np.ones(n, dtype=np.bool_)
    while True:
        keep = alive & (edges & alive[None, :]).any(axis=1)
        if np.array_equal(keep, alive):
            break
        alive = keep
    if not alive.any():
        raise ValueError("the graph has no cycle")
    nodes = np.flatnonzero(alive)
    sub = w if nodes.size == n else w[np.ix_(nodes, nodes)]
    sub_edges = np.isfinite(sub)
    m = sub.shape[0]
    finite = sub[sub_edges]
    tol = HOWARD_RELATIVE_TOLERANCE * max(1.0, float(np.abs(finite).max()))

    start = np.argmax(sub, axis=1).astype(np.int64)  # each node's heaviest edge
    if policy is not None and policy.shape == (n,):
        index_of = np.full(n, -1, dtype=np.int64)
        index_of[nodes] = np.arange(m)
        mapped = np.where(policy[nodes] >= 0, index_of[np.maximum(policy[nodes], 0)], -1)
        usable = (mapped >= 0) & sub_edges[np.arange(m), np.maximum(mapped, 0)]
        start = np.where(usable, mapped, start)
    pi = start
    rows = np.arange(m)
    x: FloatArray | None = None
    buffer = np.empty_like(sub)
    converged = False
    for _ in range(max(100, 2 * m)):
        eta, x = _value_determination(sub, pi, x)
        # 1. Toward a successor whose walk ends in a better cycle.
        np.copyto(buffer, np.broadcast_to(eta[None, :], sub.shape))
        buffer[~sub_edges] = -np.inf
        best = np.argmax(buffer, axis=1)
        better = buffer[rows, best] > eta + tol
        if better.any():
            pi = np.where(better, best, pi)
            continue
        # 2. Among successors of equal eta, toward the largest w(v, u) + x(u).
        np.add(sub, x[None, :], out=buffer)
        buffer[eta[None, :] < eta[:, None] - tol] = -np.inf
        best = np.argmax(buffer, axis=1)
        current = sub[rows, pi] + x[pi]
        better = buffer[rows, best] > current + tol
        if not better.any():
            converged = True
            break
        pi = np.where(better, best, pi)
    if not converged:  # never seen; Karp is exact, only slower
        mean_k, cycle_k = _karp(w)
        return mean_k, cycle_k, np.full(n, -1, dtype=np.int64)
    v = int(np.argmax(eta))
    seen: set[int] = set()
    while v not in seen:
        seen.add(v)
        v = int(pi[v])
    cycle = [v]
    while (u := int(pi[cycle[-1]])) != v:
        cycle.append(u)
    full_policy = np.full(n, -1, dtype=np.int64)
    full_policy[nodes] = nodes[pi]
    cycle_nodes = [int(nodes[c]) for c in cycle]
    return _cycle_mean(w, cycle_nodes), _rotate_canonical(cycle_nodes), full_policy


def _value_determination(
    w: FloatArray, pi: IntArray, x_prev: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """(eta, x) of policy ``pi``: each node's cycle mean and bias (see the module docstring).

    One node of each cycle, its root, keeps its previous bias (0 the first time), so that the
    biases change only where the policy did.
    """
    m = len(pi)
    succ = pi.tolist()
    weight = w[np.arange(m), pi].tolist()
    eta = [0.0] * m
    x = [0.0] * m
    prev = x_prev.tolist() if x_prev is not None else None
    state = [0] * m  # 0 unvisited, 1 on the current walk, 2 done
    for first in range(m):
        if state[first]:
            continue
        walk = []
        v = first
        while state[v] == 0:
            state[v] = 1
            walk.append(v)
            v = succ[v]
        if state[v] == 1:  # the walk closed a new cycle at v
            at = walk.index(v)
            cycle = walk[at:]
            mean = sum(weight[u] for u in cycle) / len(cycle)
            x[v] = prev[v] if prev is not None else 0.0
            eta[v] = mean
            state[v] = 2
            for u in reversed(cycle[1:]):
                x[u] = weight[u] - mean + x[succ[u]]
                eta[u] = mean
                state[u] = 2
            del walk[at:]
        for u in reversed(walk):  # the tree part, nearest the cycle first
            nxt = succ[u]
            eta[u] = eta[nxt]
            x[u] = weight[u] - eta[nxt] + x[nxt]
            state[u] = 2
    return np.array(eta), np.array(x)


# ----------------------------------------------------------------------------------- helpers


def _cycle_mean(w: FloatArray, cycle: list[int]) -> float:
    nodes = np.asarray(cycle)
    return float(w[nodes, np.roll(nodes, -1)].mean())


def _rotate_canonical(cycle: list[int]) -> list[int]:
    if not cycle:
        return cycle
    i = cycle.index(min(cycle))
    return cycle[i:] + cycle[:i]


def optimum(
    mdp: GaitMDP,
    objective: str = "mm_per_step",
    tolerance: float = 1e-9,
    method: str = "howard",
) -> CycleResult:
    """The best cyclic gait of ``mdp`` for ``objective`` ("mm_per_step" or "mm_per_s")."""
    if mdp.k > MAX_OPTIMUM_SEGMENTS:
        raise ValueError(
            f"the exact optimum is computed for at most {MAX_OPTIMUM_SEGMENTS} working segments "
            f"(6^k states, a dense 6^2k table); this MDP has {mdp.k}"
        )
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}: expected one of {', '.join(METHODS)}")
    if objective not in ("mm_per_step", "mm_per_s"):
        raise ValueError(f"unknown objective {objective!r}: expected mm_per_step or mm_per_s")
    disp, dur = mdp.tables()
    if objective == "mm_per_step":
        _mean, cycle = max_mean_cycle(disp, method)
    else:
        cycle = _best_ratio_cycle(disp, dur, tolerance, method)
    per_step, per_s = mdp.cycle_speed(cycle)
    return CycleResult(tuple(cycle), per_step, per_s, objective)


def _best_ratio_cycle(
    disp: FloatArray, dur: FloatArray, tolerance: float, method: str
) -> list[int]:
    n = disp.shape[0]
    no_loops = np.where(np.eye(n, dtype=bool), -np.inf, 0.0)
    rho = 0.0
    cycle: list[int] = []
    policy: IntArray | None = None
    for _ in range(100):
        weights = disp - rho * dur + no_loops
        if method == "howard":
            mean, candidate, policy = _howard(weights, policy)
        else:
            mean, candidate = _karp(weights)
        if cycle and mean <= tolerance:
            break
        nodes = np.asarray(candidate)
        ratio = float(disp[nodes, np.roll(nodes, -1)].sum() / dur[nodes, np.roll(nodes, -1)].sum())
        if cycle and ratio <= rho + tolerance:
            break
        rho, cycle = ratio, candidate
    return cycle
