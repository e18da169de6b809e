"""Step 2: the V-scan capsule model, imaged deeper while it runs out of the window (Sec. IV-B)."""

from __future__ import annotations

import json

from capsule_actors.actors.steps.context import Script, StepContext

from capsule_actors.imaging.stitching import MAX_EXTRA_VOLUMES, capsule_in_window, keeps_attempt
from capsule_actors.procedure.machine import FitResult, f8_array


def pc_modelling(ctx: StepContext) -> Script:
    """Step 2: V-scan, segmentation, Snell/Fermat correction, ellipsoid fit (Sec. IV-B).

    The rule of :mod:`capsule_actors.imaging.stitching` (the lab's imaging study too):
    while the capsule's A-scans run out of the window in more than
    ``stitching.MAX_TRUNCATED_FRACTION`` of its columns (what was found may be lens
    material with the capsule below the window: a gel-filled eye), the step
    images again with one more volume, the Z actuator half a window deeper
    each, and the modeller stitches them; a failed deeper attempt keeps the
    last good fit.
    """
    cfg = ctx.config
    n_medium = ctx.results.get("refractive_index", 1.0)
    z0 = float(cfg.fov_min_m[2])
    shift = 0.5 * (float(cfg.fov_max_m[2]) - z0)
    z_max = z0 if cfg.z_actuator_range_m is None else cfg.z_actuator_range_m
    params = {"medium_index": n_medium, "cornea_index": cfg.cornea_index}
    yield from ctx.switch_to(2)
    ctx.results["vscan_s"] = ctx.now_ns * 1e-9  # the first volume is taken now
    res: FitResult | None = None
    for k in range(MAX_EXTRA_VOLUMES + 1):
        zs = tuple(z0 + j * shift for j in range(k + 1))
        if zs[-1] > z_max:
            break
        attempt = yield from ctx.fit("modeler", "pc_model", params=dict(params, volumes=k + 1),
                                     volume_z_m=zs)
        if keeps_attempt(None if res is None else res.ok, attempt.ok):
            res = attempt
        if res.ok and capsule_in_window(json.loads(res.values_json).get(
                "capsule_truncated_fraction", 0.0)):
            break
    yield from ctx.switch_to(1)
    assert res is not None
    if not res.ok:
        return False, res.reason, {}
    v = json.loads(res.values_json)
    ctx.results["capsule"] = v
    ctx.results["pc_cloud"] = f8_array(res.data, 3)
    return True, "", {k: v[k] for k in ("center_m", "radii_m", "rotation", "residual_rms_m",
                                        "n_points", "pupil_radius_m", "pupil_source",
                                        "n_volumes", "capsule_truncated_fraction")}
