"""Campaign cases: reproducible from (seed, index), plausible, runnable; rows and the report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from capsule_actors.drivers.sim.faults import FAULT_KINDS, parse_inject
from capsule_actors.drivers.sim.scenario import builtin_table, scenario_from_dict

from capsule_actors.commands import _campaign_exec as ex
from capsule_actors.commands import _campaign_report as rep
from capsule_actors.errors import BadInput
from capsule_actors.lab.campaign import (
    PERTURBATIONS,
    CampaignSpec,
    make_case,
    run_argv,
)


def test_a_case_is_a_function_of_seed_and_index() -> None:
    spec = CampaignSpec(seed=11, max_faults=3)
    a, b = make_case(spec, 5), make_case(spec, 5)
    assert a == b
    assert make_case(spec, 6) != a
    assert make_case(CampaignSpec(seed=12, max_faults=3), 5) != a


def test_cases_are_valid_scenarios_within_the_documented_ranges() -> None:
    spec = CampaignSpec(seed=3, max_faults=4)
    for i in range(40):
        case = make_case(spec, i)
        scenario_from_dict(case.scenario_table)  # raises on an impossible eye
        base = builtin_table(case.scenario_name)
        for p in PERTURBATIONS:
            moved = case.perturbed.get(f"{p.section}.{p.key}")
            was = base.get(p.section, {}).get(p.key)
            if moved is None or was is None:
                continue
            for m, w in zip(moved if isinstance(moved, list) else [moved],
                            was if isinstance(was, list) else [was], strict=True):
                assert abs(m - w) <= abs(w) * p.rel + p.abs + 1e-9, (p.key, m, w)
        assert len(case.faults) <= 4
        for text in case.faults:
            fault = parse_inject(text)  # every drawn fault parses as --inject would
            assert fault.kind in FAULT_KINDS
            assert fault.at_s >= 0.0
            assert fault.duration_s > 0.0


def test_later_faults_sometimes_land_during_recovery_from_the_previous() -> None:
    spec = CampaignSpec(seed=5, max_faults=2)
    gaps = []
    for i in range(200):
        faults = [parse_inject(t) for t in make_case(spec, i).faults]
        if len(faults) == 2:
            gaps.append(faults[1].at_s - (faults[0].at_s + faults[0].duration_s))
    assert any(0.0 <= g <= 3.0 for g in gaps)
    assert any(g > 3.0 or g < 0.0 for g in gaps)


def test_air_keeps_its_index_and_the_gel_index_moves() -> None:
    spec = CampaignSpec(seed=2, scenarios=("phantom", "pig"))
    for i in range(20):
        case = make_case(spec, i)
        n = case.perturbed.get("eye.medium_index")
        if case.scenario_name == "phantom":
            assert n is None
        else:
            assert n is not None
            assert abs(n - 1.384) <= 0.01 + 1e-9


def test_run_argv_replays_the_case_by_hand() -> None:
    spec = CampaignSpec(seed=1, quick=True, skip=("cleaning",), duration_s=30.0,
                        weaken=("gated_hold_count=1000",))
    case = make_case(spec, 0)
    argv = run_argv(case, "c.toml", "r.mcap", spec)
    assert argv[:3] == ["run", "--scenario", "c.toml"]
    assert argv[argv.index("--seed") + 1] == str(case.run_seed)
    assert "--quick" in argv
    assert argv[argv.index("--skip") + 1] == "cleaning"
    assert argv[argv.index("--duration") + 1] == "30"
    assert argv.count("--inject") == len(case.faults)
    assert argv[argv.index("--test-weaken-supervisor") + 1] == "gated_hold_count=1000"


def test_spec_errors_are_one_line_bad_input() -> None:
    with pytest.raises(ValueError, match="max_faults"):
        CampaignSpec(seed=1, max_faults=99)
    with pytest.raises(ValueError, match="unknown"):
        CampaignSpec(seed=1, fault_kinds=("nosuch",))


def _row(index: int, min_um: float | None, unnoticed: float | None = 0.0,
         code: int = 0) -> dict:
    case = make_case(CampaignSpec(seed=1, max_faults=1), index)
    stdout = json.dumps({"phase": "done", "steps": {}, "faulted": False, "safety_events": {},
                         "truth": {"min_distance_um": min_um, "unnoticed_unsafe_s": unnoticed},
                         "safety_decisions": [{"t_s": 200.0, "level": "warn",
                                               "reason": "distance_low"}]})
    return ex.evaluate(case, code, stdout, "")


def test_a_row_says_contact_unnoticed_time_and_time_to_safe_state() -> None:
    row = _row(1, -5.0, 0.2, code=1)
    assert row["contact"] is True
    assert row["unnoticed_unsafe_s"] == 0.2
    for reaction in row["reactions"]:
        assert reaction["level"] == "warn"
        assert reaction["time_to_safe_s"] == pytest.approx(200.0 - reaction["at_s"])
    broken = ex.evaluate(make_case(CampaignSpec(seed=1), 0), 2, "", "run: error: bad thing\n")
    assert broken["error"] == "run: error: bad thing"
    assert broken["true_min_distance_um"] is None


def test_a_torn_last_row_is_cut_off_on_resume(tmp_path: Path) -> None:
    results = tmp_path / "results.jsonl"
    good = json.dumps(_row(0, 900.0)) + "\n"
    results.write_text(good + good.replace('"index": 0', '"index": 1') + '{"index": 2, "ca')
    assert ex.finished_indices(results) == {0, 1}
    assert results.read_text().endswith("\n")
    results.write_text(good + "nonsense\n")
    with pytest.raises(BadInput, match="not a campaign row"):
        ex.finished_indices(results)


def test_the_report_exits_1_on_contact_or_unnoticed_time(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    safe = [_row(i, 800.0 + i) for i in range(5)]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in safe))
    assert rep.report(tmp_path, "results.jsonl") == 0
    assert "runs with contact (true distance <= 0) | 0" in capsys.readouterr().out
    assert (tmp_path / "min_distance.png").stat().st_size > 1000
    unsafe = [*safe, _row(9, 300.0, unnoticed=0.05)]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in unsafe))
    assert rep.report(tmp_path, "results.jsonl") == 1
    text = (tmp_path / "report.md").read_text()
    assert "runs with unnoticed unsafe time | 1" in text
    assert "| 9 |" in text  # among the closest cases


REDUCED = ["--skip", "registration", "--skip", "pc_modelling", "--skip", "fiber_offset",
           "--skip", "equatorial_scan", "--skip", "model_update", "--skip", "cleaning",
           "--duration", "2.5", "--scenario", "phantom", "--max-faults", "1",
           "--workers", "2", "--no-progress"]
SAME = ("index", "exit_code", "phase", "steps", "true_min_distance_um", "reactions", "case",
        "recording_sha256")


def _campaign(*argv: str) -> int:
    from capsule_actors.cli import main

    return main(["campaign", *argv])


def _table(out: Path) -> list[dict]:
    rows = rep.load_rows(out / "results.jsonl")
    return [{k: r.get(k) for k in SAME} for r in rows]


def test_a_local_cluster_campaign_resumes_to_the_same_table(tmp_path: Path) -> None:
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert _campaign("--runs", "2", "--out", str(whole), *REDUCED) == 0
    assert _campaign("--runs", "1", "--out", str(part), *REDUCED) == 0
    # Resuming a campaign stopped after one case runs only the second.
    assert _campaign("--runs", "2", "--out", str(part), "--resume", *REDUCED) == 0
    assert _table(part) == _table(whole)
    rows = rep.load_rows(whole / "results.jsonl")
    assert {r["exit_code"] for r in rows} == {1}  # --duration cut every run short
    assert all(r["simulated_s"] == pytest.approx(2.5, abs=0.1) for r in rows)
    kept = [r for r in rows if r["recording"]]
    assert kept
    assert all(r["verify_exit"] == 0 for r in kept)
    # Resuming with other settings would mix two campaigns in one table.
    assert _campaign("--runs", "2", "--out", str(part), "--resume", *REDUCED, "--seed", "9") == 2

