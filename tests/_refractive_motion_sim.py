"""Monte-Carlo study of the refractive-index sweep under tissue motion (test helper).

The procedure's step 1 (``actors/steps/refractive.py: refractive_calibration``) is
simulated without the actors: d3 steps of 50 um in a given visiting order,
each a move (its duration as measured on the pig ``--quick`` recording:
0.14 s + 2.0 s/mm of travel at ``speed_fraction`` 0.1), 0.25 s settle and 30
tracker distances on the 20 Hz A-scan clock. The target moves with the
scenario's :class:`~capsule_actors.drivers.sim.tissue_motion.TissueMotion` (its component
along the eye axis, taken as the fibre axis: the sinusoid's full amplitude
enters), each distance carries Gaussian tracker noise (the paper's 5.6 um).
Both fits see the same samples: the per-step median line
(:func:`fit_refractive_index`, the procedure before) and the motion-aware fit
of every sample (:func:`fit_refractive_index_motion`).

``python tests/_refractive_motion_sim.py [seeds]`` prints the study that
docs/calibration.md quotes; the tests call :func:`simulate_sweep` with a few
seeds.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from capsule_actors.actors.steps.refractive import _passes
from capsule_actors.actors.steps.refractive import _zigzag as zigzag  # noqa: F401 (re-exported to the tests)
from capsule_actors.drivers.sim.scenario import MotionConfig, load_scenario
from capsule_actors.drivers.sim.tissue_motion import TissueMotion
from numpy.typing import NDArray

from capsule_actors.calibration.refractive_index import (
    STEP_M,
    fit_refractive_index,
    fit_refractive_index_motion,
)
from capsule_actors.safety import ASCAN_PERIOD_S

PIG = Path(__file__).resolve().parents[1] / "capsule_actors" / "data" / "pig.toml"
N_GEL = 1.384
SETTLE_S = 0.25
PER_STEP = 30
NOISE_M = 5.6e-6
START_S = 40.0  # the pig --quick sweep began at 43.3 s


@dataclass(frozen=True)
class Sweep:
    t_s: NDArray[np.float64]
    d3_m: NDArray[np.float64]
    optical_m: NDArray[np.float64]
    step: NDArray[np.int64]  # index into the order, per sample


def pig_motion() -> MotionConfig:
    return load_scenario(PIG).motion


def move_duration_s(travel_m: float) -> float:
    """Measured on the pig --quick recording (speed_fraction 0.1): 450 um in
    1.05 s, 250 um in 0.64 s, 50 um in 0.24 s; a null move 0.1 s."""
    return 0.1 if travel_m == 0 else 0.14 + 2.0e3 * abs(travel_m)


def simulate_sweep(order: list[int], motion: MotionConfig | None, rng: np.random.Generator,
                   n_true: float = N_GEL, through_moves: bool = False,
                   per_step: int = PER_STEP) -> Sweep:
    """Samples of one sweep: d3 visits ``order`` (step indices) x 50 um."""
    tm = None
    if motion is not None:
        tm = TissueMotion.from_config(motion, rng)
    phase = float(rng.uniform(0, ASCAN_PERIOD_S))
    d0 = 2.2e-3 / n_true  # physical distance at the first position
    t_now, d3_now = START_S, 0.0
    ts, d3s, steps = [], [], []
    for i, k in enumerate(order):
        target = k * STEP_M
        dur = move_duration_s(target - d3_now)
        if through_moves:
            g = _grid(t_now + 1e-9, t_now + dur, phase)
            ts += list(g)
            d3s += list(d3_now + (target - d3_now) * (g - t_now) / dur)
            steps += [i] * g.size
        t_now += dur
        d3_now = target
        g = _grid(t_now + SETTLE_S, np.inf, phase)[:per_step]
        ts += list(g)
        d3s += [target] * g.size
        steps += [i] * g.size
        t_now = float(g[-1])
    t = np.array(ts)
    d3 = np.round(np.array(d3s) * 1e6) / 1e6  # 1 um encoder
    along = np.zeros_like(t)
    if tm is not None:
        along = np.array([tm.offset_m(float(s))[2] for s in t])
    y = n_true * (d0 - d3 - along) + rng.normal(0.0, NOISE_M, t.size)
    return Sweep(t, d3, y, np.array(steps))


def _grid(t0: float, t1: float, phase: float) -> NDArray[np.float64]:
    j0 = int(np.ceil((t0 - phase) / ASCAN_PERIOD_S))
    j1 = int(np.floor((t1 - phase) / ASCAN_PERIOD_S)) if np.isfinite(t1) else j0 + PER_STEP + 1
    return phase + ASCAN_PERIOD_S * np.arange(j0, j1 + 1, dtype=np.float64)


def old_fit(s: Sweep) -> tuple[float, float]:
    """The procedure before: median of each step's samples, OLS line."""
    rows = [(np.median(s.d3_m[s.step == i]), np.median(s.optical_m[s.step == i]))
            for i in np.unique(s.step)]
    a = np.array(rows)
    f = fit_refractive_index(a[:, 0], a[:, 1])
    return f.refractive_index, f.refractive_index_std


