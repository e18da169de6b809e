"""``capsule-actors plan``: JSON contents, bad alpha, degenerate models."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from _cli_docs import assert_documented

from capsule_actors.cli import main


def test_plan_json_has_waypoints_in_visiting_order_and_weights(tmp_path: Path, capsys) -> None:
    out = tmp_path / "plan.json"
    assert main(["plan", "--alpha-sweep", "4,5", "--no-map", "--json-out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert_documented(data)
    assert data["weights"]["k"] == [1.0, 1.0, 10.0]
    assert "deg" in data["weights"]["cost"] and "mm" in data["weights"]["cost"]
    for rec in data["alphas"]:
        wps = np.array(rec["waypoints_in_visiting_order_deg_deg_mm_deg"])
        assert wps.shape == (rec["waypoints"], 4)
        # the reported cost is the weighted travel of exactly this order
        start = [-50.0, 10.0, 2.0, 0.0]  # the phantom's initial pose (deg, deg, mm, deg)
        path = np.vstack([start, wps])
        d = np.abs(np.diff(path, axis=0))
        assert rec["tour_cost"] == pytest.approx(float((d[:, 0] + d[:, 1] + 10 * d[:, 2]).sum()),
                                                 rel=1e-9)
        assert rec["unreachable"] == len(rec["unreachable_points_deg"])
    assert "alpha" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--alpha", "0"], ["--alpha", "abc"], ["--alpha", "nan"],
                                  ["--alpha-sweep", "2,,3"], ["--alpha-sweep", "2,2"],
                                  ["--alpha", "2,3"], ["--alpha", "40"]])
def test_bad_alpha_is_one_line_and_exit_2(argv: list[str], capsys) -> None:
    assert main(["plan", *argv, "--no-map"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("capsule-actors plan: error:")
    assert "\n" not in err


def test_degenerate_capsule_model_is_a_clear_error(tmp_path: Path, capsys) -> None:
    # a 0.5 mm pupil shows too little capsule to fit and leaves no way in
    f = tmp_path / "tiny_pupil.toml"
    f.write_text("[eye]\npupil_diameter_mm = 0.5\n")
    assert main(["plan", "--scenario", str(f), "--alpha", "5", "--no-map"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("capsule-actors plan: error:")
    assert "\n" not in err


def test_full_plan_with_mapping_and_cleaning(tmp_path: Path) -> None:
    out = tmp_path / "plan.json"
    assert main(["plan", "--alpha", "5", "--json-out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert_documented(data)
    assert "cleaning" in data and "localisation" in data["alphas"][0]
    rec = data["alphas"][0]
    assert rec["localisation"]["found"] == rec["waypoints"]
    assert np.isfinite(rec["modelling"]["with_intraocular_at_points_rms_um"])
    c = data["cleaning"]
    assert c["within_joint_limits"] and c["within_velocity_limits"]
    assert 0.0 < c["coverage"] <= 1.0
    assert c["duration_s"] > 0


def test_bench_plan_target_runs(tmp_path: Path, capsys) -> None:
    import argparse

    from capsule_actors.commands import bench_plan

    parser = argparse.ArgumentParser()
    bench_plan.add_target(parser.add_subparsers())
    out = tmp_path / "bench.json"
    from importlib import resources

    phantom = str(resources.files("capsule_actors").joinpath("data/phantom.toml"))
    args = parser.parse_args(["plan", "--scenario", phantom, "--alpha-sweep", "5",
                              "--ref-time", "0.05", "--restarts", "1", "--bound-iterations", "20",
                              "--json-out", str(out)])
    assert args.func(args) == 0
    doc = json.loads(out.read_text())
    assert doc["schema"] == "capsule-actors.bench.plan/1"
    assert_documented(doc)
    data = doc["scenarios"][0]
    row = data["alphas"][0]
    assert row["best_known"] <= row["tour_cost"]
    assert row["lower_bound"] <= row["best_known"] + 1e-9
    # fast_tsp solves <= 20 nodes exactly on the rounded costs: only rounding is left
    assert data["small"]["max_gap"] < 1e-3
    assert "target cleaning" in capsys.readouterr().out
