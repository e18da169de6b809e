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
    ["plan", "--alpha", "5", "--no-map", "--json-out"],
    ["reproduce", "--seeds", "1", "--quick", "--json-out"],
    ["bench", "plan", "--alpha-sweep", "5", "--json-out"],
    ["info", str(Path(__file__).resolve().parents[1] / "recordings" / "demo.mcap"),
     "--json-out"],
    ["run", "--quick", "--json-out"],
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


# ---------------------------------------------------------------- no link, no overwrite

GOLDEN = Path(__file__).resolve().parents[1] / "recordings" / "demo.mcap"


def _one_line_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    return err


def _dangling(tmp_path: Path, name: str) -> tuple[Path, Path]:
    """A symlink ``name`` pointing at a file that does not exist (yet)."""
    target = tmp_path / f"{name}.target"
    link = tmp_path / name
    link.symlink_to(target)
    return link, target


@pytest.mark.parametrize("argv", [
    ["run", "--quick", "--out", "{out}"],
    ["export", str(GOLDEN), "--topic", "sample", "-o", "{out}"],
    ["recover", str(GOLDEN), "-o", "{out}"],
    ["info", str(GOLDEN), "--json-out", "{out}"],
    ["events", str(GOLDEN), "--json-out", "{out}"],
    ["faults", "--json-out", "{out}"],
    ["scenario", "show", "--json-out", "{out}"],
    ["bench", "runtime", "--json-out", "{out}"],
    ["bench", "control", "--json-out", "{out}"],
    ["plan", "--no-map", "--json-out", "{out}"],
    ["reproduce", "--seeds", "1", "--quick", "--json-out", "{out}"],
], ids=lambda a: " ".join(a[:2]))
@pytest.mark.parametrize("kind", ["dangling link", "link to a file", "existing file"])
def test_no_output_follows_a_link_or_overwrites(argv: list[str], kind: str, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    if kind == "existing file":
        out = tmp_path / "out"
        out.write_text("precious", encoding="utf-8")
        target = out
    else:
        out, target = _dangling(tmp_path, "out")
        if kind == "link to a file":
            target.write_text("precious", encoding="utf-8")
    err = _one_line_exit_2([a.replace("{out}", str(out)) for a in argv], capsys)
    assert ("symbolic link" in err) if kind != "existing file" else ("already exists" in err)
    if kind == "dangling link":
        assert not target.exists()  # nothing was written through the link
    else:
        assert target.read_text(encoding="utf-8") == "precious"


@pytest.mark.parametrize("argv", [
    ["plot", str(GOLDEN), "-o", "{dir}"],
    ["reproduce", "--seeds", "1", "--quick", "--report", "{dir}"],
], ids=lambda a: a[0])
@pytest.mark.parametrize("what", ["directory is a link", "a file in it is a link",
                                  "a file in it exists"])
def test_output_directories_and_their_files(argv: list[str], what: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    real = tmp_path / "real"
    real.mkdir()
    name = "timeline.png" if argv[0] == "plot" else "errors.png"
    if what == "directory is a link":
        out = tmp_path / "linked"
        out.symlink_to(real)
    else:
        out = real
        if what == "a file in it is a link":
            (real / name).symlink_to(tmp_path / "elsewhere.png")
        else:
            (real / name).write_bytes(b"old")
    _one_line_exit_2([a.replace("{dir}", str(out)) for a in argv], capsys)
    assert not (tmp_path / "elsewhere.png").exists()
    if what == "a file in it exists":
        assert (real / name).read_bytes() == b"old"
    assert sorted(p.name for p in real.iterdir()) == ([] if what == "directory is a link"
                                                      else [name])


def test_open_new_refuses_a_link_that_appears_after_the_check(tmp_path: Path) -> None:
    """The check up front is for the user; the exclusive open is what holds (a race)."""
    from capsule_actors.commands._output import open_new

    path = check_new_file(tmp_path / "x.png", "-o")
    victim = tmp_path / "victim"
    victim.write_text("keep", encoding="utf-8")
    path.symlink_to(victim)
    with pytest.raises(BadInput, match="symbolic link"), open_new(path, "-o", binary=True) as fh:
        fh.write(b"overwritten")
    assert victim.read_text(encoding="utf-8") == "keep"


def test_run_default_runs_directory_must_not_be_a_link(tmp_path: Path, monkeypatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").symlink_to(tmp_path / "nowhere")
    err = _one_line_exit_2(["run", "--quick"], capsys)
    assert "symbolic link" in err
    assert not (tmp_path / "nowhere").exists()
