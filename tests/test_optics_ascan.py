"""Intraocular A-scan forward model: edge position, index scaling, noise, truth.

The reference edge detector below (zero-phase low-pass, max slope with a
parabolic sub-sample peak, paper Sec. III-C/D) lives here on purpose: the
library's tracker (capsule_actors/sensing/ascan.py) is written independently.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from capsule_actors.drivers.sim.ascan_model import (
    AScanConfig,
    decorrelation_time_for_precision,
    speckle_average,
    speckle_looks,
    synthesize_ascan,
)
from capsule_actors.drivers.sim.eye import EyeModel, EyeParameters
from capsule_actors.drivers.sim.optics import rolloff_factor
from capsule_actors.drivers.sim.scenario import load_scenario
from scipy.optimize import curve_fit
from scipy.signal import butter, filtfilt

APEX_M = np.array([0.0, 0.0, 10e-3])
DOWN = np.array([0.0, 0.0, 1.0])


def detect_edge_m(samples: np.ndarray, spacing_m: float, gain: float = 8.0) -> float:
    """Optical distance of the first rising edge: max slope after a zero-phase low-pass."""
    b, a = butter(2, 0.35)
    y = filtfilt(b, a, samples.astype(np.float64))
    g = np.gradient(y)
    floor = np.mean(samples[int(0.8 * samples.size):])  # last 20 % is noise (Sec. III-D)
    above = np.flatnonzero(y > gain * floor)
    if above.size == 0:
        return np.nan
    lo, hi = max(above[0] - 8, 1), min(above[0] + 8, g.size - 2)
    k = lo + int(np.argmax(g[lo:hi]))
    den = g[k - 1] - 2 * g[k] + g[k + 1]
    off = 0.5 * (g[k - 1] - g[k + 1]) / den if den != 0 else 0.0
    return (k + off) * spacing_m


def _eye(medium: str = "air", index: float = 1.0) -> EyeModel:
    return EyeModel.from_parameters(EyeParameters(medium=medium, medium_index=index),
                                    eye_position_m=APEX_M)


def _pole(eye: EyeModel) -> np.ndarray:
    return eye.capsule.center_m + eye.axis * eye.capsule.radii_m[2]


def test_detected_edge_matches_the_true_surface_and_precision_is_the_papers() -> None:
    eye = _eye()
    cfg = AScanConfig.from_scenario(load_scenario())
    rng = np.random.default_rng(11)
    origin = _pole(eye) - 1e-3 * DOWN  # 1 mm stand-off, as in the paper's bench test
    scans = [synthesize_ascan(eye, origin, DOWN, cfg, rng) for _ in range(30)]
    d = np.array([detect_edge_m(s.samples, cfg.sample_spacing_m) for s in scans])
    truth = scans[0].true_optical_distance_m
    assert scans[0].surface_kind == "capsule"
    assert truth == pytest.approx(1e-3, abs=1e-12)
    # Accuracy: the max-slope edge sits on the surface within a few um (Table I).
    assert abs(d.mean() - truth) < 4e-6
    # Precision over 30 A-scans at a fixed pose; the paper measured 5.6 um.
    # Over 100 sets of 30 this model gives a mean std of 5.6 um (10-90 %:
    # 3.4-8.2 um); the tolerance covers that spread of a 30-sample std.
    assert 3.5e-6 < d.std(ddof=1) < 8.0e-6


def test_edge_position_is_continuous_below_one_sample() -> None:
    eye = _eye()
    cfg = AScanConfig()
    base = _pole(eye) - 1e-3 * DOWN
    steps = np.arange(0.0, 10.01e-6, 1e-6)  # 1 um steps across one 9.4 um sample
    # Noise-free: the expected A-scan must track sub-sample motion exactly.
    mean_edges = [detect_edge_m(synthesize_ascan(eye, base + s * DOWN, DOWN, cfg,
                                                 np.random.default_rng(0)).mean_intensity,
                                cfg.sample_spacing_m, gain=1e-3) for s in steps]
    slope, icpt = np.polyfit(steps, mean_edges, 1)
    assert slope == pytest.approx(-1.0, abs=0.05)
    resid = np.asarray(mean_edges) - (slope * steps + icpt)
    assert np.sqrt(np.mean(resid**2)) < 0.6e-6  # no staircase at the sample grid


def test_optical_distance_scales_with_the_medium_index() -> None:
    rng = np.random.default_rng(5)
    cfg = AScanConfig()
    for medium, n in (("air", 1.0), ("water", 1.333), ("gel", 1.384)):
        eye = _eye(medium, n)
        s = synthesize_ascan(eye, _pole(eye) - 1.5e-3 * DOWN, DOWN, cfg, rng)
        assert s.true_distance_m == pytest.approx(1.5e-3, abs=1e-12)
        assert s.true_optical_distance_m == pytest.approx(n * 1.5e-3, rel=1e-12)
    # Refractive calibration protocol (Sec. IV-A): 20 steps of 50 um along the
    # fibre in gel; slope of detected optical distance vs motion = index.
    eye = _eye("gel", 1.384)
    moves = np.arange(20) * 50e-6
    d = [np.mean([detect_edge_m(synthesize_ascan(eye, _pole(eye) - (2e-3 - m) * DOWN, DOWN,
                                                 cfg, rng).samples, cfg.sample_spacing_m)
                  for _ in range(4)]) for m in moves]
    slope = -np.polyfit(moves, d, 1)[0]
    assert slope == pytest.approx(1.384, rel=0.008)


def test_averaging_lowers_the_noise_floor_and_the_speckle() -> None:
    eye = _eye()
    rng = np.random.default_rng(2)
    origin = _pole(eye) - 1e-3 * DOWN
    one = AScanConfig(lines_averaged=1)
    many = AScanConfig(lines_averaged=100, speckle_decorrelation_time_s=1e-6)
    s1 = np.stack([synthesize_ascan(eye, origin, DOWN, one, rng).samples for _ in range(20)])
    s100 = np.stack([synthesize_ascan(eye, origin, DOWN, many, rng).samples for _ in range(20)])
    tail = slice(800, 1024)  # beyond everything: noise only, mean 1
    assert s1[:, tail].mean() == pytest.approx(1.0, rel=0.05)
    ratio = s1[:, tail].std() / s100[:, tail].std()
    assert ratio == pytest.approx(10.0, rel=0.15)  # independent noise: 1/sqrt(N)
    # Speckle contrast inside the capsule plateau follows 1/sqrt(looks).
    k = round(1e-3 / many.sample_spacing_m) + 3
    plateau = slice(k, k + 5)
    c1 = (s1[:, plateau].std(axis=0) / s1[:, plateau].mean(axis=0)).mean()
    c100 = (s100[:, plateau].std(axis=0) / s100[:, plateau].mean(axis=0)).mean()
    assert c1 == pytest.approx(1.0, rel=0.25)
    assert c100 == pytest.approx(0.1, rel=0.3)
    # Correlated lines give fewer looks: precision gets worse, as calibrated.
    assert speckle_looks(100, AScanConfig().line_correlation) < 5.0
    assert decorrelation_time_for_precision(3e-6) < decorrelation_time_for_precision(8e-6)


def test_rolloff_lowers_deep_signals_as_specified() -> None:
    eye = _eye()
    cfg = AScanConfig(rolloff_m=2e-3)
    pole = _pole(eye)
    peak = {}
    for dist in (1e-3, 3e-3):
        s = synthesize_ascan(eye, pole - dist * DOWN, DOWN, cfg, np.random.default_rng(0))
        peak[dist] = s.mean_intensity.max()
    expected = rolloff_factor(3e-3, 2e-3) / rolloff_factor(1e-3, 2e-3)
    assert peak[3e-3] / peak[1e-3] == pytest.approx(expected, rel=0.03)
    # Deep edges are then detected less precisely (speckle averaged away so
    # that the detection noise, which the roll-off exposes, dominates).
    cfg = AScanConfig(rolloff_m=2e-3, speckle_decorrelation_time_s=1e-6)
    rng = np.random.default_rng(4)
    spread = {dist: np.std([detect_edge_m(synthesize_ascan(eye, pole - dist * DOWN, DOWN, cfg,
                                                           rng).samples, cfg.sample_spacing_m,
                                          gain=1.8) for _ in range(30)])
              for dist in (1e-3, 4.5e-3)}
    assert np.isfinite(spread[4.5e-3])
    assert spread[4.5e-3] > 1.5 * spread[1e-3]


def test_axial_resolution_from_a_specular_reflection() -> None:
    # Fibre in air facing the cornea apex: the Fresnel peak is the axial PSF.
    eye = _eye()
    cfg = AScanConfig()
    rng = np.random.default_rng(8)
    fwhm = []
    for off in (0.0, 2.3e-6, 4.7e-6, 7.1e-6):
        origin = eye.apex_m - (0.8e-3 + off) * DOWN
        avg = np.mean([synthesize_ascan(eye, origin, DOWN, cfg, rng).samples
                       for _ in range(10)], axis=0)
        z = np.arange(cfg.n_samples) * cfg.sample_spacing_m
        k = int(np.argmax(avg))
        sl = slice(k - 4, k + 5)

        def g(zz: np.ndarray, a: float, c: float, s: float, b: float) -> np.ndarray:
            return a * np.exp(-0.5 * ((zz - c) / s) ** 2) + b

        popt, _ = curve_fit(g, z[sl], avg[sl], p0=(avg[k], z[k], 4e-6, 1.0))
        fwhm.append(2.3548 * abs(popt[2]))
        assert popt[1] == pytest.approx(0.8e-3 + off, abs=1.5e-6)
    print("axial FWHM um:", np.round(np.array(fwhm) * 1e6, 2))
    # Paper: ~9.2 um (Sec. III-C); measured 9.1-9.4 um over sub-sample offsets.
    assert np.mean(fwhm) == pytest.approx(9.2e-6, abs=0.5e-6)


def test_a_beam_into_the_iris_reports_iris_and_a_miss_reports_none() -> None:
    eye = _eye()
    p = eye.parameters
    origin = eye.apex_m + np.array([4.5e-3, 0.0, p.iris_front_depth_m - 1e-3])
    s = synthesize_ascan(eye, origin, DOWN, AScanConfig(), np.random.default_rng(0))
    assert s.surface_kind == "iris"
    assert s.true_distance_m == pytest.approx(1e-3, abs=1e-12)
    up = synthesize_ascan(eye, eye.apex_m + [0, 0, 2e-3], -DOWN, AScanConfig(),
                          np.random.default_rng(0))
    assert up.surface_kind == "cornea"
    out = synthesize_ascan(eye, eye.apex_m - [0, 0, 20e-3], -DOWN, AScanConfig(),
                           np.random.default_rng(0))
    assert out.surface_kind == "none"
    assert np.isnan(out.true_distance_m)
    assert out.samples.dtype == np.float32
    assert out.samples.shape == (1024,)


def test_same_seed_same_ascan() -> None:
    eye = _eye()
    origin = _pole(eye) - 1e-3 * DOWN
    a = synthesize_ascan(eye, origin, DOWN, AScanConfig(), np.random.default_rng(9)).samples
    b = synthesize_ascan(eye, origin, DOWN, AScanConfig(), np.random.default_rng(9)).samples
    c = synthesize_ascan(eye, origin, DOWN, AScanConfig(), np.random.default_rng(10)).samples
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_inputs_are_validated() -> None:
    eye = _eye()
    rng = np.random.default_rng(0)
    cfg = AScanConfig()
    with pytest.raises(ValueError, match="fiber_direction"):
        synthesize_ascan(eye, np.zeros(3), np.zeros(3), cfg, rng)
    with pytest.raises(ValueError, match="fiber_origin_m"):
        synthesize_ascan(eye, [0.0, np.inf, 0.0], DOWN, cfg, rng)
    with pytest.raises(ValueError, match="rng"):
        synthesize_ascan(eye, np.zeros(3), DOWN, cfg, 42)
    with pytest.raises(ValueError, match="eye"):
        synthesize_ascan(None, np.zeros(3), DOWN, cfg, rng)
    for field, value in (("n_samples", 4), ("lines_averaged", 0), ("rolloff_m", -1.0),
                         ("snr_db", float("nan")), ("sample_spacing_m", 0.0)):
        with pytest.raises(ValueError, match=field):
            dataclasses.replace(cfg, **{field: value})
    with pytest.raises(ValueError, match="precision_m"):
        decorrelation_time_for_precision(-1.0)
    with pytest.raises(ValueError, match="mean_intensity"):
        speckle_average(np.array([1.0, np.nan]), cfg, rng)
    with pytest.raises(ValueError, match="mean_intensity"):
        speckle_average(np.array([-1.0]), cfg, rng)
