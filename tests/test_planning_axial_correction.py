"""The scan's measured-minus-modelled tissue distance corrects the cleaning
feed-forward (mapping.axial_correction -> cleaning.plan_cleaning)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from capsule_actors.drivers.sim.scenario import load_scenario

from capsule_actors.geometry import Ellipsoid
from capsule_actors.lab import cleaning_speed as cs
from capsule_actors.lab.mapping import axial_correction, scene_from_scenario, simulate_mapping
from capsule_actors.planning.axial_correction import AxialCorrection
from capsule_actors.planning.cleaning import CleaningConfig, plan_cleaning
from capsule_actors.planning.waypoints import WaypointConfig, generate_waypoints


def test_interpolates_between_waypoints_and_takes_the_nearest_outside() -> None:
    g = np.array([[a, b] for a in (0.0, 0.1, 0.2) for b in (0.0, 0.1, 0.2)])
    corr = AxialCorrection(g, 1e-3 * g[:, 0] - 2e-3 * g[:, 1])
    inside = np.array([[0.05, 0.15], [0.12, 0.03]])
    assert np.allclose(corr.at(inside), 1e-3 * inside[:, 0] - 2e-3 * inside[:, 1])
    assert np.allclose(corr.at(np.array([[0.5, 0.0]])), [1e-3 * 0.2])
    with pytest.raises(ValueError, match="aims_rad"):
        corr.at(np.zeros(3))


@pytest.fixture(scope="module")
def biased():
    s = load_scenario(None)
    scene, world = scene_from_scenario(s)
    # a model 150 um too deep along the pupil axis: the feed-forward inherits it
    m = scene.capsule
    model = Ellipsoid(m.center_m + 150e-6 * scene.pupil.axis, m.radii_m, m.rotation)
    scene = replace(scene, capsule_fit=replace(scene.capsule_fit, ellipsoid=model))
    wp = generate_waypoints(model, scene.pupil, scene.oct_from_base, scene.params, scene.limits,
                            WaypointConfig(math.radians(6.0)), scene.stage_m)
    mapping = simulate_mapping(scene, world, wp.q, wp.region, s.rng("test.ascan"))
    return s, scene, world, model, axial_correction(scene, wp.q, mapping, model)


def test_correction_removes_the_model_error_from_the_feed_forward(biased) -> None:
    s, scene, world, model, corr = biased
    # the model is ~150 um off the tissue (seen along each beam: +-150 um and more)
    assert 50e-6 < float(np.sqrt(np.mean(corr.offset_m**2))) < 300e-6
    cfg = CleaningConfig(working_width_m=scene.tool_diameter_m, slow_axis="theta1")
    args = (model, scene.pupil, scene.oct_from_base, scene.params, scene.limits,
            WaypointConfig(math.radians(3.0)), cfg, scene.stage_m)
    plain = plan_cleaning(*args)
    fixed = plan_cleaning(*args, axial_correction=corr.at)
    assert fixed.coverage > 0.9
    plant = cs.LoopPlant.from_scenario(s, world)
    err = {}
    for name, plan in (("plain", plain), ("fixed", fixed)):
        q = plan.trajectory.q[::50]
        err[name] = float(np.nanmean(np.abs(cs.true_standoff(q, plant) - 1e-3)))
    assert err["plain"] > 50e-6, err
    assert err["fixed"] < 0.2 * err["plain"], err


def test_constant_correction_shifts_d3_only(biased) -> None:
    _, scene, _, model, _ = biased
    cfg = CleaningConfig(working_width_m=scene.tool_diameter_m, slow_axis="theta2")
    args = (model, scene.pupil, scene.oct_from_base, scene.params, scene.limits,
            WaypointConfig(math.radians(3.0)), cfg, scene.stage_m)
    plain = plan_cleaning(*args)
    shifted = plan_cleaning(*args, axial_correction=lambda a: np.full(len(a), -50e-6))
    assert np.allclose(shifted.path_q[:, 2], plain.path_q[:, 2] - 50e-6)
    assert np.array_equal(shifted.path_q[:, [0, 1, 3]], plain.path_q[:, [0, 1, 3]])
    with pytest.raises(ValueError, match="axial_correction"):
        plan_cleaning(*args, axial_correction=lambda a: np.full(len(a), np.nan))


def test_unresolved_finds_do_not_enter_the_correction(biased) -> None:
    s, scene, world, model, _ = biased
    wp = generate_waypoints(model, scene.pupil, scene.oct_from_base, scene.params, scene.limits,
                            WaypointConfig(math.radians(8.0)), scene.stage_m)
    m = simulate_mapping(scene, world, wp.q, wp.region, s.rng("test.ascan"))
    good = axial_correction(scene, wp.q, m, model)
    # one find marked unresolved, its front distance wrong by a millimetre
    front = m.front_distance_m.copy()
    front[0] += 1e-3
    found = m.found.copy()
    found[0] = False
    unresolved = np.zeros_like(found)
    unresolved[0] = True
    bad = replace(m, front_distance_m=front, found=found, unresolved=unresolved)
    corr = axial_correction(scene, wp.q, bad, model)
    assert len(corr.offset_m) == len(good.offset_m) - 1
    assert np.allclose(corr.offset_m, good.offset_m[1:])


def test_a_misread_offset_is_found_by_its_neighbours() -> None:
    from capsule_actors.planning.axial_correction import consistent_offsets

    g = np.array([[a, b] for a in np.linspace(0, 0.5, 9) for b in np.linspace(0, 0.5, 9)])
    rng = np.random.default_rng(1)
    off = 0.4e-3 * g[:, 0] + rng.normal(0.0, 10e-6, len(g))  # smooth, 10 um noise
    assert consistent_offsets(g, off).all()
    off[40] += 1.3e-3  # the grazing misread of the user pig
    keep = consistent_offsets(g, off)
    assert not keep[40]
    assert keep.sum() == len(g) - 1
