"""A synthetic planning scene for the planning tests (no scenario, no optics).

Base frame: RCM at the stage position, z up; the OCT looks down (its z is
the base's -z) and is offset and slightly rotated, so every test exercises
the registration. The eye: pupil 2.3 mm below the RCM and 3.5 mm to the side
of it (the incision is on the cornea, off axis), pupil radius 3 mm, a
spheroidal bag 8 x 5.5 mm whose equator lies 2.4 mm behind the iris.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capsule_actors.geometry import (
    Ellipsoid,
    apply_rotation,
    apply_transform,
    make_transform,
    transform_from_euler,
)
from capsule_actors.kinematics import JointLimits, KinematicParams
from capsule_actors.planning.waypoints import PupilAperture

STAGE_M = np.array([0.002, -0.001, 0.0015])


@dataclass(frozen=True)
class Scene:
    capsule: Ellipsoid
    pupil: PupilAperture
    oct_from_base: np.ndarray
    params: KinematicParams
    limits: JointLimits
    stage_m: np.ndarray
    start_q: np.ndarray


def make_scene(params: KinematicParams | None = None) -> Scene:
    # OCT z down: a half turn about x, plus a small tilt, and an offset.
    o_from_b = transform_from_euler([np.pi + 0.02, 0.015, -0.01], [0.003, -0.002, 0.011])
    axis_b = np.array([0.0, 0.0, -1.0])  # into the eye = down
    pupil_b = STAGE_M + np.array([0.0035, 0.0, -0.0023])
    capsule_b = pupil_b + axis_b * (0.0024 + 0.0004)
    rot_b = make_transform(np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # local z = into the eye
    capsule = Ellipsoid(apply_transform(o_from_b, capsule_b), np.array([4e-3, 4e-3, 2.75e-3]),
                        (o_from_b @ rot_b)[:3, :3])
    pupil = PupilAperture(apply_transform(o_from_b, pupil_b), apply_rotation(o_from_b, axis_b),
                          3e-3, 0.4e-3)
    return Scene(capsule, pupil, o_from_b, params or KinematicParams.nominal(), JointLimits(),
                 STAGE_M.copy(), np.array([np.deg2rad(-50.0), np.deg2rad(10.0), 0.002, 0.0]))


def test_scene_is_consistent() -> None:
    s = make_scene()
    # the pupil centre sits on the capsule axis, in front of the capsule
    rel = s.pupil.center_m - s.capsule.center_m
    axis = s.capsule.rotation[:, 2]
    np.testing.assert_allclose(np.cross(rel, axis), 0.0, atol=1e-12)
    assert float(rel @ s.pupil.axis) < 0
    # the RCM is outside the capsule, in front of the iris
    rcm = apply_transform(s.oct_from_base, s.stage_m)
    assert s.capsule.implicit(rcm) > 0
    assert float((rcm - s.pupil.center_m) @ s.pupil.axis) < 0
