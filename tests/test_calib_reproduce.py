"""``capsule-actors reproduce`` end to end on a small, non-default scenario.

Checks the JSON's stable keys, units (SI) and sanity -- not the targets
(one seed of the quick configuration cannot show a mean over 10 seeds).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from _cli_docs import assert_documented

from capsule_actors.cli import main

# Coarser V-scan (100 um lateral step) to keep the test short; another eye
# pose, bag and fibre offset so nothing is checked only on the phantom.
SCENARIO = """
seed = 7
[eye]
capsule_equatorial_diameter_mm = 8.6
capsule_thickness_mm = 5.0
eye_position_mm = [0.3, -0.2, 10.2]
eye_rotation_deg = [2.0, -2.0, 0.0]
[noise]
fiber_offset_mm = 0.15
[transpupillary_oct]
lateral_step_um = 100.0
"""

KEYS = ("schema", "n_seeds", "seeds", "scenario", "quick", "distance_models",
        "refractive_index", "spatial_calibration", "probe_calibration", "registration",
        "localization_air", "localization_gel", "targets", "all_pass")


@pytest.fixture(scope="module")
def summary(tmp_path_factory: pytest.TempPathFactory) -> dict:
    d = tmp_path_factory.mktemp("reproduce")
    scen = d / "scenario.toml"
    scen.write_text(SCENARIO, encoding="utf-8")
    out = d / "out.json"
    code = main(["reproduce", "--scenario", str(scen), "--seeds", "1", "--quick",
                 "--json-out", str(out), "--report", str(d / "report"), "--no-progress"])
    assert code == 0
    assert (d / "report" / "report.md").is_file()
    assert (d / "report" / "errors.png").is_file()
    return json.loads(out.read_text(encoding="utf-8"))


def test_json_has_the_documented_keys(summary: dict) -> None:
    assert_documented(summary)
    for key in KEYS:
        assert key in summary, key
    assert summary["schema"] == "capsule-actors.reproduce/1"
    assert set(summary["distance_models"]) >= {"threshold", "peak", "edge", "precision_m"}
    assert set(summary["refractive_index"]) == {"air", "gel"}
    for mode in ("without_calibration", "with_calibration"):
        assert set(summary["localization_gel"][mode]) == {"pupillary", "whole"}
    for t in summary["targets"]:
        assert set(t) == {"name", "measured", "op", "limit", "unit", "pass"}


def test_numbers_are_si_and_sane(summary: dict) -> None:
    edge = summary["distance_models"]["edge"]["rms_m"]
    assert 0 < edge < 50e-6  # metres, micrometre scale
    for r in summary["refractive_index"].values():
        assert abs(r["estimate_mean"] - r["nominal"]) < 0.05
    sc = summary["spatial_calibration"]
    assert sc["after"]["rms_m"] < sc["before"]["rms_m"]
    pc = summary["probe_calibration"]
    assert pc["after"]["rms_m"] < pc["before"]["rms_m"]
    gel = summary["localization_gel"]
    cal = gel["with_calibration"]["whole"]["rms_m"]
    uncal = gel["without_calibration"]["whole"]["rms_m"]
    assert math.isfinite(cal) and math.isfinite(uncal)
    assert cal < uncal


def test_bad_seed_count_is_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reproduce", "--seeds", "0"]) == 2
    assert "--seeds" in capsys.readouterr().err


def test_missing_scenario_is_bad_input(tmp_path: Path) -> None:
    assert main(["reproduce", "--scenario", str(tmp_path / "nope.toml"), "--seeds", "1"]) == 2
