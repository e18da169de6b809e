"""``capsule-actors plot FILE -o DIR``: a run's signals over time as one PNG.

Panels (each drawn when its topic is in the recording): tool-to-tissue
distance (tracker readings and the Kalman estimate), d3 measured and
commanded, theta1/theta2, and IOP; procedure steps shaded, supervisor
decisions as vertical lines. Writes ``DIR/timeline.png`` (never overwritten)
and prints its path.
"""

from __future__ import annotations

import argparse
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
    p.add_argument("file", help="MCAP recording")
    p.add_argument("-o", "--out", required=True, metavar="DIR",
                   help=f"output directory (created if missing; not a symlink); gets "
                        f"{PLOT_NAME}, which must not exist")
    p.add_argument("--start", type=float, default=None, metavar="S",
                   help="first second shown (from the run's start)")
    p.add_argument("--end", type=float, default=None, metavar="S", help="last second shown")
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


def draw(rec: Any, path: Path, start_s: float | None = None, end_s: float | None = None) -> int:
    """Draw the panels into ``path`` (x range ``start_s..end_s`` if given); returns
    how many panels were drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dist = _series(rec, "distance", ("distance_m", "found"))
    est = _series(rec, "distance_estimate", ("distance_m",))
    joints = _series(rec, "joint_state", ("theta1_rad", "theta2_rad", "d3_m"))
    cmd = _series(rec, "robot_command", ("d3_m",))
    iop = _series(rec, "pressure", ("iop_pa",))
    safety = _series(rec, "safety_event", ("level", "reason"))
    panels = [p for p in ("distance", "d3", "angles", "iop")
              if {"distance": dist or est, "d3": joints, "angles": joints, "iop": iop}[p]]
    if not panels:
        return 0
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(11, 2.3 * len(panels) + 0.6),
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
    spans = _step_spans(rec)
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
    out = check_output_dir(args.out, "-o", (PLOT_NAME,))
    with activity(args, f"reading {args.file}"):
        rec = read_recording(args.file)
    make_output_dir(out, "-o")
    path = out / PLOT_NAME
    with activity(args, f"drawing {path}"):
        drawn = draw(rec, path, args.start, args.end)
    if drawn == 0:
        raise BadInput(f"{args.file}: none of distance, distance_estimate, joint_state, "
                       "pressure is recorded; nothing to plot")
    print(path)
    return 0
