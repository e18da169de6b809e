"""Actor handlers in isolation: acquisition, tracker, smoother, controller."""

from __future__ import annotations

import numpy as np
from capsule_actors.actors.acquisition import Acquisition
from capsule_actors.actors.controller import Controller
from capsule_actors.actors.smoother import Smoother
from capsule_actors.actors.tracker import Tracker

from capsule_actors.messages import (
    AScanBlock,
    Distance,
    DistanceEstimate,
    JointState,
    SafetyEvent,
    SwitchState,
    f32_bytes,
)
from capsule_actors.procedure.machine import MotionRequest, SensorConfig, SwitchRequest, f8_bytes
from capsule_actors.runtime.records import Tick

MS = 1_000_000
SPACING = 9.4e-6


def _ascan(seq, optical_m, nan=False):
    z = np.arange(1024) * SPACING
    rng = np.random.default_rng(seq)
    s = 0.02 + 0.002 * rng.standard_normal(1024)
    s = s + np.where(z >= optical_m, np.exp(-(z - optical_m) / 200e-6), 0.0)
    if nan:
        s[100] = np.nan
    return AScanBlock(stamp_ns=seq * 50 * MS, seq=seq, sample_spacing_m=SPACING,
                      lines_averaged=100, samples=f32_bytes(s))


def test_acquisition_forwards_only_valid_blocks_on_the_intraocular_channel():
    acq = Acquisition()
    assert list(acq.handle(_ascan(0, 2e-3), 0)) == []  # no echo yet
    acq.handle(SwitchState(stamp_ns=0, channel=1), 0)
    assert [t for t, _ in acq.handle(_ascan(1, 2e-3), 0)] == ["ascan"]
    assert list(acq.handle(_ascan(2, 2e-3, nan=True), 0)) == []
    assert acq.rejected == 1
    assert list(acq.handle(_ascan(1, 2e-3), 0)) == []  # repeated seq
    out = list(acq.handle(SwitchRequest(stamp_ns=0, channel=2), 0))
    assert [t for t, _ in out] == ["switch_command"]
    assert list(acq.handle(_ascan(3, 2e-3), 0)) == []  # engine on the other head


def test_tracker_applies_index_and_fibre_offset():
    tr = Tracker(initial_distance_m=2e-3)
    (_, d), = tr.handle(_ascan(0, 2.0e-3), 0)
    assert d.found
    assert abs(d.distance_m - 2.0e-3) < 20e-6
    tr.handle(SensorConfig(stamp_ns=0, refractive_index=1.333, fiber_offset_m=-0.3e-3), 0)
    (_, d), = tr.handle(_ascan(1, 2.0e-3), 0)
    assert abs(d.distance_m - (2.0e-3 / 1.333 - 0.3e-3)) < 20e-6


def test_smoother_actor_uses_d3_input():
    sm = Smoother()
    out = []
    for k in range(20):
        d3 = 5e-3 + (1e-4 if k >= 10 else 0.0)
        sm.handle(JointState(stamp_ns=k * 50 * MS, theta1_rad=-0.8, theta2_rad=0.1, d3_m=d3,
                             theta4_rad=0.0), k * 50 * MS)
        out += sm.handle(Distance(stamp_ns=k * 50 * MS, seq=k, distance_m=6e-3 - d3, found=True,
                                  window_m=1e-4), k * 50 * MS)
    est = [m for _, m in out]
    assert not any(e.innovation_gated for e in est)
    assert abs(est[-1].distance_m - 0.9e-3) < 2e-6


def _js(t, q):
    return JointState(stamp_ns=t, theta1_rad=q[0], theta2_rad=q[1], d3_m=q[2], theta4_rad=q[3])


