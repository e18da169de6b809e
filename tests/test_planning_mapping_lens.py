"""Equatorial mapping on a lens-shaped capsule (pig scenario): the refit matters.

On an exact ellipsoid the pupillary cap already extrapolates to the equator;
on the pig's lens-shaped bag (docs/scenario.md "Capsule shape") the
pupillary-only fit is ~200 um off the posterior equatorial capsule, and
intraocular points there pull the updated fit towards it.

The intraocular points here are drawn on the true posterior equatorial
capsule with 40 um noise (the localisation accuracy the paper reports,
53 um RMS), so the test isolates the model update from the simulated
tracker and kinematic errors (those are measured by `capsule-actors plan`,
docs/planning.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from capsule_actors.drivers.sim.capsule_shape import LensCapsule
from capsule_actors.drivers.sim.scenario import load_scenario

from capsule_actors.lab.mapping import MappingResult, refit_with_mapping, scene_from_scenario
from capsule_actors.planning.waypoints import REGION_EQUATORIAL

N_POINTS = 80  # about the equatorial waypoints found at alpha = 5 deg
PIG = Path(__file__).resolve().parents[1] / "capsule_actors" / "data" / "pig.toml"


def _equatorial_points(world, rng: np.random.Generator) -> np.ndarray:
    eye = world.eye
    truth = eye.posterior_capsule_points(100e-6)
    rel = truth - eye.pupil_center_m
    radial = np.linalg.norm(rel - np.outer(rel @ eye.axis, eye.axis), axis=1)
    behind = eye.capsule_surface.to_local(truth)[:, 2] >= 0.0
    cand = truth[(radial >= eye.pupil_radius_m) & behind]
    pts = cand[rng.choice(len(cand), N_POINTS, replace=False)]
    return pts + rng.normal(0.0, 40e-6, pts.shape)


@pytest.mark.parametrize("seed", [0, 3])
def test_refit_with_equatorial_points_reduces_the_equatorial_modelling_error(seed: int) -> None:
    s = load_scenario(PIG, seed=seed)
    scene, world = scene_from_scenario(s)
    assert isinstance(world.eye.capsule_surface, LensCapsule)
    pts = _equatorial_points(world, np.random.default_rng(seed))
    m = MappingResult(points_in_oct_m=pts, found=np.ones(N_POINTS, dtype=bool),
                      error_m=np.abs(world.eye.capsule_surface.signed_distance(pts)),
                      region=np.full(N_POINTS, REGION_EQUATORIAL))
    plain = refit_with_mapping(scene, world, m)
    # Without intraocular points the model misses the hidden equator by ~270 um
    # RMS (seeds 0-3: 270.9-272.6 um; the phantom's exact ellipsoid: 3.7 um).
    assert 200e-6 < plain.without_equatorial_truth_rms_m < 350e-6
    # Weight 1 (a V-scan point's): 80 points against ~6000 move the model a
    # little; measured with/without 0.960-0.970 over seeds 0-3.
    assert plain.with_equatorial_truth_rms_m < 0.985 * plain.without_equatorial_truth_rms_m
    # Weighted 10x (closer to the paper's use of them): 0.66-0.74 measured.
    heavy = refit_with_mapping(scene, world, m, intraocular_weight=10.0)
    assert heavy.with_equatorial_truth_rms_m < 0.85 * heavy.without_equatorial_truth_rms_m
    assert heavy.with_truth_rms_m < heavy.without_truth_rms_m


@pytest.fixture(scope="module")
def pig_scan():
    from capsule_actors.planning.tour import joint_costs, solve_local
    from capsule_actors.planning.waypoints import WaypointConfig, generate_waypoints

    s = load_scenario(PIG)
    scene, world = scene_from_scenario(s)
    wp = generate_waypoints(scene.capsule, scene.pupil, scene.oct_from_base, scene.params,
                            scene.limits, WaypointConfig(np.deg2rad(8.0)), scene.stage_m)
    tour = solve_local(joint_costs(scene.start_q, wp.q), wp.q)
    return s, scene, world, wp.q[tour.order], wp.region[tour.order]


def test_layer_edges_find_the_capsule_behind_the_residual_lens(pig_scan) -> None:
    from capsule_actors.drivers.sim.ascan_model import synthesize_ascan
    from capsule_actors.drivers.sim.eye import SURFACE_CAPSULE, SURFACE_RESIDUAL_LENS

    from capsule_actors.lab.mapping import _fiber_rays
    from capsule_actors.sensing.layers import layer_edges
    from capsule_actors.sensing.tracker import TrackerState, track

    _, scene, world, q, _ = pig_scan
    faces, axes = _fiber_rays(q[:8], world.params, world.oct_from_base, scene.stage_m,
                              world.fiber_offset_m)
    rng = np.random.default_rng(5)
    checked = 0
    for face, axis in zip(faces, axes, strict=True):
        scan = synthesize_ascan(world.eye, face, axis, world.ascan, rng)
        kinds = scan.trace.kind[0]
        if scan.surface_kind != "residual_lens" or np.degrees(scan.incidence_angle_rad) > 45:
            continue
        opt = scan.trace.optical_path_m[0]
        lens_front = opt[np.flatnonzero(kinds == SURFACE_RESIDUAL_LENS)[0]]
        capsule = opt[np.flatnonzero(kinds == SURFACE_CAPSULE)[0]]
        state = TrackerState.start(scan.true_distance_m, world.tracker)
        state, res = track(state, scan.samples, scan.sample_spacing_m, world.tracker)
        assert res.found
        # the tracker follows the first surface: the lens, ~150 um before the capsule
        assert abs(res.optical_distance_m - lens_front) < 30e-6
        edges = layer_edges(scan.samples, scan.sample_spacing_m, res.optical_distance_m,
                            world.tracker)
        assert edges is not None
        assert edges.lens_led
        assert abs(edges.last_m - capsule) < 30e-6
        checked += 1
    assert checked >= 3


def test_pig_scan_localises_the_capsule_not_the_lens_front(pig_scan) -> None:
    from capsule_actors.lab.mapping import simulate_mapping

    s, scene, world, q, region = pig_scan
    q, region = q[:40], region[:40]
    first = simulate_mapping(scene, world, q, region, s.rng("test.ascan"), edge="first")
    capsule = simulate_mapping(scene, world, q, region, s.rng("test.ascan"))
    # the first edge is the residual lens (150 um thick): ~150 um off the capsule
    assert first.rms_m() > 100e-6
    assert capsule.rms_m() < 25e-6
    assert capsule.lens_led.sum() >= 0.8 * len(q)
    # a find is either behind lens material or dropped as unresolved
    assert np.all(capsule.lens_led[capsule.found])
    assert not np.any(capsule.found & capsule.unresolved)
