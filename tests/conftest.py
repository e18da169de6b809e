"""Shared fixtures. Runtime fixtures are prefixed ``runtime_`` to stay out of others' way."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def runtime_golden() -> Path:
    """The committed golden recording of the demo graph."""
    path = ROOT / "recordings" / "demo.mcap"
    assert path.is_file(), path
    return path


@pytest.fixture(scope="session")
def viz_short_run(tmp_path_factory) -> Path:
    """A short recorded procedure shared by the Foxglove and figure tests: ``run
    --quick`` seed 3 with registration, the V-scan model and the cleaning sweep
    (refractive calibration, fibre offset and scan skipped; ~50 s CPU)."""
    import json

    from capsule_actors.cli import main

    where = tmp_path_factory.mktemp("viz")
    out, summary = where / "short.mcap", where / "short.json"
    code = main(["run", "--quick", "--no-progress", "--seed", "3",
                 "--skip", "refractive_calibration", "--skip", "fiber_offset",
                 "--skip", "equatorial_scan", "--out", str(out), "--json-out", str(summary)])
    # The figures need a completed procedure, not a safe one: the truth monitor's
    # verdict (exit 1 on the shaft's contact with the rhexis rim, #11) is its own test.
    outcome = json.loads(summary.read_text())
    assert outcome["phase"] == "done", (code, outcome["phase"], outcome.get("abort_reason"))
    assert code in (0, 1)
    return out