def test_controller_move_respects_speed_and_reports_arrival():
    c = Controller()
    q = np.array([-0.8, 0.1, 5e-3, 0.0])
    c.handle(_js(0, q), 0)
    target = q + np.array([0.0, 0.0, 1e-3, 0.0])
    c.handle(MotionRequest(stamp_ns=0, request_id=7, mode="move", theta1_rad=target[0],
                           theta2_rad=target[1], d3_m=target[2], theta4_rad=target[3],
                           speed_fraction=0.5), 0)
    cmds, status = [], []
    meas = q.copy()
    for k in range(1, 200):
        t = k * 10 * MS
        for topic, m in c.handle(Tick(stamp_ns=t, seq=k, period_ns=10 * MS), t):
            (cmds if topic == "motion_command" else status).append(m)
        if cmds:
            meas = np.array([cmds[-1].theta1_rad, cmds[-1].theta2_rad, cmds[-1].d3_m,
                             cmds[-1].theta4_rad])
        c.handle(_js(t, meas), t)
        if status:
            break
    steps = np.diff([q[2]] + [m.d3_m for m in cmds])
    assert np.all(steps <= 0.5 * 5e-3 * 0.01 + 1e-12)  # half the 5 mm/s limit, 10 ms ticks
    assert status[0].state == "arrived"
    assert status[0].request_id == 7


def test_controller_follow_applies_pi_correction_and_pauses_on_hold():
    c = Controller()
    q0 = np.array([-0.8, 0.1, 5e-3, 0.0])
    c.handle(_js(0, q0), 0)
    traj = np.array([[0.0, *q0], [10.0, *q0]])
    c.handle(MotionRequest(stamp_ns=0, request_id=3, mode="follow", distance_control=True,
                           setpoint_m=1e-3, trajectory=f8_bytes(traj)), 0)
    d3 = []
    for k in range(1, 150):
        t = k * 10 * MS
        c.handle(DistanceEstimate(stamp_ns=t, distance_m=1.5e-3, velocity_m_s=0.0,
                                  sigma_m=5e-6), t)
        for topic, m in c.handle(Tick(stamp_ns=t, seq=k, period_ns=10 * MS), t):
            if topic == "motion_command":
                d3.append(m.d3_m)
    assert d3[-1] > q0[2] + 0.2e-3  # 0.5 mm too far: the PI inserts
    c.handle(SafetyEvent(stamp_ns=0, level="warn", reason="ascan_stale"), 1500 * MS)
    assert list(c.handle(Tick(stamp_ns=1510 * MS, seq=151, period_ns=10 * MS), 1510 * MS)) == []
    out = list(c.handle(SafetyEvent(stamp_ns=0, level="retract", reason="distance_min"),
                        1520 * MS))
    assert [m.state for _, m in out] == ["aborted"]


def test_controller_follow_carries_on_after_a_refused_setpoint():
    """A refused set-point (command_*) is not a hold: no "clear" will come, so the
    follow must not pause (it did, and the run hung until --duration)."""
    c = Controller()
    q0 = np.array([-0.8, 0.1, 5e-3, 0.0])
    c.handle(_js(0, q0), 0)
    traj = np.array([[0.0, *q0], [10.0, *q0]])
    c.handle(MotionRequest(stamp_ns=0, request_id=4, mode="follow", distance_control=False,
                           setpoint_m=1e-3, trajectory=f8_bytes(traj)), 0)
    assert [t for t, _ in c.handle(Tick(stamp_ns=10 * MS, seq=1, period_ns=10 * MS),
                                   10 * MS)] == ["motion_command"]
    c.handle(SafetyEvent(stamp_ns=0, level="warn", reason="command_velocity"), 15 * MS)
    out = list(c.handle(Tick(stamp_ns=20 * MS, seq=2, period_ns=10 * MS), 20 * MS))
    assert [t for t, _ in out] == ["motion_command"]
    c.handle(SafetyEvent(stamp_ns=0, level="warn", reason="ascan_stale"), 25 * MS)
    assert list(c.handle(Tick(stamp_ns=30 * MS, seq=3, period_ns=10 * MS), 30 * MS)) == []


