"""Distance models on synthetic A-scans with a known surface depth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import erf

from capsule_actors.sensing import ascan

SPACING_M = 4.6e-6
N = 2048
SIGMA_M = 9.4e-6 / 2.355  # Gaussian PSF with the probe's 9.4 um FWHM


def synthetic(surface_m: float, rng: np.random.Generator, noise: float = 0.02,
              decay_m: float = 60e-6) -> np.ndarray:
    """Blurred step at ``surface_m`` decaying into the tissue, on a noise floor."""
    z = np.arange(N) * SPACING_M
    step = 0.5 * (1 + erf((z - surface_m) / (np.sqrt(2) * SIGMA_M)))
    body = step * np.exp(-np.clip(z - surface_m, 0, None) / decay_m)
    return body + noise * (1.0 + rng.standard_normal(N) * 0.5)


def test_edge_detection_recovers_surface_to_a_micrometre() -> None:
    rng = np.random.default_rng(1)
    errs = []
    for surface in np.linspace(0.5e-3, 2.0e-3, 20):
        det = ascan.detect_edge(synthetic(surface, rng), SPACING_M)
        assert det.ok
        errs.append(det.optical_distance_m - surface)
    # The step's maximum slope is at the surface; noise only (tolerance 2 um).
    assert np.sqrt(np.mean(np.square(errs))) < 2e-6


def test_peak_is_biased_into_the_tissue_and_threshold_before_it() -> None:
    rng = np.random.default_rng(2)
    surface = 1.0e-3
    a = synthetic(surface, rng, noise=0.0)
    peak = ascan.detect_peak(a, SPACING_M)
    thr = ascan.detect_threshold(a, SPACING_M, threshold=0.1)
    assert peak.ok and thr.ok
    assert peak.optical_distance_m > surface + 1e-6
    assert thr.optical_distance_m < surface - 1e-6


def test_threshold_interpolates_a_linear_ramp() -> None:
    a = np.zeros(64)
    a[10:20] = np.arange(10)  # 0..9 over samples 10..19
    det = ascan.detect_threshold(a, 1e-6, threshold=4.5)
    assert det.ok
    assert det.index == pytest.approx(14.5)
    assert det.optical_distance_m == pytest.approx(14.5e-6)


def test_detectors_report_misses() -> None:
    a = np.ones(64)
    assert not ascan.detect_threshold(a, 1e-6, threshold=2.0).ok
    flat_slope = np.zeros(64)
    assert not ascan.detect_max_slope(flat_slope, 1e-6).ok
    ramp = np.arange(64.0)
    # Largest slope of a ramp restricted to a window ends on its border.
    g = np.gradient(ramp**2)
    assert not ascan.detect_max_slope(g, 1e-6, 10, 20).ok


def test_low_pass_is_zero_phase() -> None:
    rng = np.random.default_rng(3)
    a = synthetic(1.2e-3, rng, noise=0.0)
    f = ascan.low_pass(a, SPACING_M, cutoff_length_m=40e-6)
    # A causal filter would shift the edge by its group delay; filtfilt does not.
    i_raw = np.argmax(np.gradient(a))
    i_f = np.argmax(np.gradient(f))
    assert abs(int(i_raw) - int(i_f)) <= 1


def test_noise_floor_is_mean_of_the_tail() -> None:
    a = np.concatenate([np.full(80, 5.0), np.full(20, 1.0)])
    assert ascan.noise_floor(a) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("samples", "match"),
    [(np.zeros((4, 20)), "1-D"), (np.zeros(4), "samples"),
     (np.array([np.nan] * 32), "non-finite"), (np.array(["a"] * 32), "dtype")],
)
def test_bad_samples_are_rejected(samples, match) -> None:
    with pytest.raises(ValueError, match=match):
        ascan.detect_peak(samples, 1e-6)


def test_bad_arguments_are_rejected() -> None:
    a = np.zeros(64)
    with pytest.raises(ValueError, match="sample_spacing_m"):
        ascan.detect_peak(a, -1.0)
    with pytest.raises(ValueError, match="cutoff_length_m"):
        ascan.low_pass(a, 1e-6, cutoff_length_m=1e-6)
    with pytest.raises(ValueError, match="stop"):
        ascan.detect_peak(a, 1e-6, 10, 5)
    with pytest.raises(ValueError, match="tail_fraction"):
        ascan.noise_floor(a, 1.5)
