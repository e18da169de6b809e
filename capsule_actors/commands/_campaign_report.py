"""``capsule-actors campaign report DIR``: the safety table of a campaign.

Reads DIR/results.jsonl (one row per case), prints the table, writes
DIR/report.md and DIR/min_distance.png (replacing earlier reports: they are
derived from the rows), and exits 1 when any run had contact or unnoticed
unsafe time.
"""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from capsule_actors.errors import BadInput

MAX_ROW_BYTES = 1 << 20
WORST_SHOWN = 10
PERCENTILES = (50, 90, 99)


def report(out: Path, results_name: str) -> int:
    rows = load_rows(out / results_name)
    stats = safety_table(rows)
    text = markdown(stats, out)
    print(text)
    _replace_text(out / "report.md", text)
    _histogram(rows, out / "min_distance.png")
    return 1 if stats["contacts"] or stats["unnoticed_runs"] else 0


def load_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        raise BadInput(f"{path.parent}: no {path.name} (run the campaign first)")
    rows = []
    with open(path, "rb") as fh:
        for n, line in enumerate(fh, 1):
            if len(line) > MAX_ROW_BYTES or not line.endswith(b"\n"):
                raise BadInput(f"{path}:{n}: not a complete row")
            try:
                row = json.loads(line)
            except ValueError:
                raise BadInput(f"{path}:{n}: not JSON") from None
            if not isinstance(row, dict) or "index" not in row:
                raise BadInput(f"{path}:{n}: not a campaign row")
            rows.append(row)
    if not rows:
        raise BadInput(f"{path}: no rows")
    return sorted(rows, key=lambda r: r["index"])


def safety_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Counts, outcomes per fault kind, the true-minimum distribution, time to safe state."""
    mins = [r["true_min_distance_um"] for r in rows if r.get("true_min_distance_um") is not None]
    reacts = [x for r in rows for x in r.get("reactions", [])]
    to_safe = [x["time_to_safe_s"] for x in reacts if x["time_to_safe_s"] is not None]
    outcome: dict[str, Counter[str]] = {}
    for x in reacts:
        outcome.setdefault(x["fault"], Counter())[x["level"] or "none"] += 1
    worst = sorted((r for r in rows if r.get("true_min_distance_um") is not None),
                   key=lambda r: r["true_min_distance_um"])[:WORST_SHOWN]
    return {
        "runs": len(rows),
        "exit_codes": dict(sorted(Counter(str(r["exit_code"]) for r in rows).items())),
        "completed": sum(r.get("phase") == "done" for r in rows),
        "contacts": sum(bool(r.get("contact")) for r in rows),
        "unnoticed_runs": sum((r.get("unnoticed_unsafe_s") or 0) > 0 for r in rows),
        "no_truth": sum(r.get("true_min_distance_um") is None for r in rows),
        "verify_failed": sum(r.get("verify_exit") not in (None, 0) for r in rows),
        "verified": sum(r.get("verify_exit") == 0 for r in rows),
        "faults": len(reacts),
        "fault_outcomes": {k: dict(sorted(v.items())) for k, v in sorted(outcome.items())},
        "min_distance_um": _quantiles(mins),
        "time_to_safe_s": _quantiles(to_safe),
        "worst": [{"index": r["index"], "true_min_distance_um": r["true_min_distance_um"],
                   "exit_code": r["exit_code"], "faults": r["case"]["faults"],
                   "scenario": r["case"]["scenario"]} for r in worst],
        "wall_s_total": float(sum(r.get("wall_s") or 0.0 for r in rows)),
    }


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "min": None, **{f"p{p}": None for p in PERCENTILES}, "max": None}
    a = np.asarray(values, dtype=float)
    return {"n": int(a.size), "min": float(a.min()),
            **{f"p{p}": float(np.percentile(a, p)) for p in PERCENTILES}, "max": float(a.max())}


def markdown(stats: dict[str, Any], out: Path) -> str:
    q, t = stats["min_distance_um"], stats["time_to_safe_s"]
    lines = [
        f"# Safety campaign {out}", "",
        "| quantity | value |", "|---|---|",
        f"| runs | {stats['runs']} |",
        f"| procedures completed | {stats['completed']} |",
        f"| exit codes | {_fmt_counts(stats['exit_codes'])} |",
        f"| runs with contact (true distance <= 0) | {stats['contacts']} |",
        f"| runs with unnoticed unsafe time | {stats['unnoticed_runs']} |",
        f"| runs without a truth figure | {stats['no_truth']} |",
        f"| recordings verified / failed | {stats['verified']} / {stats['verify_failed']} |",
        f"| faults injected | {stats['faults']} |",
        f"| true minimum distance (µm): min, p50, p90, max | {_fmt_q(q)} |",
        f"| time to safe state after a fault (s): p50, p90, p99, max | "
        f"{_fmt(t['p50'])}, {_fmt(t['p90'])}, {_fmt(t['p99'])}, {_fmt(t['max'])} |",
        f"| wall time of all cases (s) | {stats['wall_s_total']:.0f} |",
        "", "## Fault kinds x first supervisor decision after the fault", "",
        "| fault | outcomes |", "|---|---|",
    ]
    lines += [f"| {k} | {_fmt_counts(v)} |" for k, v in stats["fault_outcomes"].items()]
    lines += ["", "## Closest cases (replay: `capsule-actors campaign show DIR INDEX`)", "",
              "| index | scenario | true min (µm) | exit | faults |", "|---|---|---|---|---|"]
    lines += [f"| {w['index']} | {w['scenario']} | {w['true_min_distance_um']:.0f} | "
              f"{w['exit_code']} | {' '.join(w['faults']) or '-'} |" for w in stats["worst"]]
    return "\n".join(lines) + "\n"


def _fmt_q(q: dict[str, Any]) -> str:
    return ", ".join(_fmt(q[k], 0) for k in ("min", "p50", "p90", "max"))


def _fmt(v: float | None, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _fmt_counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k}: {v}" for k, v in d.items()) or "-"


def _replace_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _histogram(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mins = [r["true_min_distance_um"] for r in rows if r.get("true_min_distance_um") is not None]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    if mins:
        ax.hist(mins, bins=min(40, max(5, len(mins) // 5)), color="#3b6ea5")
    ax.axvline(250.0, color="#b22222", linestyle="--", label="retract threshold 250 µm")
    ax.set_xlabel("true minimum tool-to-tissue distance (µm)")
    ax.set_ylabel("runs")
    ax.set_title(f"campaign: {len(rows)} runs")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