def _lens_ascan(seq, front_m, lens_m, capsule_m=30e-6):
    """A weak diffuse (lens) layer of optical thickness ``lens_m`` leading into a
    thin bright capsule layer, as in the pig A-scans (lens ~40, capsule ~200)."""
    z = np.arange(1024) * SPACING
    rng = np.random.default_rng(seq)
    s = 1.0 + 0.1 * rng.standard_normal(1024)
    s = s + np.where((z >= front_m) & (z < front_m + lens_m), 40.0, 0.0)
    s = s + np.where((z >= front_m + lens_m) & (z < front_m + lens_m + capsule_m), 200.0, 0.0)
    return AScanBlock(stamp_ns=seq * 50 * MS, seq=seq, sample_spacing_m=SPACING,
                      lines_averaged=100, samples=f32_bytes(s))


def test_tracker_reports_the_capsule_behind_lens_material():
    from capsule_actors.media import LENS_INDEX

    tr = Tracker(initial_distance_m=1e-3)
    tr.handle(SensorConfig(stamp_ns=0, refractive_index=1.333, fiber_offset_m=-0.3e-3,
                           expected_distance_m=1.0e-3 - 0.3e-3, window_m=0.5e-3), 0)
    (_, d), = tr.handle(_lens_ascan(0, 1.333e-3, 0.21e-3), 0)
    assert d.found and d.lens_led
    assert abs(d.distance_m - (1.0e-3 - 0.3e-3)) < 20e-6  # the front the tracker follows
    assert abs(d.capsule_distance_m - (1.0e-3 + 0.21e-3 / LENS_INDEX - 0.3e-3)) < 20e-6
    # One opaque layer (the phantom): the capsule is the front.
    (_, d), = tr.handle(_ascan(1, 1.333e-3), 0)
    assert d.found and not d.lens_led and d.capsule_distance_m == d.distance_m


def test_capsule_distances_drop_unresolved_lens_fronts():
    from capsule_actors.actors.steps.poses import ROW_CAPSULE, ROW_LENS_LED, capsule_distances

    rows = np.zeros((5, ROW_LENS_LED + 1))
    rows[:, ROW_CAPSULE] = [1.1e-3, 1.2e-3, 1.0e-3, np.nan, 1.15e-3]
    rows[:, ROW_LENS_LED] = [1, 1, 0, 0, 1]
    d, ok = capsule_distances(rows)
    assert ok.tolist() == [True, True, False, False, True]  # lens lines the bag
    assert np.array_equal(d[ok], [1.1e-3, 1.2e-3, 1.15e-3])
    rows[:, ROW_LENS_LED] = [0, 0, 0, 0, 1]
    assert capsule_distances(rows)[1].tolist() == [True, True, True, False, True]


def test_deeper_volumes_stitch_in_depth():
    from capsule_actors.imaging.stitching import stitch_in_depth

    dz = 10e-6
    size = (1e-4, 1e-4, dz)
    deep = np.arange(4 * 3 * 20, dtype=np.uint8).reshape(4, 3, 20)

    def parts(*z0_k0):
        return ([deep[:, :, k0:k0 + 10] for _, k0 in z0_k0], [size] * len(z0_k0),
                [(0.0, 0.0, z0) for z0, _ in z0_k0])

    stack, why = stitch_in_depth(*parts((5e-3, 0), (5e-3 + 5 * dz + 0.4e-6, 5),
                                        (5e-3 + 10 * dz, 10)))
    assert why == "" and np.array_equal(stack, deep)
    stack, why = stitch_in_depth(*parts((5e-3, 0), (5e-3 + 12 * dz, 10)))
    assert stack is None and "overlap" in why
    vox, sizes, origins = parts((5e-3, 0), (5e-3 + 5 * dz, 5))
    stack, why = stitch_in_depth(vox, sizes, [origins[0], (1e-4, 0.0, origins[1][2])])
    assert stack is None and "lateral" in why