def new_fit(s: Sweep, **kw) -> tuple[float, float, str]:
    f = fit_refractive_index_motion(s.t_s, s.d3_m, s.optical_m, **kw)
    return f.refractive_index, f.refractive_index_std, f.motion_model


def passes(n_steps: int, n_passes: int) -> list[int]:
    """The procedure's order: zig-zag, then the zig-zag backwards (without
    repeating the turning position), alternately."""
    return [k for one in _passes(n_steps, n_passes) for k in one]


def study(seeds: int, order: list[int], motion: MotionConfig | None, per_step: int = PER_STEP,
          through_moves: bool = False, old: bool = True, **kw) -> dict[str, float | str]:
    """Old and new fit over ``seeds`` simulated sweeps (gel, n = 1.384)."""
    eo, so, en, sn, models = [], [], [], [], []
    for seed in range(seeds):
        s = simulate_sweep(order, motion, np.random.default_rng(seed),
                           through_moves=through_moves, per_step=per_step)
        if old:
            n, sd = old_fit(s)
            eo.append(n - N_GEL)
            so.append(sd)
        n, sd, m = new_fit(s, **kw)
        en.append(n - N_GEL)
        sn.append(sd)
        models.append(m)
    out: dict[str, float | str] = {"span_s": float(s.t_s[-1] - s.t_s[0])}
    for name, e, sd in (("old", eo, so), ("new", en, sn)):
        if not e:
            continue
        e, sd = np.array(e), np.array(sd)
        out[f"{name}_mean_abs_pct"] = float(100 * np.mean(np.abs(e)) / N_GEL)
        out[f"{name}_rms_pct"] = float(100 * np.sqrt(np.mean(e**2)) / N_GEL)
        out[f"{name}_std_pct"] = float(100 * np.mean(sd) / N_GEL)
        out[f"{name}_z"] = float(np.std(e / sd))  # 1: the stated std is honest
        out[f"{name}_pass"] = float(np.mean(sd / N_GEL <= 0.01))  # the 1 % gate
    out["new_models"] = ",".join(f"{m}:{models.count(m)}" for m in sorted(set(models)))
    return out


def adaptive(seeds: int, n_steps: int, motion: MotionConfig | None, max_passes: int = 3,
             gate: float = 0.01) -> dict[str, float]:
    """The procedure's rule: pass after pass (:func:`passes`) until the stated
    relative std is within ``gate``, at most ``max_passes``."""
    err, std, used = [], [], []
    for seed in range(seeds):
        s = simulate_sweep(passes(n_steps, max_passes), motion, np.random.default_rng(seed))
        visits = [n_steps + (n_steps - 1) * p for p in range(max_passes)]
        for p, v in enumerate(visits, start=1):
            k = s.step < v
            n, sd, _ = new_fit(Sweep(s.t_s[k], s.d3_m[k], s.optical_m[k], s.step[k]))
            if sd / n <= gate or p == max_passes:
                break
        err.append(n - N_GEL)
        std.append(sd)
        used.append(p)
    e, sd = np.array(err), np.array(std)
    return {"mean_abs_pct": float(100 * np.mean(np.abs(e)) / N_GEL),
            "rms_pct": float(100 * np.sqrt(np.mean(e**2)) / N_GEL),
            "max_abs_pct": float(100 * np.max(np.abs(e)) / N_GEL),
            "std_pct": float(100 * np.mean(sd) / N_GEL), "z": float(np.std(e / sd)),
            "pass": float(np.mean(sd / N_GEL <= gate)), "mean_passes": float(np.mean(used))}


def main(argv: list[str]) -> None:
    seeds = int(argv[0]) if argv else 24
    for n_steps in (10, 20):
        for n_passes in (1, 2):
            for label, motion in (("pig", pig_motion()), ("still", None)):
                r = study(seeds, passes(n_steps, n_passes), motion)
                print(n_steps, n_passes, label,
                      {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()},
                      flush=True)
        for label, motion in (("pig", pig_motion()), ("still", None)):
            a = adaptive(seeds, n_steps, motion)
            print(n_steps, "adaptive", label, {k: round(v, 3) for k, v in a.items()}, flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
