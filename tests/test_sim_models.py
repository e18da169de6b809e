"""Negative space of the pure device models: bad arguments, history limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from capsule_actors.drivers.sim.iop_model import IOPModel
from capsule_actors.drivers.sim.tissue_motion import GRID_S, HISTORY_SAMPLES, TissueMotion


def test_iop_model_rejects_bad_arguments_and_time_reversal() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="target_pa"):
        IOPModel(-1.0, 2000.0, 2.0, 10.0, rng)
    with pytest.raises(ValueError, match="time_constant_s"):
        IOPModel(2000.0, 2000.0, 0.0, 10.0, rng)
    with pytest.raises(ValueError, match="noise_pa"):
        IOPModel(2000.0, 2000.0, 2.0, math.nan, rng)
    m = IOPModel(2000.0, 1000.0, 2.0, 0.0, rng)
    m.advance_to(1.0)
    with pytest.raises(ValueError, match="before the model time"):
        m.advance_to(0.5)
    with pytest.raises(ValueError, match="target_pa"):
        m.set_target(math.inf)
    # Piecewise advancing equals one exact step.
    a = IOPModel(2000.0, 1000.0, 2.0, 0.0, np.random.default_rng(0))
    b = IOPModel(2000.0, 1000.0, 2.0, 0.0, np.random.default_rng(0))
    for t in np.linspace(0.1, 3.0, 30):
        a.advance_to(float(t))
    b.advance_to(3.0)
    assert a.pressure_pa == pytest.approx(b.pressure_pa, rel=1e-12)
    assert b.pressure_pa == pytest.approx(2000.0 - 1000.0 * math.exp(-1.5), rel=1e-12)


def test_tissue_motion_rejects_bad_arguments_and_stale_queries() -> None:
    rng = np.random.default_rng(1)
    with pytest.raises(ValueError, match="direction"):
        TissueMotion(1e-5, 1.0, [0, 0, 0], 0.0, 1.0, rng)
    with pytest.raises(ValueError, match="amplitude_m"):
        TissueMotion(-1e-5, 1.0, [0, 0, 1], 0.0, 1.0, rng)
    with pytest.raises(ValueError, match="drift_time_constant_s"):
        TissueMotion(1e-5, 1.0, [0, 0, 1], 1e-5, 0.0, rng)
    m = TissueMotion(0.0, 1.0, [0, 0, 1], 1e-5, 1.0, rng)
    m.offset_m((HISTORY_SAMPLES + 10) * GRID_S)
    with pytest.raises(ValueError, match="older than the kept history"):
        m.offset_m(0.0)
    with pytest.raises(ValueError, match="t_s"):
        m.offset_m(-1.0)
    # The drift is stationary with the requested sigma.
    long = TissueMotion(0.0, 1.0, [0, 0, 1], 10e-6, 0.05, np.random.default_rng(2))
    x = np.array([long.offset_m(t) for t in np.arange(0.0, 40.0, 0.1)])
    assert np.std(x) == pytest.approx(10e-6, rel=0.15)
