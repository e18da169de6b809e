"""The paper's calibration and localisation experiments, run on the simulated eye.

Pure: every runner takes a :class:`~capsule_actors.scenario.Scenario` (the
simulated world, including its hidden truth) and draws randomness only from
the scenario's named, seeded streams. The runners play both roles of a
bench experiment, kept apart:

* the **world** (``_World``): the true eye (:class:`~capsule_actors.eye.EyeModel`),
  the true link parameters, the true ``oct_from_base``, the true fibre offset
  ``d_tip`` and the true medium index. It synthesises A-scans
  (:func:`~capsule_actors.ascan_model.synthesize_ascan`) and V-scans
  (:func:`~capsule_actors.vscan_model.render_vscan`) and reports encoder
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

from capsule_actors import ascan
from capsule_actors.ascan_model import AScanConfig, synthesize_ascan
from capsule_actors.eye import EyeModel
from capsule_actors.geometry import apply_transform, invert_transform
from capsule_actors.kinematics import KinematicParams, forward_kinematics, inverse_kinematics
from capsule_actors.refractive_calibration import fit_refractive_index, step_positions
from capsule_actors.tracker import TrackerConfig, TrackerState, track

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
    scans_per_step: int = 4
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
        return cls(distance_steps=6, precision_repeats=6, refractive_steps=8, scans_per_step=2,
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
        return t[:3, 3] + axis * self.fiber_offset_true_m, axis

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


def refractive_calibration_run(world: _World, config: ExperimentConfig,
                               rng: np.random.Generator,
                               target_m: NDArray[np.float64] | None = None) -> dict[str, Any]:
    """One in-situ refractive calibration (paper Sec. IV-A) in ``world``'s medium.

    The probe is aimed at the posterior capsule, the tool inserted by
    ``refractive_step_m`` ``refractive_steps`` times; at each position the
    tracker runs over ``scans_per_step`` A-scans and the mean of all but the
    first (converged) optical distances is recorded against the d3 encoder.
    """
    target = _pupillary_target(world.eye) if target_m is None else target_m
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
