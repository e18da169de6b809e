"""Step scripts of the procedure actor (private to :mod:`capsule_actors.actors.procedure`).

Each step is a generator over a :class:`StepContext`: it emits messages
through the context and ``yield`` s what it waits for (a motion status, a
fit result, a time, N tracker distances, a switch echo); the actor resumes it
when the awaited message arrives. The generator returns ``(ok, reason,
figures)``. Everything here is a deterministic function of the config and
the messages consumed, so replay reproduces it.

Only the kinematics and registration the procedure measured (the joint
registration + kinematic calibration of the registration step, nominal link
parameters where it could not identify them) and the calibrations it
measured are used: never the simulator's truth.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Generator
from typing import Any

import numpy as np

from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.messages import Distance, JointState, Message, SwitchState
from capsule_actors.procedure.machine import (
    FitRequest,
    FitResult,
    MotionRequest,
    MotionStatus,
    SensorConfig,
    SwitchRequest,
    VolumeRequest,
    f8_array,
    f8_bytes,
)
from capsule_actors.runtime.records import Tick

NOT_YET = object()
AWAITING_EYE = "awaiting eye placement"  # procedure_status detail the operator acts on
OPEN_LOOP = "open-loop comparison pass"  # procedure_status detail during that pass
SETTLE_S = 0.25  # inner loop (18 Hz) settles in ~50 ms; the tracker needs 2-3 A-scans
DISTANCES_PER_POSE = 5  # median of 5 A-scans (0.25 s at 20 Hz)
DISTANCE_WAIT_S = 2.0  # a pose whose tracker finds nothing for 2 s is skipped
# Refractive calibration: tracker distances per d3 step (median). The index
# is the slope over 20 x 50 um; with the median of 5 A-scans (~3 um per
# step at the paper's 5.6 um precision) its own std was 0.24 % (phantom in
# air: 1.0019 +- 0.0024, truth 1.000), and the V-scan correction carries the
# index error over the ~7.7 mm optical depth of the capsule: 14.5 um of the
# model's 21 um depth bias, which the fibre-offset fit then absorbed into
# d_tip (true stand-off 1.033 mm). 30 A-scans (1.5 s at 20 Hz) bring a step
# to ~1.3 um and the index std to ~0.1 %.
REFRACTIVE_DISTANCES_PER_STEP = 30
MAX_INDEX = 2.0  # no ocular medium is optically denser: bounds the physical distance
APPROACH_OPTICAL_M = 2.5e-3  # refractive calibration starts at <= 2.5 mm optical
APPROACH_MARGIN_M = 1.0e-3
APPROACH_MAX_MOVES = 12
# Working range of the probe: 80 % of 1024 x 9.4 um = 7.7 mm optical, at least
# 7.7 / MAX_INDEX = 3.85 mm physical. No echo in it means nothing that close.
BLIND_RANGE_M = 3.85e-3
BLIND_STEP_M = 2.5e-3
assert BLIND_STEP_M <= BLIND_RANGE_M - APPROACH_MARGIN_M
# Centre of a whole-range search: with the tracker's widest window (5 mm
# half-width) it covers 0..8.8 mm, the probe's working range (80 % of 9.6 mm).
SEARCH_CENTRE_M = 3.8e-3
# Where the plan puts the tissue (1 mm stand-off), the model is good to a few
# hundred um: search +-0.5 mm around it, clear of the fibre face (a window
# reaching 0.2 mm locked onto the near-field signal: a false 200 um retract).
PLANNED_WINDOW_M = 0.5e-3
REGISTRATION_SETTLE_S = 0.5  # the tool must be still for the whole 0.1 s V-scan
FRESH_ASCAN_S = 0.2  # after a switch echo: the first whole intraocular A-scans are in
SCAN_SETTLE_S = 0.1  # the tracker follows a 3-deg hop within one A-scan

Script = Generator[Any, Any, tuple[bool, str, dict[str, Any]]]


class StepContext:
    """What a step script sees: emit helpers, latest observations, results so far."""

    def __init__(self, config: dict[str, Any]) -> None:
        self.config = config
        self.now_ns = 0
        self.out: list[tuple[str, Message]] = []
        self.js: JointState | None = None
        self.switch_echo: int | None = None
        self.results: dict[str, Any] = {}
        self.guarded = False
        self.next_id = 1
        self.collected: list[tuple[Distance, float]] = []
        self.params = KinematicParams.nominal()
        self.limits = JointLimits()
        self.eye_placed = False
        self.detail = ""  # shown in procedure_status

    # ------------------------------------------------------------ plumbing

    def emit(self, topic: str, msg: Message) -> None:
        self.out.append((topic, msg))

    def new_id(self) -> int:
        self.next_id += 1
        return self.next_id

    def reset_step(self) -> None:
        self.collected = []

    def observe(self, msg: Message) -> None:
        if isinstance(msg, JointState):
            self.js = msg
        elif isinstance(msg, SwitchState):
            self.switch_echo = msg.channel

    def stop_motion(self) -> None:
        self.emit("motion_request", MotionRequest(stamp_ns=self.now_ns, request_id=self.new_id(),
                                                  mode="stop"))

    def immediate(self, waiting: Any) -> Any:
        """The value of a wait that is already satisfied (else NOT_YET)."""
        kind = waiting[0]
        if kind == "switch" and self.switch_echo == waiting[1]:
            return waiting[1]
        if kind == "until" and self.now_ns >= waiting[1]:
            return None
        if kind == "joints" and self.js is not None:
            return self.js
        if kind == "eye_placed" and self.eye_placed:
            return True
        return NOT_YET

    def satisfies(self, waiting: Any, msg: Message) -> Any:
        kind = waiting[0]
        if kind == "motion" and isinstance(msg, MotionStatus) and msg.request_id == waiting[1]:
            return msg
        if kind == "fit" and isinstance(msg, FitResult) and msg.request_id == waiting[1]:
            return msg
        if kind == "distances":
            _, n, deadline_ns = waiting
            if isinstance(msg, Distance) and msg.found and self.js is not None:
                self.collected.append((msg, self.js.d3_m))
                if len(self.collected) >= n:
                    got, self.collected = self.collected, []
                    return got
            if isinstance(msg, Tick) and self.now_ns >= deadline_ns:
                got, self.collected = self.collected, []
                return got
            return NOT_YET
        if kind in ("until", "switch", "joints", "eye_placed"):
            return self.immediate(waiting)
        return NOT_YET

    # ------------------------------------------------------------ primitives

    def move_to(self, q: np.ndarray, speed_fraction: float = 0.5) -> Generator[Any, Any,
                                                                                MotionStatus]:
        rid = self.new_id()
        self.emit("motion_request", MotionRequest(
            stamp_ns=self.now_ns, request_id=rid, mode="move", theta1_rad=float(q[0]),
            theta2_rad=float(q[1]), d3_m=float(q[2]), theta4_rad=float(q[3]),
            speed_fraction=speed_fraction))
        status = yield ("motion", rid)
        return status

    def follow(self, trajectory: np.ndarray, setpoint_m: float, distance_control: bool = True
               ) -> Generator[Any, Any, MotionStatus]:
        rid = self.new_id()
        self.emit("motion_request", MotionRequest(
            stamp_ns=self.now_ns, request_id=rid, mode="follow",
            distance_control=distance_control,
            setpoint_m=setpoint_m, trajectory=f8_bytes(trajectory)))
        status = yield ("motion", rid)
        return status

    def wait_s(self, seconds: float) -> Generator[Any, Any, None]:
        yield ("until", self.now_ns + round(seconds * 1e9))

    def switch_to(self, channel: int) -> Generator[Any, Any, None]:
        """Command the switch (always: a step never trusts an old echo) and wait
        for its echo; the supervisor faults if it does not come."""
        self.switch_echo = None
        self.emit("switch_request", SwitchRequest(stamp_ns=self.now_ns, channel=channel))
        yield ("switch", channel)

    def distances(self, n: int = DISTANCES_PER_POSE, wait_s: float = DISTANCE_WAIT_S
                  ) -> Generator[Any, Any, list[tuple[Distance, float]]]:
        self.collected = []
        got = yield ("distances", n, self.now_ns + round(wait_s * 1e9))
        return got

    def fit(self, actor: str, kind: str, data: np.ndarray | None = None,
            params: dict[str, Any] | None = None, data2: np.ndarray | None = None,
            volume: bool = False, volume_z_m: tuple[float, ...] = ()
            ) -> Generator[Any, Any, FitResult]:
        rid = self.new_id()
        cols = 0 if data is None else int(data.shape[1])
        cols2 = 0 if data2 is None else int(data2.shape[1])
        self.emit(f"fit_request_{actor}", FitRequest(
            stamp_ns=self.now_ns, request_id=rid, kind=kind, columns=cols,
            data=b"" if data is None else f8_bytes(data), params_json=json.dumps(params or {}),
            columns2=cols2, data2=b"" if data2 is None else f8_bytes(data2)))
        if volume:
            self.emit("volume_request", VolumeRequest(stamp_ns=self.now_ns, request_id=rid))
        for z in volume_z_m:  # V-scans with the window at these Z actuator positions
            self.emit("volume_request", VolumeRequest(stamp_ns=self.now_ns, request_id=rid,
                                                      z_actuator_m=float(z)))
        result = yield ("fit", rid)
        return result

    def sensor(self, refractive_index: float, fiber_offset_m: float,
               expected_distance_m: float = 0.0, window_m: float = 0.0) -> None:
        self.emit("sensor_config", SensorConfig(stamp_ns=self.now_ns,
                                                refractive_index=refractive_index,
                                                fiber_offset_m=fiber_offset_m,
                                                expected_distance_m=expected_distance_m,
                                                window_m=window_m))

    # ------------------------------------------------------------ geometry

    def q_now(self) -> np.ndarray:
        assert self.js is not None
        js = self.js
        return np.array([js.theta1_rad, js.theta2_rad, js.d3_m, js.theta4_rad])

    def stage_m(self) -> np.ndarray:
        assert self.js is not None
        return np.array([self.js.stage_x_m, self.js.stage_y_m, self.js.stage_z_m])

    def tool_in_base(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = forward_kinematics(q, self.params, self.stage_m())
        return h[:3, 3].copy(), h[:3, 2].copy()

    def tool_in_oct(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        oct_from_base = np.asarray(self.results["oct_from_base"])
        tip, axis = self.tool_in_base(q)
        return oct_from_base[:3, :3] @ tip + oct_from_base[:3, 3], oct_from_base[:3, :3] @ axis


def _median(samples: list[tuple[Distance, float]]) -> tuple[float, float]:
    d = np.median([s[0].distance_m for s in samples])
    d3 = np.median([s[1] for s in samples])
    return float(d), float(d3)


# ---------------------------------------------------------------- step 0


def registration(ctx: StepContext) -> Script:
    """Pre-op robot-OCT registration: V-scans of the tool at spread poses (Sec. III-A).

    Done in air before the eye is placed (paper: "performed offline prior to
    the experiments"); the tool returns to its start pose and the step ends
    when the operator reports the eye in place (``eye_placed``).
    """
    result = yield from _register(ctx)
    if ctx.config.get("preop_in_air", False):
        ctx.detail = AWAITING_EYE
        yield ("eye_placed",)
        ctx.detail = ""
    return result


def _register(ctx: StepContext) -> Script:
    from capsule_actors.calibration.registration import choose_registration_poses

    cfg = ctx.config
    ctx.params = KinematicParams.nominal()  # a restarted step selects and fits from nominal
    yield ("joints",)
    q_start = ctx.q_now()
    guess = np.asarray(cfg["oct_from_base_guess"], dtype=np.float64).reshape(4, 4)
    sel = choose_registration_poses(int(cfg.get("registration_poses", 20)), ctx.params, guess,
                                    cfg["fov_min_m"], cfg["fov_max_m"], ctx.limits,
                                    ctx.stage_m(), seed=int(cfg.get("seed", 0)))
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
    from capsule_actors.calibration.registration import calibrate_kinematics, register_robot_to_oct

    if not ctx.config.get("kinematic_calibration", True):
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


# ---------------------------------------------------------------- step 1


def _zigzag(n: int) -> list[int]:
    """Step indices 0, n-1, 1, n-2, ...: the d3 sequence alternates between the
    ends of the range, so a slow tissue drift during the calibration (the pig:
    an Ornstein-Uhlenbeck drift of 20 um, 10 s) is nearly uncorrelated with d3
    instead of adding to the slope. Measured on the pig (--quick, 10 steps in
    order): a drift-sized error, 1.3217 +- 0.023 for 1.384."""
    out = []
    lo, hi = 0, n - 1
    while lo <= hi:
        out.append(lo)
        if hi != lo:
            out.append(hi)
        lo, hi = lo + 1, hi - 1
    return out


# The index fit's 1-sigma, relative, above which the step fails (see below).
REFRACTIVE_MAX_REL_STD = 0.01
# Passes over the d3 positions at most: zig-zag, then the zig-zag backwards,
# ... while the index is more uncertain than REFRACTIVE_MAX_REL_STD. A still
# target passes after the first; on a moving one the drift's increments across
# the moves set the index's std, which falls with the number of transitions
# (Monte-Carlo, pig motion, 10 steps: 1.1 %, 0.8 % after 2 passes, 0.7 % after
# 3; docs/calibration.md "Refractive calibration under tissue motion").
REFRACTIVE_MAX_PASSES = 3


def _passes(n_steps: int, n_passes: int) -> list[list[int]]:
    """The visiting order of each pass: :func:`_zigzag`, then alternately
    backwards and forwards, each without the position it starts on (the
    previous pass ended there)."""
    z = _zigzag(n_steps)
    return [z] + [(z[::-1] if p % 2 else z)[1:] for p in range(1, n_passes)]


def _approach(ctx: StepContext, n_steps: int) -> Generator[Any, Any, str]:
    """Bounded approach to <= APPROACH_OPTICAL_M optical of the tissue the probe
    aims at, leaving d3 room for the sweep; the reason it failed, or ""."""
    from capsule_actors.calibration.refractive_index import STEP_M

    for _ in range(APPROACH_MAX_MOVES):
        got = yield from ctx.distances()
        q = ctx.q_now()
        if got:
            optical, _ = _median(got)
            if optical <= APPROACH_OPTICAL_M:
                return ""
            # physical >= optical / MAX_INDEX: advancing by this keeps >= 1 mm margin.
            step = min(optical / MAX_INDEX - APPROACH_MARGIN_M, 2e-3)
            if step <= 0:
                return ""
        else:
            # Nothing within the working range: no tissue nearer than
            # BLIND_RANGE_M (physical), so this advance keeps a 1.35 mm margin.
            step = BLIND_STEP_M
        top = float(ctx.limits.upper[2]) - n_steps * STEP_M
        if q[2] >= top:
            return "the tracker finds no tissue within reach of d3"
        q[2] = min(q[2] + step, top)
        status = yield from ctx.move_to(q, 0.3)
        if status.state != "arrived":
            return f"approach: {status.state} {status.detail}"
        ctx.sensor(1.0, 0.0, SEARCH_CENTRE_M)
        yield from ctx.wait_s(SETTLE_S)
    return f"no tissue within {APPROACH_OPTICAL_M * 1e3:g} mm after {APPROACH_MAX_MOVES} " \
           "approach moves"


def _refractive_pass(ctx: StepContext, order: list[int], d3_start: float,
                     rows: list[tuple[float, float, float]], seen: set[int]
                     ) -> Generator[Any, Any, str]:
    """Visit ``order`` (step indices); append every distance as (t_s, d3_m,
    optical_m) to ``rows`` (time stamps strictly increasing) and the steps that
    gave one to ``seen``; "" or the reason the pass stopped."""
    from capsule_actors.calibration.refractive_index import STEP_M

    n_per_step = int(ctx.config.get("refractive_distances_per_step",
                                    REFRACTIVE_DISTANCES_PER_STEP))
    for k in order:
        q = ctx.q_now()
        q[2] = d3_start + k * STEP_M
        status = yield from ctx.move_to(q, 0.1)
        if status.state != "arrived":
            return f"d3 step {k}: {status.state} {status.detail}"
        yield from ctx.wait_s(SETTLE_S)
        got = yield from ctx.distances(n_per_step, max(DISTANCE_WAIT_S, 0.1 * n_per_step))
        if got:
            seen.add(k)
        for msg, d3 in got:
            t_s = msg.stamp_ns * 1e-9
            if not rows or t_s > rows[-1][0]:
                rows.append((t_s, float(d3), float(msg.distance_m)))
    return ""


def _refractive_sweep(ctx: StepContext, n_steps: int
                      ) -> Generator[Any, Any, tuple[bool, str, dict[str, Any]]]:
    """The d3 passes and the fits after each, until the index is certain enough."""
    from capsule_actors.calibration.refractive_index import MAX_MOTION_POINTS

    cfg = ctx.config
    max_rel = float(cfg.get("refractive_max_rel_std", REFRACTIVE_MAX_REL_STD))
    max_passes = int(cfg.get("refractive_max_passes", REFRACTIVE_MAX_PASSES))
    assert 1 <= max_passes <= 10, max_passes
    rows: list[tuple[float, float, float]] = []
    seen: set[int] = set()
    d3_start = ctx.q_now()[2]
    # Guarded from here: the probe sits >= 1 mm (optical >= physical) from the
    # tissue, so stale A-scans and a closing distance stop the arm.
    ctx.guarded = True
    v: dict[str, Any] = {}
    for n_pass, order in enumerate(_passes(n_steps, max_passes), start=1):
        reason = yield from _refractive_pass(ctx, order, d3_start, rows, seen)
        if reason:
            return False, reason, v
        if len(seen) < 5:
            return False, f"only {len(seen)} of {n_steps} steps gave a distance", v
        if len(rows) > MAX_MOTION_POINTS:
            return False, f"{len(rows)} distances: more than one fit takes", v
        res = yield from ctx.fit("calibrator", "refractive_index", np.array(rows))
        v = {**json.loads(res.values_json), "passes": n_pass}
        if not res.ok:
            return False, f"refractive index fit: {res.reason}", v
        rel = float(v.get("refractive_index_std", 0.0)) / max(float(v["refractive_index"]), 1e-9)
        if rel <= max_rel:
            return True, "", v
    # An index this uncertain is not applied: its error scales every depth of
    # the V-scan model (1 % of the capsule's ~8 mm optical depth is ~80 um),
    # d_tip absorbs it and the tracker then reads 1 mm where the tissue is
    # nearer; the interlocks act on that reading and cannot see it (pig:
    # 1.3217 for 1.384 left a true 0.37 mm while the tracker read 1 mm).
    return False, (f"refractive index {v['refractive_index']:.4f} +- {rel:.2%} after "
                   f"{max_passes} passes: more uncertain than {max_rel:.2%} (tissue "
                   "motion?), not applied"), v


def refractive_calibration(ctx: StepContext) -> Script:
    """Step 1: 20 x 50 um d3 steps, slope of the optical distance (Sec. IV-A).

    The steps are taken in zig-zag order (:func:`_zigzag`), ``REFRACTIVE_DISTANCES_PER_STEP``
    tracker distances at each; every distance goes to the calibrator with its
    time stamp, rows ``(t_s, d3_m, optical_m)``, for the fit that separates
    the index from tissue motion
    (:func:`capsule_actors.calibration.refractive_index.fit_refractive_index_motion`).
    While the index is more uncertain than ``REFRACTIVE_MAX_REL_STD`` the
    positions are visited again (:func:`_passes`), at most
    ``REFRACTIVE_MAX_PASSES`` times, and refitted with all samples."""
    from capsule_actors.calibration.refractive_index import N_STEPS

    n_steps = int(ctx.config.get("refractive_steps", N_STEPS))
    yield from ctx.switch_to(1)
    yield ("joints",)
    ctx.sensor(1.0, 0.0, SEARCH_CENTRE_M)  # optical distances from the fibre end, wide search
    q_entry = ctx.q_now()
    reason = yield from _approach(ctx, n_steps)
    if reason:
        return False, reason, {}
    ok, reason, v = yield from _refractive_sweep(ctx, n_steps)
    if not ok:
        return False, reason, v
    # Applied index: the measured slope, but never below vacuum (air measures
    # 0.9995-1.009; the tracker and the Snell correction need n >= 1).
    ctx.results["refractive_index"] = max(float(v["refractive_index"]), 1.0)
    ctx.sensor(ctx.results["refractive_index"], 0.0)
    ctx.guarded = False
    # Back to where the step began: the tool out of the way of the next V-scan.
    yield from ctx.move_to(q_entry, 0.3)
    return True, "", v


# ---------------------------------------------------------------- step 2


def pc_modelling(ctx: StepContext) -> Script:
    """Step 2: V-scan, segmentation, Snell/Fermat correction, ellipsoid fit (Sec. IV-B).

    As the imaging experiments do (:func:`capsule_actors.lab.experiments.spatial_calibration`):
    while the capsule's A-scans run out of the window in more than
    ``MAX_TRUNCATED_FRACTION`` of its columns (what was found may be lens
    material with the capsule below the window: a gel-filled eye), the step
    images again with one more volume, the Z actuator half a window deeper
    each, and the modeller stitches them; a failed deeper attempt keeps the
    last good fit.
    """
    from capsule_actors.lab.experiments import MAX_EXTRA_VOLUMES, MAX_TRUNCATED_FRACTION

    cfg = ctx.config
    n_medium = ctx.results.get("refractive_index", 1.0)
    z0 = float(cfg["fov_min_m"][2])
    shift = 0.5 * (float(cfg["fov_max_m"][2]) - z0)
    z_max = float(cfg.get("z_actuator_range_m", z0))
    params = {"medium_index": n_medium, "cornea_index": cfg["cornea_index"]}
    yield from ctx.switch_to(2)
    res: FitResult | None = None
    for k in range(MAX_EXTRA_VOLUMES + 1):
        zs = tuple(z0 + j * shift for j in range(k + 1))
        if zs[-1] > z_max:
            break
        attempt = yield from ctx.fit("modeler", "pc_model", params=dict(params, volumes=k + 1),
                                     volume_z_m=zs)
        if attempt.ok or res is None or not res.ok:
            res = attempt
        if res.ok and json.loads(res.values_json).get(
                "capsule_truncated_fraction", 0.0) <= MAX_TRUNCATED_FRACTION:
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


def _scene(ctx: StepContext) -> tuple[Any, Any]:
    from capsule_actors.geometry import Ellipsoid
    from capsule_actors.planning.waypoints import PupilAperture

    v = ctx.results["capsule"]
    capsule = Ellipsoid(np.array(v["center_m"]), np.array(v["radii_m"]),
                        np.array(v["rotation"]).reshape(3, 3))
    pupil = PupilAperture(np.array(v["pupil_center_m"]), np.array(v["pupil_axis"]),
                          float(v["pupil_radius_m"]),
                          float(ctx.config.get("iris_thickness_m", 0.0)))
    return capsule, pupil


def _waypoints(ctx: StepContext, alpha_deg: float) -> Any:
    from capsule_actors.planning.waypoints import WaypointConfig, generate_waypoints

    capsule, pupil = _scene(ctx)
    return generate_waypoints(capsule, pupil, ctx.results["oct_from_base"], ctx.params,
                              ctx.limits, WaypointConfig(alpha_rad=float(np.deg2rad(alpha_deg))),
                              ctx.stage_m())


# Moves mostly along the shaft (a withdrawn hop's way back and in, a probe's
# way in): at 0.8 of the d3 speed a 1.5 mm withdrawal ran ahead of the
# tracker and the smoother's gate held the arm (phantom --quick: 40-52 holds).
SHAFT_SPEED_FRACTION = 0.2


def _visit(ctx: StepContext, q_list: np.ndarray, n_distances: int, settle_s: float = SETTLE_S,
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
    from capsule_actors.planning.scan_outward import model_offsets_m, transit_poses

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
                d = _median(got)[0] - fiber_offset_m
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
        d = _median(got)[0] - fiber_offset_m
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


def _capsule_distances(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per visited pose the distance to the capsule and whether it is one.

    The V-scan model is the capsule (the segmentation's last layer of a
    structure, behind residual lens material), so the A-scan distances fitted
    against it and turned into capsule points must be to the same surface:
    the last layer the tracker actor reports (``Distance.capsule_distance_m``).
    As in the planner's mapping (:func:`capsule_actors.lab.mapping.simulate_mapping`):
    when most poses see lens material in front of the capsule, the lens lines
    the bag, so a pose without it saw a lens front whose capsule was not
    resolved: not a capsule distance (False in the mask).
    """
    from capsule_actors.lab.mapping import capsule_resolved

    d = rows[:, ROW_CAPSULE]
    return d, capsule_resolved(np.isfinite(d), rows[:, ROW_LENS_LED] > 0.5)


# ---------------------------------------------------------------- step 3


def fiber_offset(ctx: StepContext) -> Script:
    """Step 3: d_tip from A-scans at pupillary poses vs the corrected V-scan (Sec. IV-C)."""
    from capsule_actors.planning.waypoints import REGION_PUPILLARY

    wp = _waypoints(ctx, float(ctx.config.get("fiber_alpha_deg", 3.0)))
    pupillary = np.flatnonzero(wp.region == REGION_PUPILLARY)
    n = int(ctx.config.get("fiber_poses", 20))
    if pupillary.size < 3:
        return False, f"only {pupillary.size} pupillary waypoints", {}
    pick = pupillary[np.linspace(0, pupillary.size - 1, min(n, pupillary.size)).astype(int)]
    yield from ctx.switch_to(1)
    rows, err = yield from _visit(ctx, wp.q[pick], DISTANCES_PER_POSE)
    if err:
        return False, err, {}
    r = np.array(rows).reshape(-1, ROW_LENS_LED + 1)
    d_caps, ok = _capsule_distances(r)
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


# ---------------------------------------------------------------- step 4


# The outward, self-correcting scan is opt-in (procedure config ``scan_order =
# "outward"``, ``scan_standoff_correction = True``): on the phantom it is no
# worse (full run: model after the update 13.2 vs 14.1 um, cleaning 96.7 %),
# but on the pig (full run, seed 2, index gate loosened) the scan completed
# while the simulator's true tool-to-tissue distance reached -225 um (two
# retracts) where the TSP scan aborts after three retracts. Until that is
# understood and measured safe the default is the TSP scan (docs/planning.md).
SCAN_ORDER_DEFAULT = "tsp"
SCAN_STANDOFF_CORRECTION_DEFAULT = False


def equatorial_scan(ctx: StepContext) -> Script:
    """Step 4: waypoints at alpha = 3 deg, mapped outward, tracker running (Sec. IV-D).

    Order (``scan_order``, default :data:`SCAN_ORDER_DEFAULT`): "tsp", one
    tour over all; "outward", bands of increasing lateral distance from the
    V-scan cloud's footprint, a short tour in each
    (:func:`capsule_actors.planning.scan_outward.outward_order`). Stand-off
    (``scan_standoff_correction``, default off): before each waypoint d3 is
    moved by the model error predicted from the capsule distances already
    measured nearby (:class:`~capsule_actors.planning.scan_outward.OutwardScan`).
    """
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

    cfg = ctx.config
    alpha = float(cfg.get("scan_alpha_deg", 3.0))
    wp = _waypoints(ctx, alpha)
    if wp.count < 3:
        return False, f"only {wp.count} scanning waypoints at {alpha:g} deg", {}
    yield ("joints",)
    capsule, pupil = _scene(ctx)
    keys = outward_keys(wp.target_in_oct_m, ctx.results.get("pc_cloud"), pupil.center_m,
                        pupil.axis)
    # solve_local, not fast_tsp: fast_tsp works to a wall-clock budget with its
    # own seeds, so a run and its replay (or two runs) could order differently.
    q0 = ctx.q_now()
    width = float(cfg.get("scan_band_width_m", default_band_width_m(wp.target_in_oct_m)))
    if cfg.get("scan_order", SCAN_ORDER_DEFAULT) == "tsp":
        tour = solve_local(joint_costs(q0, wp.q), wp.q)
    else:
        tour = outward_order(q0, wp.q, outward_bands(keys, width))
    order = np.asarray(tour.order)
    cap = int(cfg.get("scan_max_waypoints", 10_000))
    # A capped outward scan (--quick) takes every k-th waypoint of the order:
    # still outward, over all bands; the neighbourhood grows with the spacing.
    # ("tsp": the first ones, as before.)
    thinning = 1.0
    if cfg.get("scan_order", SCAN_ORDER_DEFAULT) == "tsp":
        order = order[:cap]
    elif order.size > cap:
        thinning = order.size / max(cap, 1)
        order = order[np.unique(np.linspace(0, order.size - 1, cap).astype(int))]
    offset = ctx.results.get("fiber_offset_m", 0.0)
    scan = None
    if cfg.get("scan_standoff_correction", SCAN_STANDOFF_CORRECTION_DEFAULT):
        spacing = float(np.sqrt(thinning))
        scan = OutwardScan(wp.q[order], keys[order],
                           radius_rad=NEIGHBOUR_RADIUS_ALPHA * float(np.deg2rad(alpha)) * spacing,
                           band_width_m=width * spacing, limits=ctx.limits)
    yield from ctx.switch_to(1)
    # Neighbouring waypoints are 3 deg apart: short hops; 0.1 s settle, 3 A-scans.
    rows, err = yield from _visit(ctx, wp.q[order], 3, SCAN_SETTLE_S, 0.8, offset, scan, capsule,
                                  float(np.deg2rad(alpha)))
    ctx.sensor(ctx.results.get("refractive_index", 1.0), offset)
    if err:
        return False, err, {}
    r = np.array(rows).reshape(-1, ROW_LENS_LED + 1)
    d_caps, ok = _capsule_distances(r)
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


# ---------------------------------------------------------------- step 5


def model_update(ctx: StepContext) -> Script:
    """Refit the capsule with the equatorial points (Sec. V)."""
    res = yield from ctx.fit("modeler", "model_update", ctx.results["intraocular_points"],
                             params={"intraocular_weight": 1.0})
    if not res.ok:
        return False, res.reason, {}
    v = json.loads(res.values_json)
    ctx.results["capsule"].update(v)
    return True, "", v


# ---------------------------------------------------------------- step 6


def cleaning(ctx: StepContext) -> Script:
    """Sinusoidal sweep with the PI distance loop holding 1 mm (Sec. VI-D)."""
    from capsule_actors.planning.cleaning import (
        CORRECTED_SENSITIVITY_RATE_PER_S,
        CORRECTED_SURFACE_SPEED_M_S,
        CleaningConfig,
        plan_cleaning,
    )
    from capsule_actors.planning.waypoints import WaypointConfig

    capsule, pupil = _scene(ctx)
    yield ("joints",)
    corr = _axial_correction(ctx, capsule)
    options = dict(ctx.config.get("cleaning", {}))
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
    max_s = float(ctx.config.get("cleaning_max_s", 1e9))
    k = min(q.shape[0], int(max_s * traj.rate_hz) + 1)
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
    if ctx.config.get("compare_open_loop", False):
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
    model (:class:`capsule_actors.lab.mapping.AxialCorrection`), or None (no scan,
    too few points, or ``axial_correction`` false in the config)."""
    from capsule_actors.lab.mapping import (
        MIN_CORRECTION_POINTS,
        AxialCorrection,
        consistent_offsets,
    )

    rows = ctx.results.get("scan_rows")
    if rows is None or not ctx.config.get("axial_correction", True):
        return None
    offset = float(ctx.results.get("scan_fiber_offset_m", 0.0))
    faces = rows[:, 0:3] + offset * rows[:, 3:6]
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


SCRIPTS: dict[str, Callable[[StepContext], Script]] = {
    "registration": registration,
    "refractive_calibration": refractive_calibration,
    "pc_modelling": pc_modelling,
    "fiber_offset": fiber_offset,
    "equatorial_scan": equatorial_scan,
    "model_update": model_update,
    "cleaning": cleaning,
}
