"""Step 3: the fibre offset d_tip from A-scans at pupillary poses (Sec. IV-C)."""

from __future__ import annotations

import json

import numpy as np
from capsule_actors.actors.steps.context import DISTANCES_PER_POSE, Script, StepContext
from capsule_actors.actors.steps.poses import ROW_LENS_LED, capsule_distances, visit, waypoints_at

from capsule_actors.planning.waypoints import REGION_PUPILLARY


def fiber_offset(ctx: StepContext) -> Script:
    """Step 3: d_tip from A-scans at pupillary poses vs the corrected V-scan (Sec. IV-C)."""
    wp = waypoints_at(ctx, float(ctx.config.get("fiber_alpha_deg", 3.0)))
    pupillary = np.flatnonzero(wp.region == REGION_PUPILLARY)
    n = int(ctx.config.get("fiber_poses", 20))
    if pupillary.size < 3:
        return False, f"only {pupillary.size} pupillary waypoints", {}
    pick = pupillary[np.linspace(0, pupillary.size - 1, min(n, pupillary.size)).astype(int)]
    yield from ctx.switch_to(1)
    rows, err = yield from visit(ctx, wp.q[pick], DISTANCES_PER_POSE)
    if err:
        return False, err, {}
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
    if not res.ok:
        return False, f"fibre offset fit: {res.reason}", v
    ctx.results["fiber_offset_m"] = float(v["fiber_offset_m"])
    ctx.sensor(ctx.results.get("refractive_index", 1.0), ctx.results["fiber_offset_m"])
    return True, "", v

