"""Controller and smoother actors on the wall clock's timing: A-scans that arrive
late relative to the joint states (deterministic, no clocks: stamps are given)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from capsule_actors.actors.controller import Controller
from capsule_actors.actors.smoother import Smoother

from capsule_actors.messages import Distance, DistanceEstimate, JointState
from capsule_actors.procedure.machine import MotionRequest, f8_bytes
from capsule_actors.runtime.records import Tick

MS = 1_000_000
Q0 = np.array([-0.8, 0.1, 5e-3, 0.0])


def _js(t, d3):
    return JointState(stamp_ns=t, theta1_rad=Q0[0], theta2_rad=Q0[1], d3_m=d3,
                      theta4_rad=Q0[3])


def _follow(structure, latency_ms, tissue_m=6.2e-3, seconds=4.0):
    """Feed-forward d3 = 5 mm planned for a tissue at 6.0 mm (it is at 6.2 mm): the
    arm reaches each set-point at once; A-scan blocks of 50 ms, stamped at their
    end, see the distance at their middle and reach the controller ``latency_ms``
    later. Returns (t_ms, true distance) per tick."""
    c = Controller()
    c.pi_config = replace(c.pi_config, structure=structure)
    c.handle(_js(0, Q0[2]), 0)
    traj = np.array([[0.0, *Q0], [seconds + 1, *Q0]])
    c.handle(MotionRequest(stamp_ns=0, request_id=1, mode="follow", distance_control=True,
                           setpoint_m=1e-3, trajectory=f8_bytes(traj)), 0)
    d3_at = {0: Q0[2]}
    d3 = Q0[2]
    rows = []
    for k in range(1, round(seconds * 100)):
        t_ms = 10 * k
        # blocks ending at t_ms - latency were seen 25 ms before their end
        end = t_ms - latency_ms
        if end > 0 and end % 50 == 0 and end - 25 - 5 in d3_at:
            seen = 0.5 * (d3_at[end - 30] + d3_at[end - 20])  # the block's middle
            c.handle(DistanceEstimate(stamp_ns=end * MS, distance_m=tissue_m - seen,
                                      velocity_m_s=0.0, sigma_m=3e-6), t_ms * MS)
        for topic, m in c.handle(Tick(stamp_ns=t_ms * MS, seq=k, period_ns=10 * MS), t_ms * MS):
            if topic == "motion_command":
                d3 = m.d3_m
        d3_at[t_ms] = d3
        c.handle(_js(t_ms * MS, d3), t_ms * MS)
        rows.append((t_ms, tissue_m - d3))
    return np.array(rows)


def test_controller_observer_removes_the_model_error_despite_late_ascans():
    for latency in (0, 60, 150):
        rows = _follow("observer", latency)
        assert abs(rows[-1, 1] - 1e-3) < 5e-6, latency  # 200 um model error removed
        assert rows[:, 1].min() > 1e-3 - 5e-6, latency  # and never overshot toward the tissue


def test_smoother_takes_d3_at_the_ascans_time_not_at_its_arrival():
    """A 100 um insertion that happens while an A-scan is on its way is not in
    that A-scan: taken at arrival it looked like a 100 um jump and was gated."""
    sm = Smoother()
    tissue = 6e-3
    d3_hist = {}
    gated = []
    for k in range(0, 200):
        t_ms = 10 * k
        d3 = 5e-3 + (1e-4 if t_ms >= 1000 else 0.0)
        d3_hist[t_ms] = d3
        sm.handle(_js(t_ms * MS, d3), t_ms * MS)
        end = t_ms - 60  # the block stamped 60 ms ago arrives now
        if end > 0 and end % 50 == 0:
            seen = d3_hist[end]
            for _, e in sm.handle(Distance(stamp_ns=end * MS, seq=end // 50,
                                           distance_m=tissue - seen, found=True,
                                           window_m=1e-4), t_ms * MS):
                gated.append(e.innovation_gated)
    assert len(gated) > 30 and not any(gated)
