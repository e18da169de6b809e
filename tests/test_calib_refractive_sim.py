"""In-situ refractive calibration on the simulated eye (paper Sec. IV-A)."""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.scenario import MEDIUM_INDEX, load_scenario, scenario_from_dict
from test_calib_ascan_sim import CUSTOM

from capsule_actors.lab import experiments as ex


@pytest.mark.parametrize("medium", ["air", "gel", "lens"])
def test_index_within_half_a_percent_on_the_phantom(medium: str) -> None:
    world = ex._World.from_scenario(load_scenario()).with_medium(medium, MEDIUM_INDEX[medium])
    r = ex.refractive_calibration_run(world, ex.ExperimentConfig(), np.random.default_rng(7))
    assert r["ok"], r["reason"]
    n = MEDIUM_INDEX[medium]
    assert abs(r["estimate"] - n) / n < 0.005
    # The stated uncertainty is a few tenths of a percent, not zero.
    assert 1e-4 < r["std"] < 0.005


def test_index_on_a_custom_eye_and_medium() -> None:
    world = ex._World.from_scenario(scenario_from_dict(CUSTOM))
    errs = []
    for seed in range(3):
        r = ex.refractive_calibration_run(world, ex.ExperimentConfig(), np.random.default_rng(seed))
        assert r["ok"], r["reason"]
        errs.append(r["estimate"] - 1.36)
    assert np.mean(np.abs(errs)) / 1.36 < 0.005


def test_a_probe_that_sees_nothing_fails_the_fit() -> None:
    world = ex._World.from_scenario(load_scenario())
    cfg = ex.ExperimentConfig()
    # Aim at a point far outside the eye: the A-scans hold no tissue.
    far = world.eye.capsule.center_m + np.array([0.0, 0.0, 30e-3])
    r = ex.refractive_calibration_run(world, cfg, np.random.default_rng(0), target_m=far)
    assert not r["ok"]
