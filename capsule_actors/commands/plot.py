"""``capsule-actors plot FILE -o DIR``: a run's signals over time as one PNG.

Panels (each drawn when its topic is in the recording): tool-to-tissue
distance (tracker readings and the Kalman estimate), d3 measured and
commanded, theta1/theta2, and IOP; procedure steps shaded, supervisor
decisions as vertical lines. Writes ``DIR/timeline.png`` (never overwritten)
and prints its path. ``--start``/``--end`` show only that window (the y axes
scale to it, steps are labelled only where they are in it). The figure is
titled with the recorded scenario and seed.

``plot FILE -o DIR --paper`` also draws the paper's pictures the recording
supports, and ``plot --plan PLAN.json -o DIR`` the trajectory increment
figure from a ``plan --alpha-sweep`` result
(:mod:`capsule_actors.commands._paper`).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

PLOT_NAME = "timeline.png"
# Safety levels drawn, with their colours.
LEVEL_COLOURS = {"warn": "tab:orange", "retract": "tab:red", "fault": "black"}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("plot", help="plot a recording's distance, joints and IOP over time",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", nargs="?", default=None, help="MCAP recording")
    p.add_argument("-o", "--out", required=True, metavar="DIR",
                   help=f"output directory (created if missing; not a symlink); gets "
                        f"{PLOT_NAME}, which must not exist")
    p.add_argument("--start", type=float, default=None, metavar="S",
                   help="first second shown (from the run's start)")
    p.add_argument("--end", type=float, default=None, metavar="S", help="last second shown")
    p.add_argument("--paper", action="store_true",
                   help="also the paper's pictures: tracking, step response, capsule map, "
                        "calibration table")
    p.add_argument("--plan", metavar="PLAN.json", default=None,
                   help="draw alpha.png from a 'plan --alpha-sweep ... --json-out PLAN.json' "
                        "result instead")
    p.add_argument("--step-response", action="store_true",
                   help="draw step_response.png from the lab's closed-loop simulation instead "
                        "(a 200 µm feed-forward step; --scenario, --seed)")
    p.add_argument("--scenario", metavar="FILE", default=None,
                   help="--step-response: scenario TOML (default: the built-in phantom)")
    p.add_argument("--seed", type=int, default=None, help="--step-response: seed override")
    p.set_defaults(func=run)


def _series(rec: Any, topic: str, fields: tuple[str, ...]) -> dict[str, np.ndarray] | None:
    from capsule_actors.commands._timeline import decoded, start_ns

    cids = {cid for cid, ch in rec.channels.items() if ch.topic == topic}
    if not cids:
        return None
    t0 = start_ns(rec)
    rows = [((msg.log_time_ns - t0) / 1e9, *(getattr(m, f) for f in fields))
            for msg, m in decoded(rec, cids)]
    if not rows:
        return None
    cols = list(zip(*rows, strict=True))
    out = {"t": np.asarray(cols[0], dtype=float)}
    out.update({f: np.asarray(c) for f, c in zip(fields, cols[1:], strict=True)})
    return out


def _step_spans(rec: Any) -> list[tuple[float, float, str]]:
    """(start, end, step) for each running step, from the procedure status stream."""
    status = _series(rec, "procedure_status", ("phase", "step"))
    if status is None:
        return []
    spans: list[tuple[float, float, str]] = []
    current: tuple[float, str] | None = None
    for t, step in zip(status["t"], status["step"], strict=True):
        if current is not None and step != current[1]:
            spans.append((current[0], float(t), current[1]))
            current = None
        if current is None and step:
            current = (float(t), str(step))
    if current is not None:
        spans.append((current[0], float(status["t"][-1]), current[1]))
    return spans


def _in_window(series: dict[str, np.ndarray] | None, start_s: float | None,
               end_s: float | None) -> dict[str, np.ndarray] | None:
    """Only the samples inside ``start_s..end_s`` (None: that side open), so the y axes
    scale to what is shown; None when nothing is left."""
    if series is None:
        return None
    t = series["t"]
    keep = np.ones(t.shape, dtype=bool)
    if start_s is not None:
        keep &= t >= start_s
    if end_s is not None:
        keep &= t <= end_s
    if not keep.any():
        return None
    return {k: v[keep] for k, v in series.items()}


def _clip_spans(spans: list[tuple[float, float, str]], start_s: float | None,
                end_s: float | None) -> list[tuple[float, float, str]]:
    """Step spans cut to the window; spans wholly outside it are dropped."""
    lo = -math.inf if start_s is None else start_s
    hi = math.inf if end_s is None else end_s
    return [(max(a, lo), min(b, hi), step) for a, b, step in spans if b >= lo and a <= hi]


def title_of(rec: Any) -> str:
    """"<eye kind> (<medium>), seed N" from the recording's run metadata."""
    meta = rec.metadata.get("capsule_actors.run", {})
    try:
        config = json.loads(meta.get("config", "{}"))
        eye = config["scenario"]["eye"]
        scenario = f"{eye['kind']} ({eye['medium']})"
    except (ValueError, KeyError, TypeError):
        scenario = "unknown scenario"
    return f"{scenario}, seed {meta.get('seed', '?')}"


