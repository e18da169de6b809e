"""The truth monitor (drivers/sim/truth_monitor.py): distances with known answers,
the instrument's parts, unnoticed unsafe time, and the run command's verdict."""

from __future__ import annotations

import numpy as np
import pytest
from capsule_actors.drivers.sim.eye import EyeModel, EyeParameters
from capsule_actors.drivers.sim.scenario import load_scenario
from capsule_actors.drivers.sim.truth_monitor import (
    TISSUES,
    TRUTH_GRID_NS,
    Instrument,
    TruthMonitor,
    instrument_points,
    tissue_distances,
)
from capsule_actors.drivers.sim.world import SimWorld

from capsule_actors.commands import run as run_cmd

CAPSULE = TISSUES.index("capsule")
CORNEA = TISSUES.index("cornea")
IRIS = TISSUES.index("iris")
RESIDUAL = TISSUES.index("residual_lens")


def _phantom() -> EyeModel:
    return EyeModel.from_parameters(EyeParameters(), eye_position_m=(0.0, 0.0, 10e-3))


def _axis_point(eye: EyeModel, depth_m: float) -> np.ndarray:
    return eye.apex_m + depth_m * eye.axis


def test_distances_on_the_eye_axis_have_the_anatomy_s_values():
    eye = _phantom()
    p = eye.parameters
    pole = p.capsule_equator_depth_m + 0.5 * p.capsule_thickness_m  # posterior pole depth
    pts = np.array([_axis_point(eye, z) for z in (1.0e-3, pole - 0.7e-3, pole + 0.2e-3)])
    d = tissue_distances(eye, pts)
    # 1 mm deep: 0.2 mm behind the cornea's inner surface (0.8 mm thick); the iris
    # edge is at the pupil radius, 3 mm off the axis, 2.6 mm deeper.
    assert d[0, CORNEA] == pytest.approx(0.2e-3, abs=1e-9)
    assert d[0, IRIS] == pytest.approx(np.hypot(3.0e-3, 2.6e-3), abs=1e-9)
    assert d[1, CAPSULE] == pytest.approx(0.7e-3, abs=3e-6)  # inside the bag
    assert d[2, CAPSULE] == pytest.approx(-0.2e-3, abs=3e-6)  # through it: contact
    assert np.all(np.isinf(d[:, RESIDUAL]))  # the phantom has none


def test_the_open_capsulorhexis_is_not_tissue():
    eye = _phantom()
    p = eye.parameters
    # On the axis just behind the anterior pole (inside the opening): the nearest
    # capsule is the rim of the opening or the posterior pole, not the anterior pole.
    anterior_pole = p.capsule_equator_depth_m - 0.5 * p.capsule_thickness_m
    d = tissue_distances(eye, _axis_point(eye, anterior_pole + 0.1e-3)[None])
    assert d[0, CAPSULE] > 1.0e-3


def test_residual_lens_layer_is_contact():
    s = load_scenario("capsule_actors/data/pig.toml")
    eye = EyeModel.from_scenario(s)
    p = eye.parameters
    pole = p.capsule_equator_depth_m + (1 - p.capsule_anterior_fraction) * p.capsule_thickness_m
    t = p.residual_lens_thickness_m
    assert t > 0
    inside = tissue_distances(eye, _axis_point(eye, pole - t - 0.3e-3)[None])
    in_layer = tissue_distances(eye, _axis_point(eye, pole - 0.5 * t)[None])
    assert inside[0, RESIDUAL] == pytest.approx(0.3e-3, abs=5e-6)
    assert inside[0, CAPSULE] == pytest.approx(t + 0.3e-3, abs=5e-6)
    assert in_layer[0, RESIDUAL] < 0


def _tool_min(eye: EyeModel, tip: np.ndarray, axis: np.ndarray, tool: Instrument,
              shaft_m: float = 4e-3) -> tuple:
    rcm = tip - shaft_m * axis  # a shaft inside the eye, clear of the cornea
    pts, inflate, part = instrument_points(tip[None], axis[None], rcm[None], tool)
    d = tissue_distances(eye, pts[0]) - inflate[:, None]
    i = int(np.argmin(d.min(axis=1)))
    return float(d.min()), int(part[i])


def test_fibre_ahead_of_the_tip_is_the_nearest_part():
    eye = _phantom()
    p = eye.parameters
    pole = p.capsule_equator_depth_m + 0.5 * p.capsule_thickness_m
    tip = _axis_point(eye, pole - 1.0e-3)  # pointing straight at the posterior pole
    behind, part_b = _tool_min(eye, tip, eye.axis, Instrument(0.32e-3, -0.3e-3))
    ahead, part_a = _tool_min(eye, tip, eye.axis, Instrument(0.32e-3, +0.3e-3))
    # The flat end is 1 mm away across its face (the pole is flat to 1 um over 0.32 mm).
    assert behind == pytest.approx(1.0e-3, abs=15e-6)
    assert part_b == 0  # tube tip
    assert ahead == pytest.approx(0.7e-3, abs=3e-6)
    assert part_a == 1  # fibre face


