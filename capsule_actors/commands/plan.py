"""``capsule-actors plan``: scanning waypoints, tour, simulated mapping and cleaning per alpha.

For each trajectory increment alpha (paper Sec. V, "Scanning Trajectory"):
waypoint count, tour cost, planning time, joint travel and tooltip travel,
the scan's duration, and -- with the equatorial mapping simulated on the
scenario's hidden truth -- the localisation error and the capsule modelling
error without and with the intraocular points. Then the cleaning sweep on the
refitted model: covered area fraction and duration.

Human output is in degrees, millimetres and micrometres; ``--json`` (stdout) or
``--json-out FILE`` gives the full result under ``capsule-actors.plan/1``, keys
in docs/cli.md, each saying its unit. Timings are wall-clock on this machine
(``time.perf_counter``), one thread.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from typing import Any

DEFAULT_ALPHA_DEG = 3.0  # the paper's choice
TOUR_TIME_LIMIT_S = 0.3  # fast_tsp budget; polishing adds ~0.05-0.15 s at alpha = 2 deg
MAX_SWEEP = 12
SCAN_DWELL_S = 0.15  # three found A-scans at 20 Hz per waypoint (mapping.FOUND_PER_WAYPOINT)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "plan", help="scanning waypoints, TSP tour, simulated mapping and cleaning per alpha",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", metavar="FILE", help="scenario TOML (default: phantom)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--alpha", metavar="DEG", help="grid increment in degrees (default 3)")
    group.add_argument("--alpha-sweep", metavar="LIST", help="comma-separated increments, "
                       "e.g. 2,3,4,5")
    add_json_options(parser, "the full result")
    parser.add_argument("--seed", type=int, help="override the scenario seed")
    parser.add_argument("--time-limit", type=float, default=TOUR_TIME_LIMIT_S, metavar="S",
                        help=f"fast_tsp budget per tour (default {TOUR_TIME_LIMIT_S})")
    parser.add_argument("--no-map", action="store_true",
                        help="skip the simulated mapping (and the cleaning that needs it)")
    parser.add_argument("--no-clean", action="store_true", help="skip the cleaning sweep")
    parser.add_argument("--no-axial-correction", action="store_true",
                        help="cleaning feed-forward from the capsule model alone (default: plus "
                             "the scan's measured-minus-modelled tissue distance per aim)")
    parser.add_argument("--sensitivity-rate", type=float, metavar="PER_S",
                        help="cap |d sec(incidence)/dt| of the cleaning sweep (1/s; 0: no cap; "
                             "default cleaning.CORRECTED_SENSITIVITY_RATE_PER_S with the axial "
                             "correction, else DEFAULT_SENSITIVITY_RATE_PER_S)")
    parser.add_argument("--kinematics", choices=("calibrated", "nominal"), default="calibrated",
                        help="link parameters of the planner after the simulated registration: "
                             "calibrated (joint registration + kinematic calibration, default) "
                             "or nominal (registration with the design links)")
    parser.add_argument("--clean-speed", type=float, metavar="MM_S",
                        help="cleaning surface speed in mm/s (default: the measured safe "
                             "speed, cleaning.CORRECTED_SURFACE_SPEED_M_S with the axial "
                             "correction, else DEFAULT_SURFACE_SPEED_M_S)")
    parser.add_argument("--speed-curve", metavar="LIST",
                        help="comma-separated surface speeds in mm/s: simulate the closed "
                             "distance loop over the whole sweep at each (slow: ~10-50 s of "
                             "CPU per speed), report the stand-off error curve and clean at "
                             "the fastest safe one")
    parser.add_argument("--bound", action="store_true",
                        help="also compute the Held-Karp lower bound (slow: ~10-30 s per alpha "
                             "at 2 deg) so the tour's gap to the optimum is proven")
    parser.set_defaults(func=run)


def parse_alphas(alpha: str | None, sweep: str | None) -> list[float]:
    """Alpha values in degrees from the CLI strings; raises BadInput with one line."""
    from capsule_actors.errors import BadInput
    from capsule_actors.planning.waypoints import ALPHA_MAX_RAD, ALPHA_MIN_RAD

    text = sweep if sweep is not None else (alpha if alpha is not None else
                                            str(DEFAULT_ALPHA_DEG))
    where = "--alpha-sweep" if sweep is not None else "--alpha"
    parts = [p.strip() for p in text.split(",")]
    if sweep is None and len(parts) != 1:
        raise BadInput(f"{where}: expected one number, got {text!r} (use --alpha-sweep)")
    if not parts or len(parts) > MAX_SWEEP or any(not p for p in parts):
        raise BadInput(f"{where}: expected 1..{MAX_SWEEP} comma-separated numbers, got {text!r}")
    lo, hi = math.degrees(ALPHA_MIN_RAD), math.degrees(ALPHA_MAX_RAD)
    out = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise BadInput(f"{where}: {p!r} is not a number") from None
        if not math.isfinite(v) or not lo <= v <= hi:
            raise BadInput(f"{where}: {p} deg is out of range ({lo:g}..{hi:g} deg)")
        out.append(v)
    if len(set(out)) != len(out):
        raise BadInput(f"{where}: repeated value in {text!r}")
    return out


def plan_alpha(scene: Any, alpha_deg: float, time_limit_s: float) -> dict[str, Any]:
    """Waypoints and tour for one alpha; timings measured here (the edge)."""
    from capsule_actors.errors import BadInput
    from capsule_actors.planning import tour as tour_mod
    from capsule_actors.planning.waypoints import WaypointConfig, generate_waypoints

    t0 = time.perf_counter()
    wp = generate_waypoints(scene.capsule, scene.pupil, scene.oct_from_base, scene.params,
                            scene.limits, WaypointConfig(math.radians(alpha_deg)), scene.stage_m)
    t1 = time.perf_counter()
    if wp.count == 0:
        raise BadInput(f"alpha {alpha_deg:g} deg: no reachable waypoint on the capsule model "
                       f"({_status_text(wp.status_counts())})")
    costs = tour_mod.joint_costs(scene.start_q, wp.q)
    if wp.count <= tour_mod.EXACT_MAX_NODES:
        tour = tour_mod.solve_exact(costs)
    else:
        tour = tour_mod.solve_fast_tsp(costs, time_limit_s)
    t2 = time.perf_counter()
    order = tour.order
    q = wp.q[order]
    return {"waypoints": wp, "tour": tour, "costs": costs, "q": q,
            "region": wp.region[order], "waypoint_time_s": t1 - t0, "tour_time_s": t2 - t1,
            "planning_time_s": t2 - t0, "n": int(wp.count), "alpha_deg": alpha_deg}


def _status_text(counts: dict[str, int]) -> str:
    return ", ".join(f"{k}: {v}" for k, v in counts.items() if v)


def travel(start_q: Any, q: Any, stage: Any, params: Any, oct_from_base: Any) -> dict[str, float]:
    """Joint travel per joint (deg, mm) and tooltip path length (mm) along the tour."""
    import numpy as np

    from capsule_actors.kinematics import forward_kinematics

    path = np.vstack([start_q, q])
    d = np.abs(np.diff(path, axis=0)).sum(axis=0)
    tips = forward_kinematics(path, params, stage)[:, :3, 3]
    return {"theta1_deg": float(np.degrees(d[0])), "theta2_deg": float(np.degrees(d[1])),
            "d3_mm": float(d[2] * 1e3),
            "tooltip_mm": float(np.linalg.norm(np.diff(tips, axis=0), axis=1).sum() * 1e3)}


def _alpha_record(scene: Any, world: Any, res: dict[str, Any], do_map: bool,
                  bound: bool, rng_factory: Any, scenario: Any) -> tuple[dict[str, Any], Any]:
    import numpy as np

    from capsule_actors.lab.mapping import eye_motion, refit_with_mapping, simulate_mapping
    from capsule_actors.planning import tour as tour_mod
    from capsule_actors.planning.trajectory import point_to_point
    from capsule_actors.planning.waypoints import REGION_EQUATORIAL, REGION_PUPILLARY

    wp, tour = res["waypoints"], res["tour"]
    scan, arrival = point_to_point(scene.start_q, res["q"], scene.limits, dwell_s=SCAN_DWELL_S)
    rec: dict[str, Any] = {
        "alpha_deg": res["alpha_deg"],
        "waypoints": res["n"],
        "waypoints_pupillary": int(np.sum(wp.region == REGION_PUPILLARY)),
        "waypoints_equatorial": int(np.sum(wp.region == REGION_EQUATORIAL)),
        "unreachable": len(wp.unreachable()),
        "grid_status": wp.status_counts(),
        "tour_cost": tour.cost,
        "tour_method": tour.method,
        "tour_exact": tour.exact,
        "tour_quantisation_bound": tour.quantisation_bound,
        "planning_time_s": res["planning_time_s"],
        "waypoint_time_s": res["waypoint_time_s"],
        "tour_time_s": res["tour_time_s"],
        "travel": travel(scene.start_q, res["q"], scene.stage_m, scene.params,
                         scene.oct_from_base),
        "scan_duration_s": scan.duration_s,
    }
    if bound and not tour.exact:
        lb = tour_mod.lower_bound(res["costs"], 200)
        rec["tour_lower_bound"] = lb
        rec["tour_gap_to_bound"] = tour.cost / lb - 1.0 if lb > 0 else None
    model = None
    if do_map:
        motion = eye_motion(scenario, world.eye, scenario.rng("planning.motion"))
        m = simulate_mapping(scene, world, res["q"], res["region"], rng_factory(),
                             arrival_s=arrival, eye_offset_m=motion)
        me = refit_with_mapping(scene, world, m)
        model = (me.refit.ellipsoid, res["q"], m)
        rec["localisation"] = {
            "found": int(m.found.sum()),
            "capsule_behind_lens": int(m.lens_led.sum()),
            "unresolved_behind_lens": int(m.unresolved.sum()),
            "nothing_found": int((~m.found & ~m.unresolved).sum()),
            "ascans": int(m.n_ascans.sum()),
            "rms_um": m.rms_m() * 1e6,
            "pupillary_rms_um": m.rms_m(REGION_PUPILLARY) * 1e6,
            "equatorial_rms_um": m.rms_m(REGION_EQUATORIAL) * 1e6,
        }
        rec["modelling"] = {
            "without_intraocular_at_points_rms_um": me.without_at_points_rms_m * 1e6,
            "with_intraocular_at_points_rms_um": me.with_at_points_rms_m * 1e6,
            "without_intraocular_vs_truth_rms_um": me.without_truth_rms_m * 1e6,
            "with_intraocular_vs_truth_rms_um": me.with_truth_rms_m * 1e6,
            "without_intraocular_vs_truth_pupillary_rms_um":
                me.without_pupillary_truth_rms_m * 1e6,
            "with_intraocular_vs_truth_pupillary_rms_um": me.with_pupillary_truth_rms_m * 1e6,
            "without_intraocular_vs_truth_equatorial_rms_um":
                me.without_equatorial_truth_rms_m * 1e6,
            "with_intraocular_vs_truth_equatorial_rms_um": me.with_equatorial_truth_rms_m * 1e6,
            "intraocular_points": me.n_points,
        }
    joints = [[math.degrees(r[0]), math.degrees(r[1]), r[2] * 1e3, math.degrees(r[3])]
              for r in res["q"].tolist()]
    rec["waypoints_in_visiting_order_deg_deg_mm_deg"] = joints
    rec["unreachable_points_deg"] = [[math.degrees(a), math.degrees(b), why]
                                     for a, b, why in wp.unreachable()]
    return rec, model


def parse_speeds(text: str) -> list[float]:
    """Surface speeds in m/s from a comma-separated mm/s list; raises BadInput."""
    from capsule_actors.errors import BadInput

    parts = [p.strip() for p in text.split(",")]
    if not 1 <= len(parts) <= MAX_SWEEP:
        raise BadInput(f"--speed-curve: expected 1..{MAX_SWEEP} speeds, got {text!r}")
    out = []
    for p in parts:
        try:
            v = float(p)
        except ValueError:
            raise BadInput(f"--speed-curve: {p!r} is not a number") from None
        if not (math.isfinite(v) and 0.1 <= v <= 50.0):
            raise BadInput(f"--speed-curve: {p} mm/s is out of range (0.1..50)")
        out.append(v * 1e-3)
    return out


def _speed_curve_record(scenario: Any, world: Any, scene: Any, plan: Any, cfg: Any,
                        speeds_m_s: list[float]) -> dict[str, Any]:
    from capsule_actors.lab import cleaning_speed as cs

    plant = cs.LoopPlant.from_scenario(scenario, world)
    curve = cs.speed_curve(plan.path_q, plan.path_target_in_oct_m, speeds_m_s, plant,
                           scene.limits, int(scenario.seed), config=cfg,
                           incidence_cos=plan.path_incidence_cos, planner_params=scene.params)
    c = curve.criterion
    return {
        "criterion": {"max_mean_abs_error_um": c.max_mean_abs_error_m * 1e6,
                      "min_distance_mm": c.min_distance_m * 1e3,
                      "min_found_fraction": c.min_found_fraction},
        "safe_speed_mm_s": None if curve.safe_speed_m_s is None
        else curve.safe_speed_m_s * 1e3,
        "runs": [{"speed_mm_s": r.speed_m_s * 1e3, "duration_s": r.duration_s,
                  "mean_abs_error_um": r.mean_abs_error_m * 1e6,
                  "rms_error_um": r.rms_error_m * 1e6,
                  "max_abs_error_um": r.max_abs_error_m * 1e6,
                  "min_distance_mm": r.min_distance_m * 1e3,
                  "open_loop_mean_abs_error_um": r.open_loop_mean_abs_error_m * 1e6,
                  "found_fraction": r.found_fraction,
                  "within_velocity_limits": r.within_velocity_limits,
                  "safe": r.safe(c)} for r in curve.runs],
    }


def _clean_record(scene: Any, mapped: Any, alpha_deg: float, speed_m_s: float | None = None,
                  curve: tuple[Any, Any, list[float]] | None = None,
                  correct: bool = True, sensitivity_rate: float | None = -1.0
                  ) -> dict[str, Any]:
    from capsule_actors.lab.mapping import axial_correction
    from capsule_actors.planning.cleaning import CleaningConfig, plan_cleaning
    from capsule_actors.planning.waypoints import WaypointConfig

    model, q_scan, mapping = mapped
    corr = axial_correction(scene, q_scan, mapping, model) if correct else None
    from capsule_actors.planning.cleaning import (
        CORRECTED_SENSITIVITY_RATE_PER_S,
        CORRECTED_SURFACE_SPEED_M_S,
    )

    if sensitivity_rate is not None and sensitivity_rate < 0:  # the default for the plan
        extra = {} if corr is None else {
            "sensitivity_rate_per_s": CORRECTED_SENSITIVITY_RATE_PER_S}
    else:
        extra = {"sensitivity_rate_per_s": sensitivity_rate}
    if speed_m_s is None and corr is not None:
        speed_m_s = CORRECTED_SURFACE_SPEED_M_S
    cfg = CleaningConfig(working_width_m=scene.tool_diameter_m, surface_speed_m_s=speed_m_s,
                         **extra)
    wcfg = WaypointConfig(math.radians(alpha_deg))
    t0 = time.perf_counter()
    plan = plan_cleaning(model, scene.pupil, scene.oct_from_base, scene.params, scene.limits,
                         wcfg, cfg, scene.stage_m, None if corr is None else corr.at)
    t1 = time.perf_counter()
    curve_rec = None
    if curve is not None:
        curve_rec = _speed_curve_record(curve[0], curve[1], scene, plan, cfg, curve[2])
        if curve_rec["safe_speed_mm_s"] is not None:
            cfg = replace(cfg, surface_speed_m_s=curve_rec["safe_speed_mm_s"] * 1e-3)
            plan = plan_cleaning(model, scene.pupil, scene.oct_from_base, scene.params,
                                 scene.limits, wcfg, cfg, scene.stage_m,
                                 None if corr is None else corr.at)
    traj = plan.trajectory
    rec = {
        "model_from_alpha_deg": alpha_deg,
        "coverage": plan.coverage,
        "coverage_pupillary": plan.coverage_by_region.get(0),
        "coverage_equatorial": plan.coverage_by_region.get(1),
        "mapped_area_mm2": plan.mapped_area_m2 * 1e6,
        "duration_s": traj.duration_s,
        "passes": plan.passes,
        "path_length_mm": plan.path_length_m * 1e3,
        "working_width_mm": cfg.working_width_m * 1e3,
        "pass_spacing_mm": cfg.spacing_m * 1e3,
        "surface_speed_mm_s": cfg.speed_m_s * 1e3,
        "sensitivity_rate_per_s": cfg.sensitivity_rate_per_s,
        "setpoint_rate_hz": traj.rate_hz,
        "setpoints": int(traj.q.shape[0]),
        "within_joint_limits": traj.within_position_limits(scene.limits),
        "within_velocity_limits": traj.within_velocity_limits(scene.limits),
        "planning_time_s": t1 - t0,
        "min_clearance_mm": cfg.min_clearance_m * 1e3,
        "unrestricted_area_mm2": _finite_or_none(plan.unrestricted_area_m2 * 1e6),
        "unrestricted_coverage": _finite_or_none(plan.unrestricted_coverage),
        "slow_axis": plan.slow_axis,
        "axial_correction": corr is not None,
        "axial_correction_rms_um": None if corr is None
        else float(math.sqrt(float((corr.offset_m ** 2).mean())) * 1e6),
    }
    if curve_rec is not None:
        rec["speed_curve"] = curve_rec
    return rec


def _registration_record(reg: Any) -> dict[str, Any]:
    return {"kinematics": reg.kinematics, "poses": reg.n_poses,
            "residual_rms_um": reg.residual_rms_m * 1e6,
            "true_tip_error_rms_um": _finite_or_none(reg.tip_error_rms_m * 1e6),
            "check_poses": reg.n_check, "identified": list(reg.identified)}


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


WEIGHTS_DOC = {
    "k": [1.0, 1.0, 10.0],
    "applies_to": ["|dtheta1| in deg", "|dtheta2| in deg", "|dd3| in mm"],
    "cost": "|dtheta1|_deg + |dtheta2|_deg + 10 |dd3|_mm (theta4 not weighted)",
    "tour": "open path from the current pose, no return",
}


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput, ScenarioError
    from capsule_actors.lab.mapping import scene_from_scenario

    alphas = parse_alphas(args.alpha, args.alpha_sweep)
    if not (math.isfinite(args.time_limit) and 0.01 <= args.time_limit <= 600):
        raise BadInput(f"--time-limit: expected 0.01..600 s, got {args.time_limit}")
    speed = None
    if args.clean_speed is not None:
        if not (math.isfinite(args.clean_speed) and 0.1 <= args.clean_speed <= 50.0):
            raise BadInput(f"--clean-speed: expected 0.1..50 mm/s, got {args.clean_speed}")
        speed = args.clean_speed * 1e-3
    speeds = parse_speeds(args.speed_curve) if args.speed_curve else None
    if args.sensitivity_rate is not None and not (
            math.isfinite(args.sensitivity_rate) and 0 <= args.sensitivity_rate <= 100):
        raise BadInput(f"--sensitivity-rate: expected 0..100 /s, got {args.sensitivity_rate}")
    scenario = load_scenario(args.scenario, seed=args.seed)
    check_json_out(args)
    try:
        scene, world = scene_from_scenario(scenario, args.kinematics)
    except ValueError as exc:
        raise ScenarioError(f"{args.scenario or 'built-in phantom'}: {exc}") from None
    records, models = [], {}
    for a in alphas:
        try:
            res = plan_alpha(scene, a, args.time_limit)
            rec, model = _alpha_record(scene, world, res, not args.no_map, args.bound,
                                       lambda: scenario.rng("planning.ascan"), scenario)
        except ValueError as exc:
            raise BadInput(f"alpha {a:g} deg: {exc}") from None
        records.append(rec)
        models[a] = model
    out: dict[str, Any] = {"scenario": args.scenario or "built-in phantom",
                           "eye_kind": scenario.eye.kind, "seed": scenario.seed,
                           "weights": WEIGHTS_DOC, "tour_time_limit_s": args.time_limit,
                           "registration": _registration_record(scene.registration),
                           "alphas": records}
    if not args.no_map and not args.no_clean:
        a_clean = DEFAULT_ALPHA_DEG if DEFAULT_ALPHA_DEG in models else alphas[0]
        try:
            rate = -1.0 if args.sensitivity_rate is None else (
                None if args.sensitivity_rate == 0 else args.sensitivity_rate)
            out["cleaning"] = _clean_record(
                scene, models[a_clean], a_clean, speed,
                None if speeds is None else (scenario, world, speeds),
                correct=not args.no_axial_correction, sensitivity_rate=rate)
        except ValueError as exc:
            raise BadInput(f"cleaning: {exc}") from None
    if not emit_json(args, schema_name("plan"), out):
        _print_human(out, sys.stdout)
    return 0


def _print_human(out: dict[str, Any], err: Any) -> None:
    print(f"scenario: {out['scenario']} ({out['eye_kind']}, seed {out['seed']}); cost = "
          f"{out['weights']['cost']}", file=err)
    r = out["registration"]
    tip = r["true_tip_error_rms_um"]
    print(f"registration (simulated, {r['poses']} poses, {r['kinematics']} kinematics): "
          f"residual {r['residual_rms_um']:.1f} µm, true tooltip error at "
          f"{r['check_poses']} fresh poses {'-' if tip is None else f'{tip:.1f}'} µm, "
          f"{len(r['identified'])} link parameters identified", file=err)
    head = (f"{'alpha':>6} {'wps':>5} {'pup/eq':>9} {'unr':>4} {'cost':>9} {'plan s':>7} "
            f"{'tip mm':>7} {'scan s':>7} {'loc µm':>7} {'pup/eq µm':>11} {'model w/o->w µm':>16}")
    print(head, file=err)
    for r in out["alphas"]:
        loc = r.get("localisation", {})
        mod = r.get("modelling", {})
        locs = f"{loc['rms_um']:7.1f}" if loc else f"{'-':>7}"
        pe = (f"{loc['pupillary_rms_um']:5.1f}/{loc['equatorial_rms_um']:<5.1f}" if loc
              else f"{'-':>11}")
        ms = (f"{mod['without_intraocular_at_points_rms_um']:7.1f}->"
              f"{mod['with_intraocular_at_points_rms_um']:<7.1f}" if mod else f"{'-':>16}")
        print(f"{r['alpha_deg']:6g} {r['waypoints']:5d} "
              f"{r['waypoints_pupillary']:4d}/{r['waypoints_equatorial']:<4d} "
              f"{r['unreachable']:4d} {r['tour_cost']:9.1f} {r['planning_time_s']:7.3f} "
              f"{r['travel']['tooltip_mm']:7.1f} {r['scan_duration_s']:7.1f} {locs} {pe:>11} "
              f"{ms:>16}", file=err)
        if mod:
            print(f"{'':6} vs the true capsule w/o -> with: pupillary "
                  f"{mod['without_intraocular_vs_truth_pupillary_rms_um']:.1f} -> "
                  f"{mod['with_intraocular_vs_truth_pupillary_rms_um']:.1f} µm, equatorial "
                  f"{mod['without_intraocular_vs_truth_equatorial_rms_um']:.1f} -> "
                  f"{mod['with_intraocular_vs_truth_equatorial_rms_um']:.1f} µm; "
                  f"{loc['found']} points ({loc['capsule_behind_lens']} behind lens material, "
                  f"{loc['unresolved_behind_lens']} dropped: capsule not resolved behind it, "
                  f"{loc['nothing_found']} found nothing)", file=err)
        if "tour_gap_to_bound" in r:
            print(f"{'':6} lower bound {r['tour_lower_bound']:.1f}: gap <= "
                  f"{100 * r['tour_gap_to_bound']:.2f} %", file=err)
    c = out.get("cleaning")
    if c:
        print(f"cleaning (model refitted at alpha {c['model_from_alpha_deg']:g} deg): coverage "
              f"{100 * c['coverage']:.1f} % of {c['mapped_area_mm2']:.1f} mm^2 "
              f"(pupillary {100 * (c['coverage_pupillary'] or 0):.1f} %, equatorial "
              f"{100 * (c['coverage_equatorial'] or 0):.1f} %), duration {c['duration_s']:.1f} s,"
              f" {c['passes']} passes, width {c['working_width_mm']:.2f} mm at up to "
              f"{c['surface_speed_mm_s']:.2f} mm/s"
              + (f" (slower where sec(incidence) changes faster than "
                 f"{c['sensitivity_rate_per_s']:g}/s)" if c.get("sensitivity_rate_per_s")
                 else ""), file=err)
        if c.get("unrestricted_area_mm2") is not None:
            print(f"{'':9}(tooltip clearance {c['min_clearance_mm']:.2f} mm; without it the "
                  f"region is {c['unrestricted_area_mm2']:.1f} mm^2, covered "
                  f"{100 * c['unrestricted_coverage']:.1f} %)", file=err)
        sc = c.get("speed_curve")
        if sc:
            print(f"{'':9}closed-loop stand-off vs speed (safe: mean |d - 1 mm| <= "
                  f"{sc['criterion']['max_mean_abs_error_um']:.0f} µm, d >= "
                  f"{sc['criterion']['min_distance_mm']:.2f} mm):", file=err)
            for r in sc["runs"]:
                print(f"{'':11}{r['speed_mm_s']:5.2f} mm/s {r['duration_s']:6.1f} s  mean "
                      f"{r['mean_abs_error_um']:6.1f} µm  max {r['max_abs_error_um']:6.1f} µm  "
                      f"min {r['min_distance_mm']:.3f} mm  open loop "
                      f"{r['open_loop_mean_abs_error_um']:5.1f} µm  "
                      f"{'safe' if r['safe'] else 'UNSAFE'}", file=err)
            safe = sc["safe_speed_mm_s"]
            print(f"{'':9}fastest safe speed: "
                  f"{'none' if safe is None else f'{safe:.2f} mm/s'}", file=err)
