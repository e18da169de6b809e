"""Step 6: the cleaning sweep with the distance loop holding 1 mm (Sec. VI-D)."""

from __future__ import annotations

from typing import Any

import numpy as np
from capsule_actors.actors.steps.context import (
    OPEN_LOOP,
    SETTLE_S,
    Script,
    StepContext,
    Wait,
)
from capsule_actors.actors.steps.poses import ROW_FRONT, scene

from capsule_actors.geometry import fiber_face
from capsule_actors.planning.axial_correction import (
    MIN_CORRECTION_POINTS,
    AxialCorrection,
    consistent_offsets,
)
from capsule_actors.planning.cleaning import (
    CORRECTED_SENSITIVITY_RATE_PER_S,
    CORRECTED_SURFACE_SPEED_M_S,
    CleaningConfig,
    plan_cleaning,
)
from capsule_actors.planning.waypoints import WaypointConfig
from capsule_actors.sensing.tracker import PLANNED_WINDOW_M


def cleaning(ctx: StepContext) -> Script:
    """Sinusoidal sweep with the PI distance loop holding 1 mm (Sec. VI-D)."""
    capsule, pupil = scene(ctx)
    yield (Wait.JOINTS,)
    corr = _axial_correction(ctx, capsule)
    options = dict(ctx.config.cleaning)
    if corr is not None:  # measured safe with the corrected feed-forward (cleaning.py)
        options.setdefault("sensitivity_rate_per_s", CORRECTED_SENSITIVITY_RATE_PER_S)
        options.setdefault("surface_speed_m_s", CORRECTED_SURFACE_SPEED_M_S)
    cfg = CleaningConfig(**options)
    try:
        plan = plan_cleaning(capsule, pupil, ctx.results["oct_from_base"], ctx.params,
                             ctx.limits, WaypointConfig(alpha_rad=float(np.deg2rad(3.0))), cfg,
                             ctx.stage_m(), None if corr is None else corr.at)
    except ValueError as exc:
        return False, f"cleaning plan: {exc}", {}
    traj = plan.trajectory
    q = traj.q
    max_s = ctx.config.cleaning_max_s
    k = q.shape[0] if max_s is None else min(q.shape[0], int(max_s * traj.rate_hz) + 1)
    t = np.arange(k) / traj.rate_hz
    rows = np.column_stack([t, q[:k]])
    offset = ctx.results.get("fiber_offset_m", 0.0)
    yield from ctx.switch_to(1)
    status = yield from ctx.move_to(q[0])
    if status.state != "arrived":
        return False, f"move to the sweep start: {status.state} {status.detail}", {}
    ctx.sensor(ctx.results.get("refractive_index", 1.0), offset, 1.0e-3, PLANNED_WINDOW_M)
    yield from ctx.wait_s(SETTLE_S)
    ctx.guarded = True
    start_ns = ctx.now_ns
    status = yield from ctx.follow(rows, 1.0e-3)
    ctx.guarded = False
    if status.state != "finished":
        return False, f"sweep: {status.state} {status.detail}", {}
    figures = {"coverage": float(plan.coverage), "planned_duration_s": float(t[-1]),
               "duration_s": (ctx.now_ns - start_ns) * 1e-9, "setpoints": int(k),
               "truncated": bool(k < q.shape[0]), "axial_correction": corr is not None,
               "axial_correction_rms_m": None if corr is None
               else float(np.sqrt(np.mean(corr.offset_m ** 2)))}
    if ctx.config.compare_open_loop:
        # The paper's comparison: the same sweep on the feed-forward alone
        # (interlocks still armed), distances recorded under detail "open_loop".
        status = yield from ctx.move_to(q[0])
        if status.state != "arrived":
            return False, f"open-loop pass start: {status.state} {status.detail}", figures
        ctx.sensor(ctx.results.get("refractive_index", 1.0), offset, 1.0e-3, PLANNED_WINDOW_M)
        yield from ctx.wait_s(SETTLE_S)
        ctx.guarded = True
        ctx.detail = OPEN_LOOP
        status = yield from ctx.follow(rows, 1.0e-3, distance_control=False)
        ctx.guarded = False
        ctx.detail = ""
        figures["open_loop_pass"] = status.state
    return True, "", figures


def _axial_correction(ctx: StepContext, capsule: Any) -> Any:
    """The scan's measured-minus-modelled fibre distance per waypoint on the current
    model (:class:`capsule_actors.planning.axial_correction.AxialCorrection`), or None (no scan,
    too few points, or ``axial_correction`` false in the config)."""
    rows = ctx.results.get("scan_rows")
    if rows is None or not ctx.config.axial_correction:
        return None
    offset = float(ctx.results.get("scan_fiber_offset_m", 0.0))
    faces = fiber_face(rows[:, 0:3], rows[:, 3:6], offset)
    _, t = capsule.ray_intersect(faces, rows[:, 3:6])
    off = rows[:, ROW_FRONT] - t
    ok = np.isfinite(off)
    if int(ok.sum()) < MIN_CORRECTION_POINTS:
        return None
    aims, off = rows[ok][:, 7:9].copy(), off[ok]
    keep = consistent_offsets(aims, off)  # no A-scans here: misreads by their neighbours
    if int(keep.sum()) < MIN_CORRECTION_POINTS:
        return None
    return AxialCorrection(aims_rad=aims[keep], offset_m=off[keep])

