"""``capsule-actors run`` end to end on the virtual clock: exit codes, faults, determinism.

The runs use ``--quick --skip registration``: without the pre-op registration
every imaging step is skipped (its prerequisite), so the procedure is the
refractive-index calibration only (13 s simulated): the A-scan pipeline,
controller, supervisor and procedure run for real, and the distance
interlocks are armed from t = 6.2 s to 13 s (the d3 steps). Faults are
injected at 8 s.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from capsule_actors.cli import main
from capsule_actors.runtime import read_recording, verify_recording

BASE = ["run", "--quick", "--no-progress", "--skip", "registration", "--json"]


def _run(tmp_path: Path, name: str, *extra: str, seed: int = 3) -> tuple[int, dict, Path]:
    out = tmp_path / f"{name}.mcap"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main([*BASE, "--seed", str(seed), "--out", str(out), *extra])
    text = buf.getvalue()
    summary = json.loads(text) if text.strip() else {}
    return code, summary, out


def _events(summary: dict) -> set[str]:
    return set(summary.get("safety_events", {}))


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clean")
    return _run(tmp, "clean")


def test_clean_run_completes_and_calibrates(clean_run):
    code, summary, out = clean_run
    assert code == 0
    assert summary["phase"] == "done"
    assert summary["steps"]["refractive_calibration"] == "done"
    assert summary["steps"]["cleaning"] == "skipped"
    # Phantom in air: the calibrated index is within 1 % of 1.000 (paper Table II: 0.9 %).
    assert abs(summary["refractive_index"] - 1.0) < 0.01
    assert not summary["faulted"]
    assert out.stat().st_size > 0
    truth = summary["truth"]  # every 10 ms of the run, whole instrument vs every tissue
    assert truth["samples"] >= 0.99 * summary["simulated_s"] / 0.01
    assert not truth["contact"] and truth["unnoticed_unsafe_s"] == 0
    assert truth["min_distance_um"] > 250


def test_events_show_the_truth_monitor(clean_run):
    from capsule_actors.commands._timeline import timeline

    _, _, out = clean_run
    entries = timeline(read_recording(out))
    kinds = [e.kind for e in entries]
    assert "truth:min" in kinds
    assert kinds[-1] == "truth:verdict"
    assert entries[-1].text.startswith("safe; unnoticed unsafe 0.00 s")


def test_recording_replays_byte_for_byte(clean_run):
    _, _, out = clean_run
    verify_recording(out)  # raises VerificationFailed naming the first divergence


def test_same_seed_same_messages(clean_run, tmp_path):
    _, _, first = clean_run
    code, _, second = _run(tmp_path, "again")
    assert code == 0
    a, b = read_recording(first), read_recording(second)

    def by_topic(rec):
        chan = {c.id: c.topic for c in rec.channels.values()}
        out: dict[str, list[bytes]] = {}
        for m in rec.messages:
            out.setdefault(chan[m.channel_id], []).append(bytes(m.data))
        return out

    ta, tb = by_topic(a), by_topic(b)
    assert sorted(ta) == sorted(tb)
    for topic in ta:
        assert ta[topic] == tb[topic], topic


# (fault, events the supervisor must raise, exit code, outcome)
# A retract restarts the interrupted step, so dropout and IOP runs complete.
# The second tissue: the supervisor holds while the smoother gates it; the
# refractive steps take the median of 30 A-scans each (1.5 s), so the 2 s of
# it touch few steps and the index stays within 1 % (measured 0.9955 on seed
# 3; with the median of 5 the tracker followed it and the fit rejected the
# slope, exit 1).
@pytest.mark.parametrize(("fault", "expected_events", "expected_code", "faulted"), [
    ("ascan_dropout@8:1", {"warn:ascan_stale", "retract:ascan_stale"}, 0, False),
    ("second_tissue@8:2,offset_mm=-0.4", {"warn:distance_gated"}, 0, False),
    # A brighter surface 0.1 mm in front for 5 s: the tracker follows it, the
    # motion fit absorbed it as drift (n = 1.0146 +- 0.92 %, passed the 1 %
    # gate); its jumps now fail the fit and the sweep is taken again.
    ("second_tissue@7:5,offset_mm=-0.1,reflectivity=3", set(), 0, False),
    ("iop_excursion@7:3", {"retract:iop_band"}, 0, False),
    ("serial_disconnect@8:3,device=iop", {"warn:iop_stale", "retract:iop_stale"}, 0, False),
    ("encoder_freeze@8:1", {"fault:encoder_frozen"}, 1, True),
    # d3 stalled while the refractive step moves it in 50 um steps: the commanded-vs-
    # measured rules fault (nothing tripped before). Weakened to 5 % it still makes
    # each step within ~0.1 s, under the divergence rules: the step completes, and
    # the truth monitor checks it stayed safe (measured: index 0.9962, 552 um).
    ("motor_stall@8:1", set(), 1, True),
    ("following_error@8:1", set(), 0, False),
    ("switch_no_echo@0.1:5", {"fault:switch_echo"}, 1, True),
])
def test_injected_fault_makes_the_supervisor_react(tmp_path, fault, expected_events,
                                                   expected_code, faulted):
    code, summary, out = _run(tmp_path, fault.split("@")[0], "--inject", fault)
    assert code == expected_code, summary.get("safety_events")
    assert expected_events <= _events(summary), summary.get("safety_events")
    if fault.startswith("motor_stall"):
        # The other joints at rest: a stall reads like frozen encoders (all unchanged).
        assert _events(summary) & {"fault:joint_stall", "fault:following_divergence",
                                   "fault:encoder_frozen"}, summary.get("safety_events")
    assert summary["faulted"] == faulted
    # The truth monitor: no contact, never below the retract threshold unnoticed.
    assert not summary["truth"]["contact"], summary["truth"]
    assert summary["truth"]["unnoticed_unsafe_s"] == 0, summary["truth"]
    if fault.startswith("second_tissue"):
        assert abs(summary["refractive_index"] - 1.0) < 0.01
    if "reflectivity=3" in fault:
        assert summary["step_figures"]["refractive_calibration"]["sweeps"] == 2
    rec = read_recording(out)  # closed properly: footer, every channel readable
    assert rec.has_footer
    assert any(c.topic == "safety_event" for c in rec.channels.values())
    if fault.startswith("encoder_freeze"):
        verify_recording(out)  # a faulted run replays byte for byte too


@pytest.mark.parametrize("argv", [
    ["--inject", "no_such_fault@1"],
    ["--scenario", "/nonexistent/scenario.toml"],
    ["--skip", "teleport"],
    ["--duration", "-1"],
])
def test_bad_input_exits_2(tmp_path, argv, capsys):
    code = main(["run", "--quick", "--no-progress", "--out", str(tmp_path / "x.mcap"), *argv])
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_existing_output_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "exists.mcap"
    out.write_bytes(b"keep me")
    assert main(["run", "--quick", "--no-progress", "--out", str(out)]) == 2
    assert out.read_bytes() == b"keep me"
