"""Refractive-index slope fit (paper Sec. IV-A)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from capsule_actors.calibration.refractive_index import (
    fit_refractive_index,
    fit_refractive_index_motion,
    step_positions,
    surface_jumps,
)


def test_step_plan_is_20_steps_of_50_um() -> None:
    d3 = step_positions(1e-3)
    assert d3.shape == (20,)
    assert np.allclose(np.diff(d3), 50e-6)


@pytest.mark.parametrize("n_true", [1.0, 1.333, 1.384, 1.40])
def test_recovers_index_with_a_consistent_uncertainty(n_true: float) -> None:
    rng = np.random.default_rng(int(n_true * 1000))
    d3 = step_positions(2e-3)
    sigma = 5e-6
    z = []
    fits = []
    for _ in range(200):
        y = 3e-3 * n_true - n_true * (d3 - d3[0]) + rng.normal(0, sigma, d3.size)
        f = fit_refractive_index(d3, y)
        assert f.ok and f.n_rejected <= 2
        fits.append(f.refractive_index)
        z.append((f.refractive_index - n_true) / f.refractive_index_std)
    # Unbiased and the stated standard error matches the spread (tolerance 20 %).
    assert abs(np.mean(fits) - n_true) < 0.002
    assert 0.8 < np.std(z) < 1.25


def test_a_jump_to_another_reflector_is_rejected() -> None:
    d3 = step_positions(0.0)
    y = 2e-3 - 1.336 * d3
    y[7] += 300e-6
    f = fit_refractive_index(d3, y)
    assert f.ok
    assert f.n_rejected == 1
    assert f.refractive_index == pytest.approx(1.336, rel=1e-9)


def test_lost_target_fails_the_fit() -> None:
    d3 = step_positions(0.0)
    f = fit_refractive_index(d3, np.full(d3.size, 1e-3))
    assert not f.ok and "plausible" in f.reason
    g = fit_refractive_index(d3, np.where(np.arange(20) < 17, np.nan, 1e-3))
    assert not g.ok and "finite" in g.reason


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="optical_distance_m"):
        fit_refractive_index(np.zeros(10), np.zeros(9))
    with pytest.raises(ValueError, match="d3_m"):
        fit_refractive_index(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="step_m"):
        step_positions(0.0, step_m=0.0)


# ---------------------------------------------------------------- under tissue motion
# Sweeps simulated by tests/_refractive_motion_sim.py: the procedure's timing,
# the pig scenario's TissueMotion (30 um at 0.5 Hz + OU drift 20 um, 10 s)
# and 5.6 um tracker noise. Deterministic (fixed seeds).

def _sweeps(order, motion, seeds):
    from _refractive_motion_sim import simulate_sweep

    return [simulate_sweep(order, motion, np.random.default_rng(s)) for s in seeds]


def test_motion_fit_recovers_the_index_where_step_medians_do_not() -> None:
    """Pig motion, the --quick protocol after two passes (10 positions, zig-zag
    and back; 30 distances each). Measured on these 8 seeds: old (per-step
    medians, line) mean |error| 1.38 %, new 0.52 %; 24 seeds 1.44 / 0.54 %."""
    from _refractive_motion_sim import N_GEL, old_fit, passes, pig_motion

    tol = 0.008  # relative
    err_old, err_new = [], []
    for s in _sweeps(passes(10, 2), pig_motion(), range(8)):
        f = fit_refractive_index_motion(s.t_s, s.d3_m, s.optical_m)
        assert f.ok, f.reason
        assert f.motion_model == "sinusoid+drift"
        assert f.motion_frequency_hz == pytest.approx(0.5, abs=0.01)
        assert f.motion_amplitude_m == pytest.approx(30e-6 * N_GEL, rel=0.15)  # optical
        assert f.refractive_index_std / N_GEL < 0.01  # passes the procedure's gate
        assert abs(f.refractive_index - N_GEL) < 3.5 * f.refractive_index_std  # honest std
        err_new.append(abs(f.refractive_index - N_GEL) / N_GEL)
        err_old.append(abs(old_fit(s)[0] - N_GEL) / N_GEL)
    assert np.mean(err_new) < tol
    assert np.mean(err_old) > tol  # the data are hard enough to tell the fits apart


def test_motion_fit_on_a_still_target_is_the_plain_line() -> None:
    """No motion: the criterion keeps no nuisance term, so the fit is the OLS
    line through every sample (same index, same standard error), at least as
    precise as the per-step medians (24 seeds: std 0.16 % vs 0.19 %)."""
    from _refractive_motion_sim import N_GEL, old_fit, zigzag

    std_new, std_old = [], []
    for s in _sweeps(zigzag(10), None, range(6)):
        f = fit_refractive_index_motion(s.t_s, s.d3_m, s.optical_m)
        line = stats.linregress(s.d3_m, s.optical_m)
        assert f.ok and f.motion_model == "none"
        assert f.refractive_index == pytest.approx(-line.slope, rel=1e-9)
        assert f.refractive_index_std == pytest.approx(line.stderr, rel=1e-6)
        assert abs(f.refractive_index - N_GEL) < 4 * f.refractive_index_std
        std_new.append(f.refractive_index_std)
        std_old.append(old_fit(s)[1])
    assert np.mean(std_new) <= 1.05 * np.mean(std_old)


def test_motion_fit_rejects_a_jump_to_another_reflector() -> None:
    from _refractive_motion_sim import N_GEL, zigzag

    (s,) = _sweeps(zigzag(10), None, [3])
    y = s.optical_m.copy()
    y[100:110] += 300e-6
    f = fit_refractive_index_motion(s.t_s, s.d3_m, y)
    # The first fit bends towards the jump, so its neighbours go too (one pass:
    # 20 of 300 samples on this seed); the index is not bent.
    assert f.ok and 10 <= f.n_rejected <= 30
    assert abs(f.refractive_index - N_GEL) < 4 * f.refractive_index_std


@pytest.mark.parametrize("moving", [False, True])
def test_motion_fit_rejects_a_second_surface_its_motion_model_would_absorb(moving: bool) -> None:
    """A surface 0.1 mm in front for 5 s (the phantom run with
    ``second_tissue@7:5,offset_mm=-0.1,reflectivity=3`` gave n = 1.0146 +-
    0.92 %, under the 1 % gate): the drift absorbs the plateau, so only the
    jumps in and out tell; the same sweep without it passes."""
    from _refractive_motion_sim import N_GEL, passes, pig_motion

    (s,) = _sweeps(passes(10, 2), pig_motion() if moving else None, [5])
    clean = fit_refractive_index_motion(s.t_s, s.d3_m, s.optical_m)
    assert clean.ok and clean.n_jumps == 0, clean.reason
    y = s.optical_m.copy()
    on = (s.t_s >= s.t_s[0] + 10.0) & (s.t_s < s.t_s[0] + 15.0)
    y[on] -= 0.1e-3 * N_GEL
    f = fit_refractive_index_motion(s.t_s, s.d3_m, y)
    assert not f.ok and "second surface" in f.reason, f
    assert f.n_jumps >= 1
    assert f.largest_jump_m == pytest.approx(0.1e-3 * N_GEL, rel=0.3)


def test_surface_jumps_ignore_a_one_sample_glitch_and_a_rejected_plateau() -> None:
    from _refractive_motion_sim import N_GEL, zigzag

    (s,) = _sweeps(zigzag(10), None, [3])
    y = s.optical_m.copy()
    y[50] += 300e-6
    assert surface_jumps(s.t_s, s.d3_m, y, N_GEL)[0] == 0
    y[100:110] += 300e-6
    assert surface_jumps(s.t_s, s.d3_m, y, N_GEL)[0] == 2
    kept = np.ones(y.size, dtype=bool)
    kept[100:110] = False  # the outlier test took them out
    assert surface_jumps(s.t_s, s.d3_m, y, N_GEL, kept)[0] == 0


def test_motion_fit_says_when_it_fails() -> None:
    t = np.arange(40) * 0.05
    f = fit_refractive_index_motion(t, np.full(40, 1e-3), np.full(40, 2e-3))
    assert not f.ok and "did not move" in f.reason
    g = fit_refractive_index_motion(t, np.linspace(0, 1e-3, 40), np.full(40, np.nan))
    assert not g.ok and "finite" in g.reason


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"t_s": np.zeros(3), "d3_m": np.zeros(3), "optical_distance_m": np.zeros(3)}, "t_s"),
    ({"d3_m": np.zeros(9)}, "d3_m"),
    ({"optical_distance_m": np.zeros((10, 1))}, "optical_distance_m"),
    ({"t_s": np.r_[np.arange(9.0), 8.0]}, "increasing"),
    ({"t_s": np.r_[np.arange(9.0), np.nan]}, "non-finite"),
    ({"t_s": np.r_[np.arange(9.0), 1e4]}, "spans"),
    ({"d3_m": np.r_[np.zeros(9), np.inf]}, "d3_m"),
    ({"band_hz": (3.0, 0.2)}, "band_hz"),
    ({"band_hz": (0.0, 3.0)}, "band_hz"),
    ({"knot_spacing_s": -1.0}, "knot_spacing_s"),
])
def test_motion_fit_rejects_bad_inputs(kwargs, match) -> None:
    args = {"t_s": np.arange(10.0), "d3_m": np.linspace(0, 1e-3, 10),
            "optical_distance_m": np.linspace(2e-3, 1e-3, 10), **kwargs}
    with pytest.raises(ValueError, match=match):
        fit_refractive_index_motion(**args)


def test_calibrator_fits_time_stamped_rows_and_still_takes_step_medians() -> None:
    import json

    from _refractive_motion_sim import N_GEL, passes, pig_motion
    from capsule_actors.actors.calibrator import Calibrator

    from capsule_actors.procedure.machine import FitRequest, f8_bytes

    (s,) = _sweeps(passes(10, 2), pig_motion(), [0])
    cal = Calibrator()
    rows = np.column_stack([s.t_s, s.d3_m, s.optical_m])
    (topic, res), = cal.handle(FitRequest(stamp_ns=0, request_id=7, kind="refractive_index",
                                          columns=3, data=f8_bytes(rows)), 0)
    v = json.loads(res.values_json)
    assert topic == "fit_result_calibrator" and res.ok and res.request_id == 7
    assert v["motion_model"] == "sinusoid+drift"
    assert v["motion_frequency_hz"] == pytest.approx(0.5, abs=0.01)
    assert abs(v["refractive_index"] - N_GEL) < 3 * v["refractive_index_std"]
    assert v["n_points"] == s.t_s.size
    d3 = step_positions(0.0)
    old = np.column_stack([d3, 3e-3 - N_GEL * d3])
    (_, res2), = cal.handle(FitRequest(stamp_ns=0, request_id=8, kind="refractive_index",
                                       columns=2, data=f8_bytes(old)), 0)
    v2 = json.loads(res2.values_json)
    assert res2.ok and "motion_model" not in v2
    assert v2["refractive_index"] == pytest.approx(N_GEL, rel=1e-9)
