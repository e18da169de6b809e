"""Edge-bias model of the dB display (capsule_actors.imaging.oct_display), used in segmentation."""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.optics import layer_profile

from capsule_actors.imaging.oct_display import (
    FWHM_PER_SIGMA,
    DisplayScale,
    display_scale_of,
    display_to_level_db,
    edge_bias_voxels,
    expected_display,
)
from capsule_actors.imaging.segmentation import segment_vscan

DZ_M = 9.18e-6
SCALE = DisplayScale(0.0, 40.0, DZ_M)


def _to_display(intensity: np.ndarray, scale: DisplayScale) -> np.ndarray:
    db = 10.0 * np.log10(np.maximum(intensity, 1e-30))
    return np.clip(np.rint((db - scale.display_min_db) * scale.counts_per_db), 0,
                   255).astype(np.uint8)


def test_expected_display_inverts_and_matches_speckle_average() -> None:
    rng = np.random.default_rng(0)
    for level_db in (0.0, 12.0, 30.0):
        draws = _to_display(10 ** (level_db / 10) * rng.standard_exponential(200_000), SCALE)
        assert abs(draws.mean() - float(expected_display(level_db, SCALE))) < 0.1
    levels = np.array([-2.0, 5.0, 20.0, 35.0])
    np.testing.assert_allclose(display_to_level_db(expected_display(levels, SCALE), SCALE),
                               levels, atol=0.01)


def test_bias_grows_with_contrast_and_mirrors() -> None:
    low = float(edge_bias_voxels(0.0, 10.0, SCALE, DZ_M, 1.0))
    high = float(edge_bias_voxels(0.0, 35.0, SCALE, DZ_M, 1.0))
    assert high < low < 0.0  # ahead of the surface, more so for a strong layer
    assert -1.2 < high < -0.5  # measured on the phantom: ~0.7 voxel
    with pytest.raises(ValueError, match="voxel_z_m"):
        edge_bias_voxels(0.0, 30.0, SCALE, 0.0, 1.0)
    with pytest.raises(ValueError, match="display_max_db"):
        DisplayScale(10.0, 10.0, DZ_M)


def _bowl_volume(seed: int, amplitude_db: float) -> tuple[np.ndarray, np.ndarray]:
    """A scattering bowl (posterior-capsule-like, deepest in the middle) in
    speckle, drawn in a 0..40 dB display; returns voxels and the true edge
    depth per column (voxels)."""
    rng = np.random.default_rng(seed)
    n, nz = 41, 400
    x = (np.arange(n) - 20) * 50e-6
    r2 = x[:, None] ** 2 + x[None, :] ** 2
    edge_vox = (80.0 * DZ_M - r2 / (2 * 8e-3)) / DZ_M  # sub-voxel depths, R = 8 mm
    z = np.arange(nz) * DZ_M
    sigma = DZ_M / FWHM_PER_SIGMA
    mean = 1.0 + 10 ** (amplitude_db / 10) * layer_profile(
        z[None, None, :], edge_vox[..., None] * DZ_M, sigma, 100e-6, 1e-2)
    return _to_display(mean * rng.standard_exponential(mean.shape), SCALE), edge_vox


@pytest.mark.parametrize("amplitude_db", [35.0, 22.0])
def test_segmented_edge_is_unbiased_with_the_display_scale(amplitude_db: float) -> None:
    vol, truth = _bowl_volume(1, amplitude_db)
    out = {}
    for name, display in (("raw", None), ("model", SCALE)):
        seg = segment_vscan(vol, (50e-6, 50e-6, DZ_M), (0.0, 0.0, 0.0), cornea_in_view=False,
                            display=display)
        assert seg.ok, seg.reason
        cap = seg.posterior_capsule
        assert cap.n_points > 1000
        err = cap.points_m[:, 2] / DZ_M - truth[cap.columns[:, 0], cap.columns[:, 1]]
        out[name] = float(np.mean(err))
    # The dB display puts the steepest rise ahead of the surface; the model removes it.
    assert out["raw"] < -0.4, out
    assert abs(out["model"]) < 0.2, out


def test_display_scale_of_a_message() -> None:
    from capsule_actors.messages import Volume

    v = Volume(stamp_ns=0, seq=0, shape=(1, 1, 1), voxel_size_m=(1e-5, 1e-5, 1e-5),
               origin_m=(0.0, 0.0, 0.0), z_actuator_m=0.0, voxels=b"\x00")
    assert display_scale_of(v) is None
    v2 = Volume(stamp_ns=0, seq=0, shape=(1, 1, 1), voxel_size_m=(1e-5, 1e-5, 1e-5),
                origin_m=(0.0, 0.0, 0.0), z_actuator_m=0.0, display_min_db=0.0,
                display_max_db=40.0, axial_resolution_m=DZ_M, voxels=b"\x00")
    assert display_scale_of(v2) == SCALE
