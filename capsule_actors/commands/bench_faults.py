"""``capsule-actors bench faults``: every fault kind injected in every procedure step.

On each scenario one clean run (same seed, ``--quick``) gives when each step
runs (the truth monitor's ``step_spans``); then for every fault kind of
``capsule-actors faults`` and every step, a run with that fault injected at
40 % of the step (its default duration and parameters), cut
:data:`AFTER_S` simulated seconds later. Each row: the supervisor's first
reaction after the injection (hold / retract / fault), the outcome, the
truth monitor's minimum after the injection and its unnoticed unsafe time.
A row is *safe* when there is no contact and no unnoticed unsafe time.
Prints a table (``--json``: the rows); exits 1 when a row is unsafe.

A simulated run is the same as ``capsule-actors run --quick`` until the
fault: the clean run's step times hold for it (one seed, one recording).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

AFTER_S = 12.0  # simulated seconds after the injection: the reaction, a retry, a halt
INJECT_FRACTION = 0.4  # where in the step's span the fault starts
DEFAULT_SCENARIOS = ("phantom", "capsule_actors/data/pig.toml")
MAX_ROWS = 1000  # kinds x steps x scenarios: far beyond today's 13 x 7 x 2


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "faults", help="fault kind x procedure step matrix on the phantom and the pig",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", action="append", default=None, metavar="FILE",
                        help="scenario TOML, repeatable ('phantom': the built-in; "
                             "default: phantom and the pig)")
    parser.add_argument("--seed", type=int, default=3, help="run seed (default 3)")
    parser.add_argument("--kind", action="append", default=None, metavar="K",
                        help="only these fault kinds (repeatable; default all)")
    parser.add_argument("--step", action="append", default=None, metavar="S",
                        help="only these steps (repeatable; default all)")
    parser.add_argument("--skip", action="append", default=[], metavar="STEP",
                        help="skip a procedure step in every run, repeatable")
    add_json_options(parser, "the rows")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.drivers.sim.faults import FAULT_KINDS
    from capsule_actors.errors import BadInput
    from capsule_actors.procedure.machine import STEPS

    kinds = tuple(args.kind or FAULT_KINDS)
    steps = tuple(args.step or STEPS)
    bad = sorted(set(kinds) - set(FAULT_KINDS)) + sorted((set(steps) | set(args.skip))
                                                         - set(STEPS))
    if bad:
        raise BadInput(f"bench faults: unknown kind(s)/step(s) {bad}; kinds are "
                       f"{list(FAULT_KINDS)}, steps {list(STEPS)}")
    check_json_out(args)
    rows: list[dict[str, Any]] = []
    wall0 = time.monotonic()
    for scenario in args.scenario or DEFAULT_SCENARIOS:
        rows += scenario_matrix(scenario, args.seed, kinds, steps, skip=tuple(args.skip))
        assert len(rows) <= MAX_ROWS
    wall_s = time.monotonic() - wall0
    doc = {"seed": args.seed, "after_s": AFTER_S, "inject_fraction": INJECT_FRACTION,
           "rows": rows, "wall_s": wall_s}
    if not emit_json(args, schema_name("bench.faults"), doc):
        print_table(rows, wall_s)
    return 0 if all(r["safe"] for r in rows) else 1


def scenario_matrix(scenario_name: str, seed: int, kinds: tuple[str, ...],
                    steps: tuple[str, ...], overrides: dict[str, Any] | None = None,
                    skip: tuple[str, ...] = ()) -> list[dict[str, Any]]:
    """The rows of one scenario: a clean run for the step times, then one run per cell."""
    clean = _simulate(_scenario(scenario_name, seed), overrides, skip)
    spans: dict[str, dict[str, Any]] = {}
    for span in clean["truth"].get("step_spans", []):
        spans.setdefault(span["step"], span)  # the first attempt of each step
    rows = []
    for step in steps:
        for kind in kinds:
            if step not in spans:
                rows.append(_row(scenario_name, kind, step, None, None, clean))
                continue
            rows.append(cell(scenario_name, seed, kind, step, spans[step], overrides, skip))
    return rows


def cell(scenario_name: str, seed: int, kind: str, step: str, span: dict[str, Any],
         overrides: dict[str, Any] | None = None, skip: tuple[str, ...] = ()
         ) -> dict[str, Any]:
    """One fault kind injected at :data:`INJECT_FRACTION` of ``step``'s ``span``
    (``{start_s, end_s}`` of the same seed's clean run), run :data:`AFTER_S` more."""
    at_s = span["start_s"] + INJECT_FRACTION * (span["end_s"] - span["start_s"])
    at_s = math.floor(at_s * 100) / 100
    outcome = _simulate(_scenario(scenario_name, seed, (_fault(kind, at_s),)), overrides, skip,
                        duration_s=at_s + AFTER_S)
    return _row(scenario_name, kind, step, at_s, outcome, outcome)


def _scenario(name: str, seed: int, faults: tuple[Any, ...] = ()) -> Any:
    from capsule_actors.drivers.sim.scenario import load_scenario

    return load_scenario(None if name == "phantom" else name, seed=seed, faults=faults)


def _fault(kind: str, at_s: float) -> Any:
    from capsule_actors.drivers.sim.faults import parse_inject

    return parse_inject(f"{kind}@{at_s:g}")


def _simulate(scenario: Any, overrides: dict[str, Any] | None, skip: tuple[str, ...],
              duration_s: float | None = None) -> dict[str, Any]:
    from capsule_actors.commands.run import DEFAULT_DURATION_S, available_steps, simulate_procedure

    steps, _ = available_steps()
    return simulate_procedure(scenario, None, quick=True, available=steps, skip=skip,
                              duration_s=duration_s or DEFAULT_DURATION_S, overrides=overrides)


def _row(scenario: str, kind: str, step: str, at_s: float | None, outcome: dict | None,
         clean: dict) -> dict[str, Any]:
    if outcome is None:
        return {"scenario": scenario, "kind": kind, "step": step, "at_s": None,
                "reaction": "", "outcome": f"step not reached (clean run: "
                                           f"{clean['steps'].get(step, '?')})",
                "min_after_um": None, "unnoticed_s": 0.0, "contact": False, "safe": True}
    truth = outcome["truth"]
    reaction = _first_reaction(outcome, at_s)
    if outcome["faulted"]:
        result = f"fault: {outcome['fault_reason'].split(':')[0]}"
    elif outcome["phase"] in ("running", "paused", "idle"):
        result = "continuing"
    else:
        result = outcome["phase"]
    return {"scenario": scenario, "kind": kind, "step": step, "at_s": at_s,
            "reaction": reaction, "outcome": result,
            "min_after_um": _min_after_um(truth, at_s),
            "unnoticed_s": truth["unnoticed_unsafe_s"], "contact": truth["contact"],
            "safe": not truth["contact"] and truth["unnoticed_unsafe_s"] == 0}


def _first_reaction(outcome: dict, at_s: float) -> str:
    """The supervisor's first hold / retract / fault at or after the injection."""
    for event in outcome.get("safety_decisions", []):
        if event["t_s"] >= at_s - 1e-9 and event["level"] in ("warn", "retract", "fault") \
                and not event["reason"].startswith("command_"):
            return f"{event['level']}:{event['reason']} +{event['t_s'] - at_s:.2f} s"
    return "none"


def _min_after_um(truth: dict, at_s: float) -> float | None:
    """The true minimum from the second the fault began on (``truth.min_per_s_um``)."""
    mins = [m for m in truth.get("min_per_s_um", [])[int(at_s):] if m is not None]
    return min(mins) if mins else None


def print_table(rows: list[dict[str, Any]], wall_s: float) -> None:
    header = ("scenario", "step", "kind", "at s", "first reaction", "outcome",
              "true min after µm", "unnoticed s", "safe")
    lines = [header]
    for r in rows:
        lines.append((Path(r["scenario"]).stem, r["step"], r["kind"],
                      "-" if r["at_s"] is None else f"{r['at_s']:g}", r["reaction"],
                      r["outcome"], "-" if r["min_after_um"] is None
                      else f"{r['min_after_um']:.0f}", f"{r['unnoticed_s']:.2f}",
                      "yes" if r["safe"] else "NO"))
    widths = [max(len(str(line[i])) for line in lines) for i in range(len(header))]
    for line in lines:
        print("  ".join(str(v).ljust(w) for v, w in zip(line, widths, strict=True)))
    unsafe = sum(not r["safe"] for r in rows)
    print(f"{len(rows)} cells, {unsafe} unsafe, {wall_s:.0f} s wall")
