"""Scenario keys of the capsule shape: defaults, ranges, cross-checks, round trip."""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.capsule_shape import LensCapsule
from capsule_actors.drivers.sim.eye import EyeModel
from capsule_actors.drivers.sim.scenario import load_scenario, scenario_from_dict

from capsule_actors.errors import ScenarioError
from capsule_actors.geometry import Ellipsoid


def test_phantom_is_an_ellipsoid_and_pig_a_lens() -> None:
    ph = load_scenario(None)
    assert ph.eye.capsule_shape == "ellipsoid"
    eye = EyeModel.from_scenario(ph)
    assert isinstance(eye.capsule_surface, Ellipsoid)
    assert eye.capsule_surface is eye.capsule  # the truth is the ellipsoid itself
    pig = scenario_from_dict({"eye": {"kind": "pig"}})
    assert pig.eye.capsule_shape == "lens"
    assert pig.eye.capsule_anterior_fraction == 0.41
    assert pig.eye.capsule_posterior_radius_m == pytest.approx(5.5e-3)
    assert pig.eye.capsule_anterior_radius_m == pytest.approx(8.0e-3)
    assert pig.eye.capsule_equator_rounding_m == pytest.approx(1.0e-3)
    lens = EyeModel.from_scenario(pig).capsule_surface
    assert isinstance(lens, LensCapsule)
    # The existing keys keep their meaning: D, T, equator depth.
    assert 2 * lens.equatorial_radius_m == pytest.approx(pig.eye.capsule_equatorial_diameter_m)
    assert lens.thickness_m == pytest.approx(pig.eye.capsule_thickness_m)
    eye_pig = EyeModel.from_scenario(pig)
    eq_depth = (eye_pig.capsule_surface.center_m - eye_pig.apex_m) @ eye_pig.axis
    assert eq_depth == pytest.approx(pig.eye.capsule_equator_depth_m, abs=1e-12)
    # The nominal ellipsoid shares the equator and the posterior pole.
    np.testing.assert_allclose(eye_pig.capsule.center_m + eye_pig.axis * eye_pig.capsule.radii_m[2],
                               lens.posterior_pole_m, atol=1e-12)


def test_a_phantom_can_ask_for_the_lens_shape_and_round_trips() -> None:
    s = scenario_from_dict({"eye": {"capsule_shape": "lens"}})
    assert isinstance(EyeModel.from_scenario(s).capsule_surface, LensCapsule)
    assert scenario_from_dict(s.to_dict()) == s
    assert s.to_dict()["eye"]["capsule_shape"] == "lens"


@pytest.mark.parametrize(("eye", "key"), [
    ({"capsule_shape": "cube"}, "eye.capsule_shape"),
    ({"capsule_anterior_fraction": 0.9}, "eye.capsule_anterior_fraction"),
    ({"capsule_anterior_fraction": float("nan")}, "eye.capsule_anterior_fraction"),
    ({"capsule_posterior_radius_mm": 0.5}, "eye.capsule_posterior_radius_mm"),
    ({"capsule_anterior_radius_mm": 31.0}, "eye.capsule_anterior_radius_mm"),
    ({"capsule_equator_rounding_mm": 0.0}, "eye.capsule_equator_rounding_mm"),
    ({"capsule_equator_rounding_mm": "1"}, "eye.capsule_equator_rounding_mm"),
])
def test_out_of_range_keys_are_named(eye: dict, key: str) -> None:
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        scenario_from_dict({"eye": {"kind": "pig", **eye}})


@pytest.mark.parametrize(("eye", "key"), [
    # In range, but no posterior conic through the pole meets the rim tangentially.
    ({"capsule_posterior_radius_mm": 10.0}, "eye.capsule_posterior_radius_mm"),
    ({"capsule_anterior_radius_mm": 20.0}, "eye.capsule_anterior_radius_mm"),
    ({"capsule_equator_rounding_mm": 2.8}, "eye.capsule_equator_rounding_mm"),
    ({"residual_lens_thickness_um": 1000.0, "capsule_equator_rounding_mm": 0.9},
     "eye.residual_lens_thickness_um"),
])
def test_lens_cross_checks_name_the_key(eye: dict, key: str) -> None:
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.")):
        scenario_from_dict({"eye": {"kind": "pig", **eye}})


def test_ellipsoid_ignores_the_lens_parameters() -> None:
    # Only range-checked: an ellipsoid is not built from them.
    s = scenario_from_dict({"eye": {"capsule_posterior_radius_mm": 10.0}})
    eye = EyeModel.from_scenario(s)
    assert isinstance(eye.capsule_surface, Ellipsoid)
    np.testing.assert_allclose(eye.capsule.radii_m, [4e-3, 4e-3, 2.75e-3])
