"""``capsule-actors reproduce``: the paper's experiments on the simulated eye.

Runs every experiment of :mod:`capsule_actors.lab.experiments` over N seeds and
prints our value beside the paper's, with the project's targets and an
honest PASS/MISS for each. ``--json`` writes the same numbers in SI under the
stable keys documented in the README (section "reproduce JSON"); ``--report``
writes a Markdown report with plots (matplotlib, Agg backend).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

MAX_SEEDS = 1000


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reproduce", help="run the paper's calibration/localisation experiments on the sim eye")
    p.add_argument("--scenario", metavar="FILE", default=None,
                   help="scenario TOML (default: the built-in phantom)")
    p.add_argument("--seeds", type=int, default=10, metavar="N",
                   help="number of seeds (default 10); seed k is the scenario seed + k")
    p.add_argument("--json", metavar="OUT", default=None, help="write the numbers (SI) as JSON")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="write a Markdown report with plots into DIR")
    p.add_argument("--quick", action="store_true",
                   help="smaller experiments (fewer poses/scans): a smoke test, not the targets")
    p.add_argument("--jobs", type=int, default=None, metavar="J",
                   help="worker processes (default: min(2, CPUs)); seeds run in parallel")
    p.add_argument("--no-progress", action="store_true", help="do not show a progress bar")
    p.set_defaults(func=run)


def _fmt_um(v: float) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v * 1e6:7.1f}"


def _fmt(v: float | None, digits: int = 4) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _print_tables(summary: dict[str, Any], console: Any) -> None:
    from rich.table import Table

    dm = summary["distance_models"]
    t = Table(title="Distance models (flat target, 50 um steps) [um]")
    for c in ("model", "RMS", "std", "paper RMS", "paper std"):
        t.add_column(c, justify="right")
    for name in ("threshold", "peak", "edge"):
        r = dm[name]
        t.add_row(name, _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                  _fmt_um(r["paper_rms_m"]), _fmt_um(r["paper_std_m"]))
    t.add_row("precision (edge, fixed pose)", _fmt_um(dm["precision_m"]), "",
              _fmt_um(dm["paper_precision_m"]), "")
    console.print(t)

    t = Table(title="Refractive index (d3 steps 20 x 50 um)")
    for c in ("medium", "nominal", "estimate", "+- (fit)", "|error| %", "paper", "paper err %"):
        t.add_column(c, justify="right")
    for name, r in summary["refractive_index"].items():
        t.add_row(name, _fmt(r["nominal"]), _fmt(r["estimate_mean"]),
                  _fmt(r["uncertainty_mean"]), _fmt(100 * r["abs_error_fraction_mean"], 2),
                  _fmt(r["paper_estimate"], 3), _fmt(100 * r["paper_error_fraction"], 2))
    console.print(t)

    t = Table(title="Calibration and localisation [um]")
    for c in ("quantity", "RMS", "std", "paper RMS", "paper std"):
        t.add_column(c, justify="right")
    for key, label in (("spatial_calibration", "spatial"), ("probe_calibration", "probe")):
        for when in ("before", "after"):
            r = summary[key][when]
            t.add_row(f"{label} calibration {when}", _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                      _fmt_um(r["paper_rms_m"]), _fmt_um(r["paper_std_m"]))
    for region in ("pupillary", "whole"):
        r = summary["localization_air"][region]
        t.add_row(f"localisation air, {region}", _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                  _fmt_um(r["paper_rms_m"]), "")
    for mode in ("without_calibration", "with_calibration"):
        for region in ("pupillary", "whole"):
            r = summary["localization_gel"][mode][region]
            t.add_row(f"gel {mode.replace('_', ' ')}, {region}", _fmt_um(r["rms_m"]),
                      _fmt_um(r["std_m"]), _fmt_um(r["paper_rms_m"]), _fmt_um(r["paper_std_m"]))
    console.print(t)

    t = Table(title="Targets (mean over seeds)")
    for c in ("target", "measured", "limit", "result"):
        t.add_column(c, justify="right")
    for tg in summary["targets"]:
        unit = tg["unit"]
        scale = 1e6 if unit == "um" else 100.0 if unit == "%" else 1.0
        meas = tg["measured"]
        ok = tg["pass"]
        t.add_row(tg["name"], "-" if meas is None else f"{meas * scale:.3g} {unit}",
                  f"{tg['op']} {tg['limit'] * scale:.3g} {unit}",
                  "[green]PASS[/green]" if ok else "[red]MISS[/red]")
    console.print(t)


def _json_ready(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_ready(obj.tolist())
    if isinstance(obj, np.generic):
        return _json_ready(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _run_one(scenario_path: str | None, seed: int, quick: bool) -> dict[str, Any]:
    """One seed in a worker process (module-level so it pickles)."""
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.lab import experiments

    config = experiments.ExperimentConfig.quick() if quick else experiments.ExperimentConfig()
    return experiments.run_seed(load_scenario(scenario_path, seed=seed), config)


def run(args: argparse.Namespace) -> int:
    import os
    from concurrent.futures import ProcessPoolExecutor

    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from capsule_actors.commands._output import check_new_file, check_output_dir, write_new_text
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput
    from capsule_actors.lab import experiments

    if not 1 <= args.seeds <= MAX_SEEDS:
        raise BadInput(f"--seeds: expected 1..{MAX_SEEDS}, got {args.seeds}")
    jobs = min(2, os.cpu_count() or 1) if args.jobs is None else args.jobs
    if not 1 <= jobs <= 64:
        raise BadInput(f"--jobs: expected 1..64, got {jobs}")
    scenario = load_scenario(args.scenario)  # validates the file before any work
    if args.json:
        check_new_file(args.json, "--json")
    if args.report:
        check_output_dir(args.report, "--report", ("report.md",))
    config = experiments.ExperimentConfig.quick() if args.quick else experiments.ExperimentConfig()
    console = Console()
    seeds = [scenario.seed + k for k in range(args.seeds)]
    columns = (TextColumn("{task.description}"), BarColumn(),
               TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn())
    with Progress(*columns, console=console, disable=args.no_progress) as progress:
        if jobs == 1 or len(seeds) == 1:
            task = progress.add_task("reproduce", total=len(seeds) * experiments.N_STAGES)
            runs = []
            for seed in seeds:
                def step(name: str, _seed: int = seed) -> None:
                    progress.update(task, advance=1, description=f"seed {_seed}: {name}")
                runs.append(experiments.run_seed(scenario.with_seed(seed), config, step))
        else:
            task = progress.add_task(f"reproduce ({jobs} processes)", total=len(seeds))
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = [pool.submit(_run_one, args.scenario, seed, args.quick)
                           for seed in seeds]
                for fut in futures:
                    fut.add_done_callback(lambda _f: progress.update(task, advance=1))
                runs = [f.result() for f in futures]
    summary = experiments.summarise(runs)
    summary["scenario"] = args.scenario or "built-in phantom"
    summary["seeds"] = seeds
    summary["quick"] = bool(args.quick)
    _print_tables(summary, console)
    if args.json:
        write_new_text(args.json, json.dumps(_json_ready(summary), indent=2) + "\n", "--json")
        console.print(f"wrote {args.json}")
    if args.report:
        try:
            path = write_report(Path(args.report), summary, runs)
        except OSError as exc:
            raise BadInput(f"--report: cannot write {args.report} ({exc.strerror})") from None
        console.print(f"wrote {path}")
    return 0


# ------------------------------------------------------------------ report


def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _report_tables(summary: dict[str, Any]) -> list[str]:
    lines = ["## Distance models (Table I)", "",
             _md_row(["model", "RMS [um]", "std [um]", "paper RMS [um]", "paper std [um]"]),
             _md_row(["---"] * 5)]
    dm = summary["distance_models"]
    for name in ("threshold", "peak", "edge"):
        r = dm[name]
        lines.append(_md_row([name, _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                              _fmt_um(r["paper_rms_m"]), _fmt_um(r["paper_std_m"])]))
    lines += ["", f"Precision at a fixed pose (edge, std): {_fmt_um(dm['precision_m'])} um "
              f"(paper {_fmt_um(dm['paper_precision_m'])} um).", "",
              "## Refractive index (Table II)", "",
              _md_row(["medium", "nominal", "estimate", "fit +-", "abs error %", "paper",
                       "paper error %"]), _md_row(["---"] * 7)]
    for name, r in summary["refractive_index"].items():
        lines.append(_md_row([name, _fmt(r["nominal"]), _fmt(r["estimate_mean"]),
                              _fmt(r["uncertainty_mean"]),
                              _fmt(100 * r["abs_error_fraction_mean"], 2),
                              _fmt(r["paper_estimate"], 3),
                              _fmt(100 * r["paper_error_fraction"], 2)]))
    lines += ["", "## Calibration and localisation (Tables III-V, Sec. V-B)", "",
              _md_row(["quantity", "RMS [um]", "std [um]", "paper RMS [um]", "paper std [um]"]),
              _md_row(["---"] * 5)]
    for key, label in (("spatial_calibration", "spatial"), ("probe_calibration", "probe")):
        for when in ("before", "after"):
            r = summary[key][when]
            lines.append(_md_row([f"{label} calibration {when}", _fmt_um(r["rms_m"]),
                                  _fmt_um(r["std_m"]), _fmt_um(r["paper_rms_m"]),
                                  _fmt_um(r["paper_std_m"])]))
    for region in ("pupillary", "whole"):
        r = summary["localization_air"][region]
        lines.append(_md_row([f"localisation air, {region}", _fmt_um(r["rms_m"]),
                              _fmt_um(r["std_m"]), _fmt_um(r["paper_rms_m"]), "-"]))
    for mode in ("without_calibration", "with_calibration"):
        for region in ("pupillary", "whole"):
            r = summary["localization_gel"][mode][region]
            lines.append(_md_row([f"gel {mode.replace('_', ' ')}, {region}",
                                  _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                                  _fmt_um(r["paper_rms_m"]), _fmt_um(r["paper_std_m"])]))
    lines += ["", "## Targets", "", _md_row(["target", "measured", "limit", "result"]),
              _md_row(["---"] * 4)]
    for tg in summary["targets"]:
        scale = 1e6 if tg["unit"] == "um" else 100.0 if tg["unit"] == "%" else 1.0
        meas = "-" if tg["measured"] is None else f"{tg['measured'] * scale:.3g} {tg['unit']}"
        lines.append(_md_row([tg["name"], meas, f"{tg['op']} {tg['limit'] * scale:.3g} "
                              f"{tg['unit']}", "PASS" if tg["pass"] else "MISS"]))
    return lines


def _plots(out_dir: Path, summary: dict[str, Any], runs: list[dict[str, Any]]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = []
    fig, ax = plt.subplots(figsize=(5, 3.2))
    models = ("threshold", "peak", "edge")
    data = [np.concatenate([r["distance_models"]["errors_m"][m] for r in runs]) * 1e6
            for m in models]
    ax.boxplot(data, tick_labels=models)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel("distance error [um]")
    ax.set_title("Distance models vs ground truth")
    fig.tight_layout()
    fig.savefig(out_dir / "distance_models.png", dpi=120)
    plt.close(fig)
    names.append("distance_models.png")

    fig, ax = plt.subplots(figsize=(5, 3.2))
    media = list(summary["refractive_index"])
    err = [100 * np.array([r["refractive_index"][m]["error_fraction"] for r in runs])
           for m in media]
    ax.boxplot(err, tick_labels=media)
    ax.axhline(0.5, color="r", ls="--", lw=0.8)
    ax.axhline(-0.5, color="r", ls="--", lw=0.8)
    ax.set_ylabel("index error [%]")
    ax.set_title("Refractive calibration error per medium (target +-0.5 %)")
    fig.tight_layout()
    fig.savefig(out_dir / "refractive_index.png", dpi=120)
    plt.close(fig)
    names.append("refractive_index.png")

    fig, axes = plt.subplots(1, 3, figsize=(10, 3.2))
    panels = (("probe calibration (air)", "probe_calibration", ("before", "after")),
              ("localisation air", "localization_air", ("whole",)),
              ("localisation gel, whole", "localization_gel", ("without_calibration",
                                                               "with_calibration")))
    for ax, (title, key, parts) in zip(axes, panels, strict=True):
        for part in parts:
            vals = np.concatenate([r[key]["errors_m"][part] for r in runs]) * 1e6
            vals = vals[np.isfinite(vals)]
            if vals.size:
                ax.hist(vals, bins=40, alpha=0.6, label=part.replace("_", " "))
        ax.set_xlabel("error [um]")
        ax.set_title(title)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "errors.png", dpi=120)
    plt.close(fig)
    names.append("errors.png")
    return names


def write_report(out_dir: Path, summary: dict[str, Any], runs: list[dict[str, Any]]) -> Path:
    """Write ``report.md`` and its plots into ``out_dir``; returns the report's path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plots = _plots(out_dir, summary, runs)
    lines = ["# capsule-actors reproduce", "",
             f"Scenario: {summary['scenario']}; seeds: {summary['seeds']}"
             f"{' (quick configuration: not the targets)' if summary['quick'] else ''}.", "",
             "Values are means over seeds of per-seed statistics; errors are measured "
             "against the simulation's hidden truth. Paper values from "
             "capsule-cleaning-paper.tex.", ""]
    lines += _report_tables(summary)
    lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
