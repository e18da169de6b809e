"""The experiments read the capsule behind residual lens material, as the procedure does.

On the pig (150 um of lens at n = 1.40 lining the bag) the tracker follows the
lens front; the probe calibration and the localisation must place their
points on the capsule behind it, the surface the V-scan model is of. On the
phantom (no lens) nothing changes.
"""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.scenario import MEDIUM_INDEX, load_scenario

from capsule_actors.calibration.fiber_offset import tissue_points
from capsule_actors.lab.experiments import (
    ExperimentConfig,
    Knowledge,
    _measure,
    _normal_target,
    _Readings,
    _World,
)

STANDOFF_M = 1.0e-3


def _read(scenario_path: str | None, medium: str, seed: int = 3
          ) -> tuple[_World, _Readings, Knowledge]:
    scn = load_scenario(scenario_path)
    n = float(MEDIUM_INDEX[medium])
    world = _World.from_scenario(scn).with_medium(medium, n)
    target = _normal_target(world)
    # Four poses around the normal-most capsule point, all inside the opening.
    qs = []
    for dx, dy in ((0.0, 0.0), (0.4e-3, 0.0), (0.0, 0.4e-3), (-0.4e-3, -0.2e-3)):
        q = world.aim(target + np.array([dx, dy, 0.0]), STANDOFF_M)
        assert q is not None
        qs.append(q)
    know = Knowledge(kin=world.kin_true, oct_from_base=world.oct_from_base_true,
                     stage_m=world.stage_m, refractive_index=n)
    seen = _measure(world, know, np.array(qs), STANDOFF_M, ExperimentConfig.quick(),
                    np.random.default_rng(seed))
    return world, seen, know


def _surface_error_m(world: _World, seen: _Readings, d: np.ndarray) -> np.ndarray:
    pts = tissue_points(seen.tip_m, seen.axis, d, world.fiber_offset_true_m)
    return np.abs(world.eye.capsule_surface.signed_distance(pts))


# Seeds 5 and 11 each have a pose where one of its three scans lost the capsule
# peak to speckle; averaged in as 0 um of lens it read 135-144 um.
@pytest.mark.parametrize("seed", [3, 5, 11])
def test_pig_readings_land_on_the_capsule_not_the_lens_front(seed: int) -> None:
    world, seen, know = _read("capsule_actors/data/pig.toml", "gel", seed)
    assert seen.capsule.all()
    lens = seen.lens_optical_m
    # 150 um of lens at 1.40 is 210 um of optical path (longer at incidence).
    assert np.all((lens > 0.15e-3) & (lens < 0.35e-3))
    capsule_err = _surface_error_m(world, seen, seen.capsule_distance_m(know.refractive_index))
    front_err = _surface_error_m(world, seen, seen.front_optical_m / know.refractive_index)
    assert np.all(capsule_err < 20e-6), capsule_err
    assert np.all(front_err > 120e-6), front_err


def test_phantom_readings_are_unchanged_by_the_layer_rule() -> None:
    world, seen, know = _read(None, "air")
    assert seen.capsule.all()
    assert np.all(seen.lens_optical_m == 0.0)
    err = _surface_error_m(world, seen, seen.capsule_distance_m(know.refractive_index))
    assert np.all(err < 20e-6), err
