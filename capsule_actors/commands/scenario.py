"""``capsule-actors scenario show|check [FILE]``: the resolved scenario, in file units.

Also home of the shared scenario options other commands reuse
(``--scenario FILE``, ``--seed N``, ``--inject SPEC``)::

    from capsule_actors.commands.scenario import add_scenario_options, scenario_from_args
"""

from __future__ import annotations

import argparse
from typing import Any

INJECT_HELP = ("inject a fault: NAME@T[:DURATION][,KEY=VALUE...] (seconds; e.g. "
               "ascan_dropout@2.5:0.5); repeatable; `capsule-actors faults` lists the kinds")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "scenario", help="show or check a scenario file (the built-in phantom by default)",
        description="Show a scenario resolved (every key, defaults filled in, file units) or "
                    "check one (one line; exit 2 naming the key if bad). Keys: "
                    "docs/scenario.md.")
    sub = parser.add_subparsers(dest="scenario_command", metavar="ACTION", required=True)
    show = sub.add_parser("show", help="print the resolved scenario (every key, file units)",
                          description="Print the resolved scenario as TOML (or JSON): every "
                                      "key, defaults filled in, file units.")
    check = sub.add_parser("check", help="validate a scenario file; one line, exit 2 if bad",
                           description="Validate a scenario file: one line, exit 0 if it is "
                                       "good, exit 2 naming the offending key if not.")
    for p in (show, check):
        p.add_argument("file", nargs="?", default=None,
                       help="scenario TOML (default: the built-in phantom; 'pig' for the "
                            "built-in pig eye)")
        p.add_argument("--seed", type=int, default=None, help="override the scenario seed")
        p.add_argument("--inject", action="append", default=[], metavar="SPEC",
                       help=INJECT_HELP)
    add_json_options(show, "the resolved scenario")
    parser.set_defaults(func=run)


def add_scenario_options(parser: argparse.ArgumentParser) -> None:
    """``--scenario FILE``, ``--seed N`` and repeatable ``--inject SPEC`` on ``parser``."""
    parser.add_argument("--scenario", default=None, metavar="FILE",
                        help="scenario TOML (default: the built-in phantom; 'pig' for the "
                             "built-in pig eye)")
    parser.add_argument("--seed", type=int, default=None, help="override the scenario seed")
    parser.add_argument("--inject", action="append", default=[], metavar="SPEC",
                        help=INJECT_HELP)


def resolve(path: str | None, seed: int | None, inject: list[str]) -> Any:
    """Load a scenario (``None``/"phantom"/"pig" = built-in), override seed, add faults.

    Raises
    ------
    BadInput
        Bad file, key or ``--inject`` text (one line).
    """
    from importlib import resources

    from capsule_actors.drivers.sim.faults import parse_inject
    from capsule_actors.drivers.sim.scenario import EYE_KINDS, load_scenario

    faults = tuple(parse_inject(text) for text in inject)
    if path in EYE_KINDS:
        with resources.as_file(resources.files("capsule_actors") / f"data/{path}.toml") as p:
            return load_scenario(p, seed=seed, faults=faults)
    return load_scenario(path, seed=seed, faults=faults)


def scenario_from_args(args: argparse.Namespace) -> Any:
    """The scenario named by :func:`add_scenario_options` arguments."""
    return resolve(args.scenario, args.seed, list(args.inject))


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name

    if args.scenario_command == "show":
        check_json_out(args)
    scenario = resolve(args.file, args.seed, list(args.inject))
    if args.scenario_command == "check":
        name = args.file or "built-in phantom"
        print(f"{name}: ok (eye {scenario.eye.kind}, seed {scenario.seed}, "
              f"{len(scenario.faults)} faults)")
        return 0
    if not emit_json(args, schema_name("scenario"),
                     {"source": args.file or "built-in phantom", "scenario": scenario.to_dict()}):
        print(scenario.to_toml(), end="")
    return 0
