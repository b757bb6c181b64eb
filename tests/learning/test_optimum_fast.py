"""The exact optimum: Howard's policy iteration against Karp and against brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from learning.mdp import GaitMDP
from learning.optimum import _best_ratio_cycle, max_mean_cycle, optimum
from wormcore.params import RobotParams


def simple_cycles(n: int, edges: np.ndarray) -> list[list[int]]:
    """Every simple cycle of a small graph, each once (starting at its smallest node)."""
    cycles = []
    for size in range(1, n + 1):
        for nodes in itertools.permutations(range(n), size):
            if nodes[0] != min(nodes):
                continue
            closed = (*nodes, nodes[0])
            if all(edges[u, v] for u, v in itertools.pairwise(closed)):
                cycles.append(list(nodes))
    return cycles


def mean_of(w: np.ndarray, cycle: list[int]) -> float:
    nodes = np.asarray(cycle)
    return float(w[nodes, np.roll(nodes, -1)].mean())


def ratio_of(disp: np.ndarray, dur: np.ndarray, cycle: list[int]) -> float:
    nodes = np.asarray(cycle)
    nxt = np.roll(nodes, -1)
    return float(disp[nodes, nxt].sum() / dur[nodes, nxt].sum())


def random_graph(rng: np.random.Generator, n: int, density: float) -> np.ndarray:
    w = rng.normal(0.0, 10.0, (n, n))
    if rng.random() < 0.3:  # ties: small integer weights
        w = rng.integers(-3, 4, (n, n)).astype(np.float64)
    w[rng.random((n, n)) > density] = -np.inf
    return w


def test_two_and_three_node_graphs_by_hand():
    # Loops of 1 and 0; the 2-cycle 0 -> 1 -> 0 has mean (5 + 3) / 2 = 4.
    w = np.array([[1.0, 5.0], [3.0, 0.0]])
    for method in ("howard", "karp"):
        mean, cycle = max_mean_cycle(w, method)
        assert mean == pytest.approx(4.0)
        assert cycle == [0, 1]
    # A heavy self-loop beats every longer cycle.
    mean, cycle = max_mean_cycle(np.array([[1.0, 5.0], [3.0, 4.5]]))
    assert mean == pytest.approx(4.5)
    assert cycle == [1]
    # Three nodes, no loops: 0 -> 1 -> 2 -> 0 (mean 2) beats 0 <-> 1 (mean 1.5) and 1 <-> 2 (0).
    ninf = -np.inf
    w3 = np.array([[ninf, 2.0, ninf], [1.0, ninf, 1.0], [3.0, -1.0, ninf]])
    for method in ("howard", "karp"):
        mean, cycle = max_mean_cycle(w3, method)
        assert mean == pytest.approx(2.0)
        assert cycle == [0, 1, 2]


def test_a_graph_without_cycles_is_refused():
    ninf = -np.inf
    dag = np.array([[ninf, 1.0, 2.0], [ninf, ninf, 3.0], [ninf, ninf, ninf]])
    for method in ("howard", "karp"):
        with pytest.raises(ValueError, match="no cycle"):
            max_mean_cycle(dag, method)
    with pytest.raises(ValueError, match="unknown method"):
        max_mean_cycle(dag, "bellman")
    with pytest.raises(ValueError, match="square"):
        max_mean_cycle(np.zeros((2, 3)))


def test_howard_equals_brute_force_on_random_small_graphs():
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(300):
        n = int(rng.integers(1, 7))
        w = random_graph(rng, n, float(rng.uniform(0.3, 1.0)))
        cycles = simple_cycles(n, np.isfinite(w))
        if not cycles:
            with pytest.raises(ValueError, match="no cycle"):
                max_mean_cycle(w)
            continue
        best = max(mean_of(w, c) for c in cycles)
        mean, cycle = max_mean_cycle(w, "howard")
        assert mean == pytest.approx(best, abs=1e-9)
        assert mean_of(w, cycle) == pytest.approx(best, abs=1e-9)  # the cycle is a real one
        assert len(set(cycle)) == len(cycle)
        assert all(np.isfinite(w[u, v]) for u, v in zip(cycle, np.roll(cycle, -1), strict=True))
        checked += 1
    assert checked > 200


def test_howard_equals_karp_on_random_larger_graphs():
    rng = np.random.default_rng(5)
    for _ in range(40):
        n = int(rng.integers(5, 60))
        w = random_graph(rng, n, float(rng.uniform(0.05, 1.0)))
        try:
            karp_mean, karp_cycle = max_mean_cycle(w, "karp")
        except ValueError:
            with pytest.raises(ValueError, match="no cycle"):
                max_mean_cycle(w, "howard")
            continue
        mean, cycle = max_mean_cycle(w, "howard")
        assert mean == pytest.approx(karp_mean, abs=1e-9)
        assert mean_of(w, cycle) == pytest.approx(mean_of(w, karp_cycle), abs=1e-9)


def test_dinkelbach_ratio_equals_brute_force():
    rng = np.random.default_rng(8)
    for _ in range(60):
        n = int(rng.integers(2, 6))
        disp = rng.normal(5.0, 10.0, (n, n))
        dur = rng.uniform(0.05, 0.3, (n, n))
        np.fill_diagonal(disp, 0.0)
        np.fill_diagonal(dur, 0.0)  # standing still takes no time: no self-loops here
        cycles = [c for c in simple_cycles(n, ~np.eye(n, dtype=bool)) if len(c) > 1]
        best = max(ratio_of(disp, dur, c) for c in cycles)
        if best <= 0:  # Dinkelbach from rho = 0 looks for a cycle that moves forward
            continue
        for method in ("howard", "karp"):
            cycle = _best_ratio_cycle(disp, dur, 1e-12, method)
            assert ratio_of(disp, dur, cycle) == pytest.approx(best, rel=1e-9)


@pytest.fixture(scope="module")
def three() -> GaitMDP:
    mdp = GaitMDP(RobotParams(n_segments=3))
    mdp.tables()
    return mdp


@pytest.mark.parametrize("objective", ["mm_per_step", "mm_per_s"])
def test_howard_equals_karp_on_the_three_segment_gait_mdp(three, objective):
    howard = optimum(three, objective)
    karp = optimum(three, objective, method="karp")
    assert howard.mm_per_step == pytest.approx(karp.mm_per_step, abs=1e-9)
    assert howard.mm_per_s == pytest.approx(karp.mm_per_s, abs=1e-9)
    assert howard.objective == objective
    assert howard.mm_per_step > 0 and howard.mm_per_s > 0
    # mm/s is a ratio: the per-second optimum is at least as fast in mm/s as the per-step one.
    other = optimum(three, "mm_per_step" if objective == "mm_per_s" else "mm_per_s")
    if objective == "mm_per_s":
        assert howard.mm_per_s >= other.mm_per_s - 1e-9
    else:
        assert howard.mm_per_step >= other.mm_per_step - 1e-9


def test_one_working_segment_with_two_levels_cannot_crawl():
    # One segment at 0 or 100 deg: three cycles, 0 (stay contracted), 1 (stay expanded) and
    # 0 -> 1 -> 0. A lone segment only changes length about its own centre (the weighted median
    # of one segment is that segment), so going and coming back cancel: the best mean is 0.
    mdp = GaitMDP(RobotParams(n_segments=1), working=(0,), levels_deg=(0.0, 100.0))
    disp, _dur = mdp.tables()
    assert disp[0, 1] != 0.0
    assert disp[0, 1] == pytest.approx(-disp[1, 0], abs=1e-9)
    brute = max(0.0, 0.0, (disp[0, 1] + disp[1, 0]) / 2)
    for method in ("howard", "karp"):
        best = optimum(mdp, method=method)
        assert best.mm_per_step == pytest.approx(brute, abs=1e-9)
        assert abs(best.mm_per_step) < 1e-9


def test_the_optimum_refuses_more_than_four_working_segments():
    with pytest.raises(ValueError, match="at most 4 working segments"):
        optimum(GaitMDP())
    with pytest.raises(ValueError, match="unknown method"):
        optimum(
            GaitMDP(RobotParams(n_segments=1), working=(0,), levels_deg=(0.0, 100.0)),
            method="simplex",
        )
