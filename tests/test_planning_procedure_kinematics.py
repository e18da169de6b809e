"""The procedure's registration step calibrates the kinematics and every later
step uses them (actors/steps/registration.py ``_calibrate``): measured on a simulated arm
with the scenario's hidden link errors."""

from __future__ import annotations

import msgspec
import numpy as np
from capsule_actors.actors.steps import StepContext
from capsule_actors.actors.steps.registration import _calibrate
from capsule_actors.drivers.sim.scenario import load_scenario

from capsule_actors.calibration.registration import choose_registration_poses, register_robot_to_oct
from capsule_actors.geometry import apply_rotation, apply_transform
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics
from capsule_actors.messages import JointState
from capsule_actors.procedure.config import ProcedureConfig

_CONFIG = ProcedureConfig(oct_from_base_guess=tuple(np.eye(4).ravel()), fov_min_m=(0, 0, 0),
                          fov_max_m=(0, 0, 1e-2), cornea_index=1.376)


def _setup(n_poses: int, seed: int):
    s = load_scenario()
    true_kin = s.true_kinematics()
    o_from_b = s.robot.true_oct_from_base()
    stage = np.asarray(s.robot.stage_m)
    tp = s.transpupillary_oct
    fov_min = (-tp.field_of_view_m[0] / 2, -tp.field_of_view_m[1] / 2, tp.z_actuator_m)
    fov_max = (tp.field_of_view_m[0] / 2, tp.field_of_view_m[1] / 2,
               tp.z_actuator_m + tp.depth_range_m)
    rng = np.random.default_rng(seed)

    def poses(n: int, k: int):
        sel = choose_registration_poses(n, true_kin, o_from_b, fov_min, fov_max, JointLimits(),
                                        stage, seed=k)
        assert sel.ok
        fk = forward_kinematics(sel.q, true_kin, stage)
        return sel.q, apply_transform(o_from_b, fk[:, :3, 3]), apply_rotation(o_from_b,
                                                                              fk[:, :3, 2])

    q, tips, axes = poses(n_poses, seed)
    tips = tips + rng.normal(0.0, 4e-6, tips.shape)
    nom = forward_kinematics(q, KinematicParams.nominal(), stage)
    rows = np.hstack([tips, axes, nom[:, :3, 3], nom[:, :3, 2]])
    ctx = StepContext(_CONFIG)
    ctx.js = JointState(stamp_ns=0, theta1_rad=0.0, theta2_rad=0.0, d3_m=0.0, theta4_rad=0.0,
                        stage_x_m=float(stage[0]), stage_y_m=float(stage[1]),
                        stage_z_m=float(stage[2]))
    reg = register_robot_to_oct(tips, axes, nom[:, :3, 3], nom[:, :3, 2])
    ctx.results["oct_from_base"] = reg.oct_from_base
    return ctx, rows, q, poses(20, seed + 100)


def _tip_error(ctx: StepContext, check) -> float:
    q, tips, _ = check
    pred = np.array([ctx.tool_in_oct(qi)[0] for qi in q])
    return float(np.sqrt(np.mean(np.sum((pred - tips) ** 2, axis=1))))


def test_registration_step_calibrates_the_kinematics_used_afterwards() -> None:
    ctx, rows, q, check = _setup(12, 3)
    nominal_error = _tip_error(ctx, check)
    figures = _calibrate(ctx, rows, q)
    assert figures["kinematics"] == "calibrated", figures
    assert figures["identified"]
    assert not np.array_equal(ctx.params.as_vector(), KinematicParams.nominal().as_vector())
    assert np.allclose(ctx.results["oct_from_base"],
                       np.reshape(figures["calibrated_oct_from_base"], (4, 4)))
    # the tip the later steps compute (tool_in_oct) at fresh poses
    assert _tip_error(ctx, check) < 0.5 * nominal_error
    # deterministic: the same rows give the same parameters (replay)
    again, rows2, q2, _ = _setup(12, 3)
    _calibrate(again, rows2, q2)
    assert np.array_equal(again.params.as_vector(), ctx.params.as_vector())


def test_calibration_can_be_disabled() -> None:
    ctx, rows, q, _ = _setup(8, 4)
    ctx.config = msgspec.structs.replace(ctx.config, kinematic_calibration=False)
    before = ctx.results["oct_from_base"].copy()
    assert _calibrate(ctx, rows, q)["kinematics"] == "nominal"
    assert np.array_equal(ctx.params.as_vector(), KinematicParams.nominal().as_vector())
    assert np.array_equal(ctx.results["oct_from_base"], before)


def test_cleaning_step_corrects_the_feed_forward_by_the_scan() -> None:
    from capsule_actors.actors.steps.cleaning import _axial_correction

    from capsule_actors.geometry import Ellipsoid

    sphere = Ellipsoid(np.zeros(3), np.full(3, 4e-3), np.eye(3))
    # fibre faces at the centre looking outwards along x, y, -x, -y, z: the
    # model says 4 mm; the scan measured 4 mm + k * 10 um
    axes = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1.0]])
    offset = -0.3e-3
    tips = -offset * axes  # tip 0.3 mm ahead of the face
    d = 4e-3 + 1e-5 * np.arange(5)
    q = np.column_stack([np.arange(5) * 0.1, np.arange(5) * 0.05 % 0.13, np.zeros(5),
                         np.zeros(5)])
    ctx = StepContext(_CONFIG)
    ctx.results["scan_rows"] = np.column_stack([tips, axes, d, q])
    ctx.results["scan_fiber_offset_m"] = offset
    corr = _axial_correction(ctx, sphere)
    assert corr is not None
    assert np.allclose(corr.offset_m, 1e-5 * np.arange(5))
    assert np.array_equal(corr.aims_rad, q[:, :2])
    ctx.config = msgspec.structs.replace(ctx.config, axial_correction=False)
    assert _axial_correction(ctx, sphere) is None
