"""The paper's calibration and localisation experiments, run on the simulated eye.

Pure: every runner takes a :class:`~capsule_actors.drivers.sim.scenario.Scenario` (the
simulated world, including its hidden truth) and draws randomness only from
the scenario's named, seeded streams. The runners play both roles of a
bench experiment, kept apart:

* the **world** (``_World``): the true eye (:class:`~capsule_actors.drivers.sim.eye.EyeModel`),
  the true link parameters, the true ``oct_from_base``, the true fibre offset
  ``d_tip`` and the true medium index. It synthesises A-scans
  (:func:`~capsule_actors.drivers.sim.ascan_model.synthesize_ascan`) and V-scans
  (:func:`~capsule_actors.drivers.sim.vscan_model.render_vscan`) and reports encoder
  readings, and it is the *evaluator*: errors are measured against it;
* the **algorithm**: sees only A-scan samples, V-scan voxels, encoder readings,
  nominal kinematics and design values, and the results of earlier steps
  (registration, calibrated index, fitted ``d_tip``), exactly as on the robot.

Where a runner must put the probe somewhere (the operator aiming it at the
tissue for the refractive calibration, the bench's flat-target stage), the
*pose* is an experimental condition computed from the truth; nothing the
algorithm estimates is.

Experiments (paper section in brackets):

1. distance models on a flat target, 50 um steps, 20 measurements, and the
   precision at a fixed pose (Sec. III-B, Table I);
2. refractive index of each medium from 20 d3 steps of 50 um (Sec. IV-A,
   Table II);
3. registration, spatial (refraction) calibration of the V-scan before/after
   (Sec. III-A, IV-B, Table III);
4. fibre-offset (probe) calibration before/after (Sec. IV-C, Table IV);
5. capsule localisation in air, pupillary and whole capsule (Sec. V-B);
6. the same in gel without and with in-situ calibration (Table V).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from capsule_actors.calibration.fiber_offset import fit_fiber_offset, tissue_points
from capsule_actors.calibration.refractive_index import fit_refractive_index, step_positions
from capsule_actors.calibration.registration import (
    calibrate_kinematics,
    choose_registration_poses,
    register_robot_to_oct,
)
from capsule_actors.drivers.sim.ascan_model import AScanConfig, synthesize_ascan
from capsule_actors.drivers.sim.eye import EyeModel
from capsule_actors.drivers.sim.vscan_model import ToolGeometry, VScanConfig, render_vscan
from capsule_actors.geometry import apply_transform, fiber_face, invert_transform
from capsule_actors.imaging.capsule_model import (
    CapsulePrior,
    estimate_pupil,
    fit_capsule_ellipsoid,
)
from capsule_actors.imaging.refraction import spatially_calibrate_vscan
from capsule_actors.imaging.stitching import (
    MAX_EXTRA_VOLUMES,
    capsule_in_window,
    keeps_attempt,
    stitch_in_depth,
)
from capsule_actors.imaging.tooltip import detect_tooltip
from capsule_actors.kinematics import (
    JointLimits,
    KinematicParams,
    forward_kinematics,
    inverse_kinematics,
)
from capsule_actors.lab.localization import LocalizationErrors, localization_errors
from capsule_actors.media import LENS_INDEX, MEDIUM_INDEX
from capsule_actors.planning.waypoints import (
    REGION_PUPILLARY,
    PupilAperture,
    WaypointConfig,
    Waypoints,
    generate_waypoints,
)
from capsule_actors.sensing import ascan
from capsule_actors.sensing.layers import capsule_resolved, layer_edges
from capsule_actors.sensing.tracker import TrackerConfig, TrackerState, track

MEDIA: tuple[str, ...] = ("air", "gel", "water", "bss", "lens", "vitreous")
# Paper values (SI). Table I distance models, Sec. III-B precision.
PAPER_DISTANCE_MODELS: dict[str, tuple[float, float]] = {
    "threshold": (0.020e-3, 0.008e-3), "peak": (0.055e-3, 0.019e-3), "edge": (0.007e-3, 0.007e-3),
}
PAPER_PRECISION_M = 5.6e-6
# Table II: (calibration result, error fraction).
PAPER_REFRACTIVE: dict[str, tuple[float, float]] = {
    "air": (1.009, 0.009), "gel": (1.353, 0.0224), "water": (1.332, 0.0007),
    "bss": (1.329, 0.0042), "lens": (1.38, 0.014), "vitreous": (1.332, 0.002),
}
# Tables III, IV, V and Sec. V-B: (RMS, std), NaN where the paper gives none.
PAPER_SPATIAL = {"before": (0.352e-3, 0.014e-3), "after": (0.042e-3, 0.017e-3)}
PAPER_PROBE = {"before": (0.352e-3, 0.130e-3), "after": (0.074e-3, 0.030e-3)}
PAPER_LOCALIZATION_AIR = {"pupillary": (39.8e-6, math.nan), "whole": (52.6e-6, math.nan)}
PAPER_LOCALIZATION_GEL = {
    "without_calibration": {"pupillary": (0.796e-3, 0.393e-3), "whole": (0.938e-3, 0.470e-3)},
    "with_calibration": {"pupillary": (0.067e-3, 0.031e-3), "whole": (0.057e-3, 0.028e-3)},
}
STAGES: tuple[str, ...] = ("distance models", "refractive index", "registration + V-scan",
                           "probe calibration", "localisation air", "localisation gel")
N_STAGES = len(STAGES)
Progress = Callable[[str], None]


@dataclass(frozen=True)
class ExperimentConfig:
    """Sizes of the experiments; the defaults are the paper's."""

    distance_steps: int = 20
    distance_step_m: float = 50e-6
    distance_start_m: float = 1.0e-3
    precision_repeats: int = 30
    refractive_steps: int = 20
    refractive_step_m: float = 50e-6
    # A-scans tracked at each d3 position; the last ones, after the tracker
    # has converged, are averaged (paper: "the final converged distance").
    scans_per_step: int = 8
    refractive_standoff_m: float = 2.0e-3
    media: tuple[str, ...] = MEDIA
    registration_poses: int = 20
    fiber_poses: int = 20
    alpha_deg: float = 3.0
    truth_spacing_m: float = 10e-6
    tracker: TrackerConfig = field(default_factory=TrackerConfig)

    @classmethod
    def quick(cls) -> ExperimentConfig:
        """A smoke-test size: fewer steps, poses and media (not for the targets)."""
        return cls(distance_steps=6, precision_repeats=6, scans_per_step=3,
                   media=("air", "gel"), registration_poses=8, fiber_poses=8, alpha_deg=6.0,
                   truth_spacing_m=20e-6)


