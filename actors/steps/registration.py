"""Step 0: the pre-op robot-OCT registration and kinematic calibration (Sec. III-A)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
from capsule_actors.actors.steps.context import AWAITING_EYE, Script, StepContext, Wait

from capsule_actors.calibration.registration import (
    calibrate_kinematics,
    choose_registration_poses,
    register_robot_to_oct,
)
from capsule_actors.kinematics import KinematicParams

REGISTRATION_SETTLE_S = 0.5  # the tool must be still for the whole 0.1 s V-scan


def registration(ctx: StepContext) -> Script:
    """Pre-op robot-OCT registration: V-scans of the tool at spread poses (Sec. III-A).

    Done in air before the eye is placed (paper: "performed offline prior to
    the experiments"); the tool returns to its start pose and the step ends
    when the operator reports the eye in place (``eye_placed``).
    """
    result = yield from _register(ctx)
    if ctx.config.preop_in_air:
        ctx.detail = AWAITING_EYE
        yield (Wait.EYE_PLACED,)
        ctx.detail = ""
    return result


def _register(ctx: StepContext) -> Script:

    cfg = ctx.config
    ctx.params = KinematicParams.nominal()  # a restarted step selects and fits from nominal
    yield (Wait.JOINTS,)
    q_start = ctx.q_now()
    guess = np.asarray(cfg.oct_from_base_guess, dtype=np.float64).reshape(4, 4)
    sel = choose_registration_poses(cfg.registration_poses, ctx.params, guess,
                                    cfg.fov_min_m, cfg.fov_max_m, ctx.limits,
                                    ctx.stage_m(), seed=cfg.seed)
    if not sel.ok:
        return False, sel.reason, {}
    yield from ctx.switch_to(2)
    rows, joints, failed = [], [], 0
    for q in sel.q:
        status = yield from ctx.move_to(q)
        if status.state != "arrived":
            return False, f"move to a registration pose: {status.state} {status.detail}", {}
        yield from ctx.wait_s(REGISTRATION_SETTLE_S)
        q_meas = ctx.q_now()
        tip_b, axis_b = ctx.tool_in_base(q_meas)
        hint = (guess[:3, :3] @ axis_b).tolist()
        res = yield from ctx.fit("calibrator", "tooltip", params={"axis_hint": hint}, volume=True)
        if not res.ok:
            failed += 1
            continue
        v = json.loads(res.values_json)
        rows.append(np.concatenate([v["tip_m"], v["axis"], tip_b, axis_b]))
        joints.append(q_meas)
    yield from ctx.switch_to(1)
    status = yield from ctx.move_to(q_start)
    if status.state != "arrived":
        return False, f"return to the start pose: {status.state} {status.detail}", {}
    if len(rows) < 3:
        return False, f"tool detected in only {len(rows)} of {len(sel.q)} V-scans", {}
    res = yield from ctx.fit("calibrator", "registration", np.array(rows))
    if not res.ok:
        return False, f"registration fit: {res.reason}", {}
    v = json.loads(res.values_json)
    ctx.results["oct_from_base"] = np.asarray(v["oct_from_base"]).reshape(4, 4)
    figures = {"oct_from_base": v["oct_from_base"], "residual_rms_m": v["residual_rms_m"],
               "n_poses": v["n_poses"], "detections_failed": failed,
               "orientation_rms_rad": v["orientation_rms_rad"]}
    figures.update(_calibrate(ctx, np.array(rows), np.array(joints)))
    return True, "", figures


def _calibrate(ctx: StepContext, rows: np.ndarray, joints: np.ndarray) -> dict[str, Any]:
    """Joint registration + kinematic calibration on the registration poses.

    :func:`capsule_actors.calibration.registration.calibrate_kinematics` (a pure,
    deterministic fit, milliseconds) refines ``oct_from_base`` together with
    the link parameters the poses identify; every later step uses both
    (``ctx.params``). Measured in the planner's simulation: intraocular
    points with the nominal links carry the link errors (tens of um); see
    docs/planning.md. When the fit fails, the nominal links and the plain
    registration stay, and the figures say so.
    """
    if not ctx.config.kinematic_calibration:
        return {"kinematics": "nominal", "kinematics_reason": "disabled by config"}
    # The plain registration again (same rows, same deterministic fit as the
    # calibrator's): calibrate_kinematics needs its inliers and start point.
    reg = register_robot_to_oct(rows[:, 0:3], rows[:, 3:6], rows[:, 6:9], rows[:, 9:12])
    if not reg.ok:
        return {"kinematics": "nominal", "kinematics_reason": reg.reason}
    cal = calibrate_kinematics(joints, rows[:, 0:3], rows[:, 3:6], ctx.params, reg,
                               ctx.stage_m())
    if not cal.ok or not np.all(np.isfinite(cal.oct_from_base)):
        return {"kinematics": "nominal", "kinematics_reason": cal.reason or "non-finite fit"}
    ctx.params = cal.params
    ctx.results["oct_from_base"] = np.asarray(cal.oct_from_base)
    return {"kinematics": "calibrated", "calibrated_residual_rms_m": cal.residual_rms_m,
            "calibrated_orientation_rms_rad": cal.orientation_rms_rad,
            "identified": list(cal.identified),
            "link_parameters": cal.params.as_vector().tolist(),
            "calibrated_oct_from_base": cal.oct_from_base.ravel().tolist()}

