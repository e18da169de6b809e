"""Inner-loop motor PID model: bandwidth, rise time, quantisation, limits (pure)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capsule_actors.drivers.sim.robot_model import (
    ArmModel,
    closed_loop_gain,
    design_servo,
    quantize,
)

from capsule_actors.kinematics import JointLimits

RATE_HZ = 1000.0
BANDWIDTH_HZ = 18.0  # paper Sec. VI-C
TAU_S = 0.01
D3 = 2


def _arm(resolution_m: float = 1e-12, angle_resolution_rad: float = 1e-12) -> ArmModel:
    design = design_servo(RATE_HZ, BANDWIDTH_HZ, TAU_S)
    return ArmModel.for_arm(design, JointLimits(), 2e-3, resolution_m, angle_resolution_rad,
                            [-0.87, 0.17, 5e-3, 0.0], [0.0, 0.0, 0.0])


def _measured_gain(frequency_hz: float, amplitude_m: float = 5e-6) -> float:
    """|X/R| of d3 from a time-domain sine through the full (nonlinear) model."""
    arm = _arm()
    base = arm.position.copy()
    n_settle, n_fit = 1000, 2000
    t = np.arange(n_settle + n_fit) / RATE_HZ
    x = np.empty_like(t)
    for i, ti in enumerate(t):
        target = base.copy()
        target[D3] += amplitude_m * math.sin(2 * math.pi * frequency_hz * ti)
        arm.set_target(target)
        arm.step(1)
        x[i] = arm.position[D3] - base[D3]
    tf = t[n_settle:] + 1.0 / RATE_HZ  # position after the step
    basis = np.stack([np.sin(2 * math.pi * frequency_hz * tf),
                      np.cos(2 * math.pi * frequency_hz * tf)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, x[n_settle:], rcond=None)
    return float(np.hypot(*coef) / amplitude_m)


def test_time_domain_bandwidth_is_18_hz() -> None:
    freqs = [5.0, 12.0, 16.0, 17.0, 18.0, 19.0, 20.0, 30.0]
    gains = [_measured_gain(f) for f in freqs]
    assert gains[0] > 0.95  # tracks slow motion
    assert gains[-1] < 0.5  # rejects fast motion
    i = next(k for k, g in enumerate(gains) if g < 1 / math.sqrt(2))
    f0, f1 = freqs[i - 1], freqs[i]
    g0, g1 = math.log(gains[i - 1]), math.log(gains[i])
    crossing = f0 + (math.log(1 / math.sqrt(2)) - g0) / (g1 - g0) * (f1 - f0)
    assert crossing == pytest.approx(BANDWIDTH_HZ, abs=0.5)
    # The analytic discrete response agrees with the simulation.
    np.testing.assert_allclose(closed_loop_gain(design_servo(RATE_HZ, BANDWIDTH_HZ, TAU_S),
                                                freqs), gains, rtol=0.01)


def test_step_rise_time_matches_the_bandwidth() -> None:
    arm = _arm()
    start = arm.position[D3]
    target = arm.position.copy()
    target[D3] += 10e-6  # small: the profile ramp (5 mm/s) covers it in 2 ms
    arm.set_target(target)
    x = []
    for _ in range(300):
        arm.step(1)
        x.append((arm.position[D3] - start) / 10e-6)
    x = np.array(x)
    rise_ms = int(np.argmax(x >= 0.9)) - int(np.argmax(x >= 0.1))
    # First-order rule of thumb 0.35 / 18 Hz = 19 ms.
    assert 10 <= rise_ms <= 30
    assert abs(x[-1] - 1.0) < 1e-3  # zero steady-state error (integral action)


def test_design_hits_other_bandwidths_and_rejects_bad_ones() -> None:
    for bw in (5.0, 40.0):
        d = design_servo(RATE_HZ, bw, TAU_S)
        assert closed_loop_gain(d, bw)[0] == pytest.approx(1 / math.sqrt(2), rel=1e-3)
    with pytest.raises(ValueError, match="bandwidth_hz"):
        design_servo(RATE_HZ, 150.0, TAU_S)
    with pytest.raises(ValueError, match="rate_hz"):
        design_servo(-1.0, 18.0, TAU_S)


def test_encoder_settles_within_one_count_after_a_large_move() -> None:
    arm = _arm(resolution_m=1e-6, angle_resolution_rad=20e-6)
    target = arm.position.copy()
    target[:4] = [-0.80, 0.05, 8e-3, 0.3]
    arm.set_target(target)
    ferr = []
    for _ in range(3000):  # 3 s: the 3 mm d3 move takes 0.6 s at 5 mm/s
        arm.step(1)
        ferr.append(arm.following_error()[D3])
    reading = arm.encoder()
    np.testing.assert_array_less(np.abs(reading - quantize(target, arm.resolution)),
                                 arm.resolution * 1.01)
    assert arm.settled(tolerance=arm.resolution * 1.01)
    # The profile ramp keeps the d3 following error small during the move.
    assert 5e-6 < np.max(np.abs(ferr)) < 150e-6
    # Readings are multiples of the resolution.
    np.testing.assert_allclose(reading / arm.resolution, np.round(reading / arm.resolution),
                               atol=1e-9)


def test_stall_and_weak_drive_make_following_error() -> None:
    healthy, stalled, weak = _arm(1e-6), _arm(1e-6), _arm(1e-6)
    target = healthy.position.copy()
    target[D3] += 2e-3
    jam = np.zeros(7, dtype=bool)
    jam[D3] = True
    scale = np.ones(7)
    scale[D3] = 0.05
    for arm in (healthy, stalled, weak):
        arm.set_target(target)
    healthy.step(300)
    stalled.step(300, jammed=jam)
    weak.step(300, drive_scale=scale)
    assert abs(healthy.following_error()[D3]) < 100e-6
    assert abs(stalled.following_error()[D3]) > 1e-3
    assert stalled.position[D3] == pytest.approx(5e-3)
    assert abs(weak.following_error()[D3]) > 200e-6


def test_targets_are_clipped_to_travel_and_validated() -> None:
    arm = _arm()
    arm.set_target(np.array([-3.0, 2.0, 1.0, 0.0, 1.0, 0.0, 0.0]))
    np.testing.assert_array_equal(arm.target[:3], [arm.lower[0], arm.upper[1], arm.upper[2]])
    with pytest.raises(ValueError, match="non-finite"):
        arm.set_target(np.full(7, np.nan))
    with pytest.raises(ValueError, match="initial"):
        ArmModel(arm.design, np.ones(7), np.ones(7) * 1e-6, np.full(7, 9.0), -np.ones(7),
                 np.ones(7))


def test_scalar_stepping_is_bit_identical_to_the_numpy_reference() -> None:
    # Moves, holds, saturation, weak drives, jams and coarse encoders, stepped by
    # both paths: every state array must agree byte for byte.
    import copy

    rng = np.random.default_rng(7)
    span = np.array([0.05, 0.05, 1e-3, 0.05, 1e-3, 1e-3, 1e-3])
    for trial in range(12):
        fast = _arm(*(10.0 ** rng.uniform(-9, -5, 2)))
        ref = copy.deepcopy(fast)
        for _ in range(6):
            target = fast.position + rng.normal(0, 1, 7) * span * rng.choice([0, 1, 10])
            fast.set_target(target)
            ref.set_target(target)
            if rng.random() < 0.2:
                fast.hold()
                ref.hold()
            scale = np.where(rng.random(7) < 0.3, rng.uniform(0, 1, 7), 1.0)
            jammed = rng.random(7) < 0.15
            n = int(rng.integers(1, 300))
            fast.step(n, scale, jammed)
            ref.step_reference(n, scale, jammed)
            for name in ("profile", "position", "velocity", "integral", "_y_filtered"):
                assert getattr(fast, name).tobytes() == getattr(ref, name).tobytes(), (trial, name)
        assert fast.steps == ref.steps
