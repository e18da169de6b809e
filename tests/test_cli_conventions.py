"""Command-line conventions: help for everything, enumerations that say what is valid,
``--version``, shell completion, ``--no-progress`` everywhere and output fit for pipes."""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from capsule_actors import __version__
from capsule_actors.cli import build_parser, main, subparsers_of

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "demo.mcap"
SKIP_ACTIONS = (argparse._HelpAction, argparse._SubParsersAction)


def _walk(parser: argparse.ArgumentParser, name: str = "capsule-actors"):
    yield name, parser
    for sub_name, sub in subparsers_of(parser).items():
        yield from _walk(sub, f"{name} {sub_name}")


ALL = list(_walk(build_parser()))


@pytest.mark.parametrize(("name", "parser"), ALL, ids=[n for n, _ in ALL])
def test_every_command_and_argument_has_a_description(name: str,
                                                      parser: argparse.ArgumentParser) -> None:
    assert parser.description and parser.description.strip(), f"{name}: no description"
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helped = {a.dest for a in action._choices_actions if a.help}
            assert helped == set(action.choices), f"{name}: sub-commands without help"
        elif not isinstance(action, SKIP_ACTIONS):
            what = "/".join(action.option_strings) or action.dest
            assert action.help and action.help != argparse.SUPPRESS, f"{name}: {what} has no help"


def test_the_walk_reaches_the_leaves() -> None:
    names = {n for n, _ in ALL}
    assert {"capsule-actors device robot move", "capsule-actors bench runtime",
            "capsule-actors scenario show", "capsule-actors completion"} <= names


@pytest.mark.parametrize(("name", "parser"), ALL, ids=[n for n, _ in ALL])
def test_no_progress_is_accepted_everywhere(name: str, parser: argparse.ArgumentParser) -> None:
    if not subparsers_of(parser) and name != "capsule-actors":
        assert "--no-progress" in parser._option_string_actions, name


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(("argv", "valid"), [
    (["events", str(GOLDEN), "--kind", "nosuch"], "safety"),
    (["events", str(GOLDEN), "--kind", "saf"], "supervision"),
    (["export", str(GOLDEN), "--topic", "sample", "--format", "xml"], "jsonl"),
    (["export", str(GOLDEN), "--topic", "nosuch"], "sample"),
    (["plan", "--kinematics", "ideal"], "calibrated"),
    (["completion", "tcsh"], "fish"),
    (["run", "--skip", "nosuch"], "cleaning"),
    (["device", "emulate", "toaster"], "switch"),
    (["scenario", "check", "--inject", "meteor@1"], "ascan_dropout"),
    (["ctl", "explode"], "status"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else v)
def test_unknown_enumerated_values_exit_2_listing_the_valid_ones(
        argv: list[str], valid: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _cli(argv, capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert valid in err and "Traceback" not in err


def test_events_kind_filters_by_family(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _cli(["events", str(GOLDEN), "--kind", "supervision", "--json"], capsys)
    assert code == 0
    assert [e["kind"] for e in json.loads(out)["events"]] == ["supervision:restart"]
    code, out, _ = _cli(["events", str(GOLDEN), "--kind", "supervision:stop", "--json"], capsys)
    assert code == 0 and json.loads(out)["events"] == []


def test_every_timeline_kind_is_a_known_family() -> None:
    """The --kind check lists the families; a new kind must be added to KINDS."""
    from capsule_actors.commands import _timeline

    source = Path(_timeline.__file__).read_text(encoding="utf-8")
    for family in ("phase", "step", "safety:", "operator", "switch", "motion:", "fit:",
                   "supervision:", "drop"):
        assert f'"{family}' in source or f"f\"{family}" in source, family
        assert family.rstrip(":") in _timeline.KINDS


def test_version_names_the_git_revision(capsys: pytest.CaptureFixture[str]) -> None:
    from capsule_actors.runtime.kernel import git_revision

    code, out, _ = _cli(["--version"], capsys)
    assert code == 0
    rev = git_revision()
    assert out.strip() == f"capsule-actors {__version__}" + (f" (git {rev})" if rev else "")
    if (ROOT / ".git").exists():
        assert rev and rev in out


@pytest.mark.parametrize("shell", ["bash", "zsh", "fish"])
def test_completion_scripts(shell: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _cli(["completion", shell], capsys)
    assert code == 0
    assert "capsule-actors" in out and "_ARGCOMPLETE" in out


def _complete(line: str) -> list[str]:
    """What the shell would offer for ``line``: the command called back as the bash
    script calls it (argcomplete's protocol: the request in the environment, the
    answer on fd 8)."""
    env = {**os.environ, "_ARGCOMPLETE": "1", "_ARGCOMPLETE_IFS": "\n", "COMP_LINE": line,
           "COMP_POINT": str(len(line)), "_ARGCOMPLETE_SHELL": "bash"}
    proc = subprocess.run(
        ["bash", "-c", f"{sys.executable} -m capsule_actors.cli 8>&1 9>/dev/null 1>/dev/null"],
        capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split("\n")


def test_completion_offers_commands_options_and_choices() -> None:
    assert {"events", "export"} <= {c.strip() for c in _complete("capsule-actors e")}
    assert "--kind" in {c.strip() for c in _complete("capsule-actors events F --ki")}
    assert {c.strip() for c in _complete("capsule-actors completion ")} >= {"bash", "zsh", "fish"}


def _pipe(*argv: str) -> subprocess.CompletedProcess[str]:
    """Run the CLI with stdout and stderr as pipes (not terminals)."""
    return subprocess.run([sys.executable, "-m", "capsule_actors.cli", *argv],
                          capture_output=True, text=True, timeout=300, cwd=ROOT,
                          env={**os.environ, "COLUMNS": "40"})


BOX = set("─│┌┐└┘├┤┬┴┼━┃┏┓┗┛╭╮╰╯═║╔╗╚╝")


def test_human_output_into_a_pipe_is_plain_lines() -> None:
    from capsule_actors.commands._output import print_table

    buf = io.StringIO()
    long = "x" * 150
    print_table("title", ("a", "b"), [["1", long], ["22", "y"]], file=buf)
    assert buf.getvalue().splitlines() == ["title", "a   b", f"1   {long}", "22  y"]
    proc = _pipe("info", str(GOLDEN))
    assert proc.returncode == 0
    assert not BOX & set(proc.stdout)
    assert proc.stderr == ""  # no progress into a pipe


def test_micrometres_are_written_mu_m() -> None:
    """Human output says µm, never "um" (JSON keys keep their ASCII ``_um``)."""
    import re

    for path in sorted((ROOT / "capsule_actors" / "commands").glob("*.py")):
        for k, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if line.lstrip().startswith("#"):
                continue
            for literal in re.findall(r'"([^"]*)"', line):
                if literal == "um":  # the ``unit`` value of reproduce's JSON targets
                    continue
                assert not re.search(r"(?<![\w{\-])um\b", literal), f"{path.name}:{k}: {literal!r}"
