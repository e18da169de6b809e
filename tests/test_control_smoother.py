"""Kalman distance smoother: noise reduction, known d3 input, pre-update gate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capsule_actors.sensing.smoother import SmootherConfig, SmootherState, smoother_step

PERIOD_NS = 50_000_000  # 20 Hz A-scans


CONFIG = SmootherConfig()


def _run(distances, d3=None, found=None, config=CONFIG):
    st = SmootherState.empty()
    outs = []
    for k, z in enumerate(distances):
        st, out = smoother_step(st, float(z), True if found is None else found[k],
                                k * PERIOD_NS, config, None if d3 is None else float(d3[k]))
        outs.append(out)
    return st, outs


def test_reduces_measurement_noise_on_a_still_target():
    rng = np.random.default_rng(1)
    z = 1e-3 + rng.normal(0, 5.6e-6, 400)
    _, outs = _run(z)
    est = np.array([o.distance_m for o in outs[50:]])
    raw_err = np.std(z[50:] - 1e-3)
    est_err = np.sqrt(np.mean((est - 1e-3) ** 2))
    assert est_err < 0.85 * raw_err  # measured 0.74 for seed 1
    assert not any(o.gated for o in outs)


def test_known_insertion_is_not_mistaken_for_a_jump():
    """d3 inserts 100 µm in one A-scan period: the distance drops 100 µm, no gating."""
    n = 40
    d3 = np.where(np.arange(n) < 20, 5e-3, 5.1e-3)
    z = 6e-3 - d3
    _, outs = _run(z, d3=d3)
    assert not any(o.gated for o in outs)
    assert outs[-1].distance_m == pytest.approx(0.9e-3, abs=2e-6)
    # Without the input the same step is gated (it is 18 sigma of the prediction).
    _, blind = _run(z)
    assert blind[20].gated


def test_second_tissue_in_window_is_rejected_then_reacquired_if_persistent():
    rng = np.random.default_rng(2)
    z = 1e-3 + rng.normal(0, 5.6e-6, 100)
    z[30:33] = 0.6e-3  # a floating lens fragment for three A-scans
    _, outs = _run(z)
    assert all(o.gated for o in outs[30:33])
    assert all(abs(o.distance_m - 1e-3) < 20e-6 for o in outs[30:34])
    # A change that persists is eventually accepted (the gate widens while coasting).
    z2 = np.concatenate([np.full(30, 1e-3), np.full(60, 0.6e-3)])
    _, outs2 = _run(z2)
    first_accept = next(i for i in range(30, 90) if not outs2[i].gated)
    assert 30 < first_accept < 60  # 0.05 .. 1.5 s of coasting
    assert outs2[-1].distance_m == pytest.approx(0.6e-3, abs=20e-6)


def test_garbage_and_not_found_predict_only():
    z = np.full(20, 1e-3)
    z[10] = math.nan
    found = [True] * 20
    found[12] = False
    st, outs = _run(z, found=found)
    assert outs[10].gated
    assert outs[12].gated
    assert st.rejected == 2
    assert st.accepted == 18
    assert outs[-1].distance_m == pytest.approx(1e-3, abs=1e-7)


def test_tracks_slow_tissue_motion_with_small_lag():
    t = np.arange(400) * 0.05
    truth = 1e-3 + 20e-6 * np.sin(2 * np.pi * 1.0 * t)  # 20 µm, 1 Hz pulsation
    rng = np.random.default_rng(3)
    _, outs = _run(truth + rng.normal(0, 5.6e-6, t.size))
    est = np.array([o.distance_m for o in outs])
    assert np.sqrt(np.mean((est[40:] - truth[40:]) ** 2)) < 8e-6
    assert not any(o.gated for o in outs[5:])


def test_gap_reinitialises():
    st = SmootherState.empty()
    st, _ = smoother_step(st, 1e-3, True, 0, SmootherConfig())
    st, out = smoother_step(st, 3e-3, True, 2_000_000_000, SmootherConfig())
    assert not out.gated
    assert out.distance_m == 3e-3


def test_input_not_mutated_and_time_must_advance():
    st0 = SmootherState.empty()
    st1, _ = smoother_step(st0, 1e-3, True, 0, SmootherConfig())
    x_before = st1.x.copy()
    smoother_step(st1, 1.1e-3, True, PERIOD_NS, SmootherConfig())
    assert np.array_equal(st1.x, x_before)
    with pytest.raises(ValueError, match="backwards"):
        smoother_step(st1, 1e-3, True, -PERIOD_NS, SmootherConfig())


def test_config_validation():
    with pytest.raises(ValueError, match="gate_sigma"):
        SmootherConfig(gate_sigma=0.0)
    with pytest.raises(ValueError, match="measurement_sigma_m"):
        SmootherConfig(measurement_sigma_m=math.nan)
