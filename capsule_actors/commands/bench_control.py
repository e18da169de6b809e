"""``capsule-actors bench control``: the distance loop against its open-loop baseline.

On one scenario the cleaning sweep is planned as ``capsule-actors plan`` does
(alpha 3 deg, calibrated links, axial correction, the corrected speed and
cap), then played through :func:`capsule_actors.lab.cleaning_speed.simulate_standoff`
three times per feed-forward shift, with the same seed: open loop (no
correction), the PI (``structure="pi"``) and the observer (the default).
Printed: true mean / RMS |d - 1 mm| and the minimum distance, and each closed
loop's mean as a ratio of the open loop's measured in the same run; then the
cost of one controller step (PI vs observer), as a ratio too.
"""

from __future__ import annotations

import argparse
import math
import time
import timeit
from dataclasses import replace
from typing import Any

MAX_SHIFT_UM = 500.0


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "control", help="distance loop: closed (PI, observer) vs open loop on a cleaning sweep",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default=None, help="scenario TOML (default: phantom)")
    parser.add_argument("--seed", type=int, default=None, help="scenario seed override")
    parser.add_argument("--shift-um", default="0,-200",
                        help="feed-forward d3 shifts (model errors) to run, µm (default 0,-200)")
    parser.add_argument("--window", default=None,
                        help="simulate only this fraction of the sweep, e.g. 0.2,0.4")
    add_json_options(parser, "the figures")
    parser.set_defaults(func=run)


