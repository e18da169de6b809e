"""Step 1: the refractive index from d3 steps against the tracker's optical distance (Sec. IV-A)."""

from __future__ import annotations

import json
from collections.abc import Generator
from typing import Any

import numpy as np
from capsule_actors.actors.steps.context import (
    DISTANCE_WAIT_S,
    SETTLE_S,
    Script,
    StepContext,
    Wait,
    median_distance,
)

from capsule_actors.calibration.refractive_index import MAX_MOTION_POINTS, STEP_M

MAX_INDEX = 2.0  # no ocular medium is optically denser: bounds the physical distance
APPROACH_OPTICAL_M = 2.5e-3  # refractive calibration starts at <= 2.5 mm optical
APPROACH_MARGIN_M = 1.0e-3
APPROACH_MAX_MOVES = 12
# Working range of the probe: 80 % of 1024 x 9.4 um = 7.7 mm optical, at least
# 7.7 / MAX_INDEX = 3.85 mm physical. No echo in it means nothing that close.
BLIND_RANGE_M = 3.85e-3
BLIND_STEP_M = 2.5e-3
assert BLIND_STEP_M <= BLIND_RANGE_M - APPROACH_MARGIN_M
# Centre of a whole-range search: with the tracker's widest window (5 mm
# half-width) it covers 0..8.8 mm, the probe's working range (80 % of 9.6 mm).
SEARCH_CENTRE_M = 3.8e-3


def _zigzag(n: int) -> list[int]:
    """Step indices 0, n-1, 1, n-2, ...: the d3 sequence alternates between the
    ends of the range, so a slow tissue drift during the calibration (the pig:
    an Ornstein-Uhlenbeck drift of 20 um, 10 s) is nearly uncorrelated with d3
    instead of adding to the slope. Measured on the pig (--quick, 10 steps in
    order): a drift-sized error, 1.3217 +- 0.023 for 1.384."""
    out = []
    lo, hi = 0, n - 1
    while lo <= hi:
        out.append(lo)
        if hi != lo:
            out.append(hi)
        lo, hi = lo + 1, hi - 1
    return out


# Sweeps at most: a fit whose distances jump to a second surface and stay
# there (a membrane drifting through the window) is discarded with all its
# samples and the sweep begins again; a surface still there the next time
# refuses the step.
REFRACTIVE_MAX_SWEEPS = 2


def _passes(n_steps: int, n_passes: int) -> list[list[int]]:
    """The visiting order of each pass: :func:`_zigzag`, then alternately
    backwards and forwards, each without the position it starts on (the
    previous pass ended there)."""
    z = _zigzag(n_steps)
    return [z] + [(z[::-1] if p % 2 else z)[1:] for p in range(1, n_passes)]


def _approach(ctx: StepContext, n_steps: int) -> Generator[Any, Any, str]:
    """Bounded approach to <= APPROACH_OPTICAL_M optical of the tissue the probe
    aims at, leaving d3 room for the sweep; the reason it failed, or ""."""
    for _ in range(APPROACH_MAX_MOVES):
        got = yield from ctx.distances()
        q = ctx.q_now()
        if got:
            optical, _ = median_distance(got)
            if optical <= APPROACH_OPTICAL_M:
                return ""
            # physical >= optical / MAX_INDEX: advancing by this keeps >= 1 mm margin.
            step = min(optical / MAX_INDEX - APPROACH_MARGIN_M, 2e-3)
            if step <= 0:
                return ""
        else:
            # Nothing within the working range: no tissue nearer than
            # BLIND_RANGE_M (physical), so this advance keeps a 1.35 mm margin.
            step = BLIND_STEP_M
        top = float(ctx.limits.upper[2]) - n_steps * STEP_M
        if q[2] >= top:
            return "the tracker finds no tissue within reach of d3"
        q[2] = min(q[2] + step, top)
        status = yield from ctx.move_to(q, 0.3)
        if status.state != "arrived":
            return f"approach: {status.state} {status.detail}"
        ctx.sensor(1.0, 0.0, SEARCH_CENTRE_M)
        yield from ctx.wait_s(SETTLE_S)
    return f"no tissue within {APPROACH_OPTICAL_M * 1e3:g} mm after {APPROACH_MAX_MOVES} " \
           "approach moves"


def _refractive_pass(ctx: StepContext, order: list[int], d3_start: float,
                     rows: list[tuple[float, float, float]], seen: set[int]
                     ) -> Generator[Any, Any, str]:
    """Visit ``order`` (step indices); append every distance as (t_s, d3_m,
    optical_m) to ``rows`` (time stamps strictly increasing) and the steps that
    gave one to ``seen``; "" or the reason the pass stopped."""
    n_per_step = ctx.config.refractive_distances_per_step
    for k in order:
        q = ctx.q_now()
        q[2] = d3_start + k * STEP_M
        status = yield from ctx.move_to(q, 0.1)
        if status.state != "arrived":
            return f"d3 step {k}: {status.state} {status.detail}"
        yield from ctx.wait_s(SETTLE_S)
        got = yield from ctx.distances(n_per_step, max(DISTANCE_WAIT_S, 0.1 * n_per_step))
        if got:
            seen.add(k)
        for msg, d3 in got:
            t_s = msg.stamp_ns * 1e-9
            if not rows or t_s > rows[-1][0]:
                rows.append((t_s, float(d3), float(msg.distance_m)))
    return ""


