"""SimWorld.move_eye_out_of_view / restore_eye: what the OCTs can see (pre-op in air)."""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.eye import SURFACE_NONE
from capsule_actors.drivers.sim.scenario import load_scenario
from capsule_actors.drivers.sim.world import EYE_OUT_OF_VIEW_M, SimWorld

from capsule_actors.wiring import Monitor, preop_world


def _first_hit_depth_m(world: SimWorld) -> float:
    """Path from the V-scan window top, along the OCT axis at the field centre, to the
    first surface (inf when nothing is hit)."""
    z0 = world.scenario.transpupillary_oct.z_actuator_m
    trace = world.eye_at(0.0).trace(np.array([[0.0, 0.0, z0]]), np.array([[0.0, 0.0, 1.0]]),
                                    max_events=1)
    if int(trace.kind[0, 0]) == SURFACE_NONE:
        return float("inf")
    return float(trace.path_m[0, 0])


def test_eye_out_of_view_leaves_the_vscan_window_and_comes_back_exactly() -> None:
    world = SimWorld.from_scenario(load_scenario(None), lambda: 0)
    depth_range_m = world.scenario.transpupillary_oct.depth_range_m
    eye = world.eye
    in_view = _first_hit_depth_m(world)
    assert world.eye_in_view
    assert in_view < depth_range_m  # the cornea is inside the 9.4 mm window
    world.move_eye_out_of_view()
    world.move_eye_out_of_view()  # idempotent: still one offset
    assert not world.eye_in_view
    assert _first_hit_depth_m(world) > depth_range_m
    np.testing.assert_allclose(world.eye.oct_from_eye[:3, 3] - eye.oct_from_eye[:3, 3],
                               EYE_OUT_OF_VIEW_M)
    world.restore_eye()
    assert world.eye_in_view
    assert world.eye is eye
    assert _first_hit_depth_m(world) == in_view
    world.restore_eye()  # no-op when in view
    assert world.eye is eye


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.0, float("nan"), 1.0), (1.0, 2.0)])
def test_eye_out_of_view_refuses_bad_offsets(offset: tuple) -> None:
    world = SimWorld.from_scenario(load_scenario(None), lambda: 0)
    with pytest.raises(ValueError, match="offset_m"):
        world.move_eye_out_of_view(offset)
    assert world.eye_in_view


def test_preop_world_uses_the_world_call_and_place_restores() -> None:
    world = SimWorld.from_scenario(load_scenario(None), lambda: 0)
    eye = world.eye
    monitor = Monitor()
    preop_world(world, monitor)
    assert not world.eye_in_view
    assert monitor.ascans_paused
    monitor.place_eye()
    assert world.eye is eye
    assert not monitor.ascans_paused
