"""Outer distance loop: Ziegler–Nichols gains, limits, and a closed loop on a simulated plant.

The closed loop is the paper's Fig. (step response): inner motor loop (first
order, 18 Hz) at 1 kHz, A-scans at 20 Hz with 5.6 µm noise through the
Kalman smoother, PI at 10 Hz. Seeds are fixed; tolerances are stated.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from capsule_actors.control.distance_control import (
    DistanceControllerConfig,
    InnerLoop,
    LoopModel,
    PIGains,
    PIState,
    pi_step,
    reset_to,
    ultimate_gain,
    ziegler_nichols_pi,
)
from capsule_actors.sensing.smoother import SmootherConfig, SmootherState, smoother_step

DT_S = 1e-3


def _closed_loop(setpoint_fn, tissue_fn, duration_s, *, control=True, ff_fn=lambda t: 0.0,
                 seed=0, noise_m=5.6e-6):
    """Simulate; returns rows (t_s, setpoint_m, true_distance_m, d3_m)."""
    rng = np.random.default_rng(seed)
    cfg = DistanceControllerConfig.default()
    inner = InnerLoop()
    pi = reset_to(PIState(), ff_fn(0.0))
    sm, sc = SmootherState.empty(), SmootherConfig()
    d3 = cmd = ff_fn(0.0)
    est = None
    rows = []
    for k in range(round(duration_s / DT_S)):
        t = k * DT_S
        true_d = tissue_fn(t) - d3
        if k % 50 == 0:  # one A-scan every 50 ms
            z = true_d + rng.normal(0.0, noise_m)
            sm, out = smoother_step(sm, z, True, k * 1_000_000, sc, d3)
            est = out.distance_m
        if k % 100 == 0 and est is not None:  # 10 Hz outer loop
            if control:
                pi, o = pi_step(pi, cfg, est, ff_fn(t), setpoint_fn(t))
                cmd = o.d3_command_m
            else:
                cmd = ff_fn(t)
        d3 = inner.step(d3, cmd, DT_S)
        rows.append((t, setpoint_fn(t), true_d, d3))
    return np.array(rows)


def test_ultimate_gain_matches_the_phase_crossover():
    model = LoopModel()
    ku, tu = ultimate_gain(model)
    omega = 2 * math.pi / tu
    # Phase of the plant at the crossover is -pi and the loop gain is 1.
    assert abs(np.angle(model.response(omega)) + math.pi) < 1e-6 or \
        abs(np.angle(model.response(omega)) - math.pi) < 1e-6
    assert abs(ku * abs(model.response(omega)) - 1.0) < 1e-9
    # Pure delay L (no lag): Ku = 1, Tu = 2L.
    pure = LoopModel(inner_bandwidth_hz=1e9, delay_s=0.05, period_s=0.1)
    ku2, tu2 = ultimate_gain(pure)
    assert abs(ku2 - 1.0) < 1e-6
    assert abs(tu2 - 2 * 0.1) < 1e-6


def test_ziegler_nichols_pi_rule():
    model = LoopModel()
    ku, tu = ultimate_gain(model)
    g = ziegler_nichols_pi(model)
    assert g.kp == pytest.approx(0.45 * ku)
    assert g.ki_per_s == pytest.approx(g.kp / (tu / 1.2))


def test_step_response_rise_time_and_zero_steady_state_error():
    """Seven set-points 5 -> 1 mm (paper Fig.): rise ~1 s, no steady-state error."""
    setpoints = [5e-3 - i * 4e-3 / 6 for i in range(7)]
    hold_s = 4.0
    rows = _closed_loop(lambda t: setpoints[min(int(t // hold_s), 6)], lambda t: 6e-3,
                        7 * hold_s)
    for i in range(1, 7):
        seg = rows[(rows[:, 0] >= i * hold_s) & (rows[:, 0] < (i + 1) * hold_s)]
        start, target = seg[0, 2], seg[0, 1]
        frac = (start - seg[:, 2]) / (start - target)
        rise_s = seg[np.argmax(frac >= 0.9), 0] - seg[np.argmax(frac >= 0.1), 0]
        assert 0.6 < rise_s < 1.6, (i, rise_s)
        steady = seg[-1000:, 2] - target  # last second of the step
        assert abs(steady.mean()) < 10e-6, (i, steady.mean())
        # No overshoot towards the tissue beyond the noise.
        assert (target - seg[:, 2]).max() < 20e-6


def test_tracking_with_tissue_motion_beats_open_loop():
    """A capsule 0.8 mm off the plan plus a 20 µm, 1 Hz pulsation."""
    def tissue(t):
        return 6e-3 + 0.8e-3 * math.sin(2 * math.pi * 0.05 * t) + 20e-6 * math.sin(2 * math.pi * t)

    def ff(t):  # the plan believes the tissue is at 6 mm: d3 = 5 mm gives 1 mm
        return 5e-3

    closed = _closed_loop(lambda t: 1e-3, tissue, 30.0, ff_fn=ff)
    opened = _closed_loop(lambda t: 1e-3, tissue, 30.0, ff_fn=ff, control=False)
    err_closed = np.abs(closed[5000:, 2] - 1e-3)
    err_open = np.abs(opened[5000:, 2] - 1e-3)
    assert err_open.mean() > 400e-6
    assert err_closed.mean() < 80e-6
    assert err_closed.mean() < err_open.mean() / 5


def test_rate_limit_and_saturation():
    cfg = DistanceControllerConfig(gains=PIGains(kp=10.0, ki_per_s=50.0), rate_limit_m_s=1e-3,
                                   correction_limit_m=2e-3)
    st = reset_to(PIState(), 10e-3)
    commands = []
    for _ in range(50):
        st, out = pi_step(st, cfg, distance_m=20e-3, d3_feedforward_m=10e-3)
        commands.append(out.d3_command_m)
    steps = np.diff([10e-3, *commands])
    assert np.all(steps <= 1e-3 * 0.1 + 1e-12)
    assert max(commands) == pytest.approx(12e-3)  # correction clamp
    assert st.saturated


def test_anti_windup_recovers_quickly():
    """After a long saturation the integral has not wound up: one period of
    reversed error pulls the command off the clamp."""
    cfg = DistanceControllerConfig(gains=PIGains(kp=0.5, ki_per_s=2.0), correction_limit_m=1e-3)
    st = reset_to(PIState(), 5e-3)
    for _ in range(200):  # 20 s far away: would wind up to 2*20*... without anti-windup
        st, _ = pi_step(st, cfg, distance_m=10e-3, d3_feedforward_m=5e-3)
    assert st.integral_m_s < 1e-3 / 2.0 * 1.01 + 1e-12
    for _ in range(3):
        st, out = pi_step(st, cfg, distance_m=0.2e-3, d3_feedforward_m=5e-3)
    assert out.correction_m < 1e-3 - 1e-5


def test_bounds_on_d3():
    cfg = DistanceControllerConfig.default()
    st = reset_to(PIState(), 0.0)
    st, out = pi_step(st, cfg, distance_m=0.0, d3_feedforward_m=0.0)
    assert out.d3_command_m == 0.0  # cannot retract past d3_min
    assert out.saturated


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_rejects_non_finite_input(bad):
    cfg = DistanceControllerConfig.default()
    with pytest.raises(ValueError, match="distance_m"):
        pi_step(PIState(), cfg, bad, 0.0)
    with pytest.raises(ValueError, match="d3_feedforward_m"):
        pi_step(PIState(), cfg, 1e-3, bad)


# ------------------------------------------------------------ feed-forward-error observer

def test_observer_takes_the_feedforward_error_less_the_deadband():
    from dataclasses import replace

    from capsule_actors.control.distance_control import ff_error_step

    cfg = replace(DistanceControllerConfig.default(), structure="observer", observer_gain=0.5,
                  deadband_sigmas=1.0)
    # 1.2 mm seen with the arm 50 um deeper than planned: the model is 250 um off
    c = ff_error_step(0.0, cfg, 1.2e-3, 5.05e-3, 5.0e-3, sigma_m=4e-6, setpoint_m=1e-3)
    assert c == pytest.approx(0.5 * (250e-6 - 4e-6))
    # within the deadband of the estimate's sigma nothing moves (no noise injected)
    assert ff_error_step(10e-6, cfg, 1.0e-3, 5.013e-3, 5.0e-3, sigma_m=4e-6) == 10e-6
    # clamped like the PI's correction
    big = ff_error_step(0.0, replace(cfg, observer_gain=1.0), 9e-3, 5e-3, 5e-3)
    assert big == cfg.correction_limit_m
    with pytest.raises(ValueError):
        ff_error_step(0.0, cfg, math.nan, 5e-3, 5e-3)
    with pytest.raises(ValueError):
        replace(cfg, observer_gain=0.0)
    with pytest.raises(ValueError):
        replace(cfg, structure="pid")


def _latency_loop(structure, latency_s, model_error_m=200e-6, duration_s=6.0, seed=3,
                  pulsation_m=0.0):
    """A feed-forward wrong by ``model_error_m``, tissue pulsing at 1 Hz, A-scans
    arriving ``latency_s`` after their block. Returns the true distance per ms."""
    from dataclasses import replace

    from capsule_actors.control.distance_control import ff_error_step

    rng = np.random.default_rng(seed)
    cfg = replace(DistanceControllerConfig.default(), structure=structure)
    inner = InnerLoop()
    ff = 5e-3
    tissue0 = ff + 1e-3 + model_error_m
    pi = reset_to(PIState(), ff)
    d3 = cmd = ff
    corr = 0.0
    lag_ms = round(latency_s * 1e3)
    scans, d3_hist, rows, est = [], [], [], None
    for k in range(round(duration_s / DT_S)):
        d3_hist.append(d3)
        tissue = tissue0 + pulsation_m * math.sin(2 * math.pi * k * DT_S)
        if k % 50 == 0:  # block seen now, delivered lag_ms later
            scans.append((k + lag_ms, tissue - d3 + rng.normal(0.0, 5.6e-6), k))
        while scans and scans[0][0] <= k:
            est = scans.pop(0)
            if structure == "observer":
                corr = ff_error_step(corr, cfg, est[1], d3_hist[est[2]], ff, 5.6e-6)
                cmd = ff + corr
        if structure == "pi" and k % 100 == 0 and est is not None:
            pi, o = pi_step(pi, cfg, est[1], ff)
            cmd = o.d3_command_m
        d3 = inner.step(d3, cmd, DT_S)
        rows.append(tissue - d3)
    return np.array(rows)


def test_observer_removes_a_model_error_whatever_the_ascan_latency():
    """The observer compares each distance with the d3 of its own A-scan, so a
    late A-scan (the --realtime case) only delays the correction: a 200 um model
    error is removed at 0, 100 and 200 ms of latency without an overshoot."""
    for lat in (0.0, 0.1, 0.2):
        d = _latency_loop("observer", lat)
        tail = np.abs(d[3000:] - 1e-3)
        assert tail.mean() < 10e-6, (lat, tail.mean())
        assert d.min() > 0.985e-3  # noise only, no overshoot toward the tissue


def test_observer_follows_a_pulsation_better_than_the_open_loop_when_prompt():
    """20 um at 1 Hz, A-scans without transport latency: the observer and the PI
    both beat the open loop (12.7 um mean), the observer by more. (With 100-200 ms
    of latency neither does: the correction comes a quarter period late.)"""
    obs = np.abs(_latency_loop("observer", 0.0, pulsation_m=20e-6)[3000:] - 1e-3).mean()
    pi = np.abs(_latency_loop("pi", 0.0, pulsation_m=20e-6)[3000:] - 1e-3).mean()
    assert obs < pi < 2 / math.pi * 20e-6