def test_a_tilted_tube_s_rim_is_nearer_than_its_axis():
    eye = _phantom()
    p = eye.parameters
    pole = p.capsule_equator_depth_m + 0.5 * p.capsule_thickness_m
    tip = _axis_point(eye, pole - 1.0e-3)
    tilt = np.deg2rad(45.0)
    axis = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    d, part = _tool_min(eye, tip, axis, Instrument(0.32e-3, -0.3e-3), shaft_m=1e-3)
    # The rim reaches 0.32 sin(45 deg) = 0.23 mm deeper (the bag curves away a little).
    assert 0.74e-3 < d < 0.80e-3
    assert part == 0  # tube tip (its rim)


def _world() -> tuple[SimWorld, list[int]]:
    now = [0]
    world = SimWorld.from_scenario(load_scenario(None), lambda: now[0])
    return world, now


def test_samples_every_10_ms_and_backfills_a_late_poll():
    world, now = _world()
    monitor = TruthMonitor.for_world(world, 0.25e-3)
    monitor.sample_to(0)
    for t_ms in (10, 20, 500, 510):  # a 480 ms gap between polls
        now[0] = t_ms * 1_000_000
        world.advance_robot()
        monitor.sample_to(now[0])
    s = monitor.summary()
    assert s["samples"] == 52  # 0 .. 510 ms every 10 ms, none skipped
    assert np.all(np.diff(monitor.stamps_ns) == TRUTH_GRID_NS)
    assert s["min_distance_um"] > 250 and not s["contact"]


def _synthetic(monitor: TruthMonitor, distances_m: list[float]) -> None:
    monitor.stamps_ns = [k * TRUTH_GRID_NS for k in range(len(distances_m))]
    monitor.min_m = list(distances_m)
    monitor.part = [0] * len(distances_m)
    monitor.tissue = [CAPSULE] * len(distances_m)
    monitor.next_ns = len(distances_m) * TRUTH_GRID_NS  # nothing more to sample


def test_unnoticed_time_counts_only_while_no_interlock_is_in_force():
    world, _ = _world()
    monitor = TruthMonitor.for_world(world, 0.25e-3)
    # 10 samples below the threshold (100 ms), a hold from the 4th to the 7th.
    _synthetic(monitor, [1e-3] * 5 + [0.2e-3] * 10 + [1e-3] * 5)
    monitor.on_safety_event(8 * TRUTH_GRID_NS, "warn", "distance_low")
    monitor.on_safety_event(9 * TRUTH_GRID_NS, "warn", "command_velocity")  # holds nothing
    monitor.on_safety_event(12 * TRUTH_GRID_NS, "info", "clear")
    monitor.on_step(0, "cleaning")
    s = monitor.summary()
    assert s["step_spans"] == [{"step": "cleaning", "start_s": 0.0, "end_s": 0.2}]
    assert s["min_per_s_um"] == [200.0]
    assert s["by_step"] == {"cleaning": {"min_distance_um": pytest.approx(200.0)}}
    assert s["below_threshold_s"] == pytest.approx(0.10)
    assert s["unnoticed_unsafe_s"] == pytest.approx(0.06)  # 5, 6, 7, 12, 13, 14
    assert [sp["start_s"] for sp in s["unnoticed_spans"]] == pytest.approx([0.05, 0.12])
    assert run_cmd.truth_verdict(s).startswith("0.06 s unnoticed")


def test_a_fault_stays_in_force_and_a_refused_command_holds_nothing():
    world, _ = _world()
    monitor = TruthMonitor.for_world(world, 0.25e-3)
    _synthetic(monitor, [0.2e-3] * 10)
    monitor.on_safety_event(0, "warn", "command_limit")
    monitor.on_safety_event(2 * TRUTH_GRID_NS, "fault", "encoder_frozen")
    monitor.on_safety_event(5 * TRUTH_GRID_NS, "info", "clear")
    assert monitor.summary()["unnoticed_unsafe_s"] == pytest.approx(0.02)


def test_contact_is_unsafe_even_under_an_interlock():
    world, _ = _world()
    monitor = TruthMonitor.for_world(world, 0.25e-3)
    _synthetic(monitor, [1e-3, -10e-6, 1e-3])
    monitor.on_safety_event(0, "retract", "distance_min")
    s = monitor.summary()
    assert s["contact"] and s["unnoticed_unsafe_s"] == 0
    assert run_cmd.truth_verdict(s).startswith("contact: true distance -10 µm")


def test_run_exits_1_on_the_truth_verdict(monkeypatch, tmp_path, capsys):
    from capsule_actors.cli import main

    truth = {"samples": 3, "contact": True, "min_distance_um": -5.0, "min_part": "shaft",
             "min_tissue": "iris", "min_at_s": 1.0, "unnoticed_unsafe_s": 0.0}
    outcome = {"error": None, "faulted": False, "phase": "done", "truth": truth,
               "stopped_by_signal": None}
    monkeypatch.setattr(run_cmd, "simulate_procedure", lambda *a, **k: dict(outcome))
    monkeypatch.setattr(run_cmd, "print_summary", lambda s: None)
    code = main(["run", "--quick", "--no-progress", "--out", str(tmp_path / "x.mcap")])
    assert code == 1
    err = capsys.readouterr().err
    assert "contact: true distance -5 µm (shaft to iris at 1.00 s) (truth monitor" in err


def test_bench_faults_refuses_an_unknown_kind_or_step(capsys):
    from capsule_actors.cli import main

    assert main(["bench", "faults", "--kind", "no_such_fault"]) == 2
    assert main(["bench", "faults", "--step", "teleport"]) == 2
    err = capsys.readouterr().err
    assert "no_such_fault" in err and "teleport" in err and "Traceback" not in err
