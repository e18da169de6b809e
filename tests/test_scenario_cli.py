"""``capsule-actors scenario`` and ``capsule-actors faults``."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from capsule_actors.drivers.sim.faults import FAULT_KINDS, parse_inject
from capsule_actors.drivers.sim.scenario import load_scenario, scenario_from_dict

from capsule_actors.cli import main


def test_show_prints_a_scenario_that_loads_back(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "show", "--seed", "9", "--inject", "ascan_dropout@2.5:0.5"]) == 0
    text = capsys.readouterr().out
    s = scenario_from_dict(tomllib.loads(text))
    assert s == load_scenario(None, seed=9, faults=(parse_inject("ascan_dropout@2.5:0.5"),))
    assert "pupil_diameter_mm = 6.0" in text


def test_show_json_and_builtin_pig(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "show", "pig", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["schema"] == "capsule-actors.scenario/1"
    d = doc["scenario"]
    assert d["eye"]["kind"] == "pig" and d["eye"]["cornea_index"] == 1.38
    assert scenario_from_dict(d).eye.kind == "pig"


def test_check_good_and_bad_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenario", "check"]) == 0
    assert "ok" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text("[eye]\nmedium = 'air'\nmedium_index = 1.0\n", encoding="utf-8")
    assert main(["scenario", "check", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "eye.medium_index: give exactly one of eye.medium and eye.medium_index" in err
    assert main(["scenario", "show", "--inject", "ascan_dropout@soon"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_faults_lists_every_kind(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["faults"]) == 0
    text = capsys.readouterr().out
    assert "NAME@T[:DURATION]" in text
    for name in FAULT_KINDS:
        assert f"\n{name}  [" in text
    assert main(["faults", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert {k["kind"] for k in d["kinds"]} == set(FAULT_KINDS)
    for example in d["examples"]:
        parse_inject(example)
