"""Visiting planned poses and measuring there: shared by the fibre-offset and scan steps."""

from __future__ import annotations

from collections.abc import Generator
from typing import Any

import numpy as np
from capsule_actors.actors.steps.context import (
    FRESH_ASCAN_S,
    SETTLE_S,
    StepContext,
    median_distance,
)

from capsule_actors.geometry import Ellipsoid
from capsule_actors.messages import Distance
from capsule_actors.planning.scan_outward import model_offsets_m, transit_poses
from capsule_actors.planning.waypoints import PupilAperture, WaypointConfig, generate_waypoints
from capsule_actors.sensing.layers import capsule_resolved
from capsule_actors.sensing.tracker import PLANNED_WINDOW_M


def scene(ctx: StepContext) -> tuple[Any, Any]:

    v = ctx.results["capsule"]
    capsule = Ellipsoid(np.array(v["center_m"]), np.array(v["radii_m"]),
                        np.array(v["rotation"]).reshape(3, 3))
    pupil = PupilAperture(np.array(v["pupil_center_m"]), np.array(v["pupil_axis"]),
                          float(v["pupil_radius_m"]),
                          ctx.config.iris_thickness_m)
    return capsule, pupil


def waypoints_at(ctx: StepContext, alpha_deg: float) -> Any:

    capsule, pupil = scene(ctx)
    return generate_waypoints(capsule, pupil, ctx.results["oct_from_base"], ctx.params,
                              ctx.limits, WaypointConfig(alpha_rad=float(np.deg2rad(alpha_deg))),
                              ctx.stage_m())


# Moves mostly along the shaft (a withdrawn hop's way back and in, a probe's
# way in): at 0.8 of the d3 speed a 1.5 mm withdrawal ran ahead of the
# tracker and the smoother's gate held the arm (phantom --quick: 40-52 holds).
SHAFT_SPEED_FRACTION = 0.2


def visit(ctx: StepContext, q_list: np.ndarray, n_distances: int, settle_s: float = SETTLE_S,
           speed_fraction: float = 0.5, fiber_offset_m: float = 0.0, scan: Any = None,
           model: Any = None, alpha_rad: float = 0.0
           ) -> Generator[Any, Any, tuple[list[np.ndarray], str]]:
    """Visit planned poses (1 mm from the capsule model); at each, re-centre the
    tracker on the planned distance and take the median fibre distance ->
    rows (tip_oct, axis_oct, distance, q). The distance interlocks are armed from
    the first arrival on (the transit from elsewhere is not near tissue).

    With ``scan`` (:class:`capsule_actors.planning.scan_outward.OutwardScan` over
    ``q_list``) each pose is first moved along the shaft by the model error
    predicted from the poses already measured (None: skipped); where the
    prediction is not trusted the pose is probed first, further back, and
    placed from what the probe measured; long hops go withdrawn
    (:func:`~capsule_actors.planning.scan_outward.transit_poses`); the offset measured
    against ``model`` is recorded for the next poses."""
    rows = []
    # From where the arm is: after a retract (2 mm back at the periphery) the
    # restarted scan's first hop, to the centre, crossed the bag at depth
    # (pig, full run: a retract 0.25 s after the restart).
    prev = None if scan is None else ctx.q_now()
    for i, q_plan in enumerate(q_list):
        q = q_plan if scan is None else scan.pose(i)
        if q is None:
            continue
        hops = [] if scan is None or prev is None else transit_poses(prev, q, alpha_rad,
                                                                     ctx.limits)
        probing = scan is not None and scan.probing(i)
        extra = max(float(prev[2] - hops[0][2]) if hops else 0.0,
                    scan.probe_withdrawal_m(i) if probing else 0.0)
        if extra > 0:
            # The tracker's window from the planned 1 mm out to the withdrawn
            # distance: it follows the tissue back and in (a +-0.5 mm window
            # lost it, re-found it 1 mm further and the smoother's gate held).
            ctx.sensor(ctx.results.get("refractive_index", 1.0), fiber_offset_m,
                       1.0e-3 + 0.5 * extra, PLANNED_WINDOW_M + 0.5 * extra)
        for k, hop in enumerate(hops):  # back along the shaft slowly, across at speed
            status = yield from ctx.move_to(hop, SHAFT_SPEED_FRACTION if k == 0
                                            else speed_fraction)
            if status.state != "arrived":
                return rows, f"move: {status.state} {status.detail}"
        if probing:
            extra = scan.probe_withdrawal_m(i)
            err, got = yield from _measure_at(ctx, q, n_distances, settle_s,
                                              SHAFT_SPEED_FRACTION if hops else speed_fraction,
                                              fiber_offset_m, extra)
            if err:
                return rows, err
            prev = ctx.q_now()
            offset = float("nan")
            if got:
                tip, axis = ctx.tool_in_oct(prev)
                d = median_distance(got)[0] - fiber_offset_m
                offset = float(model_offsets_m(model, tip, axis, fiber_offset_m, d)[0])
            q = scan.refine(i, offset)
            if q is None:
                continue
        err, got = yield from _measure_at(ctx, q, n_distances, settle_s,
                                          SHAFT_SPEED_FRACTION if hops or probing
                                          else speed_fraction, fiber_offset_m, 0.0)
        if err:
            return rows, err
        prev = ctx.q_now()
        if not got:
            if scan is not None:
                scan.record(i, float("nan"))
            continue
        d = median_distance(got)[0] - fiber_offset_m
        caps = [s[0].capsule_distance_m - fiber_offset_m for s in got
                if s[0].capsule_distance_m is not None]
        led = sum(1 for s in got if s[0].capsule_distance_m is not None and s[0].lens_led)
        d_caps = float(np.median(caps)) if caps else float("nan")
        q_meas = prev
        tip, axis = ctx.tool_in_oct(q_meas)
        rows.append(np.concatenate([tip, axis, [d], q_meas,
                                    [d_caps, float(bool(caps) and 2 * led > len(caps))]]))
        if scan is not None:
            scan.record(i, float(model_offsets_m(model, tip, axis, fiber_offset_m, d)[0]))
    return rows, ""


