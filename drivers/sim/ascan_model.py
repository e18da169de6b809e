"""Forward model of the intraocular OCT fibre probe: one averaged A-scan.

Physics (paper Sec. II-B, III-C, VI-C):

* the fibre axis is cast through the true scene (:meth:`EyeModel.trace`);
  sample ``k`` of the A-scan sits at optical path ``k * sample_spacing_m``
  from the fibre face, optical path being ``sum n_i L_i`` (Eq. 1), so a
  surface at physical distance ``d`` in a medium of index ``n`` appears at
  ``n d`` (the basis of the refractive calibration, Sec. IV-A);
* every surface the beam meets contributes its mean backscatter profile:
  scattering layers (capsule, iris, residual lens, corneal stroma) as a step
  times an exponential decay, interfaces as a specular Fresnel peak that is
  only seen near normal incidence; both convolved with the Gaussian axial
  PSF (FWHM ``axial_resolution_m``) and, at oblique incidence, with the
  depth spread of the beam footprint. The edge position is a closed-form,
  continuous function of the geometry (no snapping to the sample grid);
* round-trip Fresnel losses at the interfaces crossed and the SD-OCT
  sensitivity roll-off (-6 dB at ``rolloff_m``) scale the signal;
* each raw line is a complex field ``sqrt(I) a_k + n_k``: ``a_k`` is unit
  circular-Gaussian speckle (exponential intensity, Rayleigh amplitude),
  correlated between successive lines as
  ``exp(-dt / speckle_decorrelation_time_s)`` (AR(1), micro-motion);
  ``n_k`` is the detection noise (unit power, independent); the block is the
  mean of ``lines_averaged`` line intensities (paper Sec. VI-C: 100 lines),
  drawn exactly in distribution (:func:`speckle_average`).

Output intensities are in units of the mean noise-floor power (the averaged
floor has mean 1.0); ``snr_db`` is the mean signal of the reference reflector
(backscatter 1, normal incidence, zero delay) over that floor.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from capsule_actors.drivers.sim.eye import (
    SURFACE_CORNEA_INNER,
    SURFACE_CORNEA_OUTER,
    SURFACE_NAMES,
    SURFACE_NONE,
    EyeModel,
    RayTrace,
    event_backscatter,
)
from capsule_actors.drivers.sim.optics import (
    FWHM_PER_SIGMA,
    layer_profile,
    peak_profile,
    rolloff_factor,
)
from numpy.typing import ArrayLike, NDArray

# Public surface kinds of an A-scan (both cornea surfaces report "cornea").
ASCAN_SURFACE_KINDS = ("capsule", "iris", "cornea", "residual_lens", "none")
MAX_LINES_AVERAGED = 10_000
MAX_SAMPLES = 16_384
# Edge precision vs speckle looks, measured with the reference max-slope edge
# detector of tests/test_optics_ascan.py (2nd-order Butterworth, cut-off 0.35
# Nyquist, filtfilt; parabolic peak of the gradient) on the phantom capsule at
# 1 mm, normal incidence, 35 dB: std of 30 repeats, mean over 33 sets, for
# tau = 2..30 ms (looks 25..2.3). Power-law fit: precision = A looks^-B,
# within +-11 % of every measured point (A = 16.5 um, B = 0.766).
PRECISION_AT_ONE_LOOK_M = 16.5e-6
PRECISION_LOOKS_EXPONENT = 0.766
# The reference acquisition the precision refers to (paper Sec. III-C, VI-C).
REFERENCE_LINES = 100
REFERENCE_LINE_RATE_HZ = 2000.0
_TAU_MIN_S, _TAU_MAX_S = 1e-6, 10.0
# One look (fully correlated lines) is the worst precision the law can give.
assert PRECISION_AT_ONE_LOOK_M > 5.6e-6
assert 0.0 < PRECISION_LOOKS_EXPONENT < 1.0


@dataclass(frozen=True)
class AScanConfig:
    """Intraocular OCT probe and noise parameters (SI).

    Paper values: 2 kHz line rate is the engine's mode used here, 100 lines
    averaged per A-scan (Sec. VI-C), sample spacing / resolution 9.4 um
    (Sec. II-B), axial resolution ~9.2 um (Sec. III-C). ``snr_db`` and
    ``rolloff_m`` come from the scenario. ``beam_radius_m`` (1/e^2 intensity
    radius of the probe beam on the tissue), ``specular_lobe_rad`` (angular
    acceptance of the fibre for mirror reflections, ~ its NA) and
    ``speckle_decorrelation_time_s`` are model assumptions; the last is
    calibrated so that a max-slope edge detector on repeated A-scans at a
    fixed pose scatters by the paper's 5.6 um (see docs/optics.md).
    """

    n_samples: int = 1024
    sample_spacing_m: float = 9.4e-6
    axial_resolution_m: float = 9.2e-6
    line_rate_hz: float = 2000.0
    lines_averaged: int = 100
    snr_db: float = 35.0
    rolloff_m: float = 4.0e-3
    speckle_decorrelation_time_s: float = 14.2e-3
    beam_radius_m: float = 15e-6
    specular_lobe_rad: float = 0.1
    max_events: int = 4

    def __post_init__(self) -> None:
        if not (isinstance(self.n_samples, int) and 16 <= self.n_samples <= MAX_SAMPLES):
            raise ValueError(f"n_samples: expected an int in 16..{MAX_SAMPLES}, "
                             f"got {self.n_samples!r}")
        if not (isinstance(self.lines_averaged, int)
                and 1 <= self.lines_averaged <= MAX_LINES_AVERAGED):
            raise ValueError(f"lines_averaged: expected an int in 1..{MAX_LINES_AVERAGED}, "
                             f"got {self.lines_averaged!r}")
        if not (isinstance(self.max_events, int) and 1 <= self.max_events <= 8):
            raise ValueError(f"max_events: expected an int in 1..8, got {self.max_events!r}")
        positive = ("sample_spacing_m", "axial_resolution_m", "line_rate_hz", "rolloff_m",
                    "speckle_decorrelation_time_s", "beam_radius_m", "specular_lobe_rad")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in positive and not (np.isfinite(v) and v > 0):
                raise ValueError(f"{f.name}: expected a finite value > 0, got {v!r}")
        if not (np.isfinite(self.snr_db) and -20.0 <= self.snr_db <= 150.0):
            raise ValueError(f"snr_db: expected in [-20, 150] dB, got {self.snr_db!r}")

    @classmethod
    def from_scenario(cls, scenario: Any) -> AScanConfig:
        """Probe parameters from ``scenario.intraocular_oct``; the speckle
        decorrelation time from ``scenario.noise.ascan_precision_m`` (the
        fixed-pose precision at the reference 100 lines / 2 kHz, see
        :func:`decorrelation_time_for_precision`)."""
        o = scenario.intraocular_oct
        tau = decorrelation_time_for_precision(float(scenario.noise.ascan_precision_m))
        return cls(n_samples=int(o.n_samples), sample_spacing_m=float(o.sample_spacing_m),
                   line_rate_hz=float(o.line_rate_hz), lines_averaged=int(o.lines_averaged),
                   snr_db=float(o.snr_db), rolloff_m=float(o.rolloff_m),
                   speckle_decorrelation_time_s=tau)

    @property
    def range_m(self) -> float:
        """Optical path covered by the A-scan."""
        return self.n_samples * self.sample_spacing_m

    @property
    def block_period_s(self) -> float:
        return self.lines_averaged / self.line_rate_hz

    @property
    def line_correlation(self) -> float:
        """Speckle field correlation between successive lines, ``exp(-1 / (rate tau))``."""
        return float(np.exp(-1.0 / (self.line_rate_hz * self.speckle_decorrelation_time_s)))


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class AScanSynthesis:
    """One synthesized A-scan and the truth behind it.

    ``samples`` float32 (n_samples,): averaged intensity in noise-floor units,
    sample ``k`` at optical path ``k * sample_spacing_m``. ``mean_intensity``
    float64 (n_samples,): its noise-free expectation. ``true_distance_m``:
    physical distance from the fibre face to the first surface hit along the
    axis (NaN if none within range); ``true_optical_distance_m`` the optical
    path to it; ``surface_kind`` one of :data:`ASCAN_SURFACE_KINDS`;
    ``trace`` the full ray trace (events beyond the first included).
    """

    samples: NDArray[np.float32]
    mean_intensity: NDArray[np.float64]
    sample_spacing_m: float
    true_distance_m: float
    true_optical_distance_m: float
    surface_kind: str
    incidence_angle_rad: float
    trace: RayTrace


def _vec3(value: ArrayLike, name: str) -> NDArray[np.float64]:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected a finite (3,) vector, got {value!r}")
    return v


def _public_kind(code: int) -> str:
    if code in (SURFACE_CORNEA_OUTER, SURFACE_CORNEA_INNER):
        return "cornea"
    if code == SURFACE_NONE:
        return "none"
    return SURFACE_NAMES[code]


def mean_ascan_profile(
    eye: EyeModel, trace: RayTrace, config: AScanConfig, ray: int = 0
) -> NDArray[np.float64]:
    """Noise-free mean intensity (noise-floor units) along one traced ray.

    Sums the layer, diffuse and specular contributions
    (:func:`~capsule_actors.drivers.sim.eye.event_backscatter`) of every event of ``ray``
    at the sample depths ``k * sample_spacing_m``, times the SNR gain and the
    depth roll-off.
    """
    z = np.arange(config.n_samples, dtype=np.float64) * config.sample_spacing_m
    sigma_psf = config.axial_resolution_m / FWHM_PER_SIGMA
    beam_sigma = 0.5 * config.beam_radius_m  # intensity std of a 1/e^2-radius w beam
    out = np.zeros_like(z)
    sub = _one_ray(trace, ray)
    for j in range(sub.kind.shape[1]):  # bounded by config.max_events (<= 8)
        if sub.kind[0, j] == SURFACE_NONE:
            break
        ev = event_backscatter(eye, sub, j, sigma_psf, beam_sigma, config.specular_lobe_rad)
        d = ev.depth_m[0]
        if d - 8.0 * ev.sigma_m[0] > z[-1]:
            break
        if ev.layer_amplitude[0] > 0:
            out += ev.layer_amplitude[0] * layer_profile(
                z, d, ev.sigma_m[0], ev.layer_decay_m[0], ev.layer_thickness_m[0])
        if ev.diffuse_amplitude[0] > 0:
            out += ev.diffuse_amplitude[0] * peak_profile(z, d, ev.sigma_m[0])
        if ev.specular_amplitude[0] > 1e-12:
            out += ev.specular_amplitude[0] * peak_profile(z, d, ev.specular_sigma_m)
    gain = 10.0 ** (config.snr_db / 10.0)
    return gain * out * rolloff_factor(z, config.rolloff_m)


def _one_ray(trace: RayTrace, ray: int) -> RayTrace:
    sl = slice(ray, ray + 1)
    return RayTrace(**{f.name: getattr(trace, f.name)[sl] for f in fields(trace)})


def speckle_looks(n_lines: int, line_correlation: float) -> float:
    """Effective number of independent speckle looks in ``n_lines`` averaged lines.

    The speckle field ``a_k`` of line ``k`` is circular Gaussian with
    correlation ``rho^|i-j|`` between lines (AR(1) decorrelation). The summed
    speckle intensity ``A = sum |a_k|^2`` has mean ``N`` and variance
    ``sum_ij rho^(2|i-j|)``; a Gamma law with the same two moments has shape
    ``N^2 / var`` (exact for ``rho = 0`` and for ``N = 1``).
    """
    if not 1 <= n_lines <= MAX_LINES_AVERAGED:
        raise ValueError(f"n_lines: expected 1..{MAX_LINES_AVERAGED}, got {n_lines}")
    if not 0.0 <= line_correlation < 1.0:
        raise ValueError(f"line_correlation: expected in [0, 1), got {line_correlation}")
    lag = np.arange(1, n_lines, dtype=np.float64)
    var = n_lines + 2.0 * np.sum((n_lines - lag) * line_correlation ** (2.0 * lag))
    return float(n_lines * n_lines / var)


def decorrelation_time_for_precision(precision_m: float) -> float:
    """Speckle decorrelation time giving a fixed-pose edge precision ``precision_m``.

    Inverts the measured law ``precision = PRECISION_AT_ONE_LOOK_M *
    looks^-PRECISION_LOOKS_EXPONENT`` for the looks of the reference
    acquisition (100 lines at 2 kHz), by bisection on ``tau`` (looks fall
    monotonically as ``tau`` grows). Precision below what uncorrelated lines
    give returns the shortest time; above one look, the longest.
    """
    if not (np.isfinite(precision_m) and precision_m >= 0.0):
        raise ValueError(f"precision_m: expected a finite value >= 0, got {precision_m!r}")
    if precision_m == 0.0:
        return _TAU_MIN_S
    looks = (precision_m / PRECISION_AT_ONE_LOOK_M) ** (-1.0 / PRECISION_LOOKS_EXPONENT)

    def looks_at(tau: float) -> float:
        return speckle_looks(REFERENCE_LINES, float(np.exp(-1.0 / (REFERENCE_LINE_RATE_HZ * tau))))

    if looks >= looks_at(_TAU_MIN_S):
        return _TAU_MIN_S
    if looks <= looks_at(_TAU_MAX_S):
        return _TAU_MAX_S
    lo, hi = np.log(_TAU_MIN_S), np.log(_TAU_MAX_S)
    for _ in range(60):  # bisection in log tau: 60 halvings of ln(1e7) ~ 1e-17
        mid = 0.5 * (lo + hi)
        if looks_at(float(np.exp(mid))) > looks:
            lo = mid
        else:
            hi = mid
    return float(np.exp(0.5 * (lo + hi)))


def speckle_average(
    mean_intensity: NDArray[np.float64], config: AScanConfig, rng: np.random.Generator
) -> NDArray[np.float32]:
    """Mean of ``lines_averaged`` speckled, noisy line intensities (float32).

    Line ``k`` at a sample is ``|s a_k + n_k|^2`` with ``s^2`` the mean signal
    intensity, ``a_k`` unit circular-Gaussian speckle correlated between lines
    (:attr:`AScanConfig.line_correlation`) and ``n_k`` independent unit-power
    complex detection noise. Drawn in distribution, without generating the
    lines: given ``A = sum |a_k|^2`` (Gamma, :func:`speckle_looks`), the sum
    over lines is exactly ``0.5 chi'^2(N, 2 s^2 A) + Gamma(N / 2, 1)``
    (noise split into components parallel and orthogonal to each ``a_k``).
    Samples are independent (speckle grain ~ the PSF ~ one sample).
    """
    mean_intensity = np.asarray(mean_intensity, dtype=np.float64)
    if mean_intensity.ndim != 1 or not np.all(np.isfinite(mean_intensity)):
        raise ValueError("mean_intensity: expected a finite 1-D array")
    if np.any(mean_intensity < 0):
        raise ValueError("mean_intensity: expected intensities >= 0")
    n = config.lines_averaged
    looks = speckle_looks(n, config.line_correlation)
    shape = mean_intensity.shape
    a_sum = rng.gamma(looks, n / looks, size=shape)
    parallel = 0.5 * rng.noncentral_chisquare(float(n), 2.0 * mean_intensity * a_sum)
    orthogonal = rng.gamma(0.5 * n, 1.0, size=shape)
    return ((parallel + orthogonal) / n).astype(np.float32)


def synthesize_ascan(
    eye: EyeModel,
    fiber_origin_m: ArrayLike,
    fiber_direction: ArrayLike,
    config: AScanConfig,
    rng: np.random.Generator,
) -> AScanSynthesis:
    """Synthesize one averaged intraocular A-scan from the fibre face.

    Parameters
    ----------
    eye : EyeModel
        The true scene (OCT frame).
    fiber_origin_m : (3,) float
        Fibre face position, OCT frame (the tooltip plus the fibre offset
        ``d_tip`` along the tool axis, paper Eq. 4, is the caller's business).
    fiber_direction : (3,) float
        Fibre axis (normalised here), OCT frame.
    config : AScanConfig
    rng : numpy.random.Generator
        The only source of randomness (speckle and detection noise).

    Returns
    -------
    AScanSynthesis
    """
    if not isinstance(eye, EyeModel):
        raise ValueError(f"eye: expected an EyeModel, got {type(eye).__name__}")
    if not isinstance(config, AScanConfig):
        raise ValueError(f"config: expected an AScanConfig, got {type(config).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    origin = _vec3(fiber_origin_m, "fiber_origin_m")
    direction = _vec3(fiber_direction, "fiber_direction")
    norm = float(np.linalg.norm(direction))
    if norm < 1e-12:
        raise ValueError("fiber_direction: expected a non-zero vector")
    trace = eye.trace(origin[None], (direction / norm)[None], max_events=config.max_events)
    mean = mean_ascan_profile(eye, trace, config)
    samples = speckle_average(mean, config, rng)
    code = int(trace.kind[0, 0])
    opl = float(trace.optical_path_m[0, 0]) if code else np.nan
    in_range = code != SURFACE_NONE and opl <= config.range_m
    return AScanSynthesis(
        samples=samples,
        mean_intensity=mean,
        sample_spacing_m=config.sample_spacing_m,
        true_distance_m=float(trace.path_m[0, 0]) if in_range else np.nan,
        true_optical_distance_m=opl if in_range else np.nan,
        surface_kind=_public_kind(code) if in_range else "none",
        incidence_angle_rad=float(np.arccos(np.clip(trace.cos_incidence[0, 0], -1, 1)))
        if in_range else np.nan,
        trace=trace,
    )