def _parse_floats(text: str, name: str) -> list[float]:
    from capsule_actors.errors import BadInput

    try:
        vals = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise BadInput(f"{name}: expected numbers separated by commas, got {text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise BadInput(f"{name}: expected finite numbers, got {text!r}")
    return vals


def planned_sweep(scenario: Any) -> tuple[Any, Any, Any]:
    """The cleaning sweep as ``plan`` makes it (alpha 3 deg, calibrated links, the
    mapped and refitted model, axial correction, the corrected speed) and the
    closed-loop plant of the scenario's truth: (scene, plant, trajectory)."""
    from capsule_actors.commands.plan import _alpha_record, plan_alpha
    from capsule_actors.lab import cleaning_speed as cs
    from capsule_actors.lab.mapping import axial_correction, scene_from_scenario
    from capsule_actors.planning.cleaning import (
        CORRECTED_SENSITIVITY_RATE_PER_S,
        CORRECTED_SURFACE_SPEED_M_S,
        CleaningConfig,
        plan_cleaning,
        time_sweep,
    )
    from capsule_actors.planning.waypoints import WaypointConfig

    scene, world = scene_from_scenario(scenario, "calibrated")
    res = plan_alpha(scene, 3.0, 0.3)
    _, mapped = _alpha_record(scene, world, res, True, False,
                              lambda: scenario.rng("planning.ascan"), scenario)
    model, q_scan, mapping = mapped
    corr = axial_correction(scene, q_scan, mapping, model)
    cfg = CleaningConfig(working_width_m=scene.tool_diameter_m,
                         surface_speed_m_s=CORRECTED_SURFACE_SPEED_M_S,
                         sensitivity_rate_per_s=CORRECTED_SENSITIVITY_RATE_PER_S)
    plan = plan_cleaning(model, scene.pupil, scene.oct_from_base, scene.params, scene.limits,
                         WaypointConfig(math.radians(3.0)), cfg, scene.stage_m, corr.at)
    plant = cs.LoopPlant.from_scenario(scenario, world)
    traj = time_sweep(plan.path_q, plan.path_target_in_oct_m, scene.limits, cfg,
                      plan.path_incidence_cos)
    return scene, plant, traj


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.control.distance_control import (
        DistanceControllerConfig,
        PIState,
        ff_error_step,
        pi_step,
        reset_to,
    )
    from capsule_actors.drivers.sim.scenario import load_scenario
    from capsule_actors.errors import BadInput
    from capsule_actors.lab import cleaning_speed as cs
    from capsule_actors.planning.trajectory import JointTrajectory

    shifts = _parse_floats(args.shift_um, "--shift-um")
    if any(abs(s) > MAX_SHIFT_UM for s in shifts) or len(shifts) > 8:
        raise BadInput(f"--shift-um: at most 8 shifts within +-{MAX_SHIFT_UM:g} µm")
    window = None
    if args.window is not None:
        w = _parse_floats(args.window, "--window")
        if len(w) != 2 or not 0 <= w[0] < w[1] <= 1:
            raise BadInput(f"--window: expected F0,F1 with 0 <= F0 < F1 <= 1, got {args.window}")
        window = (w[0], w[1])
    check_json_out(args)
    t_start = time.perf_counter()
    scenario = load_scenario(args.scenario, seed=args.seed)
    scene, plant, traj = planned_sweep(scenario)
    lead = 0.0
    if window is not None:
        k0 = round(window[0] * (traj.q.shape[0] - 1))
        k1 = max(round(window[1] * (traj.q.shape[0] - 1)) + 1, k0 + 2)
        traj = JointTrajectory(traj.rate_hz, traj.q[k0:k1], traj.qdot[k0:k1])
        lead = 2.0
    observer = DistanceControllerConfig.default()
    pi = replace(observer, structure="pi")
    loops = {"open": replace(pi, gains=replace(pi.gains, kp=0.0, ki_per_s=0.0)),
             "pi": pi, "observer": observer}
    rows = []
    for shift in shifts:
        q = traj.q.copy()
        q[:, 2] += shift * 1e-6
        t = JointTrajectory(traj.rate_hz, q, traj.qdot)
        row: dict[str, object] = {"shift_um": shift}
        for name, ctl in loops.items():
            s, _, _ = cs.simulate_standoff(t, plant, scene.limits,
                                           np.random.default_rng(int(scenario.seed)),
                                           controller=ctl, lead_in_s=lead)
            e = s - 1e-3
            row[name] = {"mean_um": float(np.nanmean(np.abs(e)) * 1e6),
                         "rms_um": float(np.sqrt(np.nanmean(e**2)) * 1e6),
                         "min_mm": float(np.nanmin(s) * 1e3)}
        rows.append(row)
    state = reset_to(PIState(), 5e-3)
    n = 20_000
    pi_us = timeit.timeit(lambda: pi_step(state, pi, 1.01e-3, 5e-3), number=n) / n * 1e6
    obs_us = timeit.timeit(lambda: ff_error_step(0.0, observer, 1.01e-3, 5e-3, 5e-3, 3e-6),
                           number=n) / n * 1e6
    out = {"scenario": args.scenario or "built-in phantom", "seed": int(scenario.seed),
           "sweep_s": traj.duration_s, "window": window, "rows": rows,
           "step_us": {"pi": pi_us, "observer": obs_us}, "wall_s": time.perf_counter() - t_start}
    if emit_json(args, schema_name("bench.control"), out):
        return 0
    print(f"{out['scenario']} (seed {out['seed']}), sweep {traj.duration_s:.1f} s"
          + (f" (window {window[0]:g}-{window[1]:g})" if window else ""))
    print("true |d - 1 mm| mean / RMS µm, min d mm; ratio = mean / open-loop mean (same run)")
    for row in rows:
        o = row["open"]
        print(f"  feed-forward shift {row['shift_um']:+.0f} µm:")
        for name in loops:
            r = row[name]
            ratio = r["mean_um"] / o["mean_um"] if o["mean_um"] > 0 else math.nan
            print(f"    {name:9s} {r['mean_um']:7.1f} / {r['rms_um']:7.1f}  min {r['min_mm']:.3f}"
                  f"  ratio {ratio:.2f}")
    print(f"controller step: pi {pi_us:.1f} µs, observer {obs_us:.1f} µs "
          f"(ratio {obs_us / pi_us:.2f})")
    print(f"(bench took {out['wall_s']:.1f} s)")
    return 0
