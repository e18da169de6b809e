"""Timed joint set-points: the feed-forward the distance controller corrects.

The planner hands the controller a :class:`JointTrajectory`: joint positions
and velocities sampled at a fixed rate (default 100 Hz, ten times the
paper's 10 Hz outer distance loop so the set-point never steps by more than
a tenth of a loop period's motion). The controller follows ``q`` and adds its
PI correction on ``d3`` (paper Sec. VI-C, Fig. 12).

Two ways to time a motion:

* :func:`time_path` -- a dense geometric path (the cleaning sweep) timed by
  the per-joint velocity limits, an optional tool speed limit along the
  capsule surface, and a tangential acceleration limit that brings the tool
  from rest and back to rest (forward/backward pass on the path speed).
* :func:`point_to_point` -- waypoint to waypoint (the scanning tour): every
  move is a minimum-jerk (quintic) blend of all four joints, as long as the
  slowest joint needs under its velocity and acceleration limits, with a
  dwell at each waypoint for the A-scans.

``JointLimits`` carries no acceleration limits; :data:`DEFAULT_ACCEL` is an
assumption stated here: 120 deg/s^2 for the rotations, 20 mm/s^2 for the
insertion and 360 deg/s^2 for the roll, well inside an inner loop with an
18 Hz bandwidth (a 2 mm/s insertion change in 0.1 s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from capsule_actors.kinematics import JointLimits

DEFAULT_RATE_HZ = 100.0  # 10x the 10 Hz outer distance loop (paper Sec. VI-C)
DEFAULT_ACCEL = np.array([np.deg2rad(120.0), np.deg2rad(120.0), 0.02, np.deg2rad(360.0)])
MAX_SETPOINTS = 2_000_000  # 5.5 h at 100 Hz: far beyond any procedure; bounds memory (64 MB)
_QUINTIC_PEAK_VEL = 1.875  # max of d/dtau (10 tau^3 - 15 tau^4 + 6 tau^5)
_QUINTIC_PEAK_ACC = 5.7735  # max of d2/dtau2 of the same (10 / sqrt(3))


@dataclass(frozen=True)
class JointTrajectory:
    """Joint set-points at a fixed rate: row ``k`` is for ``t = k / rate_hz``.

    Attributes
    ----------
    rate_hz : float
    q : (n, 4) float
        ``(theta1_rad, theta2_rad, d3_m, theta4_rad)``.
    qdot : (n, 4) float
        Feed-forward velocities (rad/s, m/s).
    """

    rate_hz: float
    q: NDArray[np.float64]
    qdot: NDArray[np.float64]

    def __post_init__(self) -> None:
        q = np.asarray(self.q, dtype=np.float64)
        qd = np.asarray(self.qdot, dtype=np.float64)
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz: expected > 0, got {self.rate_hz}")
        if q.ndim != 2 or q.shape[1] != 4 or q.shape[0] < 1:
            raise ValueError(f"q: expected (n >= 1, 4), got {q.shape}")
        if qd.shape != q.shape:
            raise ValueError(f"qdot: expected {q.shape}, got {qd.shape}")
        if q.shape[0] > MAX_SETPOINTS:
            raise ValueError(f"q: {q.shape[0]} set-points exceed {MAX_SETPOINTS}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            raise ValueError("q, qdot: expected finite values")
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "qdot", qd)

    @property
    def duration_s(self) -> float:
        return (self.q.shape[0] - 1) / self.rate_hz

    @property
    def times_s(self) -> NDArray[np.float64]:
        return np.arange(self.q.shape[0]) / self.rate_hz

    def to_bytes(self) -> tuple[bytes, bytes]:
        """``(q, qdot)`` as little-endian float64 bytes, row-major (n, 4)."""
        return (np.ascontiguousarray(self.q, "<f8").tobytes(),
                np.ascontiguousarray(self.qdot, "<f8").tobytes())

    @classmethod
    def from_bytes(cls, rate_hz: float, q: bytes, qdot: bytes) -> JointTrajectory:
        qa = np.frombuffer(q, dtype="<f8")
        qd = np.frombuffer(qdot, dtype="<f8")
        if qa.size % 4 or qd.size != qa.size:
            raise ValueError("q, qdot: expected matching multiples of 4 float64")
        return cls(rate_hz, qa.reshape(-1, 4).copy(), qd.reshape(-1, 4).copy())

    def within_velocity_limits(self, limits: JointLimits, tolerance: float = 1e-6) -> bool:
        return bool(np.all(np.abs(self.qdot) <= limits.velocity * (1 + tolerance)))

    def within_position_limits(self, limits: JointLimits) -> bool:
        return bool(np.all(limits.contains(self.q)))


def _check_path(q_path: ArrayLike) -> NDArray[np.float64]:
    q = np.asarray(q_path, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4 or q.shape[0] < 2:
        raise ValueError(f"q_path: expected (m >= 2, 4), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("q_path: contains non-finite values")
    return q


def _check_rate(rate_hz: float) -> None:
    if not (np.isfinite(rate_hz) and 1.0 <= rate_hz <= 10_000.0):
        raise ValueError(f"rate_hz: expected 1..10000 Hz, got {rate_hz}")


def time_path(
    q_path: ArrayLike,
    limits: JointLimits,
    rate_hz: float = DEFAULT_RATE_HZ,
    surface_points_m: ArrayLike | None = None,
    surface_speed_m_s: float | ArrayLike | None = None,
    surface_accel_m_s2: float = 0.02,
    accel: ArrayLike | None = None,
) -> JointTrajectory:
    """Time a dense joint path and sample it at ``rate_hz``.

    Parameters
    ----------
    q_path : (m, 4) float
        Geometric path, consecutive samples close together (the timing is
        exact for the polyline through them).
    limits : JointLimits
        Joint speed limits (``limits.velocity``) bound every segment.
    rate_hz : float
        Output rate.
    surface_points_m : (m, 3) float, optional
        Where the tool works on the capsule at each sample; with
        ``surface_speed_m_s`` it bounds the tool's speed over the tissue.
    surface_speed_m_s : float or (m - 1,) float, optional
        Largest speed of the footprint over the capsule (m/s), for the whole
        path or per segment.
    surface_accel_m_s2 : float
        Tangential acceleration (m/s^2) of the footprint for starting and
        stopping; applied to the path speed in the same units.
    accel : (4,) float, optional
        Per-joint acceleration limits (rad/s^2, m/s^2). Bounds the path speed
        at every vertex where the joint direction turns (a joint reversing
        at ``v`` over a vertex of length ``ds`` accelerates by about
        ``|du| v^2 / ds``, ``u = dq/ds``) and the tangential acceleration
        along each segment (``|u| a_t``). None: only the limits above.

    Returns
    -------
    JointTrajectory
        Starting and ending at rest.
    """
    q = _check_path(q_path)
    _check_rate(rate_hz)
    dq = np.abs(np.diff(q, axis=0))
    dt_min = np.max(dq / limits.velocity, axis=1)
    if surface_points_m is not None or surface_speed_m_s is not None:
        p = np.asarray(surface_points_m, dtype=np.float64)
        if p.shape != (q.shape[0], 3) or not np.all(np.isfinite(p)):
            raise ValueError(f"surface_points_m: expected finite ({q.shape[0]}, 3)")
        v_s = None if surface_speed_m_s is None else np.asarray(surface_speed_m_s,
                                                                 dtype=np.float64)
        if v_s is None or v_s.shape not in ((), (q.shape[0] - 1,)) \
                or not np.all(np.isfinite(v_s) & (v_s > 0)):
            raise ValueError(f"surface_speed_m_s: expected > 0 (scalar or one per segment), "
                             f"got {surface_speed_m_s}")
        ds = np.linalg.norm(np.diff(p, axis=0), axis=1)
        dt_min = np.maximum(dt_min, ds / v_s)
    else:
        ds = np.linalg.norm(np.diff(q[:, :3] * [1e-2, 1e-2, 1.0], axis=0), axis=1)
    if not (np.isfinite(surface_accel_m_s2) and surface_accel_m_s2 > 0):
        raise ValueError(f"surface_accel_m_s2: expected > 0, got {surface_accel_m_s2}")
    v_vertex = np.full(len(ds) + 1, np.inf)
    accel_seg = np.full(len(ds), float(surface_accel_m_s2))
    if accel is not None:
        a = np.asarray(accel, dtype=np.float64)
        if a.shape != (4,) or not np.all(np.isfinite(a) & (a > 0)):
            raise ValueError(f"accel: expected four positive limits, got {a}")
        v_vertex, accel_seg = _joint_accel_caps(np.diff(q, axis=0), ds, a, accel_seg)
    dt = _accel_limited_dt(ds, dt_min, accel_seg, v_vertex)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return _resample(t, q, rate_hz)


def _joint_accel_caps(dq: NDArray[np.float64], ds: NDArray[np.float64], a: NDArray[np.float64],
                      accel_seg: NDArray[np.float64]
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Vertex speed caps and per-segment tangential accelerations from joint accelerations."""
    safe_ds = np.where(ds > 0, ds, 1.0)
    u = np.where(ds[:, None] > 0, dq / safe_ds[:, None], 0.0)  # dq/ds per segment
    du = np.abs(np.diff(u, axis=0))  # (m - 1, 4) at the inner vertices
    lever = 0.5 * (ds[:-1] + ds[1:])
    with np.errstate(divide="ignore"):
        caps = np.sqrt(np.min(np.where(du > 0, a * lever[:, None] / np.where(du > 0, du, 1.0),
                                       np.inf), axis=1))
        tangential = np.min(np.where(np.abs(u) > 0, a / np.where(np.abs(u) > 0, np.abs(u), 1.0),
                                     np.inf), axis=1)
    v_vertex = np.concatenate([[np.inf], caps, [np.inf]])
    return v_vertex, np.minimum(accel_seg, tangential)


