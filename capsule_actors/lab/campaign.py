"""Monte-Carlo safety campaigns: randomized faulted procedures from one campaign seed.

A case is a function of ``(campaign seed, index)`` alone: a scenario (a
built-in eye or a user file) with its physical values perturbed within the
plausible ranges of :data:`PERTURBATIONS`, a run seed, and 0..K faults of
random kinds, times, durations and parameters (:func:`make_case`). The
campaign command runs each case as an ordinary ``capsule-actors run``
(:func:`run_argv`), so any row of a campaign replays by hand.

Pure: no I/O, no clock. Randomness only from the generator seeded by
``numpy.random.SeedSequence([campaign_seed, index])``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from capsule_actors.drivers.sim.faults import FAULT_KINDS, FaultKind
from capsule_actors.drivers.sim.scenario import ScenarioError, builtin_table, scenario_from_dict

BUILTIN_SCENARIOS = ("phantom", "pig")
MAX_FAULTS = 8  # per case: more is a different experiment (a storm, not a procedure)
MAX_RUNS = 1_000_000
# Resampling a perturbation that made an impossible eye: bounded, then the case
# falls back to the unperturbed scenario (named in the case as such).
MAX_PERTURB_ATTEMPTS = 20
# Simulated length of a procedure, to place faults anywhere in it (measured:
# default phantom full run 370 s, --quick 117 s).
PROCEDURE_S = {True: 120.0, False: 370.0}
# Probability that a further fault lands during the recovery from the previous
# one (within RECOVERY_WINDOW_S of its end) rather than anywhere.
P_DURING_RECOVERY = 0.5
RECOVERY_WINDOW_S = 3.0  # the supervisor's 3 s hold timeout + the retract's 1 s clear


@dataclass(frozen=True)
class Perturbation:
    """One scenario key and how a case moves it: ``value * (1 + U(-rel, rel)) + U(-abs, abs)``."""

    section: str
    key: str
    rel: float = 0.0
    abs: float = 0.0
    why: str = ""


# Plausible ranges (docs/safety.md "Campaign ranges"): within the spread of real
# eyes and setups, not stress tests.
PERTURBATIONS: tuple[Perturbation, ...] = (
    Perturbation("eye", "capsule_equatorial_diameter_mm", rel=0.05,
                 why="adult lens diameter 9-10 mm"),
    Perturbation("eye", "capsule_thickness_mm", rel=0.05, why="lens thickness spread"),
    Perturbation("eye", "medium_index", abs=0.01, why="gel / BSS batches"),
    Perturbation("eye", "eye_position_mm", abs=0.3, why="placement under the OCT"),
    Perturbation("eye", "eye_rotation_deg", abs=2.0, why="placement tilt"),
    Perturbation("motion", "amplitude_um", rel=0.5, why="pulsation amplitude"),
    Perturbation("motion", "drift_um", rel=0.5, why="tissue drift"),
    Perturbation("noise", "ascan_precision_um", rel=0.3, why="probe and fibre condition"),
    Perturbation("noise", "fiber_offset_mm", abs=0.05, why="fibre glued in the tube"),
    Perturbation("robot", "kinematic_error_length_um", rel=0.5, why="assembly tolerance"),
    Perturbation("robot", "kinematic_error_angle_deg", rel=0.5, why="assembly tolerance"),
)

# Plausible draws for fault parameters: (low, high, log-uniform?) by file name.
FAULT_PARAM_RANGES: dict[str, tuple[float, float, bool]] = {
    "fraction": (0.1, 1.0, False),
    "gain": (2.0, 1000.0, True),
    "offset_mm": (-1.0, 1.0, False),
    "reflectivity": (0.3, 5.0, True),
    "delay_ms": (20.0, 2000.0, True),
    "drive_factor": (0.0, 0.5, False),
    "delta_mmhg": (-15.0, 15.0, False),
}
DURATION_FACTOR = (0.25, 4.0)
AIR_INDEX_MAX = 1.001  # x the kind's default duration, log-uniform


@dataclass(frozen=True)
class CampaignSpec:
    """What every case of a campaign is drawn from."""

    seed: int
    scenarios: tuple[str, ...] = BUILTIN_SCENARIOS  # built-in names or file paths
    quick: bool = True
    fault_kinds: tuple[str, ...] = tuple(FAULT_KINDS)
    max_faults: int = 2
    weaken: tuple[str, ...] = ()  # test-only supervisor overrides KEY=VALUE
    skip: tuple[str, ...] = ()  # procedure steps every case skips (reduced campaigns)
    duration_s: float | None = None  # cap on each run's simulated seconds

    def __post_init__(self) -> None:
        if not self.scenarios:
            raise ValueError("scenarios: expected at least one")
        if not 0 <= self.max_faults <= MAX_FAULTS:
            raise ValueError(f"max_faults: expected 0..{MAX_FAULTS}, got {self.max_faults}")
        unknown = sorted(set(self.fault_kinds) - set(FAULT_KINDS))
        if unknown:
            raise ValueError(f"fault kinds {unknown} unknown; known: {sorted(FAULT_KINDS)}")
        if not self.fault_kinds and self.max_faults > 0:
            raise ValueError("max_faults > 0 needs at least one fault kind")


@dataclass(frozen=True)
class Case:
    """One randomized procedure: enough to write its scenario and run it."""

    index: int
    scenario_name: str
    scenario_table: dict[str, Any]
    run_seed: int
    faults: tuple[str, ...]  # --inject texts, in time order
    perturbed: dict[str, Any] = field(default_factory=dict)  # key -> value used

    def describe(self) -> dict[str, Any]:
        return {"index": self.index, "scenario": self.scenario_name, "run_seed": self.run_seed,
                "faults": list(self.faults), "perturbed": self.perturbed}


def make_case(spec: CampaignSpec, index: int,
              user_tables: dict[str, dict[str, Any]] | None = None) -> Case:
    """The case ``index`` of the campaign: a function of ``(spec, index)`` alone.

    ``user_tables`` maps each non-built-in name of ``spec.scenarios`` to its
    parsed TOML table (the caller reads the files).
    """
    if not 0 <= index < MAX_RUNS:
        raise ValueError(f"index: expected 0..{MAX_RUNS - 1}, got {index}")
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, index]))
    name = spec.scenarios[int(rng.integers(len(spec.scenarios)))]
    base = _base_table(name, user_tables or {})
    table, perturbed = _perturbed_table(base, rng)
    run_seed = int(rng.integers(1, 2**31 - 1))
    table["seed"] = run_seed
    n_faults = int(rng.integers(0, spec.max_faults + 1)) if spec.fault_kinds else 0
    faults = _draw_faults(rng, spec, n_faults)
    return Case(index=index, scenario_name=name, scenario_table=table, run_seed=run_seed,
                faults=faults, perturbed=perturbed)


def run_argv(case: Case, scenario_path: str, out_path: str, spec: CampaignSpec) -> list[str]:
    """The ``capsule-actors`` arguments that run ``case`` (after the program name)."""
    argv = ["run", "--scenario", scenario_path, "--seed", str(case.run_seed), "--out", out_path,
            "--json", "--no-progress"]
    if spec.quick:
        argv.append("--quick")
    for step in spec.skip:
        argv += ["--skip", step]
    if spec.duration_s is not None:
        argv += ["--duration", f"{spec.duration_s:g}"]
    for text in case.faults:
        argv += ["--inject", text]
    for text in spec.weaken:
        argv += ["--test-weaken-supervisor", text]
    return argv


def _base_table(name: str, user_tables: dict[str, dict[str, Any]]) -> dict[str, Any]:
    if name in BUILTIN_SCENARIOS:
        return builtin_table(name)
    if name not in user_tables:
        raise ValueError(f"scenario {name!r}: no table given")
    return copy.deepcopy(user_tables[name])


def _perturbed_table(base: dict[str, Any], rng: np.random.Generator
                     ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``base`` with every :data:`PERTURBATIONS` key moved; resampled while impossible."""
    for _ in range(MAX_PERTURB_ATTEMPTS):
        table = copy.deepcopy(base)
        used: dict[str, Any] = {}
        for p in PERTURBATIONS:
            value = _perturb_value(table, p, rng)
            if value is not None:
                table.setdefault(p.section, {})[p.key] = value
                if p.key == "medium_index":
                    table[p.section].pop("medium", None)
                used[f"{p.section}.{p.key}"] = value
        try:
            scenario_from_dict(table)
        except ScenarioError:
            continue
        return table, used
    return copy.deepcopy(base), {"unperturbed": "no plausible perturbation passed the checks"}


