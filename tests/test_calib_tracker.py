"""Window-search tracker (paper Sec. III-C) on synthetic A-scans."""

from __future__ import annotations

import numpy as np
import pytest
from test_calib_ascan import SPACING_M, N, synthetic

from capsule_actors.sensing.tracker import TrackerConfig, TrackerState, track, track_many


def test_tracks_a_moving_surface_and_converts_with_the_index() -> None:
    rng = np.random.default_rng(10)
    cfg = TrackerConfig(refractive_index=1.336)
    true_phys = 1.0e-3 + 20e-6 * np.arange(30)  # moves 20 um per A-scan
    state = TrackerState.start(1.0e-3, cfg)
    errs = []
    for d in true_phys:
        state, res = track(state, synthetic(d * 1.336, rng), SPACING_M, cfg)
        assert res.found and res.method == "edge"
        errs.append(res.distance_m - d)
    assert np.max(np.abs(errs)) < 3e-6  # optical edge error / 1.336


def test_window_grows_on_misses_and_resets_on_a_find() -> None:
    rng = np.random.default_rng(11)
    cfg = TrackerConfig(initial_window_half_width_m=100e-6, window_growth=2.0)
    state = TrackerState.start(1.0e-3, cfg)
    far = synthetic(1.7e-3, rng)  # surface 0.7 mm away from the window centre
    widths = [state.window_half_width_m]
    for _ in range(3):
        state, res = track(state, far, SPACING_M, cfg)
        assert not res.found and res.method == "none"
        assert res.distance_m == pytest.approx(1.0e-3)  # previous distance kept
        widths.append(state.window_half_width_m)
    assert widths == pytest.approx([100e-6, 200e-6, 400e-6, 800e-6])
    assert state.misses == 3
    state, res = track(state, far, SPACING_M, cfg)  # the 0.8 mm half-width now reaches it
    assert res.found
    assert res.distance_m == pytest.approx(1.7e-3, abs=3e-6)
    assert state.window_half_width_m == pytest.approx(100e-6)
    assert state.misses == 0


def test_window_is_capped() -> None:
    rng = np.random.default_rng(12)
    cfg = TrackerConfig(initial_window_half_width_m=100e-6, max_window_half_width_m=300e-6)
    state = TrackerState.start(0.5e-3, cfg)
    noise_only = synthetic(20e-3, rng)  # surface beyond the A-scan
    for _ in range(6):
        state, _ = track(state, noise_only, SPACING_M, cfg)
    assert state.window_half_width_m == pytest.approx(300e-6)


def test_reflector_outside_the_window_is_ignored() -> None:
    rng = np.random.default_rng(13)
    cfg = TrackerConfig()
    near = synthetic(0.3e-3, rng, decay_m=20e-6)
    target = synthetic(1.5e-3, rng)
    both = np.maximum(near, target)
    state = TrackerState.start(1.5e-3, cfg)
    _, res = track(state, both, SPACING_M, cfg)
    assert res.found
    assert res.optical_distance_m == pytest.approx(1.5e-3, abs=3e-6)


def test_state_is_a_value_and_steps_are_deterministic() -> None:
    rng = np.random.default_rng(14)
    cfg = TrackerConfig()
    scans = np.stack([synthetic(1.0e-3, rng) for _ in range(5)])
    s0 = TrackerState.start(1.0e-3, cfg)
    a = track_many(s0, scans, SPACING_M, cfg)
    b = track_many(s0, scans, SPACING_M, cfg)
    assert a == b
    assert s0 == TrackerState.start(1.0e-3, cfg)


def test_bad_config_and_state_are_rejected() -> None:
    with pytest.raises(ValueError, match="refractive_index"):
        TrackerConfig(refractive_index=0.5)
    with pytest.raises(ValueError, match="window_growth"):
        TrackerConfig(window_growth=1.0)
    with pytest.raises(ValueError, match="max_window_half_width_m"):
        TrackerConfig(initial_window_half_width_m=1e-3, max_window_half_width_m=1e-4)
    with pytest.raises(ValueError, match="initial_distance_m"):
        TrackerState.start(float("nan"), TrackerConfig())
    with pytest.raises(ValueError, match="samples"):
        track(TrackerState.start(1e-3, TrackerConfig()), np.full(N, np.nan), SPACING_M,
              TrackerConfig())
