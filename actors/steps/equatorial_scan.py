"""Step 4: the equatorial scan, the tracker measuring the capsule at waypoints (Sec. IV-D)."""

from __future__ import annotations

from typing import Any

import numpy as np
from capsule_actors.actors.steps.context import Script, StepContext, Wait
from capsule_actors.actors.steps.poses import (
    ROW_FRONT,
    ROW_LENS_LED,
    capsule_distances,
    scene,
    visit,
    waypoints_at,
)

from capsule_actors.calibration.fiber_offset import tissue_points
from capsule_actors.planning.scan_outward import (
    NEIGHBOUR_RADIUS_ALPHA,
    OutwardScan,
    default_band_width_m,
    outward_bands,
    outward_keys,
    outward_order,
)
from capsule_actors.planning.tour import joint_costs, path_cost, solve_local
from capsule_actors.procedure.config import ScanOrder

SCAN_SETTLE_S = 0.1  # the tracker follows a 3-deg hop within one A-scan

def equatorial_scan(ctx: StepContext) -> Script:
    """Step 4: waypoints at alpha = 3 deg, mapped outward, tracker running (Sec. IV-D).

    Order (``scan_order``, default "tsp"): "tsp", one
    tour over all; "outward", bands of increasing lateral distance from the
    V-scan cloud's footprint, a short tour in each
    (:func:`capsule_actors.planning.scan_outward.outward_order`). Stand-off
    (``scan_standoff_correction``, default off): before each waypoint d3 is
    moved by the model error predicted from the capsule distances already
    measured nearby (:class:`~capsule_actors.planning.scan_outward.OutwardScan`).
    """
    cfg = ctx.config
    alpha = cfg.scan_alpha_deg
    wp = waypoints_at(ctx, alpha)
    if wp.count < 3:
        return False, f"only {wp.count} scanning waypoints at {alpha:g} deg", {}
    yield (Wait.JOINTS,)
    capsule, pupil = scene(ctx)
    keys = outward_keys(wp.target_in_oct_m, ctx.results.get("pc_cloud"), pupil.center_m,
                        pupil.axis)
    # solve_local, not fast_tsp: fast_tsp works to a wall-clock budget with its
    # own seeds, so a run and its replay (or two runs) could order differently.
    q0 = ctx.q_now()
    width = default_band_width_m(wp.target_in_oct_m) if cfg.scan_band_width_m is None \
        else cfg.scan_band_width_m
    if cfg.scan_order is ScanOrder.TSP:
        tour = solve_local(joint_costs(q0, wp.q), wp.q)
    else:
        tour = outward_order(q0, wp.q, outward_bands(keys, width))
    order = np.asarray(tour.order)
    cap = cfg.scan_max_waypoints
    # A capped outward scan (--quick) takes every k-th waypoint of the order:
    # still outward, over all bands; the neighbourhood grows with the spacing.
    # ("tsp": the first ones, as before.)
    thinning = 1.0
    if cfg.scan_order is ScanOrder.TSP:
        order = order[:cap]
    elif order.size > cap:
        thinning = order.size / max(cap, 1)
        order = order[np.unique(np.linspace(0, order.size - 1, cap).astype(int))]
    offset = ctx.results.get("fiber_offset_m", 0.0)
    scan = None
    if cfg.scan_standoff_correction:
        spacing = float(np.sqrt(thinning))
        scan = OutwardScan(wp.q[order], keys[order],
                           radius_rad=NEIGHBOUR_RADIUS_ALPHA * float(np.deg2rad(alpha)) * spacing,
                           band_width_m=width * spacing, limits=ctx.limits)
    yield from ctx.switch_to(1)
    # Neighbouring waypoints are 3 deg apart: short hops; 0.1 s settle, 3 A-scans.
    rows, err = yield from visit(ctx, wp.q[order], 3, SCAN_SETTLE_S, 0.8, offset, scan, capsule,
                                  float(np.deg2rad(alpha)))
    ctx.sensor(ctx.results.get("refractive_index", 1.0), offset)
    if err:
        return False, err, {}
    r = np.array(rows).reshape(-1, ROW_LENS_LED + 1)
    d_caps, ok = capsule_distances(r)
    if int(ok.sum()) < 3:
        return False, f"only {int(ok.sum())} of {len(rows)} waypoints gave a capsule " \
                      "distance", {}
    # Capsule points (the surface the V-scan model is of); the cleaning's axial
    # correction uses the front the tracker follows (column ROW_FRONT).
    pts = tissue_points(r[ok, 0:3], r[ok, 3:6], d_caps[ok], offset)
    ctx.results["intraocular_points"] = pts
    ctx.results["scan_rows"] = r
    ctx.results["scan_fiber_offset_m"] = offset
    figures: dict[str, Any] = {
        "waypoints": int(wp.count), "visited": int(order.size), "measured": len(rows),
        "capsule_points": int(ok.sum()), "lens_led": int((r[:, ROW_LENS_LED] > 0.5).sum()),
        # the path visited (the whole tour's cost when not capped)
        "tour_cost": path_cost(joint_costs(q0, wp.q), order + 1), "tour_method": tour.method,
        "standoff_correction": scan is not None,
        # The tool-to-tissue distance the tracker measured at the poses (front).
        "min_measured_standoff_m": float(np.nanmin(r[:, ROW_FRONT] + offset)) if len(r)
        else None}
    if scan is not None:
        figures.update({f"standoff_{k}": v for k, v in scan.figures().items()})
    return True, "", figures