def draw(rec: Any, path: Path, start_s: float | None = None, end_s: float | None = None) -> int:
    """Draw the panels into ``path`` (only ``start_s..end_s`` if given); returns
    how many panels were drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(topic: str, fields: tuple[str, ...]) -> dict[str, np.ndarray] | None:
        return _in_window(_series(rec, topic, fields), start_s, end_s)

    dist = series("distance", ("distance_m", "found"))
    est = series("distance_estimate", ("distance_m",))
    joints = series("joint_state", ("theta1_rad", "theta2_rad", "d3_m"))
    cmd = series("robot_command", ("d3_m",))
    iop = series("pressure", ("iop_pa",))
    safety = series("safety_event", ("level", "reason"))
    panels = [p for p in ("distance", "d3", "angles", "iop")
              if {"distance": dist or est, "d3": joints, "angles": joints, "iop": iop}[p]]
    if not panels:
        return 0
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(11, 2.3 * len(panels) + 0.9),
                             squeeze=False)
    ax_of = dict(zip(panels, axes[:, 0], strict=True))
    if "distance" in ax_of:
        ax = ax_of["distance"]
        if dist is not None:
            found = dist["found"].astype(bool)
            ax.plot(dist["t"][found], dist["distance_m"][found] * 1e3, ".", ms=1.5,
                    color="tab:gray", label="tracker")
        if est is not None:
            ax.plot(est["t"], est["distance_m"] * 1e3, lw=0.8, color="tab:blue",
                    label="Kalman estimate")
        ax.set_ylabel("distance (mm)")
        ax.legend(loc="upper right", fontsize=7)
    if joints is not None:
        ax = ax_of["d3"]
        ax.plot(joints["t"], joints["d3_m"] * 1e3, lw=0.8, label="measured")
        if cmd is not None:
            ax.plot(cmd["t"], cmd["d3_m"] * 1e3, lw=0.6, ls="--", drawstyle="steps-post",
                    label="commanded")
        ax.set_ylabel("d3 (mm)")
        ax.legend(loc="upper right", fontsize=7)
        ax = ax_of["angles"]
        ax.plot(joints["t"], np.degrees(joints["theta1_rad"]), lw=0.8, label="theta1")
        ax.plot(joints["t"], np.degrees(joints["theta2_rad"]), lw=0.8, label="theta2")
        ax.set_ylabel("angle (deg)")
        ax.legend(loc="upper right", fontsize=7)
    if iop is not None:
        ax_of["iop"].plot(iop["t"], iop["iop_pa"] / 133.322, lw=0.8)
        ax_of["iop"].set_ylabel("IOP (mmHg)")
    spans = _clip_spans(_step_spans(rec), start_s, end_s)
    for i, (a, b, step) in enumerate(spans):
        for ax in axes[:, 0]:
            ax.axvspan(a, b, color="0.9" if i % 2 else "0.96", zorder=0)
        axes[0, 0].text(0.5 * (a + b), 1.02, step, transform=axes[0, 0].get_xaxis_transform(),
                        ha="center", va="bottom", fontsize=6, rotation=20)
    if safety is not None:
        for t, level in zip(safety["t"], safety["level"], strict=True):
            colour = LEVEL_COLOURS.get(str(level))
            if colour is not None:
                for ax in axes[:, 0]:
                    ax.axvline(t, color=colour, lw=0.6, alpha=0.8)
    axes[-1, 0].set_xlabel("time from start (s)")
    if start_s is not None or end_s is not None:
        axes[-1, 0].set_xlim(start_s, end_s)
    fig.suptitle(title_of(rec), fontsize=9)
    fig.tight_layout()
    from capsule_actors.commands._output import open_new

    with open_new(path, "-o", binary=True) as fh:  # never over a file, never through a link
        fig.savefig(fh, format="png", dpi=130)
    plt.close(fig)
    return len(panels)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_output_dir, make_output_dir
    from capsule_actors.commands._progress import activity
    from capsule_actors.errors import BadInput
    from capsule_actors.runtime.reading import read_recording

    for flag, value in (("--start", args.start), ("--end", args.end)):
        if value is not None and not math.isfinite(value):
            raise BadInput(f"{flag}: {value} is not a finite number of seconds")
    if args.start is not None and args.end is not None and not args.start < args.end:
        raise BadInput(f"--start {args.start} must be before --end {args.end}")
    if args.plan is not None:
        return _plan_figure(args)
    if args.step_response:
        return _step_figure(args)
    if args.scenario is not None or args.seed is not None:
        raise BadInput("--scenario and --seed go with --step-response (a recording has its own)")
    if args.file is None:
        raise BadInput("which recording? (plot FILE -o DIR, or plot --plan PLAN.json -o DIR)")
    from capsule_actors.commands._paper import FIGURES, draw_recording

    out = check_output_dir(args.out, "-o", (PLOT_NAME, *(FIGURES if args.paper else ())))
    with activity(args, f"reading {args.file}"):
        rec = read_recording(args.file)
    make_output_dir(out, "-o")
    path = out / PLOT_NAME
    with activity(args, f"drawing {path}"):
        drawn_panels = draw(rec, path, args.start, args.end)
    if drawn_panels == 0:
        if args.start is not None or args.end is not None:
            raise BadInput(f"{args.file}: no distance, joint or IOP samples between --start "
                           f"{args.start} and --end {args.end}; nothing to plot")
        raise BadInput(f"{args.file}: none of distance, distance_estimate, joint_state, "
                       "pressure is recorded; nothing to plot")
    print(path)
    if args.paper:
        with activity(args, f"drawing the paper's pictures into {out}"):
            drawn = draw_recording(rec, out, title_of(rec))
        for name in FIGURES:
            print(out / name if name in drawn else f"{out / name}: not drawn (the recording "
                  "lacks what it needs)")
    return 0


def _step_figure(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_output_dir
    from capsule_actors.commands._paper import draw_step, simulate_step
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput

    if args.file is not None or args.paper or args.start is not None or args.end is not None:
        raise BadInput("--step-response simulates (no recording, --paper, --start or --end)")
    scenario = load_scenario(args.scenario, seed=args.seed)
    out = check_output_dir(args.out, "-o", ("step_response.png",))
    try:
        sim = simulate_step(scenario)
    except ValueError as exc:
        raise BadInput(f"--step-response: {exc}") from None
    from capsule_actors.commands._output import make_output_dir

    make_output_dir(out, "-o")
    title = f"{scenario.eye.kind} ({scenario.eye.medium}), seed {scenario.seed}"
    figures = draw_step(sim, out / "step_response.png", title)
    print(out / "step_response.png")
    print(json.dumps(figures, indent=1))
    return 0


def _plan_figure(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_output_dir
    from capsule_actors.commands._paper import draw_alpha
    from capsule_actors.errors import BadInput

    if args.file is not None or args.paper or args.start is not None or args.end is not None:
        raise BadInput("--plan draws from a plan result alone (no recording, --paper, "
                       "--start or --end)")
    try:
        with open(args.plan, encoding="utf-8") as fh:
            plan = json.load(fh)
        if not isinstance(plan, dict):
            raise ValueError("not a JSON object")
        alphas = plan["alphas"]
        if not alphas or not all("alpha_deg" in r and "tour_cost" in r for r in alphas):
            raise ValueError("no alpha records")
    except OSError as exc:
        raise BadInput(f"--plan {args.plan}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise BadInput(f"--plan {args.plan}: not a 'plan --json-out' result ({exc})") from None
    from capsule_actors.commands._output import make_output_dir

    out = check_output_dir(args.out, "-o", ("alpha.png",))
    make_output_dir(out, "-o")
    draw_alpha(plan, out / "alpha.png")
    print(out / "alpha.png")
    return 0
