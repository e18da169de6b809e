"""The whole procedure, every step and every actor, on a tiny configuration:
it completes, the recording replays byte for byte (determinism of all eight
actors, including tooltip detection, V-scan modelling and the cleaning loop),
and the measured figures are sane against the simulator's hidden truth."""

from __future__ import annotations

import pytest
from capsule_actors.drivers.sim.scenario import load_scenario

from capsule_actors.commands.run import simulate_procedure
from capsule_actors.runtime import read_recording, verify_recording

TINY = {"registration_poses": 4, "refractive_steps": 6, "fiber_poses": 4, "scan_alpha_deg": 8.0,
        "scan_max_waypoints": 6, "cleaning_max_s": 3.0,
        # the opt-in outward scan (the default is the TSP scan), so both are run
        "scan_order": "outward", "scan_standoff_correction": True}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline") / "tiny.mcap"
    summary = simulate_procedure(load_scenario(None, seed=5), out, quick=True, overrides=TINY)
    return summary, out


def test_every_step_runs(tiny_run):
    summary, _ = tiny_run
    assert summary["error"] is None
    assert summary["phase"] == "done", summary["abort_reason"]
    assert set(summary["steps"].values()) == {"done"}
    assert abs(summary["refractive_index"] - 1.0) < 0.02
    # Registration residual: paper ~50 um; 4 poses in air here, well under 0.5 mm.
    assert summary["registration_residual_um"] < 500
    # V-scan capsule model within 0.2 mm RMS of the true surface.
    assert summary["capsule_map"]["pc_modelling_rms_um"] < 200
    t = summary["tracking"]
    assert t["true_samples"] > 20
    assert t["true_mean_abs_error_um"] < 100  # holding 1 mm during the sweep


def test_scan_maps_outward_and_reports_its_correction(tiny_run):
    summary, _ = tiny_run
    f = summary["step_figures"]["equatorial_scan"]
    assert f["tour_method"].startswith("outward:")
    assert f["visited"] == TINY["scan_max_waypoints"] and f["capsule_points"] >= 3
    assert f["standoff_correction"] and f["standoff_predicted"] >= 1
    # The phantom's V-scan model is good to ~30 um: the correction stays small.
    assert f["standoff_max_correction_m"] < 0.2e-3
    assert 0.5e-3 < f["min_measured_standoff_m"] < 1.5e-3
    assert summary["scan_truth"]["true_min_distance_um"] > 500


def test_recording_replays_and_covers_every_actor(tiny_run):
    _, out = tiny_run
    verify_recording(out)
    rec = read_recording(out)
    consumed = {c.topic for c in rec.channels.values() if c.topic.startswith("_rt/consumed/")}
    assert consumed == {f"_rt/consumed/{a}" for a in (
        "acquisition", "tracker", "smoother", "controller", "supervisor", "procedure",
        "calibrator", "modeler")}


def test_an_uncertain_index_is_not_applied(tmp_path):
    """The refractive step refuses an index more uncertain than its bound (the
    pig's pulsation gave +-1.8-2.3 % with per-step medians): it visits the d3
    positions again, up to its pass limit, then the procedure stops there
    instead of building a capsule model and a stand-off on it."""
    summary = simulate_procedure(load_scenario(None, seed=3), tmp_path / "strict.mcap",
                                 quick=True, skip=("registration",),
                                 overrides={"refractive_steps": 6,
                                            "refractive_max_rel_std": 1e-6,
                                            "refractive_max_passes": 2})
    assert summary["phase"] == "aborted"
    assert summary["steps"]["refractive_calibration"] == "failed"
    assert "more uncertain than" in summary["abort_reason"]
    figures = summary["step_figures"]["refractive_calibration"]
    assert figures["passes"] == 2
    assert figures["n_points"] > 6 * 30  # every distance of both passes, not 6 medians
