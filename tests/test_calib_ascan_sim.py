"""Distance models and tracker on the optics engineer's A-scan forward model.

The truth comes from the model (``true_optical_distance_m``); the detectors
only see the samples. One test uses a non-default scenario (finer sampling,
lower SNR, another eye pose) so nothing here is tuned to the phantom.
"""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.ascan_model import synthesize_ascan
from capsule_actors.drivers.sim.scenario import load_scenario, scenario_from_dict

from capsule_actors.lab import experiments as ex
from capsule_actors.sensing.tracker import TrackerConfig, TrackerState, track

CUSTOM = {
    "eye": {"capsule_equatorial_diameter_mm": 9.0, "capsule_thickness_mm": 4.6,
            "capsule_equator_depth_mm": 5.8, "eye_position_mm": [0.6, -0.4, 10.4],
            "eye_rotation_deg": [4.0, -3.0, 0.0], "medium_index": 1.36},
    "intraocular_oct": {"sample_spacing_um": 6.0, "n_samples": 1600, "snr_db": 30.0},
    "noise": {"fiber_offset_mm": 0.2},
}


@pytest.mark.parametrize("scenario", [load_scenario(), scenario_from_dict(CUSTOM)],
                         ids=["phantom", "custom"])
def test_edge_model_beats_threshold_and_peak(scenario) -> None:
    world = ex._World.from_scenario(scenario)
    out = ex.run_distance_models(world, ex.ExperimentConfig(), np.random.default_rng(3))
    # Paper Table I ordering: edge < threshold < peak, edge RMS about the
    # paper's 7 um. The optics model's speckle is calibrated to the paper's
    # 5.6 um precision; 30 repeats estimate it to ~13 %, hence 8 um.
    assert out["edge"]["rms_m"] < 9e-6
    assert out["edge"]["rms_m"] < out["threshold"]["rms_m"] < out["peak"]["rms_m"]
    assert 1e-6 < out["precision_m"] < 8e-6


def test_tracker_follows_oblique_target_in_gel() -> None:
    scenario = load_scenario()
    world = ex._World.from_scenario(scenario).with_medium("gel", 1.384)
    q0 = world.aim(ex._pupillary_target(world.eye), 1.5e-3)
    assert q0 is not None
    cfg = TrackerConfig(refractive_index=1.384)
    rng = np.random.default_rng(4)
    spacing = world.ascan_config.sample_spacing_m
    state = None
    errs = []
    for k in range(25):
        q = q0 + np.array([0.0, 0.0, 20e-6 * k, 0.0])
        syn = world.ascan(q, rng)
        if state is None:
            state = ex.initial_state(syn.samples, spacing, cfg)
        state, res = track(state, syn.samples, spacing, cfg)
        assert res.found
        errs.append(res.distance_m - syn.true_distance_m)
    assert np.sqrt(np.mean(np.square(errs))) < 9e-6


def test_tracker_window_grows_when_the_beam_leaves_the_tissue() -> None:
    scenario = load_scenario()
    world = ex._World.from_scenario(scenario)
    eye = world.eye
    cfg = TrackerConfig()
    rng = np.random.default_rng(5)
    spacing = world.ascan_config.sample_spacing_m
    away = -eye.axis  # looking out through the cornea: nothing bright within range
    origin = eye.capsule.center_m
    syn = synthesize_ascan(eye, origin, away, world.ascan_config, rng)
    state = TrackerState(2e-3, cfg.initial_window_half_width_m)
    state, res = track(state, syn.samples, spacing, cfg)
    assert not res.found
    assert state.window_half_width_m == pytest.approx(2 * cfg.initial_window_half_width_m)
