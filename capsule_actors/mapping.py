"""Simulated equatorial mapping: scan the waypoints, localise the capsule, refit (Sec. V, VI).

Two roles are kept apart, as in :mod:`capsule_actors.experiments`:

* the **planner** (:class:`PlanningScene`) knows the transpupillary capsule
  fit, the pupil, the registration ``oct_from_base``, the nominal link
  parameters, the joint limits and the current pose;
* the **world** (:class:`MappingWorld`) is the hidden truth of a scenario:
  the true eye (:class:`~capsule_actors.eye.EyeModel`), the true link
  parameters, the true fibre offset ``d_tip``. It synthesises the A-scan at
  every waypoint from the *true* tool pose
  (:func:`~capsule_actors.ascan_model.synthesize_ascan`) and is the
  evaluator.

At each waypoint the window-search tracker (:mod:`capsule_actors.tracker`)
is started at the distance the model predicts and run over
``ascans_per_waypoint`` A-scans; the capsule point is then estimated with
the paper's Eq. (tissueEst): ``p = tip + z (d_tip + d)`` from the planner's
forward kinematics and registration. Its localisation error is the
Euclidean distance to the true capsule surface
(:attr:`~capsule_actors.eye.EyeModel.capsule_surface`: the ellipsoid, or the
lens shape of the pig scenario) -- the exact closest point, i.e. the paper's
nearest ground-truth point in the limit of a dense V-scan.

What is simulated and what is assumed (see docs/planning.md):

* the transpupillary point cloud is the true posterior capsule visible
  through the pupil, sampled every ``vscan_spacing_m``, with Gaussian error
  along the OCT beam of ``vscan_sigma_m`` (42 um: the paper's RMS after
  spatial calibration, Table III) -- the V-scan rendering, segmentation and
  refraction correction are not run here;
* the planner uses the scenario's true registration and pupil, the nominal
  link parameters (the world has the scenario's hidden link errors) and the
  true ``d_tip`` as if fibre-offset calibration (Step 3) had found it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.ascan_model import AScanConfig, synthesize_ascan
from capsule_actors.capsule_model import (
    CapsuleFit,
    CapsulePrior,
    fit_capsule_ellipsoid,
    update_capsule_fit,
)
from capsule_actors.eye import EyeModel
from capsule_actors.geometry import Ellipsoid, apply_rotation, apply_transform
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.tracker import TrackerConfig, TrackerState, track
from capsule_actors.waypoints import REGION_EQUATORIAL, REGION_PUPILLARY, PupilAperture

VSCAN_SIGMA_M = 42e-6  # paper Table III: RMS error after spatial calibration
VSCAN_SPACING_M = 0.1e-3  # 100 um between transpupillary capsule points (V-scan step 50 um)
ASCANS_PER_WAYPOINT = 3  # 0.15 s dwell at 20 Hz: the tracker converges in one
MAX_WAYPOINTS = 5000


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
    ``REGION_*`` of the planned target.
    """

    points_in_oct_m: NDArray[np.float64]
    found: NDArray[np.bool_]
    error_m: NDArray[np.float64]
    region: NDArray[np.int64]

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


