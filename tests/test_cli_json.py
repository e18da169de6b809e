"""One convention for machine-readable output, held to docs/cli.md.

``--json`` prints one document on stdout (nothing else there), ``--json-out
FILE`` writes it to a new file; every document carries its ``schema`` and has
exactly the keys docs/cli.md lists (``_cli_docs.problems``). The cheap
commands run here; the expensive ones (``run``, ``reproduce``, ``plan`` with
mapping, ``bench plan``) are checked in the tests that already run them
(test_inspect_cli, test_run_devices, test_calib_reproduce, test_planning_cli).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _cli_docs import _ancestor, assert_documented, documented, matches, paths, problems

from capsule_actors.cli import main

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "demo.mcap"

CHEAP = {
    "info": ["info", str(GOLDEN)],
    "events": ["events", str(GOLDEN)],
    "faults": ["faults"],
    "scenario": ["scenario", "show", "pig", "--inject", "ascan_dropout@2:0.5"],
    "plan": ["plan", "--alpha", "5", "--no-map"],
}


def _json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict:
    assert main([*argv, "--json"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)  # the whole of stdout is one document


@pytest.mark.parametrize("command", sorted(CHEAP))
def test_json_output_has_exactly_the_documented_keys(command: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    doc = _json(CHEAP[command], capsys)
    assert doc["schema"] == f"capsule-actors.{command}/1"
    assert next(iter(doc)) == "schema"
    assert_documented(doc)


def test_json_out_writes_the_same_document_and_keeps_the_human_output(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "faults.json"
    assert main(["faults", "--json-out", str(out)]) == 0
    human = capsys.readouterr().out
    assert human.startswith("syntax:")
    assert json.loads(out.read_text(encoding="utf-8")) == _json(["faults"], capsys)
    assert main(["faults", "--json-out", str(out)]) == 2  # never overwritten
    assert "already exists" in capsys.readouterr().err


def test_bench_info_json(capsys: pytest.CaptureFixture[str]) -> None:
    doc = _json(["bench", "info", str(GOLDEN), "--scan"], capsys)
    assert doc["source"] == "summary section"
    assert_documented(doc)


def test_bench_runtime_json(capsys: pytest.CaptureFixture[str]) -> None:
    doc = _json(["bench", "runtime", "--messages", "100", "--repeats", "1", "--live-pairs", "1"],
                capsys)
    assert_documented(doc)


def test_the_check_catches_an_undocumented_and_a_missing_key(
        capsys: pytest.CaptureFixture[str]) -> None:
    doc = _json(CHEAP["faults"], capsys)
    doc["surprise"] = 1
    del doc["syntax"]
    found = problems(doc)
    assert any("surprise is not in docs/cli.md" in p for p in found)
    assert any("lists syntax (always)" in p for p in found)
    assert problems({"schema": "capsule-actors.nosuch/1"})


def test_key_patterns() -> None:
    assert paths({"a": [{"b": 1}], "c": {"d.e": {"f": 2}}}) == {
        ("a",), ("a[]", "b"), ("c",), ("c", "d.e"), ("c", "d.e", "f")}
    assert matches(("c", "<name>", "f"), ("c", "d.e", "f"))
    assert matches(("a[]", "*"), ("a[]", "b", "x"))
    assert not matches(("a[]", "*"), ("a[]",))
    assert not matches(("c", "<name>"), ("c", "x", "f"))
    assert _ancestor(("a",), ("a[]", "b"))
    assert _ancestor(("a[]", "x"), ("a[]", "x", "*"))
    assert not _ancestor(("a[]", "x"), ("a[]", "x"))


def test_every_schema_in_the_docs_has_a_command() -> None:
    expected = {"run", "info", "events", "faults", "scenario", "plan", "reproduce",
                "bench.runtime", "bench.plan", "bench.control", "bench.serve", "bench.sim",
                "bench.faults", "bench.info", "ctl", "ctl.event"}
    assert {s.removeprefix("capsule-actors.").removesuffix("/1") for s in documented()} == expected


def test_ctl_reply_and_event_lines() -> None:
    """``ctl --json`` turns the service's protocol structs into these lines, as here."""
    from capsule_actors.commands.ctl import EVENT_JSON_SCHEMA, _as_json
    from capsule_actors.service.protocol import DeviceHealth, Reply, ServiceEvent, Status

    status = Status(state="ready", step="", reason="idle", fault_reason="", procedure_phase="",
                    recording="runs/idle-1.mcap", recordings=("runs/idle-0.mcap",),
                    procedures=1, safety="", pid=1234,
                    devices={"robot": DeviceHealth(connected=True, last_message_age_s=0.01,
                                                   reconnects=0, errors=0)})
    for reply in (Reply(ok=True, command="status", status=status),
                  Reply(ok=False, command="start", error="not ready")):
        doc = json.loads(_as_json(reply))
        assert next(iter(doc)) == "schema"
        assert_documented(doc)
    event = json.loads(_as_json(ServiceEvent(seq=3, wall_time_s=1.5, kind="operator",
                                             text="start"), EVENT_JSON_SCHEMA))
    assert event["schema"] == "capsule-actors.ctl.event/1"
    assert_documented(event)
