"""``capsule-actors bench <target>``: benchmark targets, one module each.

A target ``NAME`` lives in ``capsule_actors.commands.bench_NAME`` and exposes
``add_target(subparsers)`` which adds a sub-parser and calls
``set_defaults(func=run)``. Missing modules are skipped, as in cli.py; add a
target by adding its module and its name to :data:`TARGETS`.
"""

from __future__ import annotations

import argparse

from capsule_actors.cli import import_optional

TARGETS: tuple[str, ...] = ("runtime", "plan", "control", "serve", "sim", "faults", "info")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench", help="run a benchmark target and print its figures",
        description="Benchmark targets: figures as ratios against a baseline measured in the "
                    "same run (speed goals live here, not in timed tests); --json on each.")
    targets = parser.add_subparsers(dest="target", metavar="TARGET")
    for name in TARGETS:
        module = import_optional(f"capsule_actors.commands.bench_{name}")
        if module is not None:
            module.add_target(targets)
    parser.set_defaults(func=_no_target, bench_parser=parser)


def _no_target(args: argparse.Namespace) -> int:
    args.bench_parser.print_help()
    return 2
