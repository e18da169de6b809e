"""Smoother actor: Kalman filter on the tracker distance, gated before update.

Inputs
    ``distance`` (Distance) from the tracker; ``joint_state`` (JointState),
    latest-value, for the d3 input (insertion shortens the distance 1:1);
    ``sensor_config`` (SensorConfig): a new calibration or a re-centred
    tracker window resets the filter.
Outputs
    ``distance_estimate`` (DistanceEstimate): one per Distance once the filter
    is initialised; ``innovation_gated`` True when that measurement was rejected
    (second tissue, garbage) and the value is a prediction.
State
    :class:`capsule_actors.sensing.smoother.SmootherState`, the latest d3.
Timing budget
    One 2-state predict/update (~50 µs with filterpy) per A-scan at 20 Hz.
Failure
    Before the first usable measurement nothing is published (the supervisor's
    stale deadline applies). A handler exception restarts the actor (the
    filter re-initialises from the next measurement).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable

from capsule_actors.messages import Distance, DistanceEstimate, JointState, Message
from capsule_actors.procedure.machine import SensorConfig
from capsule_actors.sensing.smoother import SmootherConfig, SmootherState, smoother_step

# Lever from the RCM to the tissue the beam meets (tip at up to 25 mm of d3 in
# a 10-20 mm eye): a rotation by dtheta sweeps the spot by ~lever * dtheta, and
# on a surface tilted up to 45 deg the distance changes by as much.
SWEEP_LEVER_M = 15e-3
# The d3 input is taken at the A-scan's stamp, not at its arrival: on the wall clock
# an A-scan arrives 15-80 ms after its stamp (synthesis in a thread, the tracker), and
# a d3 change in between is not in it. On the virtual clock the two are the same.
HISTORY_LEN = 64  # 0.64 s of 100 Hz joint states


class Smoother:
    accepts = (Distance, JointState, SensorConfig)

    def __init__(self, measurement_sigma_m: float | None = None,
                 accel_sigma_m_s2: float | None = None, gate_sigma: float | None = None) -> None:
        kw = {k: v for k, v in (("measurement_sigma_m", measurement_sigma_m),
                                ("accel_sigma_m_s2", accel_sigma_m_s2),
                                ("gate_sigma", gate_sigma)) if v is not None}
        self.config = SmootherConfig(**kw)
        self.state = SmootherState.empty()
        self.d3_m: float | None = None
        self.angles: tuple[float, float] | None = None  # (theta1, theta2) now
        self.angles_at_last: tuple[float, float] | None = None
        self.history: deque[tuple[int, float, float, float]] = deque(maxlen=HISTORY_LEN)

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        if isinstance(msg, JointState):
            self.d3_m = msg.d3_m
            self.angles = (msg.theta1_rad, msg.theta2_rad)
            self.history.append((msg.stamp_ns, msg.d3_m, msg.theta1_rad, msg.theta2_rad))
            return ()
        if isinstance(msg, SensorConfig):
            # A new calibration changes the distance's scale and a re-centred
            # tracker follows a new echo: the old estimate must not gate it.
            self.state = SmootherState.empty()
            return ()
        assert isinstance(msg, Distance)
        if self.state.initialised and msg.stamp_ns < self.state.stamp_ns:
            return ()  # an out-of-order A-scan is older than what we know
        d3_m, angles = self._joints_at(msg.stamp_ns)
        sweep_m = 0.0
        if angles is not None and self.angles_at_last is not None:
            dtheta = max(abs(a - b) for a, b in zip(angles, self.angles_at_last, strict=True))
            sweep_m = SWEEP_LEVER_M * dtheta
        self.angles_at_last = angles
        self.state, out = smoother_step(self.state, msg.distance_m, msg.found, msg.stamp_ns,
                                        self.config, d3_m, sweep_m)
        if not self.state.initialised:
            return ()
        return [("distance_estimate", DistanceEstimate(
            stamp_ns=msg.stamp_ns, distance_m=out.distance_m, velocity_m_s=out.velocity_m_s,
            sigma_m=out.sigma_m, innovation_gated=out.gated))]

    def _joints_at(self, t_ns: int) -> tuple[float | None, tuple[float, float] | None]:
        """d3 and (theta1, theta2) at ``t_ns``, interpolated in the joint-state history
        (the latest when ``t_ns`` is after it or there is none, the oldest when before)."""
        h = self.history
        if not h or t_ns >= h[-1][0]:
            return self.d3_m, self.angles
        prev = h[0]
        if t_ns <= prev[0]:
            return prev[1], (prev[2], prev[3])
        for item in h:
            if item[0] >= t_ns:
                f = (t_ns - prev[0]) / (item[0] - prev[0])
                vals = [p + f * (c - p) for p, c in zip(prev[1:], item[1:], strict=True)]
                return vals[0], (vals[1], vals[2])
            prev = item
        return self.d3_m, self.angles
