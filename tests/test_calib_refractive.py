"""Refractive-index slope fit (paper Sec. IV-A)."""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.refractive_calibration import fit_refractive_index, step_positions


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
