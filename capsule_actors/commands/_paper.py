"""The paper's pictures from a recording (``plot F --paper``) and a plan (``plot --plan``).

From a recorded procedure, each drawn when the recording has what it needs:

* ``tracking.png``: the distance held at the set-point during the cleaning
  sweep (tracker and Kalman estimate) with the error in µm below, the
  paper's mean error with control (47 µm) and without (763 µm) overlaid
  (paper Sec. VI-D, Fig. ascan_cleaning_tracking);
* ``capsule_map.png``: sections through the capsule of the V-scan model and
  the model after the equatorial update against the true capsule of the
  recorded scenario (simulator truth, evaluation only), with the V-scan cloud
  and the intraocular points near each plane;
* ``calibration.md``: the calibration results of the step reports beside
  the paper's (Tables II, III-V, Sec. V-B).

From ``plan --alpha-sweep ... --json-out PLAN.json``: ``alpha.png``, tour cost,
planning time and scan duration, and the localisation error against the
trajectory increment α (paper Fig. tsp_time_distance; 53 µm at α = 3°).

``plot --step-response [--scenario F] -o DIR``: ``step_response.png``, the
distance loop's answer to a 200 µm step in the feed-forward (a recorded run
has no step: the sweep starts on the set-point), from the closed-loop
simulation of the lab, observer, PI and open loop.

Every figure is titled with the scenario and seed; distances in µm carry the
µ sign.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

PAPER_TRACKING_WITH_CONTROL_UM = 47.0  # paper Sec. VI-D
PAPER_TRACKING_WITHOUT_CONTROL_UM = 763.0
PAPER_LOCALISATION_UM = 53.0  # paper Sec. VII: localisation accuracy at alpha = 3 deg
PAPER_ALPHA_DEG = 3.0
STEP_M = 200e-6  # step response: the insertion set-points jump by 200 um ...
STEP_BEFORE_S = 0.5  # ... 0.5 s into the section, which runs 3 s after the step
STEP_AFTER_S = 3.0
STEP_LEAD_IN_S = 2.0  # the loop converges on the section's start first
SETTLE_BAND_M = 20e-6  # "settled": within 20 um of the set-point from then on
SECTION_HALF_WIDTH_M = 0.15e-3  # points within 0.15 mm of a section plane are drawn
FIGURES = ("tracking.png", "capsule_map.png", "calibration.md")


@dataclass(frozen=True)
class Follow:
    """One ``follow`` request of the recording: its window and set-point."""

    start_s: float
    end_s: float
    setpoint_m: float
    distance_control: bool


def _follows(rec: Any) -> list[Follow]:
    from capsule_actors.commands.plot import _series

    req = _series(rec, "motion_request", ("request_id", "mode", "setpoint_m",
                                          "distance_control"))
    st = _series(rec, "motion_status", ("request_id", "state"))
    if req is None:
        return []
    ends: dict[int, float] = {}
    if st is not None:
        for t, rid, state in zip(st["t"], st["request_id"], st["state"], strict=True):
            if state != "arrived":
                ends.setdefault(int(rid), float(t))
    out = []
    for t, rid, mode, sp, dc in zip(req["t"], req["request_id"], req["mode"],
                                    req["setpoint_m"], req["distance_control"], strict=True):
        if mode == "follow" and int(rid) in ends:
            out.append(Follow(float(t), ends[int(rid)], float(sp), bool(dc)))
    return out


def _window(series: dict[str, np.ndarray] | None, a: float, b: float
            ) -> dict[str, np.ndarray] | None:
    from capsule_actors.commands.plot import _in_window

    return _in_window(series, a, b)


def _save(fig: Any, path: Path) -> None:
    from capsule_actors.commands._output import open_new

    with open_new(path, "-o", binary=True) as fh:  # never over a file, never through a link
        fig.savefig(fh, format="png", dpi=130)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_tracking(rec: Any, path: Path, title: str) -> bool:
    from capsule_actors.commands.plot import _series

    follows = _follows(rec)
    closed = [f for f in follows if f.distance_control]
    if not closed:
        return False
    dist = _series(rec, "distance", ("distance_m", "found"))
    est = _series(rec, "distance_estimate", ("distance_m",))
    plt = _plt()
    fig, (ax, ax_e) = plt.subplots(2, 1, sharex=True, figsize=(10, 6),
                                   gridspec_kw={"height_ratios": [3, 2]})
    passes = [(closed[0], "with distance control", "tab:blue")]
    open_loop = [f for f in follows if not f.distance_control]
    if open_loop:
        passes.append((open_loop[0], "without control (open loop)", "tab:red"))
    for f, label, colour in passes:
        d = _window(dist, f.start_s, f.end_s)
        if d is None:
            continue
        found = d["found"].astype(bool)
        t = d["t"][found] - f.start_s
        err_um = (d["distance_m"][found] - f.setpoint_m) * 1e6
        ax.plot(t, d["distance_m"][found] * 1e3, ".", ms=2, color=colour,
                label=f"tracker, {label}")
        mean_abs = float(np.mean(np.abs(err_um))) if err_um.size else math.nan
        ax_e.plot(t, err_um, lw=0.8, color=colour,
                  label=f"{label}: mean |e| {mean_abs:.1f} µm, RMS "
                        f"{float(np.sqrt(np.mean(err_um**2))):.1f} µm")
    f0 = closed[0]
    e = _window(est, f0.start_s, f0.end_s)
    if e is not None:
        ax.plot(e["t"] - f0.start_s, e["distance_m"] * 1e3, lw=0.8, color="tab:cyan",
                label="Kalman estimate")
    ax.axhline(f0.setpoint_m * 1e3, color="k", lw=0.8, ls="--",
               label=f"set-point {f0.setpoint_m * 1e3:g} mm")
    ax.set_ylabel("tool-to-tissue distance (mm)")
    ax.legend(fontsize=7, loc="upper right")
    for v, style in ((PAPER_TRACKING_WITH_CONTROL_UM, "--"),):
        ax_e.axhline(v, color="0.3", lw=0.8, ls=style,
                     label=f"paper: mean error {v:g} µm with control "
                           f"({PAPER_TRACKING_WITHOUT_CONTROL_UM:g} µm without)")
        ax_e.axhline(-v, color="0.3", lw=0.8, ls=style)
    ax_e.axhline(0.0, color="k", lw=0.5)
    ax_e.set_ylabel("distance − set-point (µm)")
    ax_e.set_xlabel("time from the start of the sweep (s)")
    ax_e.legend(fontsize=7, loc="upper right")
    ax.set_title(f"{title}: distance held at the set-point during cleaning (measured)",
                 fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return True


def step_figures(t_s: np.ndarray, error_m: np.ndarray) -> dict[str, float]:
    """How a loop recovers from a step disturbance at ``t_s = 0``.

    ``error_m`` is distance minus set-point from the step on. Returns the
    peak error and its time, the time after the step until the error is back
    within 10 % of the peak (``recovery_s``), the overshoot (largest error of
    the other sign after the peak) and the settling time (from the step until
    the error stays within ``SETTLE_BAND_M``). NaN where the signal never gets
    there.
    """
    t = np.asarray(t_s, dtype=np.float64)
    e = np.asarray(error_m, dtype=np.float64)
    if t.shape != e.shape or t.ndim != 1 or t.size < 2:
        raise ValueError(f"t_s, error_m: expected equal 1-D arrays, got {t.shape}, {e.shape}")
    i_peak = int(np.argmax(np.abs(e)))
    peak = float(e[i_peak])
    out = {"peak_error_um": peak * 1e6, "peak_time_s": float(t[i_peak]),
           "recovery_s": math.nan, "overshoot_um": 0.0, "settling_time_s": math.nan}
    after = e[i_peak:]
    back = np.flatnonzero(np.abs(after) <= 0.1 * abs(peak))
    if back.size:
        out["recovery_s"] = float(t[i_peak + back[0]])
    other = -after * np.sign(peak)
    out["overshoot_um"] = float(max(0.0, other.max()) * 1e6)
    outside = np.flatnonzero(np.abs(e) > SETTLE_BAND_M)
    if outside.size == 0:
        out["settling_time_s"] = 0.0
    elif outside[-1] + 1 < t.size:
        out["settling_time_s"] = float(t[outside[-1] + 1])
    return out


def simulate_step(scenario: Any, step_m: float = STEP_M) -> dict[str, Any]:
    """The distance loop's answer to a step in the feed-forward's model error.

    A section of the cleaning sweep as ``bench control`` plans it is played
    through the closed-loop simulation
    (:func:`capsule_actors.lab.cleaning_speed.simulate_standoff`: inner-loop
    arm model, A-scans synthesised on the true eye, tracker, smoother, the
    controller's observer) after a 2 s lead-in; ``STEP_BEFORE_S`` into it the
    insertion set-points jump by ``step_m`` (a model error appearing at
    once). The same section open loop (no correction) shows the disturbance
    itself. Distances are the simulator's true stand-off (evaluation).
    """
    from dataclasses import replace

    from capsule_actors.commands.bench_control import planned_sweep
    from capsule_actors.control.distance_control import DistanceControllerConfig
    from capsule_actors.lab import cleaning_speed as cs
    from capsule_actors.planning.trajectory import JointTrajectory

    scene, plant, traj = planned_sweep(scenario)
    rate = traj.rate_hz
    k = round((STEP_BEFORE_S + STEP_AFTER_S) * rate)
    k0 = traj.q.shape[0] // 3  # mid-sweep, away from its start and end
    if k0 + k > traj.q.shape[0]:
        raise ValueError(f"the sweep ({traj.duration_s:.1f} s) is too short for the step")
    q = traj.q[k0:k0 + k].copy()
    q[round(STEP_BEFORE_S * rate):, 2] += step_m
    section = JointTrajectory(rate, q, traj.qdot[k0:k0 + k])
    observer = DistanceControllerConfig.default()
    pi = replace(observer, structure="pi")
    loops = {"observer (default)": observer, "PI": pi,
             "open loop": replace(pi, gains=replace(pi.gains, kp=0.0, ki_per_s=0.0))}
    out: dict[str, Any] = {"t_s": np.arange(k) / rate - STEP_BEFORE_S, "step_m": step_m,
                           "seed": int(scenario.seed), "runs": {}}
    for name, ctl in loops.items():
        standoff, _, _ = cs.simulate_standoff(section, plant, scene.limits,
                                              np.random.default_rng(int(scenario.seed)),
                                              controller=ctl, lead_in_s=STEP_LEAD_IN_S)
        out["runs"][name] = standoff
    return out


def draw_step(sim: dict[str, Any], path: Path, title: str) -> dict[str, dict[str, float]]:
    t = sim["t_s"]
    after = t >= 0
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4.5))
    figures: dict[str, dict[str, float]] = {}
    colours = {"observer (default)": "tab:blue", "PI": "tab:purple", "open loop": "tab:red"}
    for name, standoff in sim["runs"].items():
        e = standoff - 1e-3
        ok = np.isfinite(e)
        figures[name] = step_figures(t[after & ok], e[after & ok])
        f = figures[name]
        label = name if name == "open loop" else (
            f"{name}: peak {f['peak_error_um']:.0f} µm, back within 10 % after "
            f"{f['recovery_s']:.2f} s, overshoot {f['overshoot_um']:.0f} µm")
        ax.plot(t[ok], e[ok] * 1e6, lw=0.9, color=colours.get(name), label=label)
    ax.axhspan(-SETTLE_BAND_M * 1e6, SETTLE_BAND_M * 1e6, color="0.92",
               label=f"±{SETTLE_BAND_M * 1e6:g} µm")
    ax.axvline(0.0, color="k", lw=0.6, ls=":")
    ax.set_xlabel("time from the step (s)")
    ax.set_ylabel("true stand-off − 1 mm (µm)")
    ax.set_title(f"{title}: distance-loop step response, insertion set-points "
                 f"{sim['step_m'] * 1e6:+.0f} µm at t = 0 (closed-loop simulation, truth)",
                 fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return figures


def _true_posterior(rec: Any) -> np.ndarray | None:
    """The recorded scenario's true capsule (simulator truth; evaluation only)."""
    from capsule_actors.drivers.sim.eye import EyeModel
    from capsule_actors.drivers.sim.scenario import scenario_from_dict
    from capsule_actors.errors import ScenarioError

    meta = rec.metadata.get("capsule_actors.run", {})
    try:
        scenario = scenario_from_dict(json.loads(meta.get("config", "{}"))["scenario"])
    except (ValueError, KeyError, TypeError, ScenarioError):
        return None
    return EyeModel.from_scenario(scenario).posterior_capsule_points(50e-6)


def _section(points: np.ndarray, axis: int, at_m: float) -> np.ndarray:
    return points[np.abs(points[:, axis] - at_m) < SECTION_HALF_WIDTH_M]


def draw_capsule_map(rec: Any, path: Path, title: str) -> dict[str, float] | None:
    from capsule_actors.commands._foxglove import calibration_of
    from capsule_actors.commands._timeline import decoded
    from capsule_actors.procedure.machine import f8_array

    cal = calibration_of(rec)
    truth = _true_posterior(rec)
    if cal.capsule_before is None or truth is None:
        return None
    clouds: dict[str, np.ndarray] = {}
    for topic, kind in (("fit_result_modeler", "pc_model"), ("fit_request_modeler",
                                                             "model_update")):
        cids = {c for c, ch in rec.channels.items() if ch.topic == topic}
        for _m, msg in decoded(rec, cids):
            if msg.kind == kind and msg.columns == 3 and msg.data:
                clouds[kind] = f8_array(msg.data, 3)
    models = [("V-scan model", cal.capsule_before, "tab:blue")]
    if cal.capsule_after is not None:
        models.append(("after the equatorial update", cal.capsule_after, "tab:green"))
    figures = {f"{name} RMS vs truth (µm)": float(np.sqrt(np.mean(m.signed_distance(truth)**2))
                                                 * 1e6) for name, m, _ in models}
    centre = truth.mean(axis=0)
    th, ph = np.meshgrid(np.linspace(0, np.pi, 400), np.linspace(0, 2 * np.pi, 800),
                         indexing="ij")
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(12, 8), sharex="col",
                             gridspec_kw={"height_ratios": [3, 2]})
    for col, (axis, lateral, name) in enumerate(((1, 0, "x"), (0, 1, "y"))):
        ax, ax_d = axes[0, col], axes[1, col]
        at = centre[axis]
        s = _section(truth, axis, at)
        ax.plot(s[:, lateral] * 1e3, s[:, 2] * 1e3, ".", ms=1, color="k",
                label="true capsule (simulator)")
        for label, model, colour in models:
            surf = _section(model.surface_point(th, ph).reshape(-1, 3), axis, at)
            rms = figures[f"{label} RMS vs truth (µm)"]
            ax.plot(surf[:, lateral] * 1e3, surf[:, 2] * 1e3, ".", ms=0.5, color=colour,
                    label=f"{label} ({rms:.1f} µm RMS over the whole true capsule)")
            # dots: the equatorial band puts several depths at one lateral position
            ax_d.plot(s[:, lateral] * 1e3, model.signed_distance(s) * 1e6, ".", ms=1.5,
                      color=colour, label=label)
        for kind, colour, label in (("pc_model", "tab:cyan", "V-scan cloud"),
                                    ("model_update", "tab:orange", "intraocular points")):
            if kind in clouds:
                c = _section(clouds[kind], axis, at)
                ax.plot(c[:, lateral] * 1e3, c[:, 2] * 1e3, "o" if kind == "model_update"
                        else ".", ms=3 if kind == "model_update" else 1, color=colour,
                        label=label)
        lo, hi = s[:, 2].min(), s[:, 2].max()
        ax.set_ylim(hi * 1e3 + 0.5, lo * 1e3 - 1.5)  # depth down, the bag and a margin
        ax.set_ylabel("z, depth (mm)")
        other = "y" if name == "x" else "x"
        ax.set_title(f"section {other} = {at * 1e3:.2f} mm", fontsize=8)
        ax.legend(fontsize=6, loc="upper center", markerscale=4)
        ax_d.axhspan(-PAPER_LOCALISATION_UM, PAPER_LOCALISATION_UM, color="0.92",
                     label=f"±{PAPER_LOCALISATION_UM:g} µm (paper's localisation)")
        ax_d.axhline(0.0, color="k", lw=0.5)
        ax_d.set_xlabel(f"{name} in the OCT frame (mm)")
        ax_d.set_ylabel("true capsule − model (µm, + outside)")
        ax_d.legend(fontsize=6, loc="upper center", markerscale=4)
    fig.suptitle(f"{title}: capsule map vs the true surface", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return figures


def calibration_table(rec: Any, title: str) -> str | None:
    """The recording's calibration results beside the paper's, as Markdown."""
    from capsule_actors.commands._timeline import decoded
    from capsule_actors.lab.experiments import PAPER_LOCALIZATION_AIR, PAPER_REFRACTIVE
    from capsule_actors.procedure.machine import StepReport

    cids = {c for c, ch in rec.channels.items() if ch.topic == "step_report"}
    figs: dict[str, dict[str, Any]] = {}
    for _m, r in decoded(rec, cids):
        assert isinstance(r, StepReport)
        if r.ok:
            figs[r.step] = json.loads(r.figures_json)
    if not figs:
        return None
    meta = rec.metadata.get("capsule_actors.run", {})
    try:
        eye = json.loads(meta.get("config", "{}"))["scenario"]["eye"]
        noise = json.loads(meta.get("config", "{}"))["scenario"]["noise"]
    except (ValueError, KeyError):
        eye, noise = {}, {}
    medium = eye.get("medium", "?")
    paper_n = PAPER_REFRACTIVE.get(medium, (math.nan, math.nan))
    rows = [("step", "figure", "this run", "scenario (truth)", "paper")]

    def get(step: str, key: str, scale: float = 1.0, fmt: str = ".1f") -> str:
        v = figs.get(step, {}).get(key)
        return "—" if v is None else f"{float(v) * scale:{fmt}}"

    rows += [
        ("registration", "residual RMS, plain (µm)", get("registration", "residual_rms_m", 1e6),
         "", "~50"),
        ("registration", "residual RMS, with the calibrated links (µm)",
         get("registration", "calibrated_residual_rms_m", 1e6), "", ""),
        ("registration", "poses used", get("registration", "n_poses", 1, ".0f"), "", "20"),
        ("refractive_calibration", f"refractive index ({medium})",
         get("refractive_calibration", "refractive_index", 1, ".4f"),
         f"{eye['medium_index']:.4f}" if "medium_index" in eye else medium,
         f"{paper_n[0]:g} ({paper_n[1]:.2%} off)" if math.isfinite(paper_n[0]) else ""),
        ("refractive_calibration", "index std",
         get("refractive_calibration", "refractive_index_std", 1, ".4f"), "", ""),
        ("pc_modelling", "ellipsoid fit residual RMS (µm)",
         get("pc_modelling", "residual_rms_m", 1e6), "", ""),
        ("fiber_offset", "d_tip (mm)", get("fiber_offset", "fiber_offset_m", 1e3, ".4f"),
         f"{noise['fiber_offset_mm']:.4f}" if "fiber_offset_mm" in noise else "", ""),
        ("equatorial_scan", "capsule points", get("equatorial_scan", "capsule_points", 1,
                                                  ".0f"), "", ""),
        ("model_update", "fit residual RMS (µm)", get("model_update", "residual_rms_m", 1e6),
         "", f"{PAPER_LOCALIZATION_AIR['whole'][0] * 1e6:.1f} (localisation, air)"),
        ("cleaning", "coverage", get("cleaning", "coverage", 100, ".1f") + " %"
         if "cleaning" in figs else "—", "", ""),
    ]
    lines = [f"# Calibration results: {title}", ""]
    for i, row in enumerate(rows):
        lines.append("| " + " | ".join(row) + " |")
        if i == 0:
            lines.append("|" + "---|" * len(row))
    lines += ["", "Steps that did not run or failed show —. \"Scenario (truth)\" is the "
              "recorded scenario's value, which the procedure never reads."]
    return "\n".join(lines) + "\n"


def draw_recording(rec: Any, out_dir: Path, title: str) -> dict[str, Any]:
    """Every figure the recording supports into ``out_dir``; returns what was drawn."""
    drawn: dict[str, Any] = {}
    if draw_tracking(rec, out_dir / "tracking.png", title):
        drawn["tracking.png"] = True
    cmap = draw_capsule_map(rec, out_dir / "capsule_map.png", title)
    if cmap is not None:
        drawn["capsule_map.png"] = cmap
    table = calibration_table(rec, title)
    if table is not None:
        from capsule_actors.commands._output import write_new_text

        write_new_text(out_dir / "calibration.md", table, "-o")
        drawn["calibration.md"] = True
    return drawn


def draw_alpha(plan: dict[str, Any], path: Path) -> None:
    """Tour cost, planning time, scan duration and localisation error against alpha."""
    recs = sorted(plan["alphas"], key=lambda r: r["alpha_deg"])
    alpha = np.array([r["alpha_deg"] for r in recs])
    plt = _plt()
    fig, (ax_c, ax_t, ax_l) = plt.subplots(1, 3, figsize=(13, 4))
    ax_c.plot(alpha, [r["tour_cost"] for r in recs], "o-")
    ax_c.set_ylabel("tour cost (joint-space, weighted)")
    ax_t.plot(alpha, [r["planning_time_s"] for r in recs], "o-", label="planning time")
    ax_t.plot(alpha, [r["scan_duration_s"] for r in recs], "s-", label="scan duration")
    ax_t.set_yscale("log")
    ax_t.set_ylabel("time (s)")
    ax_t.legend(fontsize=7)
    loc = [(r["alpha_deg"], r["localisation"]["rms_um"]) for r in recs if "localisation" in r]
    if loc:
        a, v = zip(*loc, strict=True)
        ax_l.plot(a, v, "o-", label="simulated mapping (vs truth)")
    ax_l.plot([PAPER_ALPHA_DEG], [PAPER_LOCALISATION_UM], "k*", ms=10,
              label=f"paper: {PAPER_LOCALISATION_UM:g} µm at α = {PAPER_ALPHA_DEG:g}°")
    ax_l.set_ylabel("localisation error RMS (µm)")
    ax_l.legend(fontsize=7)
    for ax in (ax_c, ax_t, ax_l):
        ax.set_xlabel("joint increment α (°)")
    kind, name = str(plan.get("eye_kind", "?")), str(plan.get("scenario", "?"))
    scenario = name if kind in name else f"{kind} ({name})"
    fig.suptitle(f"{scenario}, seed {plan.get('seed', '?')}: scanning trajectory against α "
                 "(paper Fig. tsp_time_distance)", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
