"""``events``, ``export`` and ``plot``: reading what happened out of a recording.

One short recorded procedure (``run --quick``, refractive calibration only)
with an A-scan dropout injected at 8 s: the supervisor warns, retracts and
clears, and the step still completes. The tests read that recording back.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
from pathlib import Path

import pytest
from _cli_docs import assert_documented

from capsule_actors.cli import main
from capsule_actors.messages import DistanceEstimate
from capsule_actors.runtime.codec import decode
from capsule_actors.runtime.reading import read_recording


def _main(*argv: str) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(list(argv))
    return code, buf.getvalue()


@pytest.fixture(scope="module")
def dropout_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("inspect") / "dropout.mcap"
    code, text = _main("run", "--quick", "--no-progress", "--skip", "registration", "--seed", "3",
                       "--inject", "ascan_dropout@8:1", "--out", str(out), "--json")
    assert code == 0
    summary = json.loads(text)  # --json: stdout is the document and nothing else
    assert summary["schema"] == "capsule-actors.run/1"
    assert_documented(summary)
    (out.parent / "summary.json").write_text(text, encoding="utf-8")
    return out


def test_events_tell_the_story_in_order(dropout_run):
    code, text = _main("events", str(dropout_run), "--json")
    assert code == 0
    doc = json.loads(text)
    assert_documented(doc)
    events = doc["events"]
    kinds = [e["kind"] for e in events]
    times = [e["time_s"] for e in events]
    assert times == sorted(times)
    # the supervisor warned, then retracted, then cleared, and the step finished after that
    warn = kinds.index("safety:warn")
    retract = kinds.index("safety:retract")
    clear = kinds.index("safety:info")
    step = kinds.index("step")
    assert warn < retract < clear < step
    assert "ascan_stale" in events[retract]["text"]
    assert 8.0 <= events[warn]["time_s"] < events[retract]["time_s"] < 9.0
    assert events[step]["text"].startswith("refractive_calibration ok")
    assert "refractive_index=" in events[step]["text"]
    # phase entries only on change: paused and running again around the retract
    phases = [e["text"].split(" ")[0] for e in events if e["kind"] == "phase"]
    assert phases == ["idle", "running", "paused", "running", "done"]


def test_events_kind_filter(dropout_run):
    code, text = _main("events", str(dropout_run), "--kind", "safety")
    assert code == 0
    lines = text.strip().splitlines()
    assert lines[-1] == f"{len(lines) - 1} entries"
    assert all("safety:" in line for line in lines[:-1]) and len(lines) >= 4


def test_run_summary_into_a_pipe_is_one_record_per_line(dropout_run, capsys):
    """No box drawing, no wrapping (a long line stays one line), µm."""
    from capsule_actors.commands.run import print_summary

    summary = json.loads((dropout_run.parent / "summary.json").read_text(encoding="utf-8"))
    print_summary(summary)  # stdout is captured: not a terminal
    lines = capsys.readouterr().out.splitlines()
    assert not set("─│┌┐└┘├┤┬┴┼━┃┏┓┗┛╭╮╰╯═║") & set("".join(lines))
    assert lines[0].startswith("capsule-actors run (seed 3)") and lines[1].split()[0] == "step"
    steps = lines[2:2 + len(summary["steps"])]  # the table: one line per step
    assert [s.split()[:2] for s in steps] == [[k, v] for k, v in summary["steps"].items()]
    posterior = [line for line in lines if line.startswith("posterior capsule")]
    assert len(posterior) == 1 and "after update" in posterior[0] and len(posterior[0]) > 80
    assert " um" not in "\n".join(lines) and "µm" in "\n".join(lines)


def test_export_csv_matches_the_recorded_messages(dropout_run, tmp_path):
    out = tmp_path / "est.csv"
    code, _ = _main("export", str(dropout_run), "--topic", "distance_estimate", "-o", str(out))
    assert code == 0
    rows = list(csv.DictReader(out.open()))
    rec = read_recording(dropout_run)
    recorded = [m for m in rec.messages if m.topic == "distance_estimate"]
    assert len(rows) == len(recorded) > 10
    for row, msg in zip(rows[::50], recorded[::50], strict=True):
        est = decode(DistanceEstimate, msg.data)
        assert float(row["distance_m"]) == est.distance_m
        assert int(row["sequence"]) == msg.sequence
        assert int(row["stamp_ns"]) == est.stamp_ns


def test_export_bytes_fields_by_length_and_jsonl(dropout_run):
    code, text = _main("export", str(dropout_run), "--topic", "ascan", "--format", "jsonl")
    assert code == 0
    first = json.loads(text.splitlines()[0])
    assert first["samples_bytes"] > 0 and "samples" not in first


def test_export_unknown_topic_is_bad_input(dropout_run, capsys):
    assert main(["export", str(dropout_run), "--topic", "nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'nope'" in err and "distance_estimate" in err


def test_export_never_overwrites(dropout_run, tmp_path, capsys):
    out = tmp_path / "x.csv"
    out.write_text("keep me")
    assert main(["export", str(dropout_run), "--topic", "distance", "-o", str(out)]) == 2
    assert out.read_text() == "keep me"


def test_plot_writes_a_png(dropout_run, tmp_path):
    code, text = _main("plot", str(dropout_run), "-o", str(tmp_path / "p"), "--start", "5")
    assert code == 0
    png = Path(text.strip())
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second plot into the same directory would overwrite it: refused
    assert main(["plot", str(dropout_run), "-o", str(tmp_path / "p")]) == 2


@pytest.mark.parametrize("window", [["--start", "nan"], ["--end", "inf"],
                                    ["--start", "5", "--end", "3"]])
def test_plot_bad_window_is_bad_input(dropout_run, tmp_path, capsys, window):
    assert main(["plot", str(dropout_run), "-o", str(tmp_path / "p"), *window]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "p").exists()


def test_plot_of_a_recording_without_signals_is_bad_input(runtime_golden, tmp_path, capsys):
    assert main(["plot", str(runtime_golden), "-o", str(tmp_path / "p")]) == 2
    assert "nothing to plot" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["events"], ["export", "--topic", "sample"]])
def test_damaged_recording_is_bad_input(runtime_golden, tmp_path, capsys, command):
    data = bytearray(runtime_golden.read_bytes())
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data[: len(data) // 2]))
    assert main([command[0], str(damaged), *command[1:]]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_golden_timeline_has_the_restart(runtime_golden):
    code, text = _main("events", str(runtime_golden), "--json")
    assert code == 0
    kinds = [e["kind"] for e in json.loads(text)["events"]]
    assert kinds == ["supervision:restart"]


@pytest.mark.parametrize("argv", [["faults"], ["export", "{golden}", "--topic", "sample"]])
def test_a_closed_stdout_is_not_a_traceback(runtime_golden, argv):
    """``capsule-actors ... | head``: the reader going away ends the run quietly."""
    import subprocess
    import sys

    argv = [a.replace("{golden}", str(runtime_golden)) for a in argv]
    proc = subprocess.Popen([sys.executable, "-m", "capsule_actors.cli", *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # before the child writes anything: every write fails
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 141
    assert b"Traceback" not in err and b"Exception ignored" not in err
