"""``capsule-actors reproduce``: the paper's experiments on the simulated eye.

Runs every experiment of :mod:`capsule_actors.lab.experiments` over N seeds and
prints our value beside the paper's, with the project's targets and an
honest PASS/MISS for each. ``--json`` prints (``--json-out FILE`` writes) the
same numbers in SI under the schema ``capsule-actors.reproduce/1``, keys in
docs/cli.md; ``--report DIR`` writes a Markdown report with plots (matplotlib,
Agg backend), every file new.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

MAX_SEEDS = 1000
REPORT_PLOTS = ("distance_models.png", "refractive_index.png", "errors.png")
REPORT_FILES = ("report.md", *REPORT_PLOTS)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    p = subparsers.add_parser(
        "reproduce", help="run the paper's calibration/localisation experiments on the sim eye",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", metavar="FILE", default=None,
                   help="scenario TOML (default: the built-in phantom)")
    p.add_argument("--seeds", type=int, default=10, metavar="N",
                   help="number of seeds (default 10); seed k is the scenario seed + k")
    add_json_options(p, "the numbers (SI)")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="write a Markdown report with plots into DIR")
    p.add_argument("--quick", action="store_true",
                   help="smaller experiments (fewer poses/scans): a smoke test, not the targets")
    p.add_argument("--jobs", type=int, default=None, metavar="J",
                   help="worker processes (default: min(2, CPUs)); seeds run in parallel")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (shown only on a terminal, on stderr)")
    p.set_defaults(func=run)


def _fmt_um(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v * 1e6:7.1f}"


def _fmt(v: float | None, digits: int = 4) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _print_tables(summary: dict[str, Any]) -> None:
    from capsule_actors.commands._output import print_table

    dm = summary["distance_models"]
    rows = [[name, _fmt_um(dm[name]["rms_m"]), _fmt_um(dm[name]["std_m"]),
             _fmt_um(dm[name]["paper_rms_m"]), _fmt_um(dm[name]["paper_std_m"])]
            for name in ("threshold", "peak", "edge")]
    rows.append(["precision (edge, fixed pose)", _fmt_um(dm["precision_m"]), "",
                 _fmt_um(dm["paper_precision_m"]), ""])
    print_table("Distance models (flat target, 50 µm steps) [µm]",
                ("model", "RMS", "std", "paper RMS", "paper std"), rows)

    rows = [[name, _fmt(r["nominal"]), _fmt(r["estimate_mean"]), _fmt(r["uncertainty_mean"]),
             _fmt(100 * r["abs_error_fraction_mean"], 2), _fmt(r["paper_estimate"], 3),
             _fmt(100 * r["paper_error_fraction"], 2)]
            for name, r in summary["refractive_index"].items()]
    print_table("Refractive index (d3 steps 20 x 50 µm)",
                ("medium", "nominal", "estimate", "+- (fit)", "|error| %", "paper",
                 "paper err %"), rows)

    rows = []
    for key, label in (("spatial_calibration", "spatial"), ("probe_calibration", "probe")):
        for when in ("before", "after"):
            r = summary[key][when]
            rows.append([f"{label} calibration {when}", _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                         _fmt_um(r["paper_rms_m"]), _fmt_um(r["paper_std_m"])])
    for region in ("pupillary", "whole"):
        r = summary["localization_air"][region]
        rows.append([f"localisation air, {region}", _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                     _fmt_um(r["paper_rms_m"]), ""])
    for mode in ("without_calibration", "with_calibration"):
        for region in ("pupillary", "whole"):
            r = summary["localization_gel"][mode][region]
            rows.append([f"gel {mode.replace('_', ' ')}, {region}", _fmt_um(r["rms_m"]),
                         _fmt_um(r["std_m"]), _fmt_um(r["paper_rms_m"]),
                         _fmt_um(r["paper_std_m"])])
    print_table("Calibration and localisation [µm]",
                ("quantity", "RMS", "std", "paper RMS", "paper std"), rows)

    rows = []
    for tg in summary["targets"]:
        unit = tg["unit"]
        scale = 1e6 if unit == "um" else 100.0 if unit == "%" else 1.0
        shown = "µm" if unit == "um" else unit
        meas = tg["measured"]
        rows.append([tg["name"], "-" if meas is None else f"{meas * scale:.3g} {shown}",
                     f"{tg['op']} {tg['limit'] * scale:.3g} {shown}",
                     "PASS" if tg["pass"] else "MISS"])
    print_table("Targets (mean over seeds)", ("target", "measured", "limit", "result"), rows)


def _run_one(scenario_path: str | None, seed: int, quick: bool) -> dict[str, Any]:
    """One seed in a worker process (module-level so it pickles)."""
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.lab import experiments

    config = experiments.ExperimentConfig.quick() if quick else experiments.ExperimentConfig()
    return experiments.run_seed(load_scenario(scenario_path, seed=seed), config)


def run(args: argparse.Namespace) -> int:
    import os
    from concurrent.futures import ProcessPoolExecutor

    from capsule_actors.commands._output import (
        check_json_out,
        check_output_dir,
        emit_json,
        schema_name,
    )
    from capsule_actors.commands._progress import bar
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput
    from capsule_actors.lab import experiments

    if not 1 <= args.seeds <= MAX_SEEDS:
        raise BadInput(f"--seeds: expected 1..{MAX_SEEDS}, got {args.seeds}")
    jobs = min(2, os.cpu_count() or 1) if args.jobs is None else args.jobs
    if not 1 <= jobs <= 64:
        raise BadInput(f"--jobs: expected 1..64, got {jobs}")
    scenario = load_scenario(args.scenario)  # validates the file before any work
    check_json_out(args)
    if args.report:
        check_output_dir(args.report, "--report", REPORT_FILES)
    config = experiments.ExperimentConfig.quick() if args.quick else experiments.ExperimentConfig()
    seeds = [scenario.seed + k for k in range(args.seeds)]
    with bar(args) as progress:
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
    assert summary.pop("schema") == schema_name("reproduce"), "lab and CLI disagree"
    if not emit_json(args, schema_name("reproduce"), summary):
        _print_tables(summary)
    if args.json_out:
        print(f"wrote {args.json_out}", file=sys.stderr)
    if args.report:
        print(f"wrote {write_report(Path(args.report), summary, runs)}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------ report


def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _report_tables(summary: dict[str, Any]) -> list[str]:
    lines = ["## Distance models (Table I)", "",
             _md_row(["model", "RMS [µm]", "std [µm]", "paper RMS [µm]", "paper std [µm]"]),
             _md_row(["---"] * 5)]
    dm = summary["distance_models"]
    for name in ("threshold", "peak", "edge"):
        r = dm[name]
        lines.append(_md_row([name, _fmt_um(r["rms_m"]), _fmt_um(r["std_m"]),
                              _fmt_um(r["paper_rms_m"]), _fmt_um(r["paper_std_m"])]))
    lines += ["", f"Precision at a fixed pose (edge, std): {_fmt_um(dm['precision_m'])} µm "
              f"(paper {_fmt_um(dm['paper_precision_m'])} µm).", "",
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
              _md_row(["quantity", "RMS [µm]", "std [µm]", "paper RMS [µm]", "paper std [µm]"]),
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
    ax.set_ylabel("distance error [µm]")
    ax.set_title("Distance models vs ground truth")
    fig.tight_layout()
    _save(fig, out_dir / "distance_models.png")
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
    _save(fig, out_dir / "refractive_index.png")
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
        ax.set_xlabel("error [µm]")
        ax.set_title(title)
        ax.legend(fontsize=7)
    fig.tight_layout()
    _save(fig, out_dir / "errors.png")
    names.append("errors.png")
    assert tuple(names) == REPORT_PLOTS, names
    return names


def _save(fig: Any, path: Path) -> None:
    """Save a figure as a new PNG (never over a file, never through a link)."""
    import matplotlib.pyplot as plt

    from capsule_actors.commands._output import open_new

    with open_new(path, "--report", binary=True) as fh:
        fig.savefig(fh, format="png", dpi=120)
    plt.close(fig)


def write_report(out_dir: Path, summary: dict[str, Any], runs: list[dict[str, Any]]) -> Path:
    """Write ``report.md`` and its plots into ``out_dir`` (all new files); returns the
    report's path."""
    from capsule_actors.commands._output import make_output_dir, write_new_text

    make_output_dir(out_dir, "--report")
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
    write_new_text(path, "\n".join(lines) + "\n", "--report")
    return path
