"""``capsule-actors faults [--json]``: every injectable fault kind and its parameters."""

from __future__ import annotations

import argparse
import math
from typing import Any

SYNTAX = "--inject NAME@T[:DURATION][,KEY=VALUE...]   (T, DURATION in seconds)"
EXAMPLES = ("ascan_dropout@2.5:0.5", "second_tissue@3:2,offset_mm=-0.4",
            "motor_stall@4:1,joint=theta1", "latency_spike@1,device=robot,delay_ms=300")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "faults", help="list the fault kinds the simulated devices can inject",
        description="Every fault kind the simulated devices can inject, with its device, "
                    "default duration and parameters, and the --inject syntax.")
    add_json_options(parser, "the catalogue")
    parser.set_defaults(func=run)


def _range(lo: float, hi: float) -> str:
    return f"{lo:g}..{hi:g}" if math.isfinite(lo) and math.isfinite(hi) else ""


def catalogue() -> list[dict[str, Any]]:
    """The fault kinds as JSON-able dicts."""
    from capsule_actors.drivers.sim.faults import FAULT_KINDS

    out = []
    for kind in FAULT_KINDS.values():
        params = []
        for p in kind.params:
            entry: dict[str, Any] = {"name": p.name, "default": p.default, "help": p.help}
            if p.choices:
                entry["choices"] = list(p.choices)
            else:
                entry["range"] = _range(p.lo, p.hi)
            params.append(entry)
        out.append({"kind": kind.name, "device": kind.device or "(device parameter)",
                    "default_duration_s": kind.default_duration_s, "help": kind.help,
                    "params": params})
    return out


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name

    check_json_out(args)
    kinds = catalogue()
    if emit_json(args, schema_name("faults"),
                 {"syntax": SYNTAX, "examples": list(EXAMPLES), "kinds": kinds}):
        return 0
    print(f"syntax: {SYNTAX}")
    print("   or: [[faults]] tables in a scenario file: kind, at_s, duration_s, KEY = VALUE")
    print("examples: " + "  ".join(EXAMPLES))
    for k in kinds:
        print()
        print(f"{k['kind']}  [{k['device']}, default duration {k['default_duration_s']:g} s]")
        print(f"    {k['help']}")
        for p in k["params"]:
            allowed = ", ".join(p["choices"]) if "choices" in p else p["range"]
            print(f"    {p['name']} = {p['default']}  ({allowed})  {p['help']}")
    return 0
