"""How fast may the cleaning sweep go? A closed-loop stand-off simulation (paper Sec. VI-D).

The cleaning trajectory's insertion ``d3`` is feed-forward from the capsule
*model*; the true capsule differs from it by the mapping error, the true arm
from the nominal one by its link errors, and the eye moves (pulsation,
drift). The outer PI distance loop (:mod:`capsule_actors.control.distance_control`)
corrects ``d3`` from A-scans, but it corrects with a rise time of ~1 s: the
faster the tool sweeps over the tissue, the faster the feed-forward error
changes under it and the less of it the loop removes. This module measures
that, instead of assuming a speed:

* the timed sweep (:func:`capsule_actors.planning.trajectory.time_path` at a given
  surface speed) is played at 100 Hz into the inner-loop model
  (:class:`capsule_actors.drivers.sim.robot_model.ArmModel`, 1 kHz PID, 18 Hz
  bandwidth, encoder quantisation) exactly as the controller actor does
  (feed-forward + the correction spread at its rate limit; the correction from
  the feed-forward-error observer on each new estimate, or with
  ``structure="pi"`` the PI at 10 Hz, on estimates younger than 200 ms that
  passed the smoother's gate);
* every 50 ms (100 lines at 2 kHz) an A-scan is synthesised on the *true*
  eye (:func:`capsule_actors.drivers.sim.ascan_model.synthesize_ascan`) from the true
  fibre pose at the middle of the averaging block (the arm's actual joints,
  true links and registration, the eye displaced by the tissue motion),
  tracked by the window-search tracker (:func:`capsule_actors.sensing.tracker.track`)
  and smoothed (:func:`capsule_actors.sensing.smoother.smoother_step`, ``d3`` input
  and the same sweep allowance as the smoother actor);
* the stand-off is the hidden truth: tooltip to the first tissue surface on
  the true tool axis, every 10 ms.

:func:`speed_curve` runs that at several speeds with the same noise (one
seed, common random numbers) and :func:`max_safe_surface_speed` keeps the
fastest speed meeting a :class:`SafetyCriterion` -- by default the paper's
achieved mean error (|d - 1 mm| <= 47 um on average) and a floor of 0.8 mm
that the distance must never cross -- while the trajectory also stays inside
the joint speed limits (``time_path`` enforces them; the achieved peak
surface speed is reported, so a requested speed the joints cannot deliver
shows up as such).

Modelled simplifications (stated): the A-scan is synthesised from one pose
(mid-block) rather than averaged over the 50 ms of motion; the smoother and
tracker run with no transport latency beyond the block; no faults.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.control.distance_control import (
    SETPOINT_M,
    DistanceControllerConfig,
    PIState,
    ff_error_step,
    pi_step,
    reset_to,
)
from capsule_actors.drivers.sim.ascan_model import synthesize_ascan
from capsule_actors.drivers.sim.robot_model import ArmModel, ServoDesign, design_servo
from capsule_actors.drivers.sim.tissue_motion import TissueMotion
from capsule_actors.geometry import apply_rotation, apply_transform, fiber_face
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.lab.mapping import MappingWorld
from capsule_actors.planning.cleaning import CleaningConfig, time_sweep
from capsule_actors.planning.trajectory import JointTrajectory
from capsule_actors.sensing.smoother import SmootherConfig, SmootherState, smoother_step
from capsule_actors.sensing.tracker import TrackerState, track

TICK_S = 0.01  # the controller's 100 Hz set-point tick (actors/controller.py)
PI_EVERY_TICKS = 10  # 10 Hz outer loop
ASCAN_EVERY_TICKS = 5  # 20 Hz A-scans: 100 lines at 2 kHz
ESTIMATE_MAX_AGE_S = 0.2  # the controller ignores older estimates
# The smoother actor's lever (actors/smoother.py SWEEP_LEVER_M): a rotation by
# dtheta sweeps the spot by ~lever * dtheta. Kept equal by a test.
SWEEP_LEVER_M = 15e-3
MAX_SIM_TICKS = 30_000  # 300 s of sweep per run: bounds the CPU (~25 ms per simulated s)
PAPER_MEAN_ERROR_M = 47e-6  # paper Sec. VI-D: mean |d - 1 mm| with distance control
MIN_DISTANCE_M = 0.8e-3  # 200 um of the 1 mm stand-off is the most we let the loop lose
assert ASCAN_EVERY_TICKS * TICK_S == 0.05
assert PI_EVERY_TICKS * TICK_S == 0.1
assert MIN_DISTANCE_M < SETPOINT_M


@dataclass(frozen=True)
class SafetyCriterion:
    """When a sweep speed is safe: mean and worst stand-off error, tracker lock."""

    max_mean_abs_error_m: float = PAPER_MEAN_ERROR_M
    min_distance_m: float = MIN_DISTANCE_M
    min_found_fraction: float = 0.9  # A-scans with a tissue edge in the window

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_mean_abs_error_m) and self.max_mean_abs_error_m > 0):
            raise ValueError(f"max_mean_abs_error_m: expected > 0, got {self.max_mean_abs_error_m}")
        if not (math.isfinite(self.min_distance_m) and 0 < self.min_distance_m < SETPOINT_M):
            raise ValueError(f"min_distance_m: expected in (0, {SETPOINT_M}), "
                             f"got {self.min_distance_m}")
        if not 0 <= self.min_found_fraction <= 1:
            raise ValueError(f"min_found_fraction: expected in [0, 1], "
                             f"got {self.min_found_fraction}")


@dataclass(frozen=True)
class LoopPlant:
    """The hidden truth the closed loop runs against, and the inner-loop model.

    ``world`` is the mapping world (true eye, registration, links, ``d_tip``,
    A-scan and tracker configuration); ``motion`` the tissue motion
    parameters ``(amplitude_m, frequency_hz, direction, drift_m,
    drift_time_constant_s)`` or None for a still eye.
    """

    world: MappingWorld
    stage_m: NDArray[np.float64]
    servo: ServoDesign
    length_resolution_m: float = 1e-6
    angle_resolution_rad: float = 20e-6
    stage_speed_m_s: float = 2e-3
    motion: tuple[float, float, tuple[float, float, float], float, float] | None = None
    planner_fiber_offset_m: float | None = None  # d_tip the tracker is told; None: the truth

    @classmethod
    def from_scenario(cls, scenario: object, world: MappingWorld) -> LoopPlant:
        r = scenario.robot  # type: ignore[attr-defined]
        n = scenario.noise  # type: ignore[attr-defined]
        m = scenario.motion  # type: ignore[attr-defined]
        motion = (float(m.amplitude_m), float(m.frequency_hz),
                  tuple(float(v) for v in m.direction), float(m.drift_m),
                  float(m.drift_time_constant_s))
        servo = design_servo(float(r.inner_loop_rate_hz), float(r.inner_loop_bandwidth_hz),
                             float(r.motor_time_constant_s))
        return cls(world=world, stage_m=np.asarray(r.stage_m, dtype=np.float64), servo=servo,
                   length_resolution_m=float(n.robot_resolution_m),
                   angle_resolution_rad=float(n.robot_angle_resolution_rad),
                   stage_speed_m_s=float(r.stage_speed_m_s), motion=motion)


@dataclass(frozen=True)
class StandoffRun:
    """Outcome of one closed-loop sweep at one requested surface speed.

    Distances are true tooltip-to-tissue stand-offs over the evaluated ticks;
    ``open_loop_*`` the same sweep on the feed-forward alone (the arm exactly
    at the set-points), for the paper's comparison (763 um without control).
    """

    speed_m_s: float
    peak_surface_speed_m_s: float
    duration_s: float
    mean_abs_error_m: float
    rms_error_m: float
    max_abs_error_m: float
    min_distance_m: float
    open_loop_mean_abs_error_m: float
    found_fraction: float
    gated_fraction: float
    within_velocity_limits: bool

    def safe(self, criterion: SafetyCriterion) -> bool:
        return bool(self.mean_abs_error_m <= criterion.max_mean_abs_error_m
                    and self.min_distance_m >= criterion.min_distance_m
                    and self.found_fraction >= criterion.min_found_fraction
                    and self.within_velocity_limits)


@dataclass(frozen=True)
class SpeedCurve:
    """Stand-off error against surface speed and the fastest safe speed (None: none safe)."""

    runs: tuple[StandoffRun, ...]
    criterion: SafetyCriterion
    safe_speed_m_s: float | None

    @property
    def ok(self) -> bool:
        return self.safe_speed_m_s is not None


def _true_fiber(q: NDArray[np.float64], plant: LoopPlant) -> tuple[NDArray, NDArray]:
    w = plant.world
    poses = forward_kinematics(q, w.params, plant.stage_m)
    axes = apply_rotation(w.oct_from_base, poses[..., :3, 2])
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    faces = fiber_face(apply_transform(w.oct_from_base, poses[..., :3, 3]), axes, w.fiber_offset_m)
    return faces, axes


def true_standoff(q: ArrayLike, plant: LoopPlant, eye_offset_m: ArrayLike | None = None
                  ) -> NDArray[np.float64]:
    """Tooltip to the first tissue surface along the true tool axis, per pose (m; NaN: none).

    ``eye_offset_m`` (n, 3): the eye's displacement (OCT frame) at each pose.
    """
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim != 2 or qa.shape[1] != 4 or not np.all(np.isfinite(qa)):
        raise ValueError(f"q: expected finite (n, 4), got {qa.shape}")
    faces, axes = _true_fiber(qa, plant)
    if eye_offset_m is not None:
        faces = faces - np.asarray(eye_offset_m, dtype=np.float64)
    trace = plant.world.eye.trace(faces, axes, max_events=1)
    path = np.where(trace.kind[:, 0] > 0, trace.path_m[:, 0], np.nan)
    # the tooltip sits -d_tip beyond the fibre face along the axis
    return path + plant.world.fiber_offset_m


def _eye_offsets(plant: LoopPlant, n: int, rng: np.random.Generator) -> NDArray[np.float64]:
    if plant.motion is None:
        return np.zeros((n, 3))
    amp, freq, direction, drift, tau = plant.motion
    motion = TissueMotion(amp, freq, direction, drift, tau, rng)
    if motion.still:
        return np.zeros((n, 3))
    eye_rot = plant.world.eye.oct_from_eye
    return np.array([apply_rotation(eye_rot, motion.offset_m(k * TICK_S)) for k in range(n)])


def simulate_standoff(
    trajectory: JointTrajectory,
    plant: LoopPlant,
    limits: JointLimits,
    rng: np.random.Generator,
    controller: DistanceControllerConfig | None = None,
    smoother: SmootherConfig | None = None,
    lead_in_s: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], dict[str, Any]]:
    """Play ``trajectory`` through the closed loop; true stand-off per 10 ms tick.

    Parameters
    ----------
    trajectory : JointTrajectory
        Set-points at 100 Hz (feed-forward, ``d3`` from the capsule model).
    plant : LoopPlant
    limits : JointLimits
    rng : numpy.random.Generator
        A-scan speckle/noise and the tissue motion.
    controller, smoother : optional
        Defaults: Ziegler-Nichols PI, the smoother's paper tuning.
    lead_in_s : float
        The loop first holds the start pose this long (not evaluated), so a
        section from the middle of a sweep starts with a converged loop.

    Returns
    -------
    standoff_m : (n,) float
        True stand-off at each set-point tick of the sweep (after the lead-in).
    q_actual : (n, 4) float
        The arm's joints at those ticks.
    stats : dict
        ``found_fraction``, ``gated_fraction`` of the A-scans; ``scans`` (k, 6)
        per A-scan: time (s, lead-in included), tracker distance (tip, m),
        found, smoothed distance (m), gated, true distance (tip, m).
    """
    if not math.isclose(trajectory.rate_hz, 1.0 / TICK_S):
        raise ValueError(f"trajectory: expected {1 / TICK_S:g} Hz set-points, "
                         f"got {trajectory.rate_hz}")
    if not (math.isfinite(lead_in_s) and 0 <= lead_in_s <= 30):
        raise ValueError(f"lead_in_s: expected 0..30 s, got {lead_in_s}")
    n_lead = round(lead_in_s / TICK_S)
    q_ff = np.vstack([np.repeat(trajectory.q[:1], n_lead, axis=0), trajectory.q])
    n = q_ff.shape[0]
    if n > MAX_SIM_TICKS:
        raise ValueError(f"trajectory: {n} ticks exceed {MAX_SIM_TICKS}; simulate a section")
    ctl = controller or DistanceControllerConfig.default()
    smc = smoother or SmootherConfig()
    w = plant.world
    d_tip = w.fiber_offset_m if plant.planner_fiber_offset_m is None \
        else plant.planner_fiber_offset_m
    offsets = _eye_offsets(plant, n, rng)
    arm = ArmModel.for_arm(plant.servo, limits, plant.stage_speed_m_s,
                           plant.length_resolution_m, plant.angle_resolution_rad, q_ff[0],
                           plant.stage_m)
    steps = round(TICK_S * plant.servo.rate_hz)
    pi = reset_to(PIState(), float(q_ff[0, 2]))
    tracker = TrackerState.start(SETPOINT_M - d_tip, w.tracker)
    sm = SmootherState.empty()
    # (time, distance, gated, sigma, tick of the block's middle, not yet used by the observer)
    estimate: tuple[float, float, bool, float, int, bool] | None = None
    correction = correction_target = 0.0
    q_act = np.empty((n, 4))
    enc_q = np.empty((n, 4))  # encoder joints per tick (what the joint states say)
    observer = ctl.structure == "observer"
    angles_last: NDArray[np.float64] | None = None
    found = gated = scans = 0
    log: list[tuple[float, float, bool, float, bool, float]] = []
    ramp = ctl.rate_limit_m_s * TICK_S
    for k in range(n):
        t = k * TICK_S
        if observer:
            if estimate is not None and estimate[5] and not estimate[2] \
                    and t - estimate[0] <= ESTIMATE_MAX_AGE_S:
                m = estimate[4]
                correction_target = ff_error_step(correction_target, ctl, estimate[1],
                                                  float(enc_q[m, 2]), float(q_ff[m, 2]),
                                                  estimate[3])
                estimate = (*estimate[:5], False)
        elif k % PI_EVERY_TICKS == 0 and estimate is not None and not estimate[2] \
                and t - estimate[0] <= ESTIMATE_MAX_AGE_S:
            pi, res = pi_step(pi, ctl, estimate[1], float(q_ff[k, 2]))
            correction_target = res.correction_m
        correction += max(-ramp, min(ramp, correction_target - correction))
        cmd = q_ff[k].copy()
        cmd[2] = min(max(cmd[2] + correction, ctl.d3_min_m), ctl.d3_max_m)
        arm.set_target(np.concatenate([cmd, plant.stage_m]))
        arm.step(steps)
        q_act[k] = arm.position[:4]
        enc_q[k] = arm.encoder()[:4]
        if k % ASCAN_EVERY_TICKS == ASCAN_EVERY_TICKS - 1:
            mid = k - ASCAN_EVERY_TICKS // 2  # the pose in the middle of the averaging block
            face, axis = _true_fiber(q_act[mid], plant)
            scan = synthesize_ascan(w.eye, face - offsets[mid], axis, w.ascan, rng)
            tracker, tr = track(tracker, scan.samples, scan.sample_spacing_m, w.tracker)
            enc = enc_q[k]  # joints at the A-scan's stamp, as the smoother actor takes them
            sweep = 0.0 if angles_last is None else SWEEP_LEVER_M * float(
                np.max(np.abs(enc[:2] - angles_last)))
            angles_last = enc[:2].copy()
            sm, out = smoother_step(sm, tr.distance_m + d_tip, tr.found,
                                    round((t + TICK_S) * 1e9), smc, float(enc[2]), sweep)
            scans += 1
            found += int(tr.found)
            if sm.initialised and math.isfinite(out.distance_m):
                estimate = (t + TICK_S, out.distance_m, out.gated, out.sigma_m, mid, True)
                gated += int(out.gated)
            log.append((t, tr.distance_m + d_tip, tr.found, out.distance_m, out.gated,
                        scan.true_distance_m + w.fiber_offset_m))
    standoff = true_standoff(q_act[n_lead:], plant, offsets[n_lead:])
    stats = {"found_fraction": found / max(scans, 1), "gated_fraction": gated / max(scans, 1),
             "scans": np.array(log, dtype=np.float64).reshape(-1, 6)}
    return standoff, q_act[n_lead:], stats


def _surface_speed_peak(q: NDArray[np.float64], plant: LoopPlant, capsule_points: NDArray
                        ) -> float:
    return float(np.max(np.linalg.norm(np.diff(capsule_points, axis=0), axis=1)) / TICK_S)


def run_speed(
    q_path: ArrayLike,
    surface_points_m: ArrayLike,
    speed_m_s: float,
    plant: LoopPlant,
    limits: JointLimits,
    seed: int,
    config: CleaningConfig | None = None,
    window: tuple[float, float] | None = None,
    lead_in_s: float = 2.0,
    planner_params: KinematicParams | None = None,
    incidence_cos: ArrayLike | None = None,
) -> StandoffRun:
    """Time the path at ``speed_m_s`` and run the closed loop over it (or over ``window``).

    ``q_path`` (m, 4) and ``surface_points_m`` (m, 3) are the dense sweep and
    its capsule-model footprints (:class:`capsule_actors.planning.cleaning.CleaningPlan`
    ``path_q``, and the model targets). ``window_s`` ``(t0, t1)`` simulates
    only that part of the timed sweep (with ``lead_in_s`` of converged hold
    before it); None simulates all of it, from rest, with no lead-in.
    """
    if not (math.isfinite(speed_m_s) and 0 < speed_m_s <= 0.05):
        raise ValueError(f"speed_m_s: expected 0 < v <= 0.05 m/s, got {speed_m_s}")
    cfg = replace(config or CleaningConfig(), surface_speed_m_s=float(speed_m_s))
    traj = time_sweep(q_path, surface_points_m, limits, cfg, incidence_cos)
    q = traj.q
    lead = 0.0
    if window is not None:
        f0, f1 = window
        if not (0 <= f0 < f1 <= 1):
            raise ValueError(f"window: expected 0 <= f0 < f1 <= 1, got {window}")
        k0 = round(f0 * (q.shape[0] - 1))
        k1 = round(f1 * (q.shape[0] - 1)) + 1
        if k1 - k0 < 2:
            raise ValueError(f"window: {window} leaves no sweep of {traj.duration_s:.1f} s")
        traj = JointTrajectory(traj.rate_hz, q[k0:k1], traj.qdot[k0:k1])
        lead = lead_in_s
    rng = np.random.default_rng(seed)
    standoff, _, stats = simulate_standoff(traj, plant, limits, rng, lead_in_s=lead)
    ff_off = true_standoff(traj.q, plant)
    err = standoff - SETPOINT_M
    params = planner_params or KinematicParams.nominal()
    fp = _model_points(traj.q, params, plant)
    return StandoffRun(
        speed_m_s=float(speed_m_s),
        peak_surface_speed_m_s=_surface_speed_peak(traj.q, plant, fp),
        duration_s=traj.duration_s,
        mean_abs_error_m=float(np.nanmean(np.abs(err))),
        rms_error_m=float(np.sqrt(np.nanmean(err**2))),
        max_abs_error_m=float(np.nanmax(np.abs(err))),
        min_distance_m=float(np.nanmin(standoff)) if np.any(np.isfinite(standoff)) else 0.0,
        open_loop_mean_abs_error_m=float(np.nanmean(np.abs(ff_off - SETPOINT_M))),
        found_fraction=stats["found_fraction"],
        gated_fraction=stats["gated_fraction"],
        within_velocity_limits=traj.within_velocity_limits(limits),
    )


def _model_points(q: NDArray[np.float64], params: KinematicParams, plant: LoopPlant
                  ) -> NDArray[np.float64]:
    """Where the planned (nominal) tool axis puts the tip plus the 1 mm stand-off."""
    poses = forward_kinematics(q, params, plant.stage_m)
    o = plant.world.oct_from_base
    return apply_transform(o, poses[:, :3, 3]) + SETPOINT_M * apply_rotation(o, poses[:, :3, 2])


def speed_curve(
    q_path: ArrayLike,
    surface_points_m: ArrayLike,
    speeds_m_s: ArrayLike,
    plant: LoopPlant,
    limits: JointLimits,
    seed: int,
    criterion: SafetyCriterion | None = None,
    window: tuple[float, float] | None = None,
    config: CleaningConfig | None = None,
    incidence_cos: ArrayLike | None = None,
    planner_params: KinematicParams | None = None,
) -> SpeedCurve:
    """Closed-loop stand-off at each speed (same seed for all) and the fastest safe one."""
    speeds = np.asarray(speeds_m_s, dtype=np.float64)
    if speeds.ndim != 1 or not 1 <= speeds.size <= 20 or not np.all(np.isfinite(speeds)):
        raise ValueError(f"speeds_m_s: expected 1..20 finite speeds, got {speeds!r}")
    crit = criterion or SafetyCriterion()
    runs = tuple(run_speed(q_path, surface_points_m, float(v), plant, limits, seed, config,
                           window=window, incidence_cos=incidence_cos,
                           planner_params=planner_params)
                 for v in np.sort(speeds))
    return SpeedCurve(runs=runs, criterion=crit, safe_speed_m_s=max_safe_surface_speed(runs, crit))


def max_safe_surface_speed(runs: tuple[StandoffRun, ...] | list[StandoffRun],
                           criterion: SafetyCriterion) -> float | None:
    """The fastest speed whose run -- and every slower run's -- meets ``criterion``.

    Requiring the slower runs to pass too keeps a lucky fast run above an
    unsafe slower one from being chosen. None when the slowest already fails.
    """
    best = None
    for r in sorted(runs, key=lambda r: r.speed_m_s):
        if not r.safe(criterion):
            break
        best = r.speed_m_s
    return best