def _accel_limited_dt(
    ds: NDArray[np.float64], dt_min: NDArray[np.float64], accel: NDArray[np.float64],
    v_vertex: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Segment durations: speed ``ds/dt`` capped by ``ds/dt_min``, by the vertex caps
    ``v_vertex`` and by ramps at ``accel`` per segment (from rest, to rest)."""
    vmax = np.where(dt_min > 0, ds / np.where(dt_min > 0, dt_min, 1.0), np.inf)
    m = len(ds)
    v = np.empty(m + 1)  # speed at each vertex
    v[0] = 0.0
    for k in range(m):  # forward: v_{k+1}^2 <= v_k^2 + 2 a ds_k
        v[k + 1] = min(np.sqrt(v[k] ** 2 + 2 * accel[k] * ds[k]), vmax[k], v_vertex[k + 1])
    v[m] = 0.0
    for k in range(m - 1, -1, -1):  # backward
        v[k] = min(v[k], np.sqrt(v[k + 1] ** 2 + 2 * accel[k] * ds[k]), vmax[k])
    v_seg = 0.5 * (v[:-1] + v[1:])
    dt = np.where(v_seg > 0, ds / np.where(v_seg > 0, v_seg, 1.0), 0.0)
    # a segment with no surface motion still needs its joint time
    return np.maximum(dt, dt_min)


def _resample(t: NDArray[np.float64], q: NDArray[np.float64], rate_hz: float) -> JointTrajectory:
    n = int(np.floor(t[-1] * rate_hz + 1e-9)) + 1
    if n + 1 > MAX_SETPOINTS:
        raise ValueError(f"trajectory: {t[-1]:.1f} s at {rate_hz:g} Hz exceeds "
                         f"{MAX_SETPOINTS} set-points")
    ts = np.arange(n) / rate_hz
    if ts[-1] < t[-1]:
        ts = np.append(ts, ts[-1] + 1.0 / rate_hz)  # one more sample holds the end pose
    qs = np.column_stack([np.interp(ts, t, q[:, j]) for j in range(4)])
    # Segment velocity of the polyline at each sample time (exact feed-forward
    # of the interpolated path; zero at rest).
    seg = np.clip(np.searchsorted(t, ts, side="right") - 1, 0, len(t) - 2)
    dtseg = np.diff(t)
    vel = np.where(dtseg[:, None] > 0, np.diff(q, axis=0) / np.where(dtseg > 0, dtseg, 1.0
                                                                  )[:, None], 0.0)
    qd = vel[seg]
    qd[-1] = 0.0
    return JointTrajectory(rate_hz, qs, qd)


def point_to_point(
    q_start: ArrayLike,
    q_targets: ArrayLike,
    limits: JointLimits,
    rate_hz: float = DEFAULT_RATE_HZ,
    dwell_s: float = 0.0,
    accel: ArrayLike = DEFAULT_ACCEL,
) -> tuple[JointTrajectory, NDArray[np.float64]]:
    """Visit ``q_targets`` in order from ``q_start`` with minimum-jerk moves.

    Parameters
    ----------
    q_start : (4,) float
    q_targets : (n, 4) float
    limits : JointLimits
    rate_hz : float
    dwell_s : float
        Time held at each target (A-scan acquisition), >= 0.
    accel : (4,) float
        Per-joint acceleration limits (rad/s^2, m/s^2).

    Returns
    -------
    trajectory : JointTrajectory
    arrival_s : (n,) float
        When each target is reached (its dwell starts).
    """
    q0 = np.asarray(q_start, dtype=np.float64)
    qt = np.asarray(q_targets, dtype=np.float64)
    a = np.asarray(accel, dtype=np.float64)
    _check_rate(rate_hz)
    if q0.shape != (4,) or not np.all(np.isfinite(q0)):
        raise ValueError(f"q_start: expected finite (4,), got {q0.shape}")
    if qt.ndim != 2 or qt.shape[1] != 4 or qt.shape[0] < 1 or not np.all(np.isfinite(qt)):
        raise ValueError(f"q_targets: expected finite (n >= 1, 4), got {qt.shape}")
    if a.shape != (4,) or not np.all(a > 0):
        raise ValueError(f"accel: expected four positive limits, got {a}")
    if not (np.isfinite(dwell_s) and dwell_s >= 0):
        raise ValueError(f"dwell_s: expected >= 0, got {dwell_s}")
    nodes = np.vstack([q0, qt])
    dist = np.abs(np.diff(nodes, axis=0))
    move_s = np.max(np.maximum(_QUINTIC_PEAK_VEL * dist / limits.velocity,
                               np.sqrt(_QUINTIC_PEAK_ACC * dist / a)), axis=1)
    dt = 1.0 / rate_hz
    move_s = np.ceil(move_s / dt - 1e-9) * dt  # whole samples per move
    dwell = np.ceil(dwell_s / dt - 1e-9) * dt
    starts = np.concatenate([[0.0], np.cumsum(move_s + dwell)[:-1]])
    arrival = starts + move_s
    total = float(arrival[-1] + dwell)
    n = round(total * rate_hz) + 1
    if n > MAX_SETPOINTS:
        raise ValueError(f"trajectory: {total:.1f} s at {rate_hz:g} Hz exceeds "
                         f"{MAX_SETPOINTS} set-points")
    ts = np.arange(n) * dt
    k = np.clip(np.searchsorted(starts, ts + 1e-12, side="right") - 1, 0, len(starts) - 1)
    dur = move_s[k]
    tau = np.clip((ts - starts[k]) / np.where(dur > 0, dur, 1.0), 0.0, 1.0)
    tau = np.where(dur > 0, tau, 1.0)
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    sd = 30 * tau**2 * (1 - tau) ** 2 / np.where(dur > 0, dur, 1.0)
    sd = np.where((dur > 0) & (tau < 1.0), sd, 0.0)
    delta = nodes[k + 1] - nodes[k]
    q = nodes[k] + s[:, None] * delta
    qd = sd[:, None] * delta
    return JointTrajectory(rate_hz, q, qd), arrival
