"""Localisation error with the 200 um cube search (paper Eq. 10)."""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.lab.localization import localization_errors


def _plane(spacing_m: float = 10e-6) -> np.ndarray:
    g = np.arange(-1e-3, 1e-3 + 1e-12, spacing_m)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def test_errors_are_distances_to_the_nearest_truth_point() -> None:
    truth = _plane()
    rng = np.random.default_rng(30)
    heights = rng.uniform(-60e-6, 60e-6, 50)
    pts = np.stack([rng.uniform(-0.5e-3, 0.5e-3, 50) // 10e-6 * 10e-6,
                    rng.uniform(-0.5e-3, 0.5e-3, 50) // 10e-6 * 10e-6, heights], axis=1)
    res = localization_errors(pts, truth)
    assert np.allclose(res.errors_m, np.abs(heights), atol=1e-9)
    assert res.n_outside_cube == 0
    assert res.rms_m == pytest.approx(np.sqrt(np.mean(heights**2)))


def test_points_far_from_truth_fall_back_and_are_counted() -> None:
    truth = _plane()
    pts = np.array([[0.0, 0.0, 50e-6], [0.0, 0.0, 0.9e-3]])
    res = localization_errors(pts, truth)
    assert res.in_cube.tolist() == [True, False]
    assert res.errors_m == pytest.approx([50e-6, 0.9e-3])
    assert res.n_outside_cube == 1
    sub = res.subset([True, False])
    assert sub.n_points == 1 and sub.rms_m == pytest.approx(50e-6)


def test_cube_not_sphere() -> None:
    # Only truth point sits at a cube corner: inside the cube, outside the
    # inscribed sphere of the same half-width.
    truth = np.array([[90e-6, 90e-6, 90e-6], [5e-3, 0.0, 0.0]])
    res = localization_errors(np.zeros((1, 3)), truth)
    assert bool(res.in_cube[0])
    assert res.errors_m[0] == pytest.approx(np.sqrt(3) * 90e-6)


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="points_m"):
        localization_errors(np.zeros((3, 2)), _plane())
    with pytest.raises(ValueError, match="truth_points_m"):
        localization_errors(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="cube_size_m"):
        localization_errors(np.zeros((3, 3)), _plane(), cube_size_m=0.0)
