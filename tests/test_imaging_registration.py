"""Robot-OCT registration and kinematic calibration (paper Sec. III-A), known answer.

The arm is a perturbed copy of the nominal one (30 um / 0.1 deg link errors,
the default scenario's magnitudes); the OCT sees the true tooltips with
detection noise (5 um per axis, 1 mrad). Measured with the seeds below
(held-out errors are against noisy held-out detections, so ~8.7 um is the
floor): exact kinematics, 24 poses: residual 6.9 um, held-out 8.4 um;
perturbed arm, 30 poses: registration alone residual 34.4 um, held-out
31.1 um (the paper's ~50 um regime); joint registration + kinematics
(identified d4, a3, a1, b4, alpha1): residual 8.1 um, held-out 8.4 um.
"""

from __future__ import annotations

import numpy as np
import pytest

from capsule_actors.calibration.registration import (
    calibrate_kinematics,
    choose_registration_poses,
    register_robot_to_oct,
)
from capsule_actors.geometry import apply_rotation, apply_transform, transform_from_euler
from capsule_actors.kinematics import JointLimits, KinematicParams, forward_kinematics

TRUE_OCT_FROM_BASE = transform_from_euler(np.deg2rad([178.5, 1.2, -0.8]),
                                          [-5.481e-3, -0.933e-3, 12.867e-3])
GUESS = transform_from_euler(np.deg2rad([178.0, 1.8, -0.3]), [-5.0e-3, -1.4e-3, 13.3e-3])
STAGE_M = np.array([2e-3, -1e-3, 1.5e-3])
FOV_MIN_M = np.array([-4.5e-3, -4.5e-3, 10.2e-3])
FOV_MAX_M = np.array([4.5e-3, 4.5e-3, 18.8e-3])
TIP_SIGMA_M = 5e-6
AXIS_SIGMA = 1e-3


def _observe(q, params, rng):
    fk = forward_kinematics(q, params, STAGE_M)
    tips = apply_transform(TRUE_OCT_FROM_BASE, fk[:, :3, 3])
    axes = apply_rotation(TRUE_OCT_FROM_BASE, fk[:, :3, 2])
    tips = tips + rng.normal(0.0, TIP_SIGMA_M, tips.shape)
    axes = axes + rng.normal(0.0, AXIS_SIGMA, axes.shape)
    return tips, axes / np.linalg.norm(axes, axis=1, keepdims=True)


def _poses(n):
    sel = choose_registration_poses(n, KinematicParams.nominal(), GUESS, FOV_MIN_M, FOV_MAX_M,
                                    stage_m=STAGE_M)
    assert sel.ok, sel.reason
    return sel.q


def test_pose_helper_respects_limits_and_field_of_view() -> None:
    q = _poses(30)
    assert q.shape == (30, 4)
    assert np.all(JointLimits().contains(q))
    tips = apply_transform(GUESS, forward_kinematics(q, KinematicParams.nominal(), STAGE_M)
                           [:, :3, 3])
    assert np.all(tips >= FOV_MIN_M) and np.all(tips <= FOV_MAX_M)
    spread = np.ptp(tips, axis=0)
    assert np.all(spread[:2] > 5e-3), f"tips not spread laterally: {spread}"


def test_registration_recovers_known_transform_with_exact_kinematics() -> None:
    rng = np.random.default_rng(11)
    params = KinematicParams.nominal()
    q = _poses(44)
    train, test = q[:24], q[24:]
    tips, axes = _observe(train, params, rng)
    fk = forward_kinematics(train, params, STAGE_M)
    reg = register_robot_to_oct(tips, axes, fk[:, :3, 3], fk[:, :3, 2])
    assert reg.ok, reg.reason
    assert reg.n_poses == 24
    # Residual of a 6-DOF fit to 24 x 3 noisy coordinates: sigma*sqrt(3*(1-6/72)).
    assert 0.6 * TIP_SIGMA_M * np.sqrt(3) < reg.residual_rms_m < 1.4 * TIP_SIGMA_M * np.sqrt(3)
    t_tips, _ = _observe(test, params, np.random.default_rng(12))
    fk_t = forward_kinematics(test, params, STAGE_M)
    pred = apply_transform(reg.oct_from_base, fk_t[:, :3, 3])
    held_out = np.sqrt(np.mean(np.sum((pred - t_tips) ** 2, axis=1)))
    assert held_out < 2.0 * TIP_SIGMA_M * np.sqrt(3), f"held-out {held_out * 1e6:.1f} um"
    rot_err = np.linalg.norm(reg.oct_from_base[:3, :3] - TRUE_OCT_FROM_BASE[:3, :3])
    assert rot_err < 1e-3


