"""Closed-loop stand-off during the sweep: the loop removes a model error, faster is worse,
the fastest safe speed is chosen from the measured curve, and runs are deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capsule_actors.drivers.sim.scenario import load_scenario

from capsule_actors.geometry import Ellipsoid
from capsule_actors.lab import cleaning_speed as cs
from capsule_actors.lab.mapping import scene_from_scenario
from capsule_actors.planning.cleaning import CleaningConfig, plan_cleaning
from capsule_actors.planning.waypoints import WaypointConfig

WINDOW = (0.3, 0.32)  # a stretch of the phantom sweep (fractions of its duration)


@pytest.fixture(scope="module")
def setup():
    scenario = load_scenario(None)
    scene, world = scene_from_scenario(scenario)
    # The planner's model: the transpupillary fit moved 150 um deeper along
    # the pupil axis -- a mapping error the feed-forward d3 inherits.
    m = scene.capsule
    model = Ellipsoid(m.center_m + 150e-6 * scene.pupil.axis, m.radii_m, m.rotation)
    plan = plan_cleaning(model, scene.pupil, scene.oct_from_base, scene.params, scene.limits,
                         WaypointConfig(math.radians(3.0)),
                         CleaningConfig(working_width_m=scene.tool_diameter_m, slow_axis="theta1"),
                         scene.stage_m)
    plant = cs.LoopPlant.from_scenario(scenario, world)
    return scene, plan, plant


def test_smoother_lever_matches_the_smoother_actor() -> None:
    from capsule_actors.actors.smoother import SWEEP_LEVER_M

    assert cs.SWEEP_LEVER_M == SWEEP_LEVER_M


def test_closed_loop_removes_the_model_error_and_is_deterministic(setup) -> None:
    scene, plan, plant = setup
    runs = [cs.run_speed(plan.path_q, plan.path_target_in_oct_m, 1.5e-3, plant, scene.limits,
                         seed=3, window=WINDOW) for _ in range(2)]
    r = runs[0]
    assert runs[0] == runs[1]  # same seed, same numbers
    # the feed-forward alone is ~150 um off (the model is 150 um deeper);
    # the loop, converged during the lead-in, holds the paper's figure
    assert r.open_loop_mean_abs_error_m > 100e-6
    assert r.mean_abs_error_m < cs.PAPER_MEAN_ERROR_M
    assert r.min_distance_m > cs.MIN_DISTANCE_M
    assert r.found_fraction == 1.0
    assert r.within_velocity_limits
    assert r.safe(cs.SafetyCriterion())


def test_error_grows_with_speed_and_the_fastest_safe_speed_is_picked(setup) -> None:
    scene, plan, plant = setup
    curve = cs.speed_curve(plan.path_q, plan.path_target_in_oct_m, [1.5e-3, 6e-3], plant,
                           scene.limits, seed=3, window=WINDOW)
    slow, fast = curve.runs
    assert fast.max_abs_error_m > slow.max_abs_error_m
    assert fast.peak_surface_speed_m_s > 2 * slow.peak_surface_speed_m_s
    strict = cs.SafetyCriterion(max_mean_abs_error_m=0.5 * (slow.mean_abs_error_m
                                                            + fast.mean_abs_error_m))
    assert fast.mean_abs_error_m > slow.mean_abs_error_m
    assert cs.max_safe_surface_speed(curve.runs, strict) == pytest.approx(1.5e-3)


def _run(speed: float, mean_um: float, min_mm: float) -> cs.StandoffRun:
    return cs.StandoffRun(speed, speed, 10.0, mean_um * 1e-6, mean_um * 1e-6, 3 * mean_um * 1e-6,
                          min_mm * 1e-3, 100e-6, 1.0, 0.0, True)


def test_max_safe_speed_stops_at_the_first_unsafe_speed() -> None:
    c = cs.SafetyCriterion()
    runs = [_run(1e-3, 10, 0.95), _run(2e-3, 20, 0.9), _run(3e-3, 60, 0.85),
            _run(4e-3, 30, 0.9)]  # 4 mm/s passes by luck: not chosen over an unsafe 3
    assert cs.max_safe_surface_speed(runs, c) == 2e-3
    assert cs.max_safe_surface_speed([_run(1e-3, 10, 0.7)], c) is None
    assert cs.max_safe_surface_speed(runs[::-1], c) == 2e-3


@pytest.mark.parametrize("kw", [{"max_mean_abs_error_m": 0.0}, {"min_distance_m": 2e-3},
                                {"min_found_fraction": 1.5}])
def test_bad_criterion_is_rejected(kw) -> None:
    with pytest.raises(ValueError):
        cs.SafetyCriterion(**kw)


def test_bad_speeds_are_rejected(setup) -> None:
    scene, plan, plant = setup
    with pytest.raises(ValueError, match="speed"):
        cs.run_speed(plan.path_q, plan.path_target_in_oct_m, 0.0, plant, scene.limits, 1)
    with pytest.raises(ValueError, match="speeds_m_s"):
        cs.speed_curve(plan.path_q, plan.path_target_in_oct_m, [], plant, scene.limits, 1)
    assert np.isfinite(plan.path_target_in_oct_m).all()