def test_pc_modelling_images_deeper_while_the_capsule_runs_out_of_the_window():
    import json

    from capsule_actors.actors.steps import StepContext
    from capsule_actors.actors.steps.pc_modelling import pc_modelling

    from capsule_actors.procedure.config import ProcedureConfig
    from capsule_actors.procedure.machine import FitRequest, FitResult, VolumeRequest

    ctx = StepContext(ProcedureConfig(oct_from_base_guess=tuple(np.eye(4).ravel()),
                                      fov_min_m=(0, 0, 10e-3), fov_max_m=(0, 0, 19.4e-3),
                                      z_actuator_range_m=40e-3, cornea_index=1.38))
    gen = pc_modelling(ctx)
    assert next(gen) == ("switch", 2)
    ctx.switch_echo = 2
    fits = []

    def answer(values, ok=True):
        req = [m for t, m in ctx.out if isinstance(m, FitRequest)][-1]
        vols = [m for t, m in ctx.out if isinstance(m, VolumeRequest)]
        fits.append((json.loads(req.params_json)["volumes"], [v.z_actuator_m for v in vols]))
        ctx.out.clear()
        return gen.send(FitResult(stamp_ns=0, request_id=req.request_id, kind="pc_model",
                                  ok=ok, values_json=json.dumps(values)))

    wait = gen.send(2)
    assert wait[0] == "fit"
    base = {"center_m": [0, 0, 0], "radii_m": [1, 1, 1], "rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1],
            "residual_rms_m": 1e-6, "n_points": 10, "pupil_radius_m": 3e-3,
            "pupil_source": "iris margin", "pupil_center_m": [0, 0, 0], "pupil_axis": [0, 0, 1]}
    wait = answer(dict(base, n_volumes=1, capsule_truncated_fraction=0.9))  # lens front?
    wait = answer({"n_volumes": 2, "capsule_truncated_fraction": 0.0}, ok=False)  # failed
    wait = answer(dict(base, n_volumes=3, capsule_truncated_fraction=0.01))
    assert wait == ("switch", 1)
    ctx.switch_echo = 1
    try:
        gen.send(1)
    except StopIteration as stop:
        ok, _, figures = stop.value
    assert ok and figures["n_volumes"] == 3
    assert [f[0] for f in fits] == [1, 2, 3]
    assert np.allclose(fits[2][1], [10e-3, 14.7e-3, 19.4e-3])


def test_controller_held_move_does_not_time_out_on_its_own():
    """A hold does not use a move's time: the supervisor's hold timeout decides
    (the move's own deadline used to abort it, racing the supervisor)."""
    c = Controller()
    q = np.array([-0.8, 0.1, 5e-3, 0.0])
    c.handle(_js(0, q), 0)
    target = q + np.array([0.0, 0.0, 1e-3, 0.0])  # 0.4 s of travel: deadline 3.4 s
    c.handle(MotionRequest(stamp_ns=0, request_id=9, mode="move", theta1_rad=target[0],
                           theta2_rad=target[1], d3_m=target[2], theta4_rad=target[3],
                           speed_fraction=0.5), 0)
    status, meas = [], q.copy()
    for k in range(1, 1200):  # 12 s, held from 0.02 s to 2.5 s and from 2.6 s to 8 s
        t = k * 10 * MS
        if k in (2, 260):
            c.handle(SafetyEvent(stamp_ns=t, level="warn", reason="distance_low"), t)
        if k in (250, 800):
            c.handle(SafetyEvent(stamp_ns=t, level="info", reason="clear"), t)
        for topic, m in c.handle(Tick(stamp_ns=t, seq=k, period_ns=10 * MS), t):
            if topic == "motion_status":
                status.append((t, m))
            else:
                meas = np.array([m.theta1_rad, m.theta2_rad, m.d3_m, m.theta4_rad])
        c.handle(_js(t, meas), t)
        if status:
            break
    assert [m.state for _, m in status] == ["arrived"]
    assert status[0][0] > 800 * 10 * MS  # after the second hold cleared