def _refractive_sweep(ctx: StepContext, n_steps: int, d3_start: float
                      ) -> Generator[Any, Any, tuple[bool, str, dict[str, Any]]]:
    """The d3 passes and the fits after each, until the index is certain enough."""
    cfg = ctx.config
    max_rel = cfg.refractive_max_rel_std
    max_passes = cfg.refractive_max_passes
    rows: list[tuple[float, float, float]] = []
    seen: set[int] = set()
    # Guarded from here: the probe sits >= 1 mm (optical >= physical) from the
    # tissue, so stale A-scans and a closing distance stop the arm.
    ctx.guarded = True
    v: dict[str, Any] = {}
    for n_pass, order in enumerate(_passes(n_steps, max_passes), start=1):
        reason = yield from _refractive_pass(ctx, order, d3_start, rows, seen)
        if reason:
            return False, reason, v
        if len(seen) < 5:
            return False, f"only {len(seen)} of {n_steps} steps gave a distance", v
        if len(rows) > MAX_MOTION_POINTS:
            return False, f"{len(rows)} distances: more than one fit takes", v
        res = yield from ctx.fit("calibrator", "refractive_index", np.array(rows))
        v = {**json.loads(res.values_json), "passes": n_pass}
        if not res.ok:
            return False, f"refractive index fit: {res.reason}", v
        rel = float(v.get("refractive_index_std", 0.0)) / max(float(v["refractive_index"]), 1e-9)
        if rel <= max_rel:
            return True, "", v
    # An index this uncertain is not applied: its error scales every depth of
    # the V-scan model (1 % of the capsule's ~8 mm optical depth is ~80 um),
    # d_tip absorbs it and the tracker then reads 1 mm where the tissue is
    # nearer; the interlocks act on that reading and cannot see it (pig:
    # 1.3217 for 1.384 left a true 0.37 mm while the tracker read 1 mm).
    return False, (f"refractive index {v['refractive_index']:.4f} +- {rel:.2%} after "
                   f"{max_passes} passes: more uncertain than {max_rel:.2%} (tissue "
                   "motion?), not applied"), v


def refractive_calibration(ctx: StepContext) -> Script:
    """Step 1: 20 x 50 um d3 steps, slope of the optical distance (Sec. IV-A).

    The steps are taken in zig-zag order (:func:`_zigzag`),
    ``refractive_distances_per_step`` tracker distances at each; every distance
    goes to the calibrator with its time stamp, rows ``(t_s, d3_m, optical_m)``,
    for the fit that separates the index from tissue motion
    (:func:`capsule_actors.calibration.refractive_index.fit_refractive_index_motion`).
    While the index is more uncertain than ``refractive_max_rel_std`` the
    positions are visited again (:func:`_passes`), at most
    ``refractive_max_passes`` times, and refitted with all samples. A fit that
    saw a second surface (``n_jumps``) starts the sweep again, at most
    ``REFRACTIVE_MAX_SWEEPS`` sweeps, from the first position."""
    n_steps = ctx.config.refractive_steps
    yield from ctx.switch_to(1)
    yield (Wait.JOINTS,)
    ctx.sensor(1.0, 0.0, SEARCH_CENTRE_M)  # optical distances from the fibre end, wide search
    q_entry = ctx.q_now()
    reason = yield from _approach(ctx, n_steps)
    if reason:
        return False, reason, {}
    d3_start = ctx.q_now()[2]
    for sweep in range(1, REFRACTIVE_MAX_SWEEPS + 1):
        ok, reason, v = yield from _refractive_sweep(ctx, n_steps, d3_start)
        v = {**v, "sweeps": sweep}
        if ok or not v.get("n_jumps"):
            break
    if not ok:
        return False, reason, v
    # Applied index: the measured slope, but never below vacuum (air measures
    # 0.9995-1.009; the tracker and the Snell correction need n >= 1).
    ctx.results["refractive_index"] = max(float(v["refractive_index"]), 1.0)
    ctx.results["refractive_fit"] = v  # its std and motion: the fibre offset's uncertainty
    ctx.sensor(ctx.results["refractive_index"], 0.0)
    ctx.guarded = False
    # Back to where the step began: the tool out of the way of the next V-scan.
    yield from ctx.move_to(q_entry, 0.3)
    return True, "", v

