"""Simulated equatorial mapping on the built-in phantom: localisation and refit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from capsule_actors.drivers.sim.scenario import load_scenario

from capsule_actors.lab.mapping import (
    refit_with_mapping,
    scene_from_scenario,
    simulate_mapping,
)
from capsule_actors.planning.tour import joint_costs, solve_local
from capsule_actors.planning.waypoints import REGION_EQUATORIAL, WaypointConfig, generate_waypoints


@pytest.fixture(scope="module")
def phantom():
    s = load_scenario()
    scene, world = scene_from_scenario(s)
    wp = generate_waypoints(scene.capsule, scene.pupil, scene.oct_from_base, scene.params,
                            scene.limits, WaypointConfig(np.deg2rad(5.0)), scene.stage_m)
    tour = solve_local(joint_costs(scene.start_q, wp.q), wp.q)
    return s, scene, world, wp.q[tour.order], wp.region[tour.order]


def test_every_waypoint_localises_the_capsule(phantom) -> None:
    s, scene, world, q, region = phantom
    m = simulate_mapping(scene, world, q, region, s.rng("test.ascan"))
    assert m.found.all()
    assert np.any(region == REGION_EQUATORIAL)
    # the planner's arm is calibrated (a few um of tip error left of the
    # world's tens of um of link error): far below the 1 mm stand-off
    assert 1e-6 < m.rms_m() < 50e-6


def test_without_model_error_localisation_is_at_the_ascan_precision(phantom) -> None:
    s, scene, world, q, region = phantom
    # the arm and its registration exactly as the planner knows them
    exact = replace(world, params=scene.params, oct_from_base=scene.oct_from_base)
    m = simulate_mapping(scene, exact, q, region, s.rng("test.ascan"))
    assert m.found.all()
    # speckle-limited edge detection: the paper's 5.6 um precision, 7 um accuracy
    assert m.rms_m() < 25e-6


def test_refit_uses_the_intraocular_points(phantom) -> None:
    s, scene, world, q, region = phantom
    m = simulate_mapping(scene, world, q, region, s.rng("test.ascan"))
    me = refit_with_mapping(scene, world, m)
    assert me.refit.ok
    assert me.n_points == int(m.found.sum())
    assert me.refit.n_points > scene.capsule_fit.n_points
    # the refit is closer to the points it was given than the model without them
    assert me.with_at_points_rms_m < me.without_at_points_rms_m


def test_mapping_rejects_bad_input(phantom) -> None:
    s, scene, world, q, region = phantom
    with pytest.raises(ValueError, match="region"):
        simulate_mapping(scene, world, q, region[:-1], s.rng("x"))
    with pytest.raises(ValueError, match="found_per_waypoint"):
        simulate_mapping(scene, world, q, region, s.rng("x"), found_per_waypoint=0)
    with pytest.raises(ValueError, match="edge"):
        simulate_mapping(scene, world, q, region, s.rng("x"), edge="middle")


def test_calibrated_kinematics_localise_better_than_nominal() -> None:
    s = load_scenario()
    errors = {}
    for kin in ("nominal", "calibrated"):
        scene, world = scene_from_scenario(s, kin)
        assert scene.registration is not None
        assert scene.registration.kinematics == kin
        wp = generate_waypoints(scene.capsule, scene.pupil, scene.oct_from_base, scene.params,
                                scene.limits, WaypointConfig(np.deg2rad(6.0)), scene.stage_m)
        m = simulate_mapping(scene, world, wp.q, wp.region, s.rng("test.ascan"))
        assert m.found.all()
        errors[kin] = (m.rms_m(), scene.registration.tip_error_rms_m)
    # the scenario's link errors leave tens of um at the tip with the nominal
    # arm; the joint registration + calibration removes most of it
    assert errors["calibrated"][1] < 0.5 * errors["nominal"][1]
    assert errors["calibrated"][0] < 0.5 * errors["nominal"][0]


def test_unknown_kinematics_mode_is_refused() -> None:
    with pytest.raises(ValueError, match="kinematics"):
        scene_from_scenario(load_scenario(), "true")


def test_eye_motion_during_the_scan_moves_the_points(phantom) -> None:
    s, scene, world, q, region = phantom
    q, region = q[:20], region[:20]
    still = simulate_mapping(scene, world, q, region, s.rng("test.ascan"))
    shift = np.array([0.0, 0.0, 100e-6])  # the eye 100 um deeper, whenever asked
    moved = simulate_mapping(scene, world, q, region, s.rng("test.ascan"),
                             arrival_s=np.arange(20.0), eye_offset_m=lambda t: shift)
    assert still.found.all()
    assert moved.found.all()
    assert still.rms_m() < 30e-6
    assert 50e-6 < moved.rms_m() < 150e-6
    with pytest.raises(ValueError, match="arrival_s"):
        simulate_mapping(scene, world, q, region, s.rng("x"), eye_offset_m=lambda t: shift)
