"""``capsule-actors bench plan``: tour quality and speed, cleaning coverage and duration.

For each scenario (built-in phantom and pig unless ``--scenario``) and each
alpha:

* the planner's tour (``fast_tsp`` at the CLI's budget on one thread, then
  float 2-opt/Or-opt polishing) -- cost and wall time;
* the best tour known: the best of ``--restarts`` runs of ``fast_tsp`` at
  ``--ref-time`` seconds each, each polished, plus the planner's tour;
* a proven lower bound (Held-Karp 1-tree with subgradient ascent), so the gap
  of the best known tour to the unknown optimum is bounded;
* the reproducible solver the planner actor uses (serpentine + polish);
* on random subsets of at most 12 waypoints: the planner's tour against the
  Held-Karp optimum (the gap there is exact).

Then the cleaning sweep on the model refitted after the simulated mapping at
the paper's alpha = 3 deg: coverage and duration. Targets (the issue):
alpha = 2 deg ordered within 1 % of the best known tour in <= 1 s on one
core; cleaning >= 95 % coverage in <= 55 s. The bench prints whether each
holds; it does not fail on them.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

BUILTIN = ("phantom", "pig")
SMALL_TRIALS = 20
BUDGETS_S = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3)


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser("plan", help="tour gap/time per alpha; cleaning coverage",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", metavar="FILE", action="append",
                        help="scenario TOML (repeatable; default: built-in phantom and pig)")
    parser.add_argument("--alpha-sweep", default="2,3,4,5", metavar="LIST",
                        help="comma-separated grid increments in degrees (default 2,3,4,5)")
    parser.add_argument("--ref-time", type=float, default=3.0, metavar="S",
                        help="fast_tsp budget per reference restart (default 3)")
    parser.add_argument("--restarts", type=int, default=3, help="reference restarts (default 3)")
    parser.add_argument("--bound-iterations", type=int, default=300,
                        help="subgradient steps of the lower bound (0: skip; default 300)")
    add_json_options(parser, "the figures")
    parser.set_defaults(func=run)


def _bench_alpha(scene: Any, alpha_deg: float, args: argparse.Namespace) -> dict[str, Any]:
    from capsule_actors.commands.plan import TOUR_TIME_LIMIT_S, plan_alpha
    from capsule_actors.planning import tour as tour_mod

    res = plan_alpha(scene, alpha_deg, TOUR_TIME_LIMIT_S)
    costs, tour = res["costs"], res["tour"]
    best = tour.cost
    ref_costs = []
    for _ in range(args.restarts):
        ref_costs.append(tour_mod.solve_fast_tsp(costs, args.ref_time).cost)
    best = min([best, *ref_costs])
    t0 = time.perf_counter()
    local = tour_mod.solve_local(costs, res["waypoints"].q)
    t_local = time.perf_counter() - t0
    # the smallest fast_tsp budget (one run each) that lands within 1 % of the best known
    to_1pct = None
    for budget in BUDGETS_S:
        t0 = time.perf_counter()
        c_b = tour_mod.solve_fast_tsp(costs, budget).cost
        if c_b <= 1.01 * best:
            to_1pct = {"budget_s": budget, "wall_s": time.perf_counter() - t0,
                       "gap": c_b / best - 1.0}
            break
    rec: dict[str, Any] = {
        "alpha_deg": alpha_deg, "waypoints": res["n"], "tour_cost": tour.cost,
        "tour_method": tour.method, "planning_time_s": res["planning_time_s"],
        "tour_time_s": res["tour_time_s"], "reference_costs": ref_costs, "best_known": best,
        "gap_to_best_known": tour.cost / best - 1.0,
        "local_cost": local.cost, "local_time_s": t_local,
        "local_gap_to_best_known": local.cost / best - 1.0,
        "quantisation_bound": tour.quantisation_bound,
        "within_1pct": to_1pct,
    }
    if args.bound_iterations > 0 and not tour.exact:
        t0 = time.perf_counter()
        lb = tour_mod.lower_bound(costs, args.bound_iterations)
        rec["lower_bound"] = lb
        rec["lower_bound_time_s"] = time.perf_counter() - t0
        rec["best_known_gap_to_bound"] = best / lb - 1.0 if lb > 0 else None
    return rec


def _bench_small(scene: Any, rng: Any) -> dict[str, Any]:
    """Planner tour vs Held-Karp on random <= 12-waypoint subsets of the alpha = 3 grid."""
    import numpy as np

    from capsule_actors.planning import tour as tour_mod
    from capsule_actors.planning.waypoints import WaypointConfig, generate_waypoints

    wp = generate_waypoints(scene.capsule, scene.pupil, scene.oct_from_base, scene.params,
                            scene.limits, WaypointConfig(math.radians(3.0)), scene.stage_m)
    gaps = []
    for _ in range(SMALL_TRIALS):
        n = int(rng.integers(4, tour_mod.EXACT_MAX_NODES + 1))
        idx = rng.choice(wp.count, size=n, replace=False)
        c = tour_mod.joint_costs(scene.start_q, wp.q[idx])
        exact = tour_mod.solve_exact(c).cost
        heur = tour_mod.solve_fast_tsp(c, 0.05).cost
        gaps.append(heur / exact - 1.0)
    g = np.asarray(gaps)
    return {"trials": SMALL_TRIALS, "max_gap": float(g.max()), "mean_gap": float(g.mean()),
            "equal_to_optimum": int(np.sum(g <= 1e-9))}


def _bench_cleaning(scene: Any, world: Any, scenario: Any) -> dict[str, Any]:
    from capsule_actors.commands.plan import TOUR_TIME_LIMIT_S, _clean_record, plan_alpha
    from capsule_actors.lab.mapping import refit_with_mapping, simulate_mapping

    res = plan_alpha(scene, 3.0, TOUR_TIME_LIMIT_S)
    m = simulate_mapping(scene, world, res["q"], res["region"], scenario.rng("planning.ascan"))
    me = refit_with_mapping(scene, world, m)
    rec = _clean_record(scene, (me.refit.ellipsoid, res["q"], m), 3.0)
    rec["modelling"] = {
        "without_intraocular_at_points_rms_um": me.without_at_points_rms_m * 1e6,
        "with_intraocular_at_points_rms_um": me.with_at_points_rms_m * 1e6,
        "without_intraocular_vs_truth_rms_um": me.without_truth_rms_m * 1e6,
        "with_intraocular_vs_truth_rms_um": me.with_truth_rms_m * 1e6,
    }
    rec["localisation_rms_um"] = m.rms_m() * 1e6
    return rec


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.commands.plan import parse_alphas
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput, ScenarioError
    from capsule_actors.lab.mapping import scene_from_scenario

    alphas = parse_alphas(None, args.alpha_sweep)
    if not (math.isfinite(args.ref_time) and 0.05 <= args.ref_time <= 600):
        raise BadInput(f"--ref-time: expected 0.05..600 s, got {args.ref_time}")
    if not 1 <= args.restarts <= 20:
        raise BadInput(f"--restarts: expected 1..20, got {args.restarts}")
    if not 0 <= args.bound_iterations <= 5000:
        raise BadInput(f"--bound-iterations: expected 0..5000, got {args.bound_iterations}")
    check_json_out(args)
    say = print if not args.json else _quiet
    sources = args.scenario or [None, "pig"]
    out: dict[str, Any] = {"scenarios": []}
    for src in sources:
        if src == "pig":
            from importlib import resources
            path = str(resources.files("capsule_actors").joinpath("data/pig.toml"))
        else:
            path = src
        scenario = load_scenario(path)
        try:
            scene, world = scene_from_scenario(scenario)
        except ValueError as exc:
            raise ScenarioError(f"{path or 'built-in phantom'}: {exc}") from None
        name = src or "phantom"
        say(f"== {name} ({scenario.eye.kind})", flush=True)
        rows = []
        for a in alphas:
            r = _bench_alpha(scene, a, args)
            rows.append(r)
            gb = r.get("best_known_gap_to_bound")
            say(f"alpha {a:g} deg: {r['waypoints']} waypoints, cost {r['tour_cost']:.2f} in "
                  f"{r['planning_time_s']:.3f} s (tour {r['tour_time_s']:.3f} s), best known "
                  f"{r['best_known']:.2f}, gap {100 * r['gap_to_best_known']:.3f} %"
                  + (f", best known <= {100 * gb:.3f} % above optimum" if gb is not None else "")
                  + f"; reproducible local {100 * r['local_gap_to_best_known']:.2f} % "
                  f"in {r['local_time_s']:.3f} s; within 1 % from a "
                  + (f"{r['within_1pct']['budget_s']:g} s budget "
                     f"({r['within_1pct']['wall_s']:.3f} s wall)" if r["within_1pct"]
                     else "budget above 0.3 s"), flush=True)
        small = _bench_small(scene, np.random.default_rng(scenario.seed))
        say(f"small instances (<= 12 waypoints): {small['equal_to_optimum']}/{small['trials']}"
              f" equal to the Held-Karp optimum, max gap {100 * small['max_gap']:.4f} %",
              flush=True)
        clean = _bench_cleaning(scene, world, scenario)
        say(f"cleaning: coverage {100 * clean['coverage']:.1f} % of "
              f"{clean['mapped_area_mm2']:.1f} mm^2, duration {clean['duration_s']:.1f} s; "
              f"modelling error at the intraocular points "
              f"{clean['modelling']['without_intraocular_at_points_rms_um']:.1f} µm without, "
              f"{clean['modelling']['with_intraocular_at_points_rms_um']:.1f} µm with them; vs "
              f"truth {clean['modelling']['without_intraocular_vs_truth_rms_um']:.1f} -> "
              f"{clean['modelling']['with_intraocular_vs_truth_rms_um']:.1f} µm", flush=True)
        two = next((r for r in rows if r["alpha_deg"] == 2.0), None)
        if two is not None:
            ok = two["gap_to_best_known"] <= 0.01 and two["planning_time_s"] <= 1.0
            say(f"target alpha 2 deg within 1 % in <= 1 s: {'holds' if ok else 'DOES NOT hold'}")
        ok_c = clean["coverage"] >= 0.95 and clean["duration_s"] <= 55.0
        say(f"target cleaning >= 95 % in <= 55 s: {'holds' if ok_c else 'DOES NOT hold'}")
        out["scenarios"].append({"name": name, "alphas": rows, "small": small,
                                 "cleaning": clean})
    emit_json(args, schema_name("bench.plan"), out)
    sys.stdout.flush()
    return 0


def _quiet(*_args: Any, **_kwargs: Any) -> None:
    """``print`` under ``--json``: stdout carries the document only."""
