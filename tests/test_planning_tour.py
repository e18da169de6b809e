"""Tour ordering: cost units, exact DP, fast_tsp open path, polish, bound, determinism."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from test_planning_scene import make_scene

from capsule_actors.planning import tour as T
from capsule_actors.planning.waypoints import WaypointConfig, generate_waypoints


def _random_instance(rng: np.random.Generator, n: int) -> np.ndarray:
    q = np.column_stack([rng.uniform(-1.2, -0.5, n), rng.uniform(-0.4, 0.4, n),
                         rng.uniform(0.005, 0.012, n), np.zeros(n)])
    return T.joint_costs([-0.9, 0.1, 0.008, 0.0], q)


def test_cost_is_degrees_plus_ten_per_millimetre() -> None:
    q = np.array([[np.deg2rad(1.0), 0.0, 0.0, 0.0], [0.0, np.deg2rad(2.0), 0.0, 0.0],
                  [0.0, 0.0, 1e-4, 5.0]])
    c = T.joint_costs(np.zeros(4), q)
    np.testing.assert_allclose(c[0, 1:], [1.0, 2.0, 1.0])  # 0.1 mm = 1 unit; roll is free
    np.testing.assert_allclose(c[1, 2], 3.0)
    np.testing.assert_allclose(c, c.T)


@pytest.mark.parametrize("seed", range(4))
def test_held_karp_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    c = _random_instance(rng, 6)
    best = min(T.path_cost(c, np.array(p) + 1) for p in itertools.permutations(range(6)))
    ex = T.solve_exact(c)
    assert ex.exact
    np.testing.assert_allclose(ex.cost, best, rtol=1e-12)
    np.testing.assert_allclose(T.path_cost(c, ex.order + 1), ex.cost, rtol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_fast_tsp_open_path_is_optimal_on_small_instances(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(5, T.EXACT_MAX_NODES + 1))
    c = _random_instance(rng, n)
    exact = T.solve_exact(c)
    heur = T.solve_fast_tsp(c, 0.05, polish_result=False)
    assert sorted(heur.order.tolist()) == list(range(n))
    # fast_tsp solves <= 20 nodes exactly on the rounded costs: the float cost
    # can exceed the optimum by at most the stated quantisation bound.
    assert heur.cost <= exact.cost + heur.quantisation_bound + 1e-9
    assert heur.cost >= exact.cost - 1e-9


def test_the_path_starts_at_the_start_pose() -> None:
    # Start far from a cluster: an open path must leave the start once only,
    # so its cost is the distance to the nearest end plus the chain.
    q = np.array([[0.0, np.deg2rad(k), 0.0, 0.0] for k in (10, 11, 12, 13, 14, 15)])
    c = T.joint_costs(np.zeros(4), q)
    for tour in (T.solve_exact(c), T.solve_fast_tsp(c, 0.05), T.solve_local(c, q)):
        assert tour.order.tolist() == [0, 1, 2, 3, 4, 5]
        np.testing.assert_allclose(tour.cost, 15.0)


def _grid_costs(alpha_deg: float) -> tuple[np.ndarray, np.ndarray]:
    s = make_scene()
    wp = generate_waypoints(s.capsule, s.pupil, s.oct_from_base, s.params, s.limits,
                            WaypointConfig(np.deg2rad(alpha_deg)), s.stage_m)
    return T.joint_costs(s.start_q, wp.q), wp.q


def test_polish_never_worsens_and_keeps_a_permutation() -> None:
    c, _ = _grid_costs(4.0)
    n = c.shape[0] - 1
    order = np.random.default_rng(1).permutation(n)
    before = T.path_cost(c, order + 1)
    after = T.polish(c, order)
    assert sorted(after.order.tolist()) == list(range(n))
    assert after.cost < before
    np.testing.assert_allclose(after.cost, T.path_cost(c, after.order + 1))


def test_lower_bound_brackets_the_optimum() -> None:
    rng = np.random.default_rng(5)
    for _ in range(3):
        c = _random_instance(rng, 10)
        assert T.lower_bound(c, 200) <= T.solve_exact(c).cost + 1e-9
    c, _ = _grid_costs(4.0)
    tour = T.solve_fast_tsp(c, 0.2)
    lb = T.lower_bound(c, 150)
    assert lb <= tour.cost + 1e-9
    # On this grid the 1-tree bound is tight: the tour is proven within 3 %.
    assert tour.cost / lb - 1.0 < 0.03


def test_local_solver_is_reproducible() -> None:
    c, q = _grid_costs(3.0)
    a, b = T.solve_local(c, q), T.solve_local(c, q)
    assert np.array_equal(a.order, b.order)
    assert a.cost == b.cost


def test_bad_cost_matrices_are_rejected() -> None:
    c = _random_instance(np.random.default_rng(0), 5)
    bad = c.copy()
    bad[0, 1] += 1.0
    with pytest.raises(ValueError, match="symmetric"):
        T.solve_exact(bad)
    with pytest.raises(ValueError, match="exact solve"):
        T.solve_exact(_random_instance(np.random.default_rng(0), T.EXACT_MAX_NODES + 1))
    with pytest.raises(ValueError, match="weights"):
        T.joint_costs(np.zeros(4), np.zeros((2, 4)), weights=(1.0, -1.0, 10.0))
    with pytest.raises(ValueError, match="non-finite"):
        T.joint_costs(np.zeros(4), np.full((2, 4), np.nan))


def test_serpentine_keeps_scattered_rows_together() -> None:
    g1, g2 = np.meshgrid(np.deg2rad(np.arange(-60.0, -40.0, 3.0)),
                         np.deg2rad(np.arange(-20.0, 20.0, 3.0)), indexing="ij")
    q = np.column_stack([g1.ravel(), g2.ravel(), np.full(g1.size, 0.01), np.zeros(g1.size)])
    q[:, :2] += np.random.default_rng(0).normal(0.0, 1e-4, (g1.size, 2))  # calibrated-arm IK
    o = T.serpentine_order(q)
    rows = np.round(np.rad2deg(q[o, 0]) / 3.0)
    assert np.all(np.diff(rows) >= 0)  # one row after the other
    t2 = q[o, 1].reshape(g1.shape)
    assert np.all(np.diff(t2[0]) > 0) and np.all(np.diff(t2[1]) < 0)  # alternating
