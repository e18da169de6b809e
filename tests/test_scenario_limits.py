"""Scenario and devices files the schema cannot hold, and scenarios no eye could be.

Every case is exit 2 with one line on stderr naming the file and the keys, no
traceback: a TOML nested deeper than the schema (500 nested arrays used to be
a RecursionError), the cornea outside the first imaging window or behind the
scan head, the probe's entry inside the eye, a capsule that does not fit.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from capsule_actors.drivers.sim.scenario import load_scenario
from capsule_actors.drivers.tomlfile import nesting_depth

from capsule_actors.cli import main
from capsule_actors.errors import ScenarioError


def _check(text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
           command: tuple[str, ...] = ("scenario", "check")) -> str:
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    try:
        code = main([*command, str(path)])
    except RecursionError:  # what it used to be
        pytest.fail("RecursionError")
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert str(path) in err
    return err


DEEP = {
    "500 nested arrays": "x = " + "[" * 500 + "]" * 500 + "\n",
    "5000 nested arrays": "x = " + "[" * 5000 + "]" * 5000 + "\n",
    "300 nested inline tables": "a = " + "{b = " * 300 + "1" + "}" * 300 + "\n",
    "a vector of vectors": "[eye]\neye_position_mm = [[1, 2, 3], [4, 5, 6]]\n",
    "tables in a section": "[eye.cornea.front]\nindex = 1.4\n",
    "a deep fault parameter": '[[faults]]\nkind = "ascan_dropout"\nat_s = 1\nx = [[1]]\n',
}


@pytest.mark.parametrize("text", DEEP.values(), ids=DEEP.keys())
@pytest.mark.parametrize("command", [("scenario", "check"), ("scenario", "show", "--json"),
                                     ("run", "--quick", "--scenario")], ids=" ".join)
def test_nesting_deeper_than_the_schema(text: str, command: tuple[str, ...], tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert "nested deeper than 3" in _check(text, tmp_path, capsys, command)


def test_devices_file_nesting(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = '[robot]\nport = "/dev/null"\nx = ' + "[" * 500 + "]" * 500 + "\n"
    err = _check(text, tmp_path, capsys, ("run", "--quick", "--devices"))
    assert "nested deeper than 2" in err


def test_nesting_depth_counts_containers() -> None:
    assert nesting_depth(1) == 0
    assert nesting_depth({}) == 1
    assert nesting_depth({"eye": {"v": [1, 2, 3]}}) == 3
    assert nesting_depth({"faults": [{"kind": "x"}]}) == 3
    deep: list = []
    for _ in range(100_000):  # iterative: no recursion limit here
        deep = [deep]
    assert nesting_depth(deep) == 100_001


def test_the_built_in_scenarios_are_within_the_depth() -> None:
    for name in ("phantom", "pig"):
        load_scenario(Path(__file__).resolve().parents[1] / "capsule_actors" / "data"
                      / f"{name}.toml")


IMPOSSIBLE = {
    # the cornea must be in the first V-scan's window (9.85..19.25 mm) in front of the scan head
    "cornea above the window": ("[eye]\neye_position_mm = [0, 0, 5]\n",
                                ("eye.eye_position_mm", "transpupillary_oct.z_actuator_mm",
                                 "above the imaging window")),
    "cornea below the window": ("[transpupillary_oct]\nz_actuator_mm = 0.5\n",
                                ("eye.eye_position_mm", "below the imaging window")),
    "cornea behind the scan head": ("[eye]\neye_position_mm = [0, 0, -3]\n",
                                    ("eye.eye_position_mm", "behind the scan head")),
    # the RCM 2.5 mm deeper than the built-in's mid-cornea incision: in the anterior chamber
    "entry inside the eye": ("[robot]\nstage_mm = [2.0, -1.0, -1.0]\n",
                             ("robot.base_position_mm", "robot.stage_mm",
                              "eye intersects the probe's entry")),
    "capsule wider than the limbus": ("[eye]\ncapsule_equatorial_diameter_mm = 11.5\n",
                                      ("eye.capsule_equatorial_diameter_mm",
                                       "eye.limbus_diameter_mm", "does not fit the eye")),
    "capsule into the iris": ("[eye]\npupil_diameter_mm = 3.0\n",
                              ("eye.pupil_diameter_mm", "reaches into the iris")),
    "capsule through the cornea": ("[eye]\nanterior_chamber_depth_mm = 0.2\n"
                                   "capsule_equator_depth_mm = 1.5\ncapsule_thickness_mm = 1.2\n",
                                   ("eye.capsule_equator_depth_mm",
                                    "crosses the cornea's back surface")),
    "lens-shaped capsule into the iris": ('[eye]\nkind = "pig"\npupil_diameter_mm = 2.0\n',
                                          ("eye.pupil_diameter_mm", "reaches into the iris")),
}


@pytest.mark.parametrize(("text", "expected"), IMPOSSIBLE.values(), ids=IMPOSSIBLE.keys())
def test_physically_impossible_scenarios(text: str, expected: tuple[str, ...], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    err = _check(text, tmp_path, capsys)
    for part in expected:
        assert part in err


def test_an_entry_in_front_of_the_cornea_and_a_moved_eye_are_possible(tmp_path: Path) -> None:
    """Outside the eye the RCM is a pivot in air (the shaft crosses the cornea):
    not refused; an eye moved within the window with the robot unchanged neither."""
    for text in ("[robot]\nstage_mm = [2.0, -1.0, 3.0]\n",
                 "[eye]\neye_position_mm = [0.6, -0.4, 10.4]\neye_rotation_deg = [4, -3, 0]\n"):
        path = tmp_path / "ok.toml"
        path.write_text(text, encoding="utf-8")
        load_scenario(path)
    with pytest.raises(ScenarioError, match="probe's entry"):
        path.write_text("[robot]\nstage_mm = [2.0, -1.0, -1.0]\n", encoding="utf-8")
        load_scenario(path)
