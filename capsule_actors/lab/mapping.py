"""Simulated equatorial mapping: scan the waypoints, localise the capsule, refit (Sec. V, VI).

Two roles are kept apart, as in :mod:`capsule_actors.lab.experiments`:

* the **planner** (:class:`PlanningScene`) knows the transpupillary capsule
  fit, the pupil, the registration ``oct_from_base``, the nominal link
  parameters, the joint limits and the current pose;
* the **world** (:class:`MappingWorld`) is the hidden truth of a scenario:
  the true eye (:class:`~capsule_actors.drivers.sim.eye.EyeModel`), the true link
  parameters, the true fibre offset ``d_tip``. It synthesises the A-scan at
  every waypoint from the *true* tool pose
  (:func:`~capsule_actors.drivers.sim.ascan_model.synthesize_ascan`) and is the
  evaluator.

At each waypoint the window-search tracker (:mod:`capsule_actors.sensing.tracker`)
is started at the distance the model predicts (+-0.5 mm) and run over
A-scans until three find the tissue (the procedure's protocol); where the
structure found is lens material lining the bag, its last layer is the
capsule (:func:`capsule_actors.sensing.layers.layer_edges`). The capsule point is then
estimated with the paper's Eq. (tissueEst): ``p = tip + z (d_tip + d)`` from the planner's
forward kinematics and registration. Its localisation error is the
Euclidean distance to the true capsule surface
(:attr:`~capsule_actors.drivers.sim.eye.EyeModel.capsule_surface`: the ellipsoid, or the
lens shape of the pig scenario) -- the exact closest point, i.e. the paper's
nearest ground-truth point in the limit of a dense V-scan.

What is simulated and what is assumed (see docs/planning.md):

* the transpupillary point cloud is the true posterior capsule visible
  through the pupil, sampled every ``vscan_spacing_m``, with Gaussian error
  along the OCT beam of ``vscan_sigma_m`` (42 um: the paper's RMS after
  spatial calibration, Table III) -- the V-scan rendering, segmentation and
  refraction correction are not run here;
* the planner's registration and link parameters come from a simulated
  pre-operative registration (:func:`simulate_registration`): the tooltip
  and axis at ``REGISTRATION_POSES`` poses of the true arm, detected with the
  tooltip detector's measured error, then the imaging engineer's
  :func:`~capsule_actors.calibration.registration.register_robot_to_oct` and
  :func:`~capsule_actors.calibration.registration.calibrate_kinematics` (the joint fit
  of the registration and the identifiable link parameters), as the
  procedure's registration step does. ``kinematics="nominal"`` keeps the
  nominal links and the registration fitted with them (the old behaviour,
  for comparison);
* the pupil is the scenario's true pupil and ``d_tip`` the true one, as if
  fibre-offset calibration (Step 3) had found it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.drivers.sim.ascan_model import AScanConfig, synthesize_ascan
from capsule_actors.drivers.sim.eye import EyeModel
from capsule_actors.geometry import Ellipsoid, apply_rotation, apply_transform, fiber_face
from capsule_actors.imaging.capsule_model import (
    CapsuleFit,
    CapsulePrior,
    fit_capsule_ellipsoid,
    update_capsule_fit,
)
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.planning.axial_correction import MIN_CORRECTION_POINTS, AxialCorrection
from capsule_actors.planning.waypoints import REGION_EQUATORIAL, REGION_PUPILLARY, PupilAperture
from capsule_actors.safety import ASCAN_PERIOD_S
from capsule_actors.sensing.layers import capsule_resolved, layer_edges
from capsule_actors.sensing.tracker import PLANNED_WINDOW_M, TrackerConfig, TrackerState, track

VSCAN_SIGMA_M = 42e-6  # paper Table III: RMS error after spatial calibration
VSCAN_SPACING_M = 0.1e-3  # 100 um between transpupillary capsule points (V-scan step 50 um)
MAX_WAYPOINTS = 5000
# Simulated pre-operative registration (what the procedure's registration
# step does with rendered V-scans): the run's default pose count, and the
# tooltip detector's measured error on rendered tool V-scans (docs/imaging.md:
# tip 7.2 um RMS 3-D, axis 0.66 mrad RMS), split evenly over the components.
REGISTRATION_POSES = 12
TOOLTIP_SIGMA_M = 7.2e-6 / np.sqrt(3.0)
TOOL_AXIS_SIGMA_RAD = 0.66e-3 / np.sqrt(2.0)
KINEMATICS_MODES = ("calibrated", "nominal")


@dataclass(frozen=True)
class PlanningScene:
    """Everything the planner knows (OCT frame for the eye, SI)."""

    capsule_fit: CapsuleFit
    pupil: PupilAperture
    oct_from_base: NDArray[np.float64]
    params: KinematicParams
    limits: JointLimits
    stage_m: NDArray[np.float64]
    start_q: NDArray[np.float64]
    tool_diameter_m: float
    fiber_offset_m: float
    registration: SimulatedRegistration | None = None

    @property
    def capsule(self) -> Ellipsoid:
        assert self.capsule_fit.ellipsoid is not None
        return self.capsule_fit.ellipsoid


@dataclass(frozen=True)
class MappingWorld:
    """The hidden truth that answers the probe."""

    eye: EyeModel
    oct_from_base: NDArray[np.float64]
    params: KinematicParams
    fiber_offset_m: float
    ascan: AScanConfig
    tracker: TrackerConfig


@dataclass(frozen=True)
class MappingResult:
    """Per-waypoint outcome of the simulated scan, in visiting order.

    ``points_in_oct_m`` (n, 3) estimated capsule points (NaN where the
    tracker found nothing), ``found`` (n,) bool, ``error_m`` (n,) distance of
    each estimate to the true capsule (NaN where not found), ``region`` (n,)
    ``REGION_*`` of the planned target. ``n_ascans`` (n,) A-scans taken;
    ``lens_led`` (n,) the structure found has lens material in front of the
    capsule; ``unresolved`` (n,) a find dropped because the capsule behind the
    lens was not resolved (see :func:`simulate_mapping`); ``front_distance_m``
    (n,) median physical distance from the fibre face to the first tissue
    surface the tracker followed (NaN where nothing was found).
    """

    points_in_oct_m: NDArray[np.float64]
    found: NDArray[np.bool_]
    error_m: NDArray[np.float64]
    region: NDArray[np.int64]
    n_ascans: NDArray[np.int64] | None = None
    lens_led: NDArray[np.bool_] | None = None
    unresolved: NDArray[np.bool_] | None = None
    front_distance_m: NDArray[np.float64] | None = None

    def rms_m(self, region: int | None = None) -> float:
        sel = self.found if region is None else self.found & (self.region == region)
        e = self.error_m[sel]
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def transpupillary_points(eye: EyeModel, rng: np.random.Generator,
                          spacing_m: float = VSCAN_SPACING_M,
                          sigma_m: float = VSCAN_SIGMA_M) -> NDArray[np.float64]:
    """The pupillary posterior capsule as a corrected V-scan would give it (see module doc)."""
    if not (np.isfinite(sigma_m) and sigma_m >= 0):
        raise ValueError(f"sigma_m: expected >= 0, got {sigma_m}")
    pts = eye.posterior_capsule_points(spacing_m)
    rel = pts - eye.pupil_center_m
    along = rel @ eye.axis
    radial = np.linalg.norm(rel - along[:, None] * eye.axis, axis=1)
    vis = pts[radial < eye.pupil_radius_m]
    noise = np.zeros_like(vis)
    noise[:, 2] = rng.normal(0.0, sigma_m, len(vis)) if sigma_m > 0 else 0.0
    return vis + noise


@dataclass(frozen=True)
class SimulatedRegistration:
    """Outcome of :func:`simulate_registration` (planner's view and its hidden check).

    ``params`` / ``oct_from_base``: what the planner uses (calibrated, or
    nominal links with their registration); ``residual_rms_m`` the fit's tip
    residual; ``tip_error_rms_m`` the true-vs-predicted tooltip error at
    ``n_check`` fresh poses (hidden truth, evaluation only); ``identified``
    the link parameters estimated.
    """

    kinematics: str
    params: KinematicParams
    oct_from_base: NDArray[np.float64]
    residual_rms_m: float
    tip_error_rms_m: float
    n_poses: int
    n_check: int
    identified: tuple[str, ...]


def simulate_registration(scenario: Any, rng: np.random.Generator,
                          kinematics: str = "calibrated",
                          n_poses: int = REGISTRATION_POSES) -> SimulatedRegistration:
    """Pre-operative registration (and kinematic calibration) of a scenario's arm.

    Poses from :func:`~capsule_actors.calibration.registration.choose_registration_poses`
    on the true arm (where the operator jogs it) in the transpupillary field
    of view; each detection is the true tooltip and axis plus the detector's
    measured error; the fits see the commanded joints and the nominal links.

    Raises
    ------
    ValueError
        When pose selection or a fit fails, or ``kinematics`` is unknown.
    """
    from capsule_actors.calibration.registration import (
        calibrate_kinematics,
        choose_registration_poses,
        register_robot_to_oct,
    )

    if kinematics not in KINEMATICS_MODES:
        raise ValueError(f"kinematics: expected one of {KINEMATICS_MODES}, got {kinematics!r}")
    tp = scenario.transpupillary_oct
    fov_min = (-tp.field_of_view_m[0] / 2, -tp.field_of_view_m[1] / 2, tp.z_actuator_m)
    fov_max = (tp.field_of_view_m[0] / 2, tp.field_of_view_m[1] / 2,
               tp.z_actuator_m + tp.depth_range_m)
    true_kin = scenario.true_kinematics()
    o_from_b = scenario.robot.true_oct_from_base()
    stage = np.asarray(scenario.robot.stage_m, dtype=np.float64)
    limits = JointLimits()
    nominal = KinematicParams.nominal()

    def tools(q: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
        fk = forward_kinematics(q, true_kin, stage)
        return apply_transform(o_from_b, fk[:, :3, 3]), apply_rotation(o_from_b, fk[:, :3, 2])

    sel = choose_registration_poses(n_poses, true_kin, o_from_b, fov_min, fov_max, limits,
                                    stage, seed=int(rng.integers(0, 2**31 - 1)))
    if not sel.ok:
        raise ValueError(f"registration: pose selection failed ({sel.reason})")
    tips, axes = tools(sel.q)
    tips = tips + rng.normal(0.0, TOOLTIP_SIGMA_M, tips.shape)
    axes = axes + rng.normal(0.0, TOOL_AXIS_SIGMA_RAD, axes.shape)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    fk = forward_kinematics(sel.q, nominal, stage)
    reg = register_robot_to_oct(tips, axes, fk[:, :3, 3], fk[:, :3, 2])
    if not reg.ok:
        raise ValueError(f"registration: fit failed ({reg.reason})")
    params, t, resid, ident = nominal, reg.oct_from_base, reg.residual_rms_m, ()
    if kinematics == "calibrated":
        cal = calibrate_kinematics(sel.q, tips, axes, nominal, reg, stage)
        if not cal.ok:
            raise ValueError(f"registration: kinematic calibration failed ({cal.reason})")
        params, t, resid, ident = cal.params, cal.oct_from_base, cal.residual_rms_m, \
            cal.identified
    check = choose_registration_poses(20, true_kin, o_from_b, fov_min, fov_max, limits, stage,
                                      seed=int(rng.integers(0, 2**31 - 1)))
    err = float("nan")
    if check.ok:
        fk_c = forward_kinematics(check.q, params, stage)
        err = float(np.sqrt(np.mean(np.sum(
            (apply_transform(t, fk_c[:, :3, 3]) - tools(check.q)[0]) ** 2, axis=1))))
    return SimulatedRegistration(kinematics, params, t, float(resid), err, len(sel.q),
                                 len(check.q) if check.ok else 0, tuple(ident))


def scene_from_scenario(scenario: Any, kinematics: str = "calibrated"
                        ) -> tuple[PlanningScene, MappingWorld]:
    """Planner's knowledge and the simulated world of a scenario.

    ``kinematics``: ``"calibrated"`` (default) -- the registration and link
    parameters of :func:`simulate_registration` with kinematic calibration;
    ``"nominal"`` -- nominal links and their registration. The simulated
    registration is in :attr:`PlanningScene.registration`.

    Raises
    ------
    ValueError
        When the transpupillary fit or the registration fails (message says why).
    """
    eye = EyeModel.from_scenario(scenario)
    points = transpupillary_points(eye, scenario.rng("planning.vscan"))
    fit = fit_capsule_ellipsoid(points, eye.pupil_center_m, eye.axis, prior=CapsulePrior(),
                                point_sigma_m=VSCAN_SIGMA_M)
    if not fit.ok:
        raise ValueError(f"capsule model: transpupillary fit failed ({fit.reason})")
    pupil = PupilAperture(eye.pupil_center_m, eye.axis, eye.pupil_radius_m,
                          scenario.eye.iris_thickness_m)
    o_from_b = scenario.robot.true_oct_from_base()
    stage = np.asarray(scenario.robot.stage_m, dtype=np.float64)
    reg = simulate_registration(scenario, scenario.rng("planning.registration"), kinematics)
    scene = PlanningScene(capsule_fit=fit, pupil=pupil, oct_from_base=reg.oct_from_base,
                          params=reg.params, limits=JointLimits(), stage_m=stage,
                          start_q=scenario.robot.initial_joints,
                          tool_diameter_m=float(scenario.robot.tool_diameter_m),
                          fiber_offset_m=float(scenario.noise.fiber_offset_m),
                          registration=reg)
    tracker = TrackerConfig().with_refractive_index(float(scenario.eye.medium_index))
    world = MappingWorld(eye=eye, oct_from_base=o_from_b, params=scenario.true_kinematics(),
                         fiber_offset_m=float(scenario.noise.fiber_offset_m),
                         ascan=AScanConfig.from_scenario(scenario), tracker=tracker)
    return scene, world


def eye_motion(scenario: Any, eye: EyeModel, rng: np.random.Generator
               ) -> Callable[[float], NDArray[np.float64]] | None:
    """The scenario's tissue motion as the eye's displacement (OCT frame) at a time;
    None when the eye is still."""
    from capsule_actors.drivers.sim.tissue_motion import TissueMotion

    m = scenario.motion
    motion = TissueMotion(float(m.amplitude_m), float(m.frequency_hz),
                          tuple(float(v) for v in m.direction), float(m.drift_m),
                          float(m.drift_time_constant_s), rng)
    if motion.still:
        return None
    return lambda t: apply_rotation(eye.oct_from_eye, motion.offset_m(t))


def _fiber_rays(q: NDArray[np.float64], params: KinematicParams, oct_from_base: NDArray,
                stage_m: NDArray, fiber_offset_m: float) -> tuple[NDArray, NDArray]:
    poses = forward_kinematics(q, params, stage_m)
    axes = apply_rotation(oct_from_base, poses[:, :3, 2])
    faces = fiber_face(apply_transform(oct_from_base, poses[:, :3, 3]), axes, fiber_offset_m)
    return faces, axes


# The scan's A-scan protocol, as the procedure's scanning step runs it
# (actors/steps/poses.py): the tracker re-centred on the planned distance with a
# +-0.5 mm window, A-scans until ``FOUND_PER_WAYPOINT`` found the tissue or
# ``MAX_ASCANS_PER_WAYPOINT`` (2 s at 20 Hz) passed; the median is used.
FOUND_PER_WAYPOINT = 3
MAX_ASCANS_PER_WAYPOINT = 40
EDGE_MODES = ("capsule", "first")


def simulate_mapping(
    scene: PlanningScene,
    world: MappingWorld,
    q: ArrayLike,
    region: ArrayLike,
    rng: np.random.Generator,
    found_per_waypoint: int = FOUND_PER_WAYPOINT,
    max_ascans_per_waypoint: int = MAX_ASCANS_PER_WAYPOINT,
    window_m: float = PLANNED_WINDOW_M,
    edge: str = "capsule",
    arrival_s: ArrayLike | None = None,
    eye_offset_m: Callable[[float], NDArray[np.float64]] | None = None,
) -> MappingResult:
    """Visit the waypoints ``q`` (n, 4) in order and localise the capsule at each.

    Parameters
    ----------
    scene, world : PlanningScene, MappingWorld
    q : (n, 4) float
        Commanded joints in visiting order (the arm reaches them exactly;
        its true pose follows from the world's link parameters).
    region : (n,) int
        ``REGION_*`` of each waypoint.
    rng : numpy.random.Generator
        A-scan speckle and detection noise.
    found_per_waypoint, max_ascans_per_waypoint : int
        A-scans are taken until this many found the tissue (1..100) or the
        maximum (1..400) passed; the median of the found ones is used.
    window_m : float
        Physical half-width of the tracker's first search window around the
        distance the model predicts (it grows by the tracker's rule on a miss).
    edge : ``"capsule"`` | ``"first"``
        Which edge is the capsule point: the last layer of the structure
        found (the capsule behind residual lens,
        :func:`~capsule_actors.sensing.layers.layer_edges`; the
        lens layer walked at ``media.LENS_INDEX``), or the tracker's
        first surface (the old behaviour).
    arrival_s, eye_offset_m : optional
        Tissue motion during the scan: the time (s) the arm reaches each
        waypoint, and the eye's displacement (OCT frame, m) at a time; A-scan
        ``k`` at waypoint ``i`` is taken at ``arrival_s[i] + k * ASCAN_PERIOD_S``.
    """
    qa = np.asarray(q, dtype=np.float64)
    reg = np.asarray(region, dtype=np.int64)
    if qa.ndim != 2 or qa.shape[1] != 4 or not np.all(np.isfinite(qa)):
        raise ValueError(f"q: expected finite (n, 4), got {qa.shape}")
    if not 1 <= qa.shape[0] <= MAX_WAYPOINTS:
        raise ValueError(f"q: expected 1..{MAX_WAYPOINTS} waypoints, got {qa.shape[0]}")
    if reg.shape != (qa.shape[0],):
        raise ValueError(f"region: expected ({qa.shape[0]},), got {reg.shape}")
    if not 1 <= found_per_waypoint <= 100:
        raise ValueError(f"found_per_waypoint: expected 1..100, got {found_per_waypoint}")
    if not found_per_waypoint <= max_ascans_per_waypoint <= 400:
        raise ValueError(f"max_ascans_per_waypoint: expected {found_per_waypoint}..400, got "
                         f"{max_ascans_per_waypoint}")
    if not (np.isfinite(window_m) and 10e-6 <= window_m <= 5e-3):
        raise ValueError(f"window_m: expected 10 um..5 mm, got {window_m}")
    if edge not in EDGE_MODES:
        raise ValueError(f"edge: expected one of {EDGE_MODES}, got {edge!r}")
    arr = None
    if eye_offset_m is not None:
        arr = np.asarray(arrival_s, dtype=np.float64)
        if arr.shape != (qa.shape[0],) or not np.all(np.isfinite(arr) & (arr >= 0)):
            raise ValueError(f"arrival_s: expected ({qa.shape[0]},) finite times >= 0 with "
                             "eye_offset_m")
    n_med = world.tracker.refractive_index
    tcfg = replace(world.tracker, initial_window_half_width_m=window_m * n_med)
    true_face, true_axis = _fiber_rays(qa, world.params, world.oct_from_base, scene.stage_m,
                                       world.fiber_offset_m)
    est_face, est_axis = _fiber_rays(qa, scene.params, scene.oct_from_base, scene.stage_m,
                                     scene.fiber_offset_m)
    _, t_model = scene.capsule.ray_intersect(est_face, est_axis)
    points = np.full((len(qa), 3), np.nan)
    found = np.zeros(len(qa), dtype=bool)
    n_ascans = np.zeros(len(qa), dtype=np.int64)
    lens_led = np.zeros(len(qa), dtype=bool)
    front = np.full(len(qa), np.nan)
    for i in range(len(qa)):
        expected = float(t_model[i]) if np.isfinite(t_model[i]) and t_model[i] > 0 else None
        if expected is None:
            continue
        state = TrackerState.start(expected, tcfg)
        dist: list[float] = []
        fronts: list[float] = []
        led = 0
        for k in range(max_ascans_per_waypoint):
            face = true_face[i]
            if eye_offset_m is not None:
                assert arr is not None
                face = face - eye_offset_m(float(arr[i]) + k * ASCAN_PERIOD_S)
            scan = synthesize_ascan(world.eye, face, true_axis[i], world.ascan, rng)
            n_ascans[i] += 1
            state, last = track(state, scan.samples, scan.sample_spacing_m, tcfg)
            if not last.found:
                continue
            d = last.distance_m
            fronts.append(d)
            if edge == "capsule":
                layers = layer_edges(scan.samples, scan.sample_spacing_m,
                                     last.optical_distance_m, tcfg)
                if layers is None:
                    continue
                if layers.lens_led:  # the lens layer walked at its index
                    d = layers.capsule_distance_m(last.optical_distance_m, n_med)
                    led += 1
            dist.append(d)
            if len(dist) >= found_per_waypoint:
                break
        if fronts:
            front[i] = float(np.median(fronts))
        if dist:
            found[i] = True
            lens_led[i] = 2 * led > len(dist)
            points[i] = est_face[i] + est_axis[i] * float(np.median(dist))
    unresolved = np.zeros(len(qa), dtype=bool)
    if edge == "capsule":
        unresolved = found & ~capsule_resolved(found, lens_led)
        found &= ~unresolved
        points[unresolved] = np.nan
    err = np.full(len(qa), np.nan)
    if np.any(found):
        err[found] = np.abs(world.eye.capsule_surface.signed_distance(points[found]))
    return MappingResult(points_in_oct_m=points, found=found, error_m=err, region=reg,
                         n_ascans=n_ascans, lens_led=lens_led, unresolved=unresolved,
                         front_distance_m=front)


def axial_correction(scene: PlanningScene, q: ArrayLike, mapping: MappingResult,
                     model: Ellipsoid) -> AxialCorrection:
    """The :class:`AxialCorrection` of the scanned waypoints ``q`` (visiting order) on ``model``.

    Uses the waypoints whose find was accepted (``mapping.found``; the
    unresolved ones are left out).

    Raises
    ------
    ValueError
        When fewer than 4 waypoints measured the tissue (no interpolation).
    """
    qa = np.asarray(q, dtype=np.float64)
    if mapping.front_distance_m is None or qa.shape != (len(mapping.found), 4):
        raise ValueError("mapping: expected the result of simulate_mapping over q")
    face, axis = _fiber_rays(qa, scene.params, scene.oct_from_base, scene.stage_m,
                             scene.fiber_offset_m)
    _, t = model.ray_intersect(face, axis)
    off = mapping.front_distance_m - t
    # Only waypoints whose find was accepted as a structure (front and capsule
    # seen; not the unresolved ones): measured on a user pig (250 um lens), an
    # unresolved grazing find (88 deg) read 1.69 mm where the tissue was 0.36 mm.
    ok = np.isfinite(off) & mapping.found
    if int(ok.sum()) < MIN_CORRECTION_POINTS:
        raise ValueError(f"mapping: only {int(ok.sum())} waypoints measured the tissue")
    return AxialCorrection(aims_rad=qa[ok][:, :2].copy(), offset_m=off[ok])


@dataclass(frozen=True)
class ModellingError:
    """Capsule model error before and after adding the intraocular points.

    ``*_at_points_rms_m``: RMS distance of the intraocular points to the
    model (the paper's "based on intraocular A-scan measurements", 596 um on
    the pig without them). ``*_truth_rms_m``: RMS distance of the true
    capsule (dense points of the posterior and equatorial capsule up to the
    iris) to the model, from the hidden truth; ``*_equatorial_truth_rms_m``
    the same over the truth points outside the pupil radius (hidden from the
    transpupillary OCT), ``*_pupillary_truth_rms_m`` over those inside it.
    """

    refit: CapsuleFit
    without_at_points_rms_m: float
    with_at_points_rms_m: float
    without_truth_rms_m: float
    with_truth_rms_m: float
    n_points: int
    without_equatorial_truth_rms_m: float = float("nan")
    with_equatorial_truth_rms_m: float = float("nan")
    without_pupillary_truth_rms_m: float = float("nan")
    with_pupillary_truth_rms_m: float = float("nan")


def refit_with_mapping(
    scene: PlanningScene, world: MappingWorld, mapping: MappingResult,
    intraocular_weight: float = 1.0,
) -> ModellingError:
    """Add the found intraocular points to the transpupillary fit and compare the models.

    Raises
    ------
    ValueError
        When no intraocular point was found or the refit fails.
    """
    pts = mapping.points_in_oct_m[mapping.found]
    if len(pts) == 0:
        raise ValueError("mapping: no capsule point was found at any waypoint")
    refit = update_capsule_fit(scene.capsule_fit, pts, intraocular_weight)
    if not refit.ok or refit.ellipsoid is None:
        raise ValueError(f"capsule model: refit with intraocular points failed ({refit.reason})")
    eye = world.eye
    truth = eye.posterior_capsule_points(VSCAN_SPACING_M)  # on eye.capsule_surface
    rel = truth - eye.pupil_center_m
    radial = np.linalg.norm(rel - np.outer(rel @ eye.axis, eye.axis), axis=1)
    equatorial = truth[radial >= eye.pupil_radius_m]
    pupillary = truth[radial < eye.pupil_radius_m]

    def rms(e: Ellipsoid, p: NDArray[np.float64]) -> float:
        if len(p) == 0:
            return float("nan")
        return float(np.sqrt(np.mean(e.signed_distance(p) ** 2)))

    return ModellingError(
        refit=refit,
        without_at_points_rms_m=rms(scene.capsule, pts),
        with_at_points_rms_m=rms(refit.ellipsoid, pts),
        without_truth_rms_m=rms(scene.capsule, truth),
        with_truth_rms_m=rms(refit.ellipsoid, truth),
        n_points=len(pts),
        without_equatorial_truth_rms_m=rms(scene.capsule, equatorial),
        with_equatorial_truth_rms_m=rms(refit.ellipsoid, equatorial),
        without_pupillary_truth_rms_m=rms(scene.capsule, pupillary),
        with_pupillary_truth_rms_m=rms(refit.ellipsoid, pupillary),
    )


__all__ = [
    "REGION_EQUATORIAL",
    "REGION_PUPILLARY",
    "MappingResult",
    "MappingWorld",
    "ModellingError",
    "PlanningScene",
    "SimulatedRegistration",
    "axial_correction",
    "eye_motion",
    "refit_with_mapping",
    "scene_from_scenario",
    "simulate_mapping",
    "simulate_registration",
    "transpupillary_points",
]
