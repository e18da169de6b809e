"""``capsule-actors bench control``: listed, and bad options are one line, exit 2
(the bench itself plans and simulates a sweep: minutes, not run here)."""

from __future__ import annotations

import pytest

from capsule_actors.cli import main
from capsule_actors.commands.bench import TARGETS


def test_control_is_a_bench_target() -> None:
    assert "control" in TARGETS


@pytest.mark.parametrize("options", [
    ["--shift-um", "x"], ["--shift-um", "900"], ["--shift-um", "nan"],
    ["--window", "0.5,0.2"], ["--window", "0.1"],
], ids=" ".join)
def test_bench_control_bad_options(options: list[str], capsys: pytest.CaptureFixture[str]
                                   ) -> None:
    try:
        code = main(["bench", "control", *options])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1
