"""Step 3: the fibre offset d_tip from A-scans at pupillary poses (Sec. IV-C)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from capsule_actors.actors.steps.context import DISTANCES_PER_POSE, Script, StepContext
from capsule_actors.actors.steps.poses import ROW_LENS_LED, capsule_distances, visit, waypoints_at

from capsule_actors.planning.waypoints import REGION_PUPILLARY


def fiber_offset(ctx: StepContext) -> Script:
    """Step 3: d_tip from A-scans at pupillary poses vs the corrected V-scan (Sec. IV-C)."""
    wp = waypoints_at(ctx, ctx.config.fiber_alpha_deg)
    pupillary = np.flatnonzero(wp.region == REGION_PUPILLARY)
    n = ctx.config.fiber_poses
    if pupillary.size < 3:
        return False, f"only {pupillary.size} pupillary waypoints", {}
    pick = pupillary[np.linspace(0, pupillary.size - 1, min(n, pupillary.size)).astype(int)]
    yield from ctx.switch_to(1)
    t0_s = ctx.now_ns * 1e-9
    rows, err = yield from visit(ctx, wp.q[pick], DISTANCES_PER_POSE)
    if err:
        return False, err, {}
    t_mid_s = 0.5 * (t0_s + ctx.now_ns * 1e-9)
    r = np.array(rows).reshape(-1, ROW_LENS_LED + 1)
    d_caps, ok = capsule_distances(r)
    if int(ok.sum()) < 3:
        return False, f"only {int(ok.sum())} of {len(rows)} poses gave a capsule distance", {}
    res = yield from ctx.fit("calibrator", "fiber_offset",
                             np.column_stack([r[ok, 0:6], d_caps[ok]]),
                             data2=ctx.results["pc_cloud"])
    v = json.loads(res.values_json)
    v.update(poses=len(rows), lens_led=int((r[:, ROW_LENS_LED] > 0.5).sum()),
             unresolved=int(len(rows) - ok.sum()))
    if res.ok:
        v.update(uncertainty(v, ctx.results, float(np.mean(d_caps[ok])), t_mid_s))
    if not res.ok:
        return False, f"fibre offset fit: {res.reason}", v
    ctx.results["fiber_offset_m"] = float(v["fiber_offset_m"])
    ctx.sensor(ctx.results.get("refractive_index", 1.0), ctx.results["fiber_offset_m"])
    return True, "", v



def uncertainty(fit: dict[str, Any], results: dict[str, Any], distance_m: float,
                t_ascans_s: float) -> dict[str, float]:
    """The fibre offset's standard uncertainty (m) and its parts.

    ``poses``: the fit's own (the poses' scatter). The rest is common to every
    pose, so no number of poses averages it: ``index``, the V-scan's depth in
    the medium less the A-scan distance, scaled by the index's relative std
    (the V-scan and the A-scans both shorten when the index is high);
    ``motion``, the eye's displacement between the V-scan snapshot and the
    A-scans as the refractive step's motion fit describes it: the periodic
    part at an unknown phase (amplitude / sqrt 2) and the OU drift's
    difference over the time between them. Motion amplitudes are optical, as
    the fit reports them, and divided by the index here.
    """
    refr = results.get("refractive_fit", {})
    n = float(results.get("refractive_index", 1.0))
    rel = float(refr.get("refractive_index_std") or 0.0) / max(n, 1e-9)
    depth = float(results.get("capsule", {}).get("medium_depth_m") or 0.0)
    index_m = max(depth - distance_m, 0.0) * rel
    amp_m = float(refr.get("motion_amplitude_m") or 0.0) / n
    drift_m = float(refr.get("drift_std_m") or 0.0) / n
    tau_s = float(refr.get("drift_time_constant_s") or 0.0)
    dt_s = max(t_ascans_s - float(results.get("vscan_s", t_ascans_s)), 0.0)
    rho = float(np.exp(-dt_s / tau_s)) if tau_s > 0 else 0.0
    motion_m = float(np.hypot(amp_m / np.sqrt(2.0), drift_m * np.sqrt(2.0 * (1.0 - rho))))
    poses_m = float(fit.get("fiber_offset_std_m") or 0.0)
    return {"fiber_offset_std_m": float(np.sqrt(poses_m**2 + index_m**2 + motion_m**2)),
            "fiber_offset_std_poses_m": poses_m, "fiber_offset_std_index_m": index_m,
            "fiber_offset_std_motion_m": motion_m}