def _perturb_value(table: dict[str, Any], p: Perturbation, rng: np.random.Generator) -> Any:
    """The moved value of one key, or None where the table has no base value for it."""
    current = _current_value(table, p)
    if current is None:
        return None

    def move(x: float) -> float:
        x = x * (1.0 + rng.uniform(-p.rel, p.rel)) + rng.uniform(-p.abs, p.abs)
        return round(x, 6)

    if isinstance(current, list):
        return [move(float(x)) for x in current]
    return move(float(current))


def _current_value(table: dict[str, Any], p: Perturbation) -> Any:
    section = table.get(p.section, {})
    if p.key == "medium_index" and "medium_index" not in section:
        from capsule_actors.drivers.sim.scenario import MEDIUM_INDEX

        medium = section.get("medium")
        index = None if medium is None else MEDIUM_INDEX[medium]
        # Air's index is a constant of nature, not a batch property.
        return index if index is not None and index > AIR_INDEX_MAX else None
    return section.get(p.key)


def _draw_faults(rng: np.random.Generator, spec: CampaignSpec, n: int) -> tuple[str, ...]:
    """``n`` faults: kinds, times (some during recovery from the previous), durations, params."""
    total_s = PROCEDURE_S[spec.quick]
    out: list[tuple[float, str]] = []
    prev_end_s: float | None = None
    for _ in range(n):
        kind = FAULT_KINDS[spec.fault_kinds[int(rng.integers(len(spec.fault_kinds)))]]
        duration_s = kind.default_duration_s * _log_uniform(rng, *DURATION_FACTOR)
        if prev_end_s is not None and rng.random() < P_DURING_RECOVERY:
            at_s = prev_end_s + rng.uniform(0.0, RECOVERY_WINDOW_S)
        else:
            at_s = rng.uniform(0.0, total_s)
        prev_end_s = at_s + duration_s
        out.append((at_s, _inject_text(kind, at_s, duration_s, _draw_params(rng, kind))))
    return tuple(text for _, text in sorted(out))


def _draw_params(rng: np.random.Generator, kind: FaultKind) -> list[str]:
    texts = []
    for p in kind.params:
        if p.choices:
            texts.append(f"{p.name}={p.choices[int(rng.integers(len(p.choices)))]}")
            continue
        lo, hi, log = FAULT_PARAM_RANGES.get(p.name, (p.lo, p.hi, False))
        lo, hi = max(lo, p.lo), min(hi, p.hi)
        value = _log_uniform(rng, lo, hi) if log else rng.uniform(lo, hi)
        texts.append(f"{p.name}={value:.4g}")
    return texts


def _inject_text(kind: FaultKind, at_s: float, duration_s: float, params: Sequence[str]) -> str:
    text = f"{kind.name}@{at_s:.3f}:{duration_s:.3f}"
    return ",".join([text, *params])


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    if not (0 < lo <= hi):
        raise ValueError(f"log-uniform range needs 0 < lo <= hi, got {lo}, {hi}")
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
