"""Planner actor: determinism (same request, same bytes), failures answered, decoding."""

from __future__ import annotations

import numpy as np
from capsule_actors.actors.planner import OUT, PlannedTrajectory, Planner, PlanRequest, f8_rows
from test_planning_scene import make_scene

from capsule_actors.runtime.codec import decode, encode


def _request(kind: str, alpha_deg: float = 4.0, shift_m: float = 0.0) -> PlanRequest:
    s = make_scene()
    c = s.capsule
    return PlanRequest(
        stamp_ns=5, request_id=7, kind=kind, alpha_rad=float(np.deg2rad(alpha_deg)),
        start_q=tuple(float(v) for v in s.start_q),
        capsule_center_m=tuple(float(v) for v in c.center_m + [0.0, 0.0, shift_m]),
        capsule_radii_m=tuple(float(v) for v in c.radii_m),
        capsule_rotation=tuple(float(v) for v in c.rotation.ravel()),
        pupil_center_m=tuple(float(v) for v in s.pupil.center_m),
        pupil_axis=tuple(float(v) for v in s.pupil.axis),
        pupil_radius_m=s.pupil.radius_m, iris_thickness_m=s.pupil.iris_thickness_m,
        oct_from_base=tuple(float(v) for v in s.oct_from_base.ravel()),
        stage_m=tuple(float(v) for v in s.stage_m))


def _run(kind: str, **kw) -> tuple[bytes, PlannedTrajectory]:
    out = list(Planner().handle(_request(kind, **kw), now_ns=1_000))
    assert len(out) == 1
    topic, msg = out[0]
    assert topic == OUT
    assert isinstance(msg, PlannedTrajectory)
    return encode(msg), msg


def test_scan_plan_is_byte_identical_across_instances() -> None:
    a, msg = _run("scan")
    b, _ = _run("scan")
    assert a == b
    assert msg.ok, msg.reason
    assert decode(PlannedTrajectory, a) == msg
    wq = f8_rows(msg.waypoint_q)
    assert wq.shape == (msg.waypoints, 4)
    q = f8_rows(msg.q)
    assert q.shape == (msg.n_setpoints, 4)
    # the set-points pass through every waypoint in the visiting order
    hits = [np.min(np.max(np.abs(q - w), axis=1)) for w in wq]
    assert max(hits) < 1e-12


def test_clean_plan_is_byte_identical_across_instances() -> None:
    a, msg = _run("clean", alpha_deg=3.0)
    b, _ = _run("clean", alpha_deg=3.0)
    assert a == b
    assert msg.ok, msg.reason
    assert msg.coverage > 0.9
    assert msg.duration_s == (msg.n_setpoints - 1) / msg.rate_hz


def test_unplannable_request_is_answered_not_raised() -> None:
    _, msg = _run("scan", shift_m=0.2)
    assert not msg.ok
    assert "no reachable waypoint" in msg.reason
    _, msg = _run("sweep")
    assert not msg.ok and "kind" in msg.reason
    _, msg = _run("scan", alpha_deg=0.0)
    assert not msg.ok and "alpha" in msg.reason


def test_degenerate_capsule_model_is_answered_not_raised() -> None:
    import msgspec

    req = msgspec.structs.replace(_request("scan"), capsule_radii_m=(4e-3, 0.0, 2.75e-3))
    [(_, msg)] = list(Planner().handle(req, now_ns=1))
    assert not msg.ok
    assert "radii" in msg.reason