def test_failed_detection_is_rejected_as_outlier() -> None:
    rng = np.random.default_rng(13)
    params = KinematicParams.nominal()
    q = _poses(24)
    tips, axes = _observe(q, params, rng)
    tips[5] += np.array([0.0, 0.0, 1.5e-3])  # a detection that locked on the shaft end
    fk = forward_kinematics(q, params, STAGE_M)
    reg = register_robot_to_oct(tips, axes, fk[:, :3, 3], fk[:, :3, 2])
    assert reg.ok
    assert not reg.inliers[5]
    assert reg.n_poses == 23
    assert reg.residual_rms_m < 2 * TIP_SIGMA_M * np.sqrt(3)


def test_joint_kinematic_calibration_improves_held_out_prediction() -> None:
    rng = np.random.default_rng(14)
    nominal = KinematicParams.nominal()
    true_params = nominal.perturbed(rng, 30e-6, np.deg2rad(0.1))
    q = _poses(60)
    train, test = q[:30], q[30:]
    tips, axes = _observe(train, true_params, rng)
    t_tips, _ = _observe(test, true_params, rng)
    fk = forward_kinematics(train, nominal, STAGE_M)
    reg = register_robot_to_oct(tips, axes, fk[:, :3, 3], fk[:, :3, 2])
    assert reg.ok
    cal = calibrate_kinematics(train, tips, axes, nominal, reg, stage_m=STAGE_M,
                               length_sigma_m=30e-6, angle_sigma_rad=np.deg2rad(0.1),
                               noise_sigma_m=TIP_SIGMA_M)
    assert cal.ok, cal.reason
    assert len(cal.identified) >= 1
    assert set(cal.identified).isdisjoint(cal.excluded)
    assert len(cal.identified) + len(cal.excluded) == 18
    assert "d1_m" in cal.excluded  # a base-frame shift is a rigid motion
    fk_t = forward_kinematics(test, nominal, STAGE_M)
    before = np.sqrt(np.mean(np.sum(
        (apply_transform(reg.oct_from_base, fk_t[:, :3, 3]) - t_tips) ** 2, axis=1)))
    fk_c = forward_kinematics(test, cal.params, STAGE_M)
    after = np.sqrt(np.mean(np.sum(
        (apply_transform(cal.oct_from_base, fk_c[:, :3, 3]) - t_tips) ** 2, axis=1)))
    assert after < 0.5 * before, f"held-out {before * 1e6:.1f} -> {after * 1e6:.1f} um"
    assert after < 20e-6, f"held-out after calibration {after * 1e6:.1f} um"


def test_degenerate_inputs() -> None:
    p = np.zeros((2, 3))
    z = np.tile([0.0, 0.0, 1.0], (2, 1))
    assert not register_robot_to_oct(p, z, p, z).ok
    line = np.column_stack([np.linspace(0, 1e-3, 10), np.zeros(10), np.zeros(10)])
    zl = np.tile([0.0, 0.0, 1.0], (10, 1))
    res = register_robot_to_oct(line, zl, line, zl)
    assert not res.ok
    assert "collinear" in res.reason
    with pytest.raises(ValueError, match="tips_oct_m"):
        register_robot_to_oct(np.full((5, 3), np.nan), zl[:5], line[:5], zl[:5])
    with pytest.raises(ValueError, match="axes_base"):
        register_robot_to_oct(line, zl, line, zl[:4])