def scene_from_scenario(scenario: Any) -> tuple[PlanningScene, MappingWorld]:
    """Planner's knowledge and the simulated world of a scenario.

    Raises
    ------
    ValueError
        When the transpupillary fit fails (message says why).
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
    scene = PlanningScene(capsule_fit=fit, pupil=pupil, oct_from_base=o_from_b,
                          params=KinematicParams.nominal(), limits=JointLimits(), stage_m=stage,
                          start_q=scenario.robot.initial_joints,
                          tool_diameter_m=float(scenario.robot.tool_diameter_m),
                          fiber_offset_m=float(scenario.noise.fiber_offset_m))
    tracker = TrackerConfig().with_refractive_index(float(scenario.eye.medium_index))
    world = MappingWorld(eye=eye, oct_from_base=o_from_b, params=scenario.true_kinematics(),
                         fiber_offset_m=float(scenario.noise.fiber_offset_m),
                         ascan=AScanConfig.from_scenario(scenario), tracker=tracker)
    return scene, world


def _fiber_rays(q: NDArray[np.float64], params: KinematicParams, oct_from_base: NDArray,
                stage_m: NDArray, fiber_offset_m: float) -> tuple[NDArray, NDArray]:
    poses = forward_kinematics(q, params, stage_m)
    axes = apply_rotation(oct_from_base, poses[:, :3, 2])
    faces = apply_transform(oct_from_base, poses[:, :3, 3]) + fiber_offset_m * axes
    return faces, axes


def simulate_mapping(
    scene: PlanningScene,
    world: MappingWorld,
    q: ArrayLike,
    region: ArrayLike,
    rng: np.random.Generator,
    ascans_per_waypoint: int = ASCANS_PER_WAYPOINT,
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
    ascans_per_waypoint : int
        Tracker steps at each waypoint, 1..100; the last distance is used.
    """
    qa = np.asarray(q, dtype=np.float64)
    reg = np.asarray(region, dtype=np.int64)
    if qa.ndim != 2 or qa.shape[1] != 4 or not np.all(np.isfinite(qa)):
        raise ValueError(f"q: expected finite (n, 4), got {qa.shape}")
    if not 1 <= qa.shape[0] <= MAX_WAYPOINTS:
        raise ValueError(f"q: expected 1..{MAX_WAYPOINTS} waypoints, got {qa.shape[0]}")
    if reg.shape != (qa.shape[0],):
        raise ValueError(f"region: expected ({qa.shape[0]},), got {reg.shape}")
    if not 1 <= ascans_per_waypoint <= 100:
        raise ValueError(f"ascans_per_waypoint: expected 1..100, got {ascans_per_waypoint}")
    true_face, true_axis = _fiber_rays(qa, world.params, world.oct_from_base, scene.stage_m,
                                       world.fiber_offset_m)
    est_face, est_axis = _fiber_rays(qa, scene.params, scene.oct_from_base, scene.stage_m,
                                     scene.fiber_offset_m)
    _, t_model = scene.capsule.ray_intersect(est_face, est_axis)
    points = np.full((len(qa), 3), np.nan)
    found = np.zeros(len(qa), dtype=bool)
    for i in range(len(qa)):
        expected = float(t_model[i]) if np.isfinite(t_model[i]) and t_model[i] > 0 else None
        if expected is None:
            continue
        state = TrackerState.start(expected, world.tracker)
        last = None
        for _ in range(ascans_per_waypoint):
            scan = synthesize_ascan(world.eye, true_face[i], true_axis[i], world.ascan, rng)
            state, last = track(state, scan.samples, scan.sample_spacing_m, world.tracker)
        if last is not None and last.found:
            found[i] = True
            points[i] = est_face[i] + est_axis[i] * last.distance_m
    err = np.full(len(qa), np.nan)
    if np.any(found):
        err[found] = np.abs(world.eye.capsule_surface.signed_distance(points[found]))
    return MappingResult(points_in_oct_m=points, found=found, error_m=err, region=reg)


@dataclass(frozen=True)
class ModellingError:
    """Capsule model error before and after adding the intraocular points.

    ``*_at_points_rms_m``: RMS distance of the intraocular points to the
    model (the paper's "based on intraocular A-scan measurements", 596 um on
    the pig without them). ``*_truth_rms_m``: RMS distance of the true
    capsule (dense points of the posterior and equatorial capsule up to the
    iris) to the model, from the hidden truth; ``*_equatorial_truth_rms_m``
    the same over the truth points outside the pupil radius (hidden from the
    transpupillary OCT).
    """

    refit: CapsuleFit
    without_at_points_rms_m: float
    with_at_points_rms_m: float
    without_truth_rms_m: float
    with_truth_rms_m: float
    n_points: int
    without_equatorial_truth_rms_m: float = float("nan")
    with_equatorial_truth_rms_m: float = float("nan")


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
    )


__all__ = [
    "REGION_EQUATORIAL",
    "REGION_PUPILLARY",
    "MappingResult",
    "MappingWorld",
    "ModellingError",
    "PlanningScene",
    "refit_with_mapping",
    "scene_from_scenario",
    "simulate_mapping",
    "transpupillary_points",
]
