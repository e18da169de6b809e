"""Commands that write a user-named file check it before working and never overwrite."""

from __future__ import annotations

from pathlib import Path

import pytest

from capsule_actors.cli import main
from capsule_actors.commands._output import check_new_file, check_output_dir, write_new_text
from capsule_actors.errors import BadInput


def test_existing_file_is_refused_and_kept(tmp_path: Path) -> None:
    target = tmp_path / "keep.toml"
    target.write_text("seed = 1\n", encoding="utf-8")
    with pytest.raises(BadInput, match="already exists"):
        check_new_file(target, "--json")
    with pytest.raises(BadInput, match="already exists"):
        write_new_text(target, "{}", "--json")
    assert target.read_text(encoding="utf-8") == "seed = 1\n"


def test_missing_directory_and_file_as_directory(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="does not exist"):
        check_new_file(tmp_path / "nodir" / "x.json", "--json")
    f = tmp_path / "f"
    f.write_text("x", encoding="utf-8")
    with pytest.raises(BadInput, match="not a directory"):
        check_output_dir(f, "--report")
    (tmp_path / "rep").mkdir()
    (tmp_path / "rep" / "report.md").write_text("old", encoding="utf-8")
    with pytest.raises(BadInput, match="already exists"):
        check_output_dir(tmp_path / "rep", "--report", ("report.md",))


def test_new_file_is_written(tmp_path: Path) -> None:
    write_new_text(tmp_path / "new.json", "{}\n", "--json")
    assert (tmp_path / "new.json").read_text(encoding="utf-8") == "{}\n"


@pytest.mark.parametrize("argv", [
    ["plan", "--alpha", "5", "--no-map", "--json"],
    ["reproduce", "--seeds", "1", "--quick", "--json"],
])
def test_commands_refuse_an_existing_output_before_working(
    tmp_path: Path, argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "exists.json"
    target.write_text("precious", encoding="utf-8")
    assert main([*argv, str(target)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "already exists" in err[0]
    assert target.read_text(encoding="utf-8") == "precious"
