"""Planner actor: scanning tours and cleaning sweeps as timed joint set-points.

Inputs
    ``plan_request`` (:class:`PlanRequest`): the capsule model, the pupil,
    the registration, the stage position, the current pose and what to plan
    (``kind`` "scan" or "clean").
Outputs
    ``planned_trajectory`` (:class:`PlannedTrajectory`): the set-points
    ``q``/``qdot`` at ``rate_hz`` as little-endian float64 bytes (rows of 4),
    and for a scan the waypoints in visiting order (rows of 4).
Kinds
    ``scan``: waypoints at ``alpha_rad`` (:mod:`capsule_actors.planning.waypoints`),
    ordered as an open TSP path from ``start_q`` (:mod:`capsule_actors.planning.tour`),
    timed waypoint to waypoint with ``dwell_s`` at each
    (:func:`capsule_actors.planning.trajectory.point_to_point`).
    ``clean``: the sinusoidal sweep over the mapped region
    (:func:`capsule_actors.planning.cleaning.plan_cleaning`) with its coverage.
State
    Only its configuration: every request is planned from scratch.
Determinism
    The tour uses the reproducible solver by default (``solver="local"``:
    serpentine + 2-opt/Or-opt, or Held-Karp up to 12 waypoints), so the same
    request gives the same bytes, as replay requires. ``solver="fast_tsp"``
    finds shorter tours (0.2-4.4 % shorter, measured, see docs/planning.md) but
    works to a wall-clock budget with its own seeds: it is not reproducible
    and breaks replay verification.
Timing budget
    A scan plan: 0.1 s at 3 deg, 0.8 s at 2 deg (local solver); a cleaning plan: ~2-4 s
    of CPU (fine region traces with and without the tooltip clearance, two
    sweep orientations, coverage). The virtual clock does not advance
    meanwhile. The cleaning answer's ``duration_s`` is the sweep's planned
    duration (the procedure's step deadline must exceed it).
Failure
    A request that cannot be planned (no reachable waypoint, degenerate
    model, bad numbers) is answered with ``ok=False`` and a one-line
    ``reason``; nothing is raised.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, ClassVar

import numpy as np

from capsule_actors.messages import Message

IN = "plan_request"
OUT = "planned_trajectory"
KINDS = ("scan", "clean")
SOLVERS = ("local", "fast_tsp")
MAX_SETPOINT_BYTES = 64 * 1024 * 1024  # 2 M set-points x 4 x 8 B: the trajectory module's cap


class PlanRequest(Message, frozen=True):
    """What to plan and on which model (OCT frame for the eye, SI).

    ``capsule_rotation`` and ``oct_from_base`` are row-major 3x3 / 4x4.
    """

    schema_id: ClassVar[str] = "capsule_actors.actors.planner.PlanRequest"

    request_id: int
    kind: str
    alpha_rad: float
    start_q: tuple[float, float, float, float]
    capsule_center_m: tuple[float, float, float]
    capsule_radii_m: tuple[float, float, float]
    capsule_rotation: tuple[float, ...]
    pupil_center_m: tuple[float, float, float]
    pupil_axis: tuple[float, float, float]
    pupil_radius_m: float
    iris_thickness_m: float
    oct_from_base: tuple[float, ...]
    stage_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    standoff_m: float = 1e-3
    working_width_m: float = 0.64e-3


class PlannedTrajectory(Message, frozen=True):
    """The plan: set-points (float64 LE rows of 4) and what they achieve."""

    schema_id: ClassVar[str] = "capsule_actors.actors.planner.PlannedTrajectory"

    request_id: int
    kind: str
    ok: bool
    reason: str = ""
    rate_hz: float = 0.0
    n_setpoints: int = 0
    q: bytes = b""
    qdot: bytes = b""
    duration_s: float = 0.0
    waypoints: int = 0
    unreachable: int = 0
    waypoint_q: bytes = b""
    tour_cost: float = 0.0
    tour_method: str = ""
    coverage: float = 0.0


def f8_rows(data: bytes, columns: int = 4) -> np.ndarray:
    """Decode rows of ``columns`` little-endian float64 (copy)."""
    a = np.frombuffer(data, dtype="<f8")
    if a.size % columns:
        raise ValueError(f"data: {a.size} float64 is not a multiple of {columns}")
    return a.reshape(-1, columns).copy()


class Planner:
    """The planner actor (factory: the class; config: ``solver``, ``time_limit_s``,
    ``rate_hz``, ``dwell_s``, ``link_parameters`` (18 floats, default nominal))."""

    accepts = (PlanRequest,)

    def __init__(self, solver: str = "local", time_limit_s: float = 0.3,
                 rate_hz: float = 100.0, dwell_s: float = 0.15,
                 link_parameters: list[float] | None = None) -> None:
        from capsule_actors.kinematics import JointLimits, KinematicParams

        if solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
        self.solver = solver
        self.time_limit_s = float(time_limit_s)
        self.rate_hz = float(rate_hz)
        self.dwell_s = float(dwell_s)
        nominal = KinematicParams.nominal()
        self.params = nominal if link_parameters is None else nominal.with_vector(
            np.asarray(link_parameters, dtype=np.float64))
        self.limits = JointLimits()

    def handle(self, msg: Message, now_ns: int) -> Iterable[tuple[str, Message]]:
        assert isinstance(msg, PlanRequest)
        try:
            if msg.kind not in KINDS:
                raise ValueError(f"kind: expected one of {KINDS}, got {msg.kind!r}")
            fields = self._plan(msg)
            out = PlannedTrajectory(stamp_ns=now_ns, request_id=msg.request_id, kind=msg.kind,
                                    ok=True, **fields)
        except ValueError as exc:
            out = PlannedTrajectory(stamp_ns=now_ns, request_id=msg.request_id, kind=msg.kind,
                                    ok=False, reason=str(exc).splitlines()[0])
        return [(OUT, out)]

    def _scene(self, msg: PlanRequest) -> tuple[Any, ...]:
        from capsule_actors.geometry import Ellipsoid
        from capsule_actors.planning.waypoints import PupilAperture, WaypointConfig

        rot = np.asarray(msg.capsule_rotation, dtype=np.float64)
        tf = np.asarray(msg.oct_from_base, dtype=np.float64)
        if rot.size != 9 or tf.size != 16:
            raise ValueError("capsule_rotation / oct_from_base: expected 9 / 16 values")
        capsule = Ellipsoid(np.asarray(msg.capsule_center_m), np.asarray(msg.capsule_radii_m),
                            rot.reshape(3, 3))
        pupil = PupilAperture(np.asarray(msg.pupil_center_m), np.asarray(msg.pupil_axis),
                              msg.pupil_radius_m, msg.iris_thickness_m)
        cfg = WaypointConfig(alpha_rad=msg.alpha_rad, standoff_m=msg.standoff_m)
        return capsule, pupil, tf.reshape(4, 4), cfg

    def _plan(self, msg: PlanRequest) -> dict[str, Any]:
        capsule, pupil, o_from_b, cfg = self._scene(msg)
        stage = np.asarray(msg.stage_m, dtype=np.float64)
        start = np.asarray(msg.start_q, dtype=np.float64)
        if msg.kind == "clean":
            return self._clean(msg, capsule, pupil, o_from_b, cfg, stage)
        return self._scan(capsule, pupil, o_from_b, cfg, stage, start)

    def _scan(self, capsule: Any, pupil: Any, o_from_b: Any, cfg: Any, stage: Any,
              start: Any) -> dict[str, Any]:
        from capsule_actors.planning import tour as tour_mod
        from capsule_actors.planning.trajectory import point_to_point
        from capsule_actors.planning.waypoints import generate_waypoints

        wp = generate_waypoints(capsule, pupil, o_from_b, self.params, self.limits, cfg, stage)
        if wp.count == 0:
            raise ValueError("no reachable waypoint on the capsule model")
        costs = tour_mod.joint_costs(start, wp.q)
        if wp.count <= tour_mod.EXACT_MAX_NODES:
            tour = tour_mod.solve_exact(costs)
        elif self.solver == "fast_tsp":
            tour = tour_mod.solve_fast_tsp(costs, self.time_limit_s)
        else:
            tour = tour_mod.solve_local(costs, wp.q)
        q = wp.q[tour.order]
        traj, _ = point_to_point(start, q, self.limits, self.rate_hz, self.dwell_s)
        qb, qdb = traj.to_bytes()
        return {"rate_hz": traj.rate_hz, "n_setpoints": int(traj.q.shape[0]), "q": qb,
                "qdot": qdb, "duration_s": traj.duration_s, "waypoints": wp.count,
                "unreachable": len(wp.unreachable()),
                "waypoint_q": np.ascontiguousarray(q, "<f8").tobytes(),
                "tour_cost": tour.cost, "tour_method": tour.method}

    def _clean(self, msg: PlanRequest, capsule: Any, pupil: Any, o_from_b: Any, cfg: Any,
               stage: Any) -> dict[str, Any]:
        from capsule_actors.planning.cleaning import CleaningConfig, plan_cleaning

        ccfg = CleaningConfig(working_width_m=msg.working_width_m, rate_hz=self.rate_hz)
        plan = plan_cleaning(capsule, pupil, o_from_b, self.params, self.limits, cfg, ccfg,
                             stage)
        traj = plan.trajectory
        qb, qdb = traj.to_bytes()
        if len(qb) > MAX_SETPOINT_BYTES:
            raise ValueError(f"cleaning: {len(qb)} bytes of set-points exceed the cap")
        return {"rate_hz": traj.rate_hz, "n_setpoints": int(traj.q.shape[0]), "q": qb,
                "qdot": qdb, "duration_s": traj.duration_s, "coverage": plan.coverage}
