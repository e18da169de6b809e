"""Ordering the scanning waypoints: a travelling-salesman path (paper, Eq. 9).

The cost of moving between two joint poses is the paper's weighted absolute
joint travel ``J = k |(d theta1, d theta2, d d3)|`` with ``k = [1, 1, 10]``.
The paper does not state units; here the weights apply to **degrees** for
``theta1``/``theta2`` and **millimetres** for ``d3``::

    cost = 1 * |d theta1|_deg + 1 * |d theta2|_deg + 10 * |d d3|_mm

so a cost unit is "one degree of joint rotation" and 0.1 mm of insertion
costs as much as one degree. ``theta4`` (roll) is not in the cost: the fibre
is on the shaft axis and the roll does not change what it sees.

The tour starts at the current pose and ends at any waypoint (an *open*
path, no return). Solvers:

* :func:`solve_exact` -- Held-Karp dynamic programme over subsets, for at
  most :data:`EXACT_MAX_NODES` waypoints: the optimum, in float costs.
* :func:`solve_fast_tsp` -- ``fast_tsp.find_tour`` (MIT; integer costs
  0..65535, symmetric, closed tours). The open path with a fixed start is a
  closed tour over the waypoints plus a dummy node ``D`` with ``c(D, start)
  = 0`` and ``c(D, i) = B`` for every waypoint, ``B`` = largest edge + 1: a
  tour where ``D`` is not next to the start can always be shortened by moving
  ``D`` there (the change is ``c(a, b) - c(s, x) - B < 0``), so every optimal
  (and every Or-opt-optimal) tour has ``start, ..., end, D`` and its cost is
  ``B`` plus the path's. Costs are scaled so the largest edge maps to
  :data:`_INT_EDGE_MAX` and rounded: each edge is off by at most half a unit,
  so the path found is within ``n / scale`` cost units of the float optimum
  (``Tour.quantisation_bound``). The result is then polished in float costs.
* :func:`polish` -- deterministic 2-opt and Or-opt (segments of 1-3, either
  direction) in float costs, best improvement first; also the whole of the
  reproducible :func:`solve_local` (serpentine start + polish) that the
  planner actor uses, because ``fast_tsp`` works to a wall-clock budget with
  its own random seeds and so is not reproducible run to run.
* :func:`lower_bound` -- the Held-Karp 1-tree bound (subgradient ascent on
  node penalties) of the same dummy-node instance: a proven bound, so a
  tour's gap to the unknown optimum is at most ``cost / bound - 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import minimum_spanning_tree

JOINT_WEIGHTS: tuple[float, float, float] = (1.0, 1.0, 10.0)  # paper: k = [1, 1, 10]
WEIGHT_UNITS: tuple[str, str, str] = ("deg", "deg", "mm")  # what each weight multiplies
_UNIT_FROM_SI = np.array([180.0 / np.pi, 180.0 / np.pi, 1e3])  # rad->deg, rad->deg, m->mm
EXACT_MAX_NODES = 12  # Held-Karp: 2^12 * 12 states, ~50 ms in numpy
FAST_TSP_MAX_NODES = 5000  # a 5000-node int matrix is 100 MB in Python ints; plenty here
_INT_EDGE_MAX = 32767  # largest scaled edge; B = 32768 keeps every entry <= 65535
_POLISH_MAX_MOVES = 200_000  # each improving move lowers the cost: this bounds the loop
_OR_OPT_SEGMENTS = (1, 2, 3)
_EPS = 1e-9

assert 2 * _INT_EDGE_MAX + 1 <= 65535


@dataclass(frozen=True)
class Tour:
    """An ordered visit of the waypoints from the start pose.

    Attributes
    ----------
    order : (n,) int
        Waypoint indices in visiting order (the start is not included).
    cost : float
        Weighted joint travel from the start through ``order`` (cost units,
        see the module docstring).
    method : str
        Which solver produced it.
    exact : bool
        True when ``cost`` is proven optimal (Held-Karp).
    quantisation_bound : float
        Bound on the cost lost to integer rounding inside ``fast_tsp``
        (0 when no rounding was involved).
    """

    order: NDArray[np.int64]
    cost: float
    method: str
    exact: bool = False
    quantisation_bound: float = 0.0


def _as_poses(q: ArrayLike, name: str) -> NDArray[np.float64]:
    a = np.asarray(q, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise ValueError(f"{name}: expected (n, 3) or (n, 4) joints, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains non-finite values")
    return a[:, :3]


def _check_weights(weights: ArrayLike) -> NDArray[np.float64]:
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (3,) or not np.all(np.isfinite(w)) or not np.all(w >= 0) or not np.any(w > 0):
        raise ValueError(f"weights: expected three non-negative weights, not all 0, got {w}")
    return w


def joint_costs(
    start_q: ArrayLike, q: ArrayLike, weights: ArrayLike = JOINT_WEIGHTS
) -> NDArray[np.float64]:
    """Weighted joint-travel cost matrix; node 0 is the start, node ``i + 1`` waypoint ``i``.

    Parameters
    ----------
    start_q : (4,) or (3,) float
        Current pose (theta1_rad, theta2_rad, d3_m[, theta4_rad]).
    q : (n, 4) or (n, 3) float
        Waypoint joints, SI.
    weights : (3,) float
        Per-degree, per-degree and per-millimetre weights (paper: 1, 1, 10).

    Returns
    -------
    ndarray, shape (n + 1, n + 1)
        Symmetric, zero diagonal, satisfies the triangle inequality (L1).
    """
    s = np.asarray(start_q, dtype=np.float64).reshape(1, -1)
    nodes = np.vstack([_as_poses(s, "start_q"), _as_poses(q, "q")])
    scaled = nodes * _UNIT_FROM_SI * _check_weights(weights)
    return np.abs(scaled[:, None, :] - scaled[None, :, :]).sum(axis=-1)


def path_cost(costs: ArrayLike, order: ArrayLike) -> float:
    """Cost of the path ``0 -> order[0] -> order[1] ...`` (node indices of ``costs``)."""
    c = np.asarray(costs, dtype=np.float64)
    path = np.concatenate([[0], np.asarray(order, dtype=np.int64)])
    return float(np.sum(c[path[:-1], path[1:]]))


def _check_costs(costs: ArrayLike) -> NDArray[np.float64]:
    c = np.asarray(costs, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] < 1:
        raise ValueError(f"costs: expected a square (n+1, n+1) matrix, got {c.shape}")
    if not np.all(np.isfinite(c)) or np.any(c < 0):
        raise ValueError("costs: expected finite non-negative entries")
    if not np.allclose(c, c.T, rtol=0, atol=1e-9 * max(1.0, float(c.max()))):
        raise ValueError("costs: expected a symmetric matrix")
    return c


def solve_exact(costs: ArrayLike) -> Tour:
    """Optimal open path from node 0 through every node (Held-Karp DP).

    Parameters
    ----------
    costs : (n + 1, n + 1) float
        Node 0 is the start; at most :data:`EXACT_MAX_NODES` further nodes.
    """
    c = _check_costs(costs)
    n = c.shape[0] - 1
    if n > EXACT_MAX_NODES:
        raise ValueError(f"costs: exact solve is for <= {EXACT_MAX_NODES} waypoints, got {n}")
    if n == 0:
        return Tour(np.zeros(0, np.int64), 0.0, "held-karp", exact=True)
    w = c[1:, 1:]
    full = (1 << n) - 1
    dp = np.full((1 << n, n), np.inf)
    parent = np.full((1 << n, n), -1, dtype=np.int64)
    dp[1 << np.arange(n), np.arange(n)] = c[0, 1:]
    bits = (np.arange(1 << n)[:, None] >> np.arange(n)) & 1
    for mask in range(1, full + 1):
        row = dp[mask]
        if not np.isfinite(row).any():
            continue
        out = np.flatnonzero(bits[mask] == 0)
        if out.size == 0:
            continue
        # best predecessor j in mask for each next node k
        cand = row[:, None] + w[:, out]
        j_best = np.argmin(cand, axis=0)
        val = cand[j_best, np.arange(out.size)]
        nxt = mask | (1 << out)
        better = val < dp[nxt, out]
        dp[nxt[better], out[better]] = val[better]
        parent[nxt[better], out[better]] = j_best[better]
    end = int(np.argmin(dp[full]))
    order = []
    mask, k = full, end
    for _ in range(n):
        order.append(k)
        pk = int(parent[mask, k])
        mask ^= 1 << k
        k = pk
    return Tour(np.array(order[::-1], dtype=np.int64), float(dp[full, end]), "held-karp",
                exact=True)


def _dummy_instance(c: NDArray[np.float64]) -> tuple[NDArray[np.int64], float]:
    """Integer closed-tour instance with the dummy node appended, and the scale used."""
    n1 = c.shape[0]
    cmax = float(c.max())
    scale = _INT_EDGE_MAX / cmax if cmax > 0 else 1.0
    ci = np.rint(c * scale).astype(np.int64)
    big = int(ci.max()) + 1
    full = np.zeros((n1 + 1, n1 + 1), dtype=np.int64)
    full[:n1, :n1] = ci
    full[n1, 1:n1] = big
    full[1:n1, n1] = big
    return full, scale


def _open_from_closed(tour: list[int], dummy: int) -> NDArray[np.int64]:
    """Waypoint order (1-based nodes) from a closed tour containing node 0 and the dummy."""
    t = np.asarray(tour, dtype=np.int64)
    t = np.roll(t, -int(np.flatnonzero(t == 0)[0]))
    if t[-1] != dummy:  # start ... D ... : orient so the dummy follows the end
        t = np.concatenate([[0], t[1:][::-1]])
    if t[-1] != dummy:
        # D not adjacent to the start: cut the path at D and keep it anyway;
        # polish() repairs the order (see module docstring).
        k = int(np.flatnonzero(t == dummy)[0])
        t = np.concatenate([t[:k], t[k + 1:], [dummy]])
    return t[1:-1]


def solve_fast_tsp(costs: ArrayLike, time_limit_s: float = 0.5, polish_result: bool = True
                   ) -> Tour:
    """Open path from node 0 with ``fast_tsp`` (then float polishing).

    Parameters
    ----------
    costs : (n + 1, n + 1) float
        Node 0 is the start.
    time_limit_s : float
        Wall-clock budget handed to ``fast_tsp.find_tour`` (> 0).
    polish_result : bool
        Run :func:`polish` on the result in float costs.
    """
    import fast_tsp

    c = _check_costs(costs)
    n = c.shape[0] - 1
    if not (np.isfinite(time_limit_s) and time_limit_s > 0):
        raise ValueError(f"time_limit_s: expected > 0, got {time_limit_s}")
    if n > FAST_TSP_MAX_NODES:
        raise ValueError(f"costs: at most {FAST_TSP_MAX_NODES} waypoints, got {n}")
    if n <= 1:
        return Tour(np.arange(n, dtype=np.int64), path_cost(c, np.arange(n) + 1), "trivial",
                    exact=True)
    full, scale = _dummy_instance(c)
    tour = fast_tsp.find_tour(full, duration_seconds=float(time_limit_s), max_threads=1)
    nodes = _open_from_closed(tour, dummy=n + 1)
    if polish_result:
        nodes = _polish_nodes(c, nodes)
    return Tour(nodes - 1, path_cost(c, nodes), "fast_tsp" + ("+polish" if polish_result else ""),
                quantisation_bound=float(n / scale))


def serpentine_order(q: ArrayLike) -> NDArray[np.int64]:
    """Boustrophedon order of grid waypoints: by theta1 rows, theta2 alternating.

    Rows are found by gaps in the sorted theta1 values larger than half the
    largest gap, so a calibrated arm's IK angles, scattered slightly about
    their grid row, still fall in it.
    """
    a = _as_poses(q, "q")
    if a.shape[0] < 2:
        return np.arange(a.shape[0], dtype=np.int64)
    by_t1 = np.argsort(a[:, 0], kind="stable")
    gaps = np.diff(a[by_t1, 0])
    new_row = gaps > 0.5 * float(gaps.max()) if gaps.max() > 0 else np.zeros_like(gaps, bool)
    row_sorted = np.concatenate([[0], np.cumsum(new_row)])
    row_of = np.empty(a.shape[0], dtype=np.int64)
    row_of[by_t1] = row_sorted
    key2 = np.where(row_of % 2 == 0, a[:, 1], -a[:, 1])
    return np.lexsort((key2, row_of)).astype(np.int64)


LOCAL_KICKS = 0  # perturbation rounds by default: measured gain ~1 % for ~1 s, not worth it
_KICK_SPAN = 30  # a double bridge moves segments of at most this many waypoints
_LOCAL_SEED = 20240613  # fixed: the solver must give the same tour for the same input


def nearest_neighbour_order(costs: ArrayLike) -> NDArray[np.int64]:
    """Greedy open path from node 0: always the nearest unvisited node (ties: lowest index)."""
    c = _check_costs(costs)
    n1 = c.shape[0]
    visited = np.zeros(n1, dtype=bool)
    visited[0] = True
    order = np.empty(n1 - 1, dtype=np.int64)
    cur = 0
    for k in range(n1 - 1):
        row = np.where(visited, np.inf, c[cur])
        cur = int(np.argmin(row))
        visited[cur] = True
        order[k] = cur
    return order


def solve_local(costs: ArrayLike, q: ArrayLike, kicks: int = LOCAL_KICKS) -> Tour:
    """Reproducible open path: best of two polished starts, then optional kicks.

    The starts are the nearest-neighbour path from the start pose and the
    serpentine over the grid rows, each polished (:func:`polish`); the
    shorter is kept. Each of ``kicks`` rounds then applies a local double
    bridge (three cuts within :data:`_KICK_SPAN` waypoints, from a generator
    with a fixed seed), polishes, and keeps the result if it is shorter.
    Same input, same tour.

    Parameters
    ----------
    costs : (n + 1, n + 1) float
        From :func:`joint_costs`.
    q : (n, 3) or (n, 4) float
        The waypoints, for the serpentine start.
    kicks : int
        Perturbation rounds, 0..10000.
    """
    c = _check_costs(costs)
    if not 0 <= kicks <= 10_000:
        raise ValueError(f"kicks: expected 0..10000, got {kicks}")
    serp = serpentine_order(q) + 1
    if serp.size != c.shape[0] - 1:
        raise ValueError("q: must have one row per waypoint node of costs")
    # start the serpentine at whichever end is nearer the start pose
    if serp.size and c[0, serp[-1]] < c[0, serp[0]]:
        serp = serp[::-1]
    cands = [_polish_nodes(c, nearest_neighbour_order(c)), _polish_nodes(c, serp)]
    costs_ = [path_cost(c, x) for x in cands]
    k = int(np.argmin(costs_))
    nodes, cost = cands[k], costs_[k]
    rng = np.random.default_rng(_LOCAL_SEED)
    m = nodes.size
    for _ in range(kicks if m >= 8 else 0):
        a = int(rng.integers(0, m - 3))
        span = min(_KICK_SPAN, m - a)
        b, cc = sorted(a + rng.choice(np.arange(1, span), size=2, replace=False))
        trial = np.concatenate([nodes[:a], nodes[b:cc], nodes[a:b], nodes[cc:]])
        trial = _polish_nodes(c, trial)
        trial_cost = path_cost(c, trial)
        if trial_cost < cost - 1e-12:
            nodes, cost = trial, trial_cost
    return Tour(nodes - 1, cost, "local:" + ("nearest" if k == 0 else "serpentine")
                + "+polish" + (f"+{kicks}kicks" if kicks else ""))


def polish(costs: ArrayLike, order: ArrayLike) -> Tour:
    """2-opt and Or-opt local search on an open path from node 0 (float costs)."""
    c = _check_costs(costs)
    nodes = np.asarray(order, dtype=np.int64) + 1
    if sorted(nodes.tolist()) != list(range(1, c.shape[0])):
        raise ValueError("order: expected a permutation of the waypoints")
    nodes = _polish_nodes(c, nodes)
    return Tour(nodes - 1, path_cost(c, nodes), "polish")


def _polish_nodes(c: NDArray[np.float64], nodes: NDArray[np.int64]) -> NDArray[np.int64]:
    """Best-improvement 2-opt / Or-opt over candidate moves until none improves.

    Moves are generated from the :data:`NEIGHBOURS` nearest nodes of the
    nodes whose edges they create (the usual candidate-list restriction),
    so one pass costs O(n K) instead of O(n^2).
    """
    path = np.concatenate([[0], nodes]).astype(np.int64)
    if len(path) < 3:
        return path[1:]
    nb = _neighbour_lists(c)
    tol = -_EPS * (1.0 + float(c.max()))
    for _ in range(_POLISH_MAX_MOVES):
        pos = np.empty(len(path), dtype=np.int64)
        pos[path] = np.arange(len(path))
        d2, mv2 = _best_two_opt(c, path, pos, nb)
        d3, mv3 = _best_or_opt(c, path, pos, nb)
        if min(d2, d3) >= tol:
            break
        if d2 <= d3:
            i, j = mv2
            path[i:j + 1] = path[i:j + 1][::-1].copy()
        else:
            i0, seg, k0, rev = mv3
            segment = path[i0:i0 + seg].copy()
            if rev:
                segment = segment[::-1]
            rest = np.concatenate([path[:i0], path[i0 + seg:]])
            at = k0 + 1 if k0 < i0 else k0 + 1 - seg
            path = np.concatenate([rest[:at], segment, rest[at:]])
    else:
        raise AssertionError("polish: move cap reached without converging")
    return path[1:]


NEIGHBOURS = 10  # candidate neighbours per node (LKH uses 5-10)


def _neighbour_lists(c: NDArray[np.float64]) -> NDArray[np.int64]:
    """The nearest other waypoints of every node (the start is never a candidate)."""
    n1 = c.shape[0]
    k = min(NEIGHBOURS, n1 - 2)
    d = c.copy()
    np.fill_diagonal(d, np.inf)
    d[:, 0] = np.inf
    nb = np.argpartition(d, k - 1, axis=1)[:, :k] if k >= 1 else np.zeros((n1, 0), np.int64)
    return nb.astype(np.int64)


def _edge(c: NDArray[np.float64], a: NDArray[np.int64], b: NDArray[np.int64],
          valid: NDArray[np.bool_]) -> NDArray[np.float64]:
    """``c[a, b]`` where ``valid``, else 0 (edges past the open end cost nothing)."""
    return np.where(valid, c[a, np.where(valid, b, 0)], 0.0)


def _best_two_opt(c: NDArray[np.float64], path: NDArray[np.int64], pos: NDArray[np.int64],
                  nb: NDArray[np.int64]) -> tuple[float, tuple[int, int]]:
    """Best reversal ``path[i..j]`` among candidates; (delta, (i, j))."""
    m = len(path)
    i = np.arange(1, m)
    # new edge (path[i-1], path[j]) with path[j] near path[i-1] ...
    ja = pos[nb[path[i - 1]]]
    # ... or new edge (path[i], path[j+1]) with path[j+1] near path[i]
    jb = pos[nb[path[i]]] - 1
    ii = np.repeat(i, nb.shape[1] * 2)
    jj = np.concatenate([ja, jb], axis=1).ravel()
    ok = jj > ii
    jj = np.where(ok, jj, ii + 1).clip(max=m - 1)
    has_next = jj < m - 1
    nxt = path[np.minimum(jj + 1, m - 1)]
    before = c[path[ii - 1], path[ii]] + _edge(c, path[jj], nxt, has_next)
    after = c[path[ii - 1], path[jj]] + _edge(c, path[ii], nxt, has_next)
    delta = np.where(ok, after - before, np.inf)
    if delta.size == 0:
        return np.inf, (0, 0)
    k = int(np.argmin(delta))
    return float(delta[k]), (int(ii[k]), int(jj[k]))


def _best_or_opt(c: NDArray[np.float64], path: NDArray[np.int64], pos: NDArray[np.int64],
                 nb: NDArray[np.int64]) -> tuple[float, tuple[int, int, int, bool]]:
    """Best move of a segment of 1-3 nodes to a candidate gap; (delta, (i, len, k, reversed))."""
    m = len(path)
    best: tuple[float, tuple[int, int, int, bool]] = (np.inf, (0, 0, 0, False))
    kk_nb = nb.shape[1]
    for seg in _OR_OPT_SEGMENTS:
        if seg >= m - 1:
            break
        i = np.arange(1, m - seg + 1)
        first, last = path[i], path[i + seg - 1]
        has_next = i + seg < m
        nxt = path[np.minimum(i + seg, m - 1)]
        removed = c[path[i - 1], first] + _edge(c, last, nxt, has_next) \
            - _edge(c, path[i - 1], nxt, has_next)
        pf = pos[nb[first]]
        pl = pos[nb[last]]
        # (gap index k, reversed?) for: after a neighbour of first (forward),
        # before a neighbour of first (reversed), after a neighbour of last
        # (reversed), before a neighbour of last (forward)
        k = np.concatenate([pf, pf - 1, pl, pl - 1], axis=1)
        rev = np.repeat(np.array([False, True, True, False]), kk_nb)[None, :]
        rev = np.broadcast_to(rev, k.shape)
        ii = np.broadcast_to(i[:, None], k.shape)
        ok = (k < ii - 1) | (k > ii + seg - 1)
        ok &= k >= 0
        kc = np.clip(k, 0, m - 1)
        pk = path[kc]
        has_k1 = kc + 1 < m
        pk1 = path[np.minimum(kc + 1, m - 1)]
        head = np.where(rev, last[:, None], first[:, None])
        tail = np.where(rev, first[:, None], last[:, None])
        add = c[pk, head] + _edge(c, tail, pk1, has_k1) - _edge(c, pk, pk1, has_k1)
        delta = np.where(ok, add - removed[:, None], np.inf)
        idx = int(np.argmin(delta))
        if delta.flat[idx] < best[0]:
            r, col = np.unravel_index(idx, delta.shape)
            best = (float(delta.flat[idx]), (int(i[r]), seg, int(k[r, col]), bool(rev[r, col])))
    return best


def lower_bound(costs: ArrayLike, iterations: int = 300) -> float:
    """Held-Karp 1-tree lower bound on the open-path optimum from node 0.

    On the dummy-node instance (``c(D, 0) = 0``, ``c(D, i) = B``) a
    Hamiltonian cycle is a 1-tree on the dummy with every degree 2; the
    1-tree minimum with node penalties ``pi`` minus ``2 sum(pi)`` is a lower
    bound for any ``pi``, raised by subgradient ascent (Held & Karp 1971,
    Polyak-style step with a halving schedule). Returns the best bound found
    minus ``B``.

    Parameters
    ----------
    costs : (n + 1, n + 1) float
    iterations : int
        Subgradient steps, 1..5000.
    """
    c = _check_costs(costs)
    if not 1 <= iterations <= 5000:
        raise ValueError(f"iterations: expected 1..5000, got {iterations}")
    n1 = c.shape[0]
    if n1 <= 2:
        return float(c[0, 1]) if n1 == 2 else 0.0
    big = float(c.max()) + 1.0
    pi = np.zeros(n1)
    best = -np.inf
    upper = path_cost(c, _polish_nodes(c, np.arange(1, n1)))
    step_scale = 2.0
    stall = 0
    for _ in range(iterations):
        w = c + pi[:, None] + pi[None, :]
        offset = 1.0 - float(w.min())  # csgraph treats 0 as "no edge"
        tree = minimum_spanning_tree(np.triu(w + offset, 1)).tocoo()
        deg = np.bincount(tree.row, minlength=n1) + np.bincount(tree.col, minlength=n1)
        tree_cost = float(np.sum(w[tree.row, tree.col]))
        # dummy's two edges: to node 0 (cost 0 + pi0) and the cheapest other (B + pi_i)
        d_edges = np.concatenate([[0.0 + pi[0]], big + pi[1:]])
        j = 1 + int(np.argmin(d_edges[1:]))
        bound = tree_cost + d_edges[0] + d_edges[j] - 2.0 * float(pi.sum()) - big
        deg[0] += 1
        deg[j] += 1
        if bound > best + 1e-12:
            best, stall = bound, 0
        else:
            stall += 1
            if stall >= 20:
                step_scale, stall = step_scale / 2.0, 0
        g = deg - 2.0
        gg = float(g @ g)
        if gg == 0.0 or step_scale < 1e-6:
            break
        pi = pi + step_scale * max(upper - bound, 1e-9) / gg * g
    return float(best)