def _measure_at(ctx: StepContext, q: np.ndarray, n_distances: int, settle_s: float,
                speed_fraction: float, fiber_offset_m: float, extra_m: float
                ) -> Generator[Any, Any, tuple[str, list[tuple[Distance, float]]]]:
    """Move to ``q`` and take the tracker's distances there, the tracker
    re-centred on the planned 1 mm plus ``extra_m`` (a probe's withdrawal)."""
    status = yield from ctx.move_to(q, speed_fraction)
    if status.state != "arrived":
        return f"move: {status.state} {status.detail}", []
    # Tool-to-tissue distances (the calibrated offset applied): the
    # supervisor's distance interlocks are for the tip. With the offset
    # left at 0 they compared the fibre distance, 0.3 mm longer on these
    # probes: on the pig (--quick) a 394 um fibre reading only warned while
    # the true tip was 87 um from tissue. Rows keep fibre distances.
    ctx.sensor(ctx.results.get("refractive_index", 1.0), fiber_offset_m, 1.0e-3 + extra_m,
               PLANNED_WINDOW_M + 0.5 * extra_m)
    if not ctx.guarded:
        yield from ctx.wait_s(FRESH_ASCAN_S)
        ctx.guarded = True
    yield from ctx.wait_s(settle_s)
    got = yield from ctx.distances(n_distances)
    return "", got


# Columns of a _visit row: tip(3) axis(3) front distance, q(4), capsule distance, lens-led.
ROW_FRONT, ROW_Q, ROW_CAPSULE, ROW_LENS_LED = 6, slice(7, 11), 11, 12


def capsule_distances(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per visited pose the distance to the capsule and whether it is one.

    The V-scan model is the capsule (the segmentation's last layer of a
    structure, behind residual lens material), so the A-scan distances fitted
    against it and turned into capsule points must be to the same surface:
    the last layer the tracker actor reports (``Distance.capsule_distance_m``).
    The rule of :func:`capsule_actors.sensing.layers.capsule_resolved` (the lab's mapping too):
    when most poses see lens material in front of the capsule, the lens lines
    the bag, so a pose without it saw a lens front whose capsule was not
    resolved: not a capsule distance (False in the mask).
    """
    d = rows[:, ROW_CAPSULE]
    return d, capsule_resolved(np.isfinite(d), rows[:, ROW_LENS_LED] > 0.5)

