"""``plot``: the window fix, and the paper's pictures from a recording and a plan.

The recording is the session's short procedure (``viz_short_run``, conftest.py).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import warnings

import numpy as np
import pytest

from capsule_actors.cli import main
from capsule_actors.commands._paper import SETTLE_BAND_M, step_figures
from capsule_actors.commands.plot import _clip_spans, _in_window, _series, _step_spans, title_of
from capsule_actors.runtime.reading import read_recording


def _main(*argv: str) -> tuple[int, str]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(list(argv))
    return code, buf.getvalue()


def test_step_figures_of_a_first_order_recovery():
    tau_s, peak_m = 0.3, 400e-6
    t = np.linspace(0.0, 3.0, 30_001)
    f = step_figures(t, -peak_m * np.exp(-t / tau_s))
    assert f["peak_error_um"] == pytest.approx(-400.0)
    assert f["peak_time_s"] == 0.0
    assert f["recovery_s"] == pytest.approx(tau_s * math.log(10.0), abs=2e-4)
    assert f["overshoot_um"] == 0.0
    assert f["settling_time_s"] == pytest.approx(tau_s * math.log(peak_m / SETTLE_BAND_M),
                                                 abs=2e-4)
    # a loop that overshoots: the error crosses zero and comes back
    g = step_figures(t, -peak_m * np.exp(-t / tau_s) * np.cos(2 * np.pi * t))
    assert g["overshoot_um"] > 50.0
    with pytest.raises(ValueError, match="t_s, error_m"):
        step_figures(t, t[:-1])


def test_window_keeps_only_what_is_shown(viz_short_run):
    rec = read_recording(viz_short_run)
    est = _series(rec, "distance_estimate", ("distance_m",))
    assert est is not None
    a, b = float(est["t"][len(est["t"]) // 2]), float(est["t"][-1]) - 1.0
    part = _in_window(est, a, b)
    assert part is not None
    assert part["t"].min() >= a and part["t"].max() <= b
    assert part["distance_m"].size < est["distance_m"].size
    assert _in_window(est, b + 1e6, None) is None
    spans = _step_spans(rec)
    clipped = _clip_spans(spans, a, b)
    assert clipped and all(a <= s <= e <= b for s, e, _ in clipped)
    assert len(clipped) < len(spans)  # the steps before the window get no label


def test_plot_window_draws_without_warnings(viz_short_run, tmp_path):
    rec = read_recording(viz_short_run)
    est = _series(rec, "distance_estimate", ("distance_m",))
    assert est is not None
    end = float(est["t"][-1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code, _ = _main("plot", str(viz_short_run), "-o", str(tmp_path / "w"),
                           "--start", f"{end - 8:.1f}", "--end", f"{end - 2:.1f}")
    assert code == 0
    assert (tmp_path / "w" / "timeline.png").stat().st_size > 10_000
    assert title_of(rec) == "phantom (air), seed 3"
    # a window with nothing in it is one line, exit 2
    assert main(["plot", str(viz_short_run), "-o", str(tmp_path / "e"), "--start", "1e7"]) == 2


def test_paper_figures_from_a_recording(viz_short_run, tmp_path):
    out = tmp_path / "paper"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code, _ = _main("plot", str(viz_short_run), "-o", str(out), "--paper")
    assert code == 0
    for name in ("timeline.png", "tracking.png", "capsule_map.png"):
        assert (out / name).stat().st_size > 20_000, name
    table = (out / "calibration.md").read_text(encoding="utf-8")
    assert "phantom (air), seed 3" in table
    assert "| fiber_offset | d_tip (mm) | — | -0.3000 |" in table  # skipped; the truth beside
    row = next(line for line in table.splitlines() if "residual RMS, plain" in line)
    assert float(row.split("|")[3]) > 0
    # the same directory again would overwrite them: refused
    assert main(["plot", str(viz_short_run), "-o", str(out), "--paper"]) == 2


def test_alpha_figure_from_a_plan(tmp_path, capsys):
    plan = tmp_path / "plan.json"
    assert main(["plan", "--alpha-sweep", "3,5", "--no-map", "--json-out", str(plan)]) == 0
    capsys.readouterr()
    code, _ = _main("plot", "--plan", str(plan), "-o", str(tmp_path / "a"))
    assert code == 0
    assert (tmp_path / "a" / "alpha.png").stat().st_size > 20_000
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"alphas": []}))
    assert main(["plot", "--plan", str(bad), "-o", str(tmp_path / "b")]) == 2
    assert "not a 'plan --json-out' result" in capsys.readouterr().err