# ------------------------------------------------------------------ the world


@dataclass(frozen=True)
class _World:
    """The simulated world with its hidden truth (evaluation and actuation only)."""

    eye: EyeModel
    kin_true: KinematicParams
    oct_from_base_true: NDArray[np.float64]
    stage_m: NDArray[np.float64]
    fiber_offset_true_m: float
    ascan_config: AScanConfig
    robot_resolution_m: float
    angle_resolution_rad: float

    @classmethod
    def from_scenario(cls, scenario: Any) -> _World:
        return cls(
            eye=EyeModel.from_scenario(scenario),
            kin_true=scenario.true_kinematics(),
            oct_from_base_true=scenario.robot.true_oct_from_base(),
            stage_m=np.asarray(scenario.robot.stage_m, dtype=np.float64),
            fiber_offset_true_m=float(scenario.noise.fiber_offset_m),
            ascan_config=AScanConfig.from_scenario(scenario),
            robot_resolution_m=float(scenario.noise.robot_resolution_m),
            angle_resolution_rad=float(scenario.noise.robot_angle_resolution_rad),
        )

    def with_medium(self, medium: str, index: float) -> _World:
        return replace(self, eye=self.eye.with_medium(medium, index))

    @property
    def rcm_in_oct_m(self) -> NDArray[np.float64]:
        return apply_transform(self.oct_from_base_true, self.stage_m)

    def tool_in_oct(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """True ``oct_from_tool`` (4x4) at true joints ``q``."""
        return self.oct_from_base_true @ forward_kinematics(q, self.kin_true, self.stage_m)

    def fiber_ray(self, q: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """True fibre face and direction (OCT frame) at true joints ``q``."""
        t = self.tool_in_oct(q)
        axis = t[:3, 2] / np.linalg.norm(t[:3, 2])
        return fiber_face(t[:3, 3], axis, self.fiber_offset_true_m), axis

    def ascan(self, q: NDArray[np.float64], rng: np.random.Generator):
        origin, axis = self.fiber_ray(q)
        return synthesize_ascan(self.eye, origin, axis, self.ascan_config, rng)

    def actuate(self, q_cmd: NDArray[np.float64], rng: np.random.Generator
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """True joints reached for a command and the encoder reading of them.

        The axes settle within one encoder count of the command (1 um / the
        angle resolution); the encoders quantise the true position.
        """
        res = np.array([self.angle_resolution_rad, self.angle_resolution_rad,
                        self.robot_resolution_m, self.angle_resolution_rad])
        q_true = np.asarray(q_cmd, dtype=np.float64) + rng.uniform(-0.5, 0.5, 4) * res
        return q_true, np.round(q_true / res) * res

    def aim(self, target_m: NDArray[np.float64], standoff_m: float) -> NDArray[np.float64] | None:
        """Joints (true kinematics) putting the tooltip ``standoff_m`` before ``target_m``
        on the line from the RCM: the operator aiming the probe (an experimental
        condition, not an estimate)."""
        rcm = self.rcm_in_oct_m
        u = (target_m - rcm) / np.linalg.norm(target_m - rcm)
        tip_oct = target_m - u * standoff_m
        tip_base = apply_transform(invert_transform(self.oct_from_base_true), tip_oct)
        ik = inverse_kinematics(tip_base, self.kin_true, 0.0, self.stage_m)
        return ik.q if ik.ok else None


def _rms_std(errors: NDArray[np.float64]) -> dict[str, float]:
    e = np.asarray(errors, dtype=np.float64)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"rms_m": math.nan, "std_m": math.nan, "mean_m": math.nan, "n": 0}
    return {"rms_m": float(np.sqrt(np.mean(e**2))), "std_m": float(np.std(e)),
            "mean_m": float(np.mean(e)), "n": int(e.size)}


# ------------------------------------------------------- 1. distance models


def _working_stop(n: int, tail_fraction: float) -> int:
    return n - max(1, round(n * tail_fraction))


def distance_models_once(samples: NDArray[np.float32], spacing_m: float,
                         cfg: TrackerConfig) -> dict[str, float]:
    """The three distance models on one A-scan (optical distances, m; NaN = miss).

    Thresholding: first crossing of noise floor x gain in the working range
    (raw signal). Peak: the highest raw sample there. Edge: the largest slope
    of the zero-phase low-passed signal within ``edge_half_width_m`` of the
    threshold crossing (the crossing picks *which* edge, as in the paper's
    window search; the slope places it).
    """
    stop = _working_stop(samples.size, cfg.tail_fraction)
    thr_level = ascan.noise_floor(samples, cfg.tail_fraction) * cfg.gain
    thr = ascan.detect_threshold(samples, spacing_m, thr_level, 0, stop)
    peak = ascan.detect_peak(samples, spacing_m, 0, stop)
    edge = ascan.Detection.missed("no threshold crossing")
    if thr.ok:
        g = ascan.slope(ascan.low_pass(samples, spacing_m, cfg.cutoff_length_m,
                                       cfg.filter_order), spacing_m)
        half = cfg.edge_half_width_m / spacing_m
        lo = max(0, math.floor(thr.index - half))
        hi = min(samples.size, math.ceil(thr.index + half) + 1)
        edge = ascan.detect_max_slope(g, spacing_m, lo, hi)
    return {"threshold": thr.optical_distance_m, "peak": peak.optical_distance_m,
            "edge": edge.optical_distance_m}


def run_distance_models(world: _World, config: ExperimentConfig,
                        rng: np.random.Generator) -> dict[str, Any]:
    """Paper Sec. III-B / Table I on a flat target in air.

    The simulated eye has no separate flat target; the probe looks along the
    eye axis at the posterior pole of the (opaque, machined) capsule, whose
    surface is flat across the beam, and a stage moves it away in 50 um
    steps. Ground truth is the true fibre-to-surface distance (the gauge).
    """
    w = world.with_medium("air", 1.0)
    eye = w.eye
    axis = eye.axis
    pole = eye.capsule.center_m + axis * eye.capsule.radii_m[2]
    spacing = w.ascan_config.sample_spacing_m
    errors: dict[str, list[float]] = {"threshold": [], "peak": [], "edge": []}
    for k in range(config.distance_steps):
        d = config.distance_start_m + k * config.distance_step_m
        syn = synthesize_ascan(eye, pole - axis * d, axis, w.ascan_config, rng)
        got = distance_models_once(syn.samples, spacing, config.tracker)
        for name, value in got.items():  # air: optical = physical
            errors[name].append(value - syn.true_distance_m)
    repeat = []
    d0 = config.distance_start_m
    for _ in range(config.precision_repeats):
        syn = synthesize_ascan(eye, pole - axis * d0, axis, w.ascan_config, rng)
        repeat.append(distance_models_once(syn.samples, spacing, config.tracker)["edge"])
    out: dict[str, Any] = {name: _rms_std(np.array(v)) for name, v in errors.items()}
    out["precision_m"] = float(np.nanstd(repeat))
    out["errors_m"] = {name: np.array(v) for name, v in errors.items()}
    return out


# ------------------------------------------------------- 2. refractive index


def initial_state(samples: NDArray[np.float32], spacing_m: float,
                  cfg: TrackerConfig) -> TrackerState | None:
    """Tracker start from one A-scan: the first threshold crossing in the working range.

    Stands in for the operator's "initial distance" (paper Sec. III-C).
    """
    stop = _working_stop(samples.size, cfg.tail_fraction)
    level = ascan.noise_floor(samples, cfg.tail_fraction) * cfg.gain
    det = ascan.detect_threshold(samples, spacing_m, level, 0, stop)
    if not det.ok:
        return None
    return TrackerState(det.optical_distance_m, cfg.initial_window_half_width_m)


def _pupillary_target(eye: EyeModel) -> NDArray[np.float64]:
    """Posterior capsule point on the eye axis (inside the pupil)."""
    return eye.capsule.center_m + eye.axis * eye.capsule.radii_m[2]


def _normal_target(world: _World, n_candidates: int = 2000) -> NDArray[np.float64]:
    """Posterior-capsule point the beam from the RCM meets closest to normal incidence.

    The operator aims the probe at the tissue for the refractive calibration;
    at normal incidence a small angle between the d3 axis and the beam
    (link errors) changes the distance only to second order, at 25 deg
    incidence it biases the slope by ~0.1 %. Candidates lie inside the
    capsulotomy (reachable through the opening). An experimental condition
    computed from the truth, like the bench's stage.
    """
    eye = world.eye
    cap = eye.capsule
    r_open = 0.9 * eye.parameters.capsulorhexis_radius_m
    k = np.arange(n_candidates) + 0.5
    rho = r_open * np.sqrt(k / n_candidates)
    phi = np.pi * (1 + 5**0.5) * k
    a, c = cap.radii_m[0], cap.radii_m[2]
    local = np.column_stack([rho * np.cos(phi), rho * np.sin(phi),
                             c * np.sqrt(np.clip(1 - (rho / a) ** 2, 0, None))])
    pts = cap.from_local(local)
    beam = pts - world.rcm_in_oct_m
    beam /= np.linalg.norm(beam, axis=1, keepdims=True)
    cos_inc = np.abs(np.sum(beam * cap.normal(pts), axis=1))
    return pts[int(np.argmax(cos_inc))]


def refractive_calibration_run(world: _World, config: ExperimentConfig,
                               rng: np.random.Generator,
                               target_m: NDArray[np.float64] | None = None) -> dict[str, Any]:
    """One in-situ refractive calibration (paper Sec. IV-A) in ``world``'s medium.

    The probe is aimed at the posterior capsule, the tool inserted by
    ``refractive_step_m`` ``refractive_steps`` times; at each position the
    tracker runs over ``scans_per_step`` A-scans and the mean of all but the
    first (converged) optical distances is recorded against the d3 encoder.
    """
    target = _normal_target(world) if target_m is None else target_m
    q0 = world.aim(target, config.refractive_standoff_m)
    nan = math.nan
    if q0 is None:
        return {"ok": False, "reason": "cannot aim the probe", "estimate": nan, "std": nan}
    cfg = config.tracker
    spacing = world.ascan_config.sample_spacing_m
    d3_cmd = step_positions(q0[2], config.refractive_step_m, config.refractive_steps)
    state: TrackerState | None = None
    d3_read, optical = [], []
    for d3 in d3_cmd:
        q_true, q_enc = world.actuate(np.array([q0[0], q0[1], d3, q0[3]]), rng)
        found = []
        for j in range(config.scans_per_step):
            syn = world.ascan(q_true, rng)
            if state is None:
                state = initial_state(syn.samples, spacing, cfg)
                if state is None:
                    continue
            state, res = track(state, syn.samples, spacing, cfg)
            if res.found and (j > 0 or config.scans_per_step == 1):
                found.append(res.optical_distance_m)
        d3_read.append(q_enc[2])
        optical.append(float(np.mean(found)) if found else nan)
    fit = fit_refractive_index(np.array(d3_read), np.array(optical))
    return {"ok": fit.ok, "reason": fit.reason, "estimate": fit.refractive_index,
            "std": fit.refractive_index_std, "residual_rms_m": fit.residual_rms_m,
            "n_rejected": fit.n_rejected, "d3_m": np.array(d3_read),
            "optical_distance_m": np.array(optical)}


def run_refractive(world: _World, config: ExperimentConfig, rng: np.random.Generator,
                   media_index: dict[str, float]) -> dict[str, Any]:
    """Table II: one calibration per medium; errors against the true index."""
    out = {}
    for name in config.media:
        n_true = media_index[name]
        r = refractive_calibration_run(world.with_medium(name, n_true), config, rng)
        r["nominal"] = n_true
        r["error_fraction"] = (r["estimate"] - n_true) / n_true
        out[name] = r
    return out


# ----------------------------------------------- 3. registration and V-scan


@dataclass(frozen=True)
class Knowledge:
    """What the algorithm knows after the calibration steps (no truth in here).

    ``kin``/``oct_from_base``: calibrated arm and registration;
    ``refractive_index``: in-situ estimate for the medium (or the assumed 1.0);
    ``fiber_offset_m``: fitted ``d_tip`` (or the assumed 0);
    ``pc_points_m``: corrected posterior-capsule cloud from the V-scan;
    ``capsule``: the ellipsoid fitted to it; ``pupil``: the detected pupil.
    """

    kin: KinematicParams
    oct_from_base: NDArray[np.float64]
    stage_m: NDArray[np.float64]
    refractive_index: float = 1.0
    fiber_offset_m: float = 0.0
    pc_points_m: NDArray[np.float64] | None = None
    capsule: Any = None
    pupil: Any = None

    def tool_in_oct(self, q_encoder: NDArray[np.float64]) -> NDArray[np.float64]:
        """Estimated ``oct_from_tool`` (..., 4, 4) from encoder readings."""
        return self.oct_from_base @ forward_kinematics(q_encoder, self.kin, self.stage_m)


@dataclass(frozen=True)
class _Readings:
    """What the algorithm saw at each planned pose of a scan.

    ``tip_m``/``axis``: estimated tooltip and shaft direction (OCT frame, from
    encoders and the knowledge); ``front_optical_m``: the tracker's converged
    optical distance to the structure it follows (NaN where it found
    nothing); ``lens_optical_m``: the optical length of residual lens material
    between that front and the capsule behind it (0 where the structure has
    one layer, :func:`~capsule_actors.lab.mapping.layer_edges`); ``capsule``:
    whether the reading is a capsule distance
    (:func:`~capsule_actors.lab.mapping.capsule_resolved`); ``q_true``: the true
    joints (evaluation only).
    """

    tip_m: NDArray[np.float64]
    axis: NDArray[np.float64]
    front_optical_m: NDArray[np.float64]
    lens_optical_m: NDArray[np.float64]
    capsule: NDArray[np.bool_]
    q_true: NDArray[np.float64]

    def capsule_distance_m(self, medium_index: float) -> NDArray[np.float64]:
        """Physical fibre-to-capsule distance: the medium walked at ``medium_index``,
        the lens layer at its material index (NaN where not a capsule reading)."""
        d = self.front_optical_m / medium_index + self.lens_optical_m / LENS_INDEX
        return np.where(self.capsule, d, np.nan)


def _measure(world: _World, know: Knowledge, q_plan: NDArray[np.float64],
             standoff_m: float, config: ExperimentConfig, rng: np.random.Generator
             ) -> _Readings:
    """Drive to each planned pose, track the A-scans, return what the algorithm sees.

    The tracker starts from the planned stand-off, as the paper's "initial
    distance". Behind residual lens material the capsule is the last layer of
    the structure found, read as the procedure's tracker actor reads it
    (``Distance.capsule_distance_m``); the fibre offset is fitted and the
    tissue points are placed on that surface, the one the V-scan model is of.
    """
    cfg = replace(config.tracker, refractive_index=1.0)  # track in optical units
    spacing = world.ascan_config.sample_spacing_m
    n = q_plan.shape[0]
    tips, axes = np.empty((n, 3)), np.empty((n, 3))
    front, lens = np.full(n, np.nan), np.zeros(n)
    led = np.zeros(n, dtype=bool)
    q_true = []
    n_scans = max(config.scans_per_step, 1)
    for i in range(n):
        qt, qe = world.actuate(q_plan[i], rng)
        q_true.append(qt)
        t = know.tool_in_oct(qe)
        tips[i] = t[:3, 3]
        axes[i] = t[:3, 2] / np.linalg.norm(t[:3, 2])
        state = TrackerState.start(standoff_m * know.refractive_index, cfg)
        found: list[tuple[float, float, bool]] = []
        for _ in range(n_scans + 2):  # two extra scans to let the window settle
            syn = world.ascan(qt, rng)
            state, res = track(state, syn.samples, spacing, cfg)
            if not res.found:
                continue
            hint = res.optical_distance_m
            layers = layer_edges(syn.samples, spacing, hint, cfg)
            behind = layers is not None and layers.lens_led
            found.append((hint, max(layers.last_m - hint, 0.0) if behind else 0.0, behind))
        if found:
            last = np.array(found[-n_scans:])
            behind = last[:, 2] > 0.5
            front[i] = float(np.mean(last[:, 0]))
            led[i] = 2 * int(behind.sum()) > last.shape[0]
            # The lens's thickness from the scans that resolved the capsule
            # behind it: a speckle fade of the capsule peak (1 scan in ~6 on
            # the pig) says nothing about the lens, it must not count as 0 um.
            lens[i] = float(np.mean(last[behind, 1])) if led[i] else 0.0
    capsule = capsule_resolved(np.isfinite(front), led)
    return _Readings(tips, axes, front, lens, capsule, np.array(q_true))


@dataclass(frozen=True)
class _Truth:
    """Ground-truth capsule points and their KD-tree (evaluation only)."""

    points_m: NDArray[np.float64]
    tree: cKDTree

    @classmethod
    def of(cls, eye: EyeModel, spacing_m: float) -> _Truth:
        pts = eye.posterior_capsule_points(spacing_m)
        return cls(pts, cKDTree(pts))

    def errors(self, points_m: NDArray[np.float64]) -> LocalizationErrors:
        good = np.all(np.isfinite(points_m), axis=1)
        return localization_errors(points_m[good], tree=self.tree)


@dataclass(frozen=True)
class _Setup:
    """Experimental setup and design values the algorithm may know (no hidden truth)."""

    vscan_config: Any
    z_actuator_m: float
    cornea_index: float  # material of the cornea (paper: 1.45 acrylic, 1.38 tissue)
    iris_thickness_m: float
    tool_radius_m: float
    limits: JointLimits
    fov_min_m: NDArray[np.float64]
    fov_max_m: NDArray[np.float64]

    @classmethod
    def from_scenario(cls, scenario: Any) -> _Setup:
        t = scenario.transpupillary_oct
        vcfg = VScanConfig.from_scenario(scenario)
        half = 0.5 * np.array([t.field_of_view_m[0], t.field_of_view_m[1]])
        z0 = float(t.z_actuator_m)
        fmin = np.array([-half[0], -half[1], z0])
        fmax = np.array([half[0], half[1], z0 + float(t.depth_range_m)])
        return cls(vcfg, z0, float(scenario.eye.cornea_index), float(scenario.eye.iris_thickness_m),
                   0.5 * float(scenario.robot.tool_diameter_m), JointLimits(), fmin, fmax)


# Deeper volumes: the Z actuator moves the window down by half its depth per
# extra volume (whole axial pixels, so the voxel grids stay aligned; the
# actuator's resolution is ~1 um), stitched and retried by the product's rule
# (capsule_actors.imaging.stitching).


def _stitched_vscan(world: _World, setup: _Setup, n_extra: int,
                    rng: np.random.Generator) -> tuple[NDArray[np.uint8], Any, Any, Any]:
    """V-scan at the set-up's Z position plus ``n_extra`` deeper ones, stitched in
    depth: (voxels, voxel size, origin, display scale)."""
    cfg = setup.vscan_config
    first = render_vscan(world.eye, None, cfg, setup.z_actuator_m, rng)
    vox = np.asarray(first.voxel_size_m)
    shift = int(0.5 * cfg.depth_range_m / vox[2])
    parts = [first] + [render_vscan(world.eye, None, cfg,
                                    setup.z_actuator_m + k * shift * vox[2], rng)
                       for k in range(1, n_extra + 1)]
    voxels, why = stitch_in_depth([p.voxels for p in parts], [p.voxel_size_m for p in parts],
                                  [p.origin_m for p in parts])
    assert voxels is not None, why  # one grid, offsets of whole voxels
    return voxels, first.voxel_size_m, first.origin_m, first.display


def spatial_calibration(world: _World, setup: _Setup, refractive_index: float,
                        truth: _Truth, rng: np.random.Generator) -> dict[str, Any]:
    """Paper Sec. IV-B / Table III: V-scan, segmentation, Snell/Fermat correction.

    Uses the imaging engineer's :func:`spatially_calibrate_vscan` (segment,
    fit the cornea with its known index, correct with ``refractive_index``)
    and :func:`estimate_pupil`, then fits the capsule ellipsoid with the
    pupil prior. If the posterior capsule is out of the window, deeper
    volumes are stitched on (:func:`_stitched_vscan`).
    ``before``: the apparent posterior capsule (as the OCT draws it);
    ``after``: corrected; both against the ground-truth capsule.
    """
    nan_block = _rms_std(np.zeros(0))
    cal = None
    n_extra = 0
    for k in range(MAX_EXTRA_VOLUMES + 1):
        voxels, vox, origin, display = _stitched_vscan(world, setup, k, rng)
        attempt = spatially_calibrate_vscan(voxels, vox, origin, setup.cornea_index,
                                            refractive_index, display=display)
        if keeps_attempt(None if cal is None else cal.ok, attempt.ok):
            cal, n_extra = attempt, k
        if cal.ok and capsule_in_window(cal.capsule_truncated_fraction):
            break
    assert cal is not None
    if not cal.ok:
        return {"ok": False, "reason": cal.reason, "before": nan_block, "after": nan_block,
                "errors_m": {}}
    pc = cal.capsule_points_m
    pupil = estimate_pupil(cal.iris_points_m, pc) if cal.iris_points_m.shape[0] else None
    before = truth.errors(cal.capsule_apparent_m)
    after = truth.errors(pc)
    out = {"ok": False, "reason": "", "before": _rms_std(before.errors_m),
           "after": _rms_std(after.errors_m), "n_extra_volumes": n_extra,
           "errors_m": {"before": before.errors_m, "after": after.errors_m},
           "pc_points_m": pc, "pupil": None, "capsule": None}
    if pupil is None or not pupil.ok:
        out["reason"] = f"pupil: {pupil.reason if pupil is not None else 'no iris points'}"
        return out
    fit = fit_capsule_ellipsoid(pc, pupil.center_m, pupil.axis, CapsulePrior())
    if not fit.ok:
        out["reason"] = f"capsule fit: {fit.reason}"
        return out
    out.update(ok=True, pupil=PupilAperture(pupil.center_m, pupil.axis, pupil.radius_m,
                                            setup.iris_thickness_m),
               capsule=fit.ellipsoid, pupil_radius_m=pupil.radius_m)
    return out


def register(world: _World, setup: _Setup, config: ExperimentConfig,
             rng: np.random.Generator) -> dict[str, Any]:
    """Pre-operative registration and kinematic calibration (paper Sec. III-A).

    The robot visits ``registration_poses`` poses in the OCT field of view
    (chosen with the true arm: where the operator jogs it), each V-scan of
    the tool alone (no eye, as in :mod:`capsule_actors.imaging.tooltip`) gives the
    detected tooltip and axis; with the encoder readings and the nominal arm
    the imaging engineer's :func:`register_robot_to_oct` and
    :func:`calibrate_kinematics` estimate ``oct_from_base`` and the link
    parameters. Evaluated: the true-vs-estimated tooltip error at fresh poses.
    """
    nominal = KinematicParams.nominal()
    sel = choose_registration_poses(
        config.registration_poses, world.kin_true, world.oct_from_base_true,
        setup.fov_min_m, setup.fov_max_m, setup.limits, world.stage_m,
        seed=int(rng.integers(0, 2**31 - 1)))
    if not sel.ok:
        return {"ok": False, "reason": f"pose selection: {sel.reason}"}
    tips_o, axes_o, q_enc, q_true = [], [], [], []
    for q in sel.q:
        qt, qe = world.actuate(q, rng)
        t = world.tool_in_oct(qt)
        axis = t[:3, 2] / np.linalg.norm(t[:3, 2])
        vol = render_vscan(None, ToolGeometry(tip_m=t[:3, 3].copy(), axis=axis,
                                              radius_m=setup.tool_radius_m),
                           setup.vscan_config, setup.z_actuator_m, rng)
        det = detect_tooltip(vol.voxels, vol.voxel_size_m, vol.origin_m)
        if det.ok:
            tips_o.append(det.tip_m)
            axes_o.append(det.axis)
            q_enc.append(qe)
            q_true.append(qt)
    if len(tips_o) < 6:
        return {"ok": False, "reason": f"only {len(tips_o)} tooltips detected"}
    qe = np.array(q_enc)
    fk = forward_kinematics(qe, nominal, world.stage_m)
    reg = register_robot_to_oct(np.array(tips_o), np.array(axes_o), fk[:, :3, 3], fk[:, :3, 2])
    if not reg.ok:
        return {"ok": False, "reason": reg.reason}
    cal = calibrate_kinematics(qe, np.array(tips_o), np.array(axes_o), nominal, reg,
                               world.stage_m)
    kin, oct_from_base = (cal.params, cal.oct_from_base) if cal.ok else (nominal,
                                                                          reg.oct_from_base)
    know = Knowledge(kin=kin, oct_from_base=oct_from_base, stage_m=world.stage_m)
    # Held-out check: tooltip error over poses the fit did not see.
    test = choose_registration_poses(20, world.kin_true, world.oct_from_base_true,
                                     setup.fov_min_m, setup.fov_max_m, setup.limits,
                                     world.stage_m, seed=int(rng.integers(0, 2**31 - 1)))
    err = np.linalg.norm(know.tool_in_oct(test.q)[:, :3, 3]
                         - world.tool_in_oct(test.q)[:, :3, 3], axis=1) if test.ok else []
    return {"ok": True, "reason": "", "knowledge": know, "n_poses": len(tips_o),
            "residual_rms_m": cal.residual_rms_m if cal.ok else reg.residual_rms_m,
            "tip_error_rms_m": float(np.sqrt(np.mean(np.square(err)))) if len(err) else math.nan,
            "identified": list(cal.identified) if cal.ok else []}


def _spread(points_m: NDArray[np.float64], n: int) -> NDArray[np.int64]:
    """Indices of ``n`` well-spread points (farthest-point sampling from the centroid)."""
    if points_m.shape[0] <= n:
        return np.arange(points_m.shape[0])
    chosen = [int(np.argmin(np.linalg.norm(points_m - points_m.mean(axis=0), axis=1)))]
    d = np.linalg.norm(points_m - points_m[chosen[0]], axis=1)
    for _ in range(n - 1):
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(points_m - points_m[k], axis=1))
    return np.array(sorted(chosen))


def _waypoints(know: Knowledge, setup: _Setup, config: ExperimentConfig) -> Waypoints:
    wcfg = WaypointConfig(alpha_rad=float(np.deg2rad(config.alpha_deg)))
    return generate_waypoints(know.capsule, know.pupil, know.oct_from_base, know.kin,
                              setup.limits, wcfg, know.stage_m)


def probe_calibration(world: _World, know: Knowledge, setup: _Setup, config: ExperimentConfig,
                      truth: _Truth, rng: np.random.Generator) -> dict[str, Any]:
    """Paper Sec. IV-C / Table IV: fit ``d_tip`` at pupillary poses against the V-scan.

    ``before``: tissue points with ``d_tip = 0``; ``after``: with the fitted
    ``d_tip``; both against the ground-truth capsule.
    """
    wps = _waypoints(know, setup, config)
    pupillary = np.flatnonzero(wps.region == REGION_PUPILLARY)
    if pupillary.size < 3:
        return {"ok": False, "reason": f"{pupillary.size} pupillary waypoints"}
    pick = pupillary[_spread(wps.target_in_oct_m[pupillary], config.fiber_poses)]
    standoff = WaypointConfig(alpha_rad=float(np.deg2rad(config.alpha_deg))).standoff_m
    seen = _measure(world, know, wps.q[pick], standoff, config, rng)
    good = seen.capsule
    tips, axes = seen.tip_m[good], seen.axis[good]
    d = seen.capsule_distance_m(know.refractive_index)[good]
    fit = fit_fiber_offset(tips, axes, d, know.pc_points_m)
    before = truth.errors(tissue_points(tips, axes, d, 0.0))
    after = truth.errors(tissue_points(tips, axes, d, fit.fiber_offset_m))
    return {"ok": fit.ok, "reason": fit.reason, "fiber_offset_m": fit.fiber_offset_m,
            "fiber_offset_error_m": fit.fiber_offset_m - world.fiber_offset_true_m,
            "n_poses": int(good.sum()), "n_lens_led": int((seen.lens_optical_m[good] > 0).sum()),
            "before": _rms_std(before.errors_m),
            "after": _rms_std(after.errors_m),
            "errors_m": {"before": before.errors_m, "after": after.errors_m}}


def localization_scan(world: _World, know: Knowledge, setup: _Setup, config: ExperimentConfig,
                      rng: np.random.Generator) -> dict[str, Any]:
    """Paper Sec. IV Step 4 / V-B: A-scans at every waypoint (alpha grid, 1 mm stand-off)."""
    wps = _waypoints(know, setup, config)
    standoff = WaypointConfig(alpha_rad=float(np.deg2rad(config.alpha_deg))).standoff_m
    seen = _measure(world, know, wps.q, standoff, config, rng)
    return {"readings": seen, "pupillary": wps.region == REGION_PUPILLARY,
            "n_waypoints": wps.count}


def localization_errors_for(scan: dict[str, Any], refractive_index: float, fiber_offset_m: float,
                            truth: _Truth) -> dict[str, Any]:
    """Localisation error (paper Eq. 10) of a scan reconstructed with the given calibration.

    ``n_missed``: poses where the tracker found nothing; ``n_unresolved``:
    finds that were a lens front with no capsule resolved behind it (not
    capsule points, dropped as the procedure drops them)."""
    seen: _Readings = scan["readings"]
    good = seen.capsule
    d = seen.capsule_distance_m(refractive_index)[good]
    pts = tissue_points(seen.tip_m[good], seen.axis[good], d, fiber_offset_m)
    e = truth.errors(pts)
    pup = scan["pupillary"][good]
    found = np.isfinite(seen.front_optical_m)
    return {"pupillary": _rms_std(e.errors_m[pup]), "whole": _rms_std(e.errors_m),
            "n_outside_cube": e.n_outside_cube, "n_missed": int((~found).sum()),
            "n_unresolved": int((found & ~good).sum()), "errors_m": e.errors_m}


# ------------------------------------------------------------------ per seed


def _in_situ(world: _World, base: Knowledge, setup: _Setup, config: ExperimentConfig,
             truth: _Truth, refractive_index: float, rng: np.random.Generator
             ) -> tuple[Knowledge | None, dict[str, Any], dict[str, Any]]:
    """Steps 2-3 in ``world``'s medium: V-scan correction with the calibrated index,
    capsule fit, pupil, then fibre-offset calibration. Returns the knowledge."""
    # An index estimate below 1 is noise around air: no medium is faster than vacuum.
    refractive_index = max(float(refractive_index), 1.0)
    spatial = spatial_calibration(world, setup, refractive_index, truth, rng)
    if not spatial["ok"]:
        return None, spatial, {"ok": False, "reason": f"V-scan: {spatial['reason']}"}
    know = replace(base, refractive_index=refractive_index, pc_points_m=spatial["pc_points_m"],
                   capsule=spatial["capsule"], pupil=spatial["pupil"])
    probe = probe_calibration(world, know, setup, config, truth, rng)
    if "fiber_offset_m" in probe and np.isfinite(probe["fiber_offset_m"]):
        know = replace(know, fiber_offset_m=probe["fiber_offset_m"])
    return know, spatial, probe


def _strip(d: dict[str, Any]) -> dict[str, Any]:
    """Drop bulky / non-JSON members (point clouds, models) from a stage result."""
    return {k: v for k, v in d.items()
            if k not in ("pc_points_m", "pupil", "capsule", "knowledge")}


def run_seed(scenario: Any, config: ExperimentConfig, progress: Progress | None = None
             ) -> dict[str, Any]:
    """Every experiment once on ``scenario`` (its seed drives all randomness).

    ``progress(stage_name)`` is called after each of :data:`STAGES`.
    """
    step = progress if progress is not None else (lambda _name: None)
    world = _World.from_scenario(scenario)
    setup = _Setup.from_scenario(scenario)
    truth = _Truth.of(world.eye, config.truth_spacing_m)
    out: dict[str, Any] = {"seed": int(scenario.seed)}
    out["distance_models"] = run_distance_models(world, config, scenario.rng("exp.distance"))
    step(STAGES[0])
    media_index = {m: float(MEDIUM_INDEX[m]) for m in MEDIA}
    out["refractive_index"] = run_refractive(world, config, scenario.rng("exp.refractive"),
                                             media_index)
    step(STAGES[1])
    reg = register(world, setup, config, scenario.rng("exp.registration"))
    out["registration"] = _strip(reg)
    nan_loc = {"pupillary": _rms_std(np.zeros(0)), "whole": _rms_std(np.zeros(0)),
               "errors_m": {}}
    if not reg["ok"]:
        out.update(spatial_calibration={"before": _rms_std([]), "after": _rms_std([]),
                                        "errors_m": {}, "reason": reg["reason"]},
                   probe_calibration={"before": _rms_std([]), "after": _rms_std([]),
                                      "errors_m": {}, "reason": reg["reason"]},
                   localization_air=nan_loc,
                   localization_gel={"without_calibration": nan_loc,
                                     "with_calibration": nan_loc})
        for name in STAGES[2:]:
            step(name)
        return out
    base = reg["knowledge"]
    air = world.with_medium("air", 1.0)
    n_air = out["refractive_index"]["air"]["estimate"] if "air" in out["refractive_index"] \
        else 1.0
    know_air, spatial, probe = _in_situ(air, base, setup, config, truth, n_air,
                                        scenario.rng("exp.air"))
    out["spatial_calibration"] = _strip(spatial)
    step(STAGES[2])
    out["probe_calibration"] = _strip(probe)
    step(STAGES[3])
    out["localization_air"] = nan_loc
    if know_air is not None:
        scan = localization_scan(air, know_air, setup, config, scenario.rng("exp.loc_air"))
        loc = localization_errors_for(scan, know_air.refractive_index, know_air.fiber_offset_m,
                                      truth)
        out["localization_air"] = {"pupillary": loc["pupillary"], "whole": loc["whole"],
                                   "n_outside_cube": loc["n_outside_cube"],
                                   "n_missed": loc["n_missed"],
                                   "n_unresolved": loc["n_unresolved"],
                                   "errors_m": {"whole": loc["errors_m"]}}
    step(STAGES[4])
    out["localization_gel"] = _gel(world, base, setup, config, truth, out, scenario)
    step(STAGES[5])
    return out


def _gel(world: _World, base: Knowledge, setup: _Setup, config: ExperimentConfig,
         truth: _Truth, out: dict[str, Any], scenario: Any) -> dict[str, Any]:
    """Table V: the gel-filled eye, with in-situ calibration and without (n = 1, d_tip = 0).

    Both reconstructions use the same robot poses and the same A-scans (the
    trajectory planned from the calibrated model), so the difference is what
    calibration buys. The uncalibrated row also drops the V-scan's index (the
    capsule model then assumes n = 1): reported as ``vscan_model_error_*``.
    """
    n_gel_true = float(MEDIUM_INDEX["gel"])
    gel = world.with_medium("gel", n_gel_true)
    ri = out["refractive_index"]
    n_gel = ri["gel"]["estimate"] if "gel" in ri and np.isfinite(ri["gel"]["estimate"]) else \
        refractive_calibration_run(gel, config, scenario.rng("exp.gel_index"))["estimate"]
    rng = scenario.rng("exp.gel")
    know, spatial, probe = _in_situ(gel, base, setup, config, truth, n_gel, rng)
    empty = {"pupillary": _rms_std(np.zeros(0)), "whole": _rms_std(np.zeros(0))}
    if know is None:
        return {"without_calibration": empty, "with_calibration": empty,
                "errors_m": {}, "reason": spatial.get("reason", "")}
    scan = localization_scan(gel, know, setup, config, rng)
    cal = localization_errors_for(scan, n_gel, know.fiber_offset_m, truth)
    uncal = localization_errors_for(scan, 1.0, 0.0, truth)
    return {"with_calibration": {k: cal[k] for k in ("pupillary", "whole", "n_outside_cube",
                                                      "n_missed", "n_unresolved")},
            "without_calibration": {k: uncal[k] for k in ("pupillary", "whole",
                                                          "n_outside_cube")},
            "refractive_index": n_gel, "fiber_offset_m": know.fiber_offset_m,
            "spatial_after": spatial["after"], "probe_after": probe.get("after"),
            "errors_m": {"with_calibration": cal["errors_m"],
                         "without_calibration": uncal["errors_m"]}}


# ------------------------------------------------------------------ summary

# Project targets (issue "calibration", item 8), on means over >= 10 seeds.
TARGET_INDEX_ERROR = 0.005
TARGET_SPATIAL_AFTER_M = 25e-6
TARGET_PROBE_AFTER_M = 40e-6
TARGET_GEL_CALIBRATED_M = 30e-6
# "The uncalibrated run stays in the hundreds of um": at least 100 um.
TARGET_GEL_UNCALIBRATED_MIN_M = 100e-6


def _mean(values: list[float]) -> float:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    return float(np.mean(v)) if v.size else math.nan


def _stat(runs: list[dict[str, Any]], path: tuple[str, ...]) -> dict[str, float]:
    def get(r: dict[str, Any]) -> dict[str, Any]:
        for k in path:
            r = r.get(k, {}) if isinstance(r, dict) else {}
        return r if isinstance(r, dict) else {}
    return {"rms_m": _mean([get(r).get("rms_m", math.nan) for r in runs]),
            "std_m": _mean([get(r).get("std_m", math.nan) for r in runs]),
            "n_seeds_ok": int(sum(np.isfinite(get(r).get("rms_m", math.nan)) for r in runs))}


def _target(name: str, measured: float, op: str, limit: float, unit: str) -> dict[str, Any]:
    ok = bool(np.isfinite(measured)) and (measured <= limit if op == "<=" else measured >= limit)
    return {"name": name, "measured": measured if np.isfinite(measured) else None,
            "op": op, "limit": limit, "unit": unit, "pass": ok}


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Means over seeds, paper values beside them, and the targets with PASS/MISS."""
    if not runs:
        raise ValueError("runs: expected at least one run")
    dm: dict[str, Any] = {}
    for name, (p_rms, p_std) in PAPER_DISTANCE_MODELS.items():
        s = _stat(runs, ("distance_models", name))
        dm[name] = {**s, "paper_rms_m": p_rms, "paper_std_m": p_std}
    dm["precision_m"] = _mean([r["distance_models"]["precision_m"] for r in runs])
    dm["paper_precision_m"] = PAPER_PRECISION_M
    ri: dict[str, Any] = {}
    for name in runs[0]["refractive_index"]:
        rs = [r["refractive_index"][name] for r in runs]
        est = np.array([x["estimate"] for x in rs])
        ri[name] = {
            "nominal": rs[0]["nominal"], "estimate_mean": _mean(list(est)),
            "estimate_std": float(np.nanstd(est)) if np.isfinite(est).any() else math.nan,
            "uncertainty_mean": _mean([x["std"] for x in rs]),
            "error_fraction_mean": _mean([x["error_fraction"] for x in rs]),
            "abs_error_fraction_mean": _mean([abs(x["error_fraction"]) for x in rs]),
            "n_failed": int(sum(not x["ok"] for x in rs)),
            "paper_estimate": PAPER_REFRACTIVE.get(name, (math.nan, math.nan))[0],
            "paper_error_fraction": PAPER_REFRACTIVE.get(name, (math.nan, math.nan))[1]}
    out: dict[str, Any] = {"schema": "capsule-actors.reproduce/1", "n_seeds": len(runs),
                           "distance_models": dm, "refractive_index": ri}
    for key, paper in (("spatial_calibration", PAPER_SPATIAL), ("probe_calibration", PAPER_PROBE)):
        out[key] = {w: {**_stat(runs, (key, w)), "paper_rms_m": paper[w][0],
                        "paper_std_m": paper[w][1]} for w in ("before", "after")}
    out["probe_calibration"]["fiber_offset_error_mean_m"] = _mean(
        [r["probe_calibration"].get("fiber_offset_error_m", math.nan) for r in runs])
    out["registration"] = {"tip_error_rms_m": _mean(
        [r["registration"].get("tip_error_rms_m", math.nan) for r in runs])}
    out["localization_air"] = {
        reg: {**_stat(runs, ("localization_air", reg)),
              "paper_rms_m": PAPER_LOCALIZATION_AIR[reg][0],
              "paper_std_m": PAPER_LOCALIZATION_AIR[reg][1]} for reg in ("pupillary", "whole")}
    out["localization_gel"] = {
        mode: {reg: {**_stat(runs, ("localization_gel", mode, reg)),
                     "paper_rms_m": PAPER_LOCALIZATION_GEL[mode][reg][0],
                     "paper_std_m": PAPER_LOCALIZATION_GEL[mode][reg][1]}
               for reg in ("pupillary", "whole")}
        for mode in ("without_calibration", "with_calibration")}
    targets = [_target(f"refractive index error, {name}", r["abs_error_fraction_mean"], "<=",
                       TARGET_INDEX_ERROR, "%") for name, r in ri.items()]
    targets += [
        _target("spatial calibration RMS after", out["spatial_calibration"]["after"]["rms_m"],
                "<=", TARGET_SPATIAL_AFTER_M, "um"),
        _target("probe calibration RMS after", out["probe_calibration"]["after"]["rms_m"],
                "<=", TARGET_PROBE_AFTER_M, "um"),
        _target("gel whole capsule RMS, in-situ calibration",
                out["localization_gel"]["with_calibration"]["whole"]["rms_m"], "<=",
                TARGET_GEL_CALIBRATED_M, "um"),
        _target("gel whole capsule RMS, uncalibrated",
                out["localization_gel"]["without_calibration"]["whole"]["rms_m"], ">=",
                TARGET_GEL_UNCALIBRATED_MIN_M, "um"),
    ]
    out["targets"] = targets
    out["all_pass"] = all(t["pass"] for t in targets)
    out["per_seed"] = [_headline(r) for r in runs]
    return out


def _headline(run: dict[str, Any]) -> dict[str, Any]:
    """One seed's figures behind the targets (a mean hides its outliers)."""
    def rms(*path: str) -> float:
        r: Any = run
        for k in path:
            r = r.get(k, {}) if isinstance(r, dict) else {}
        return float(r.get("rms_m", math.nan)) if isinstance(r, dict) else math.nan

    gel = run.get("localization_gel", {}).get("with_calibration", {})
    return {"seed": run.get("seed"),
            "worst_index_error_fraction": max(
                (abs(x["error_fraction"]) for x in run["refractive_index"].values()),
                default=math.nan),
            "spatial_after_rms_m": rms("spatial_calibration", "after"),
            "probe_after_rms_m": rms("probe_calibration", "after"),
            "fiber_offset_error_m": float(run.get("probe_calibration", {}).get(
                "fiber_offset_error_m", math.nan)),
            "gel_calibrated_whole_rms_m": rms("localization_gel", "with_calibration", "whole"),
            "gel_uncalibrated_whole_rms_m": rms("localization_gel", "without_calibration",
                                                "whole"),
            "gel_n_missed": gel.get("n_missed"), "gel_n_unresolved": gel.get("n_unresolved")}
