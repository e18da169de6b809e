"""``capsule-actors events FILE [--kind K ...] [--json]``: what happened, in order.

The procedure's phases and steps (with their figures), every supervisor
decision, operator commands, switch changes, refused motions, failed fits,
actor restarts and inbox drops, with their log time from the run's start.
"""

from __future__ import annotations

import argparse
import json


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "events", help="timeline of a recording: steps, safety decisions, faults, drops")
    p.add_argument("file", help="MCAP recording")
    p.add_argument("--kind", action="append", default=None, metavar="K",
                   help="only entries whose kind starts with K (repeatable), e.g. safety, step")
    p.add_argument("--json", action="store_true", help="machine-readable output (a JSON list)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._timeline import timeline
    from capsule_actors.runtime.reading import read_recording

    events = timeline(read_recording(args.file))
    if args.kind:
        events = [e for e in events if any(e.kind.startswith(k) for k in args.kind)]
    if args.json:
        print(json.dumps([e.as_dict() for e in events], indent=1))
        return 0
    width = max((len(e.source) for e in events), default=0)
    for e in events:
        print(f"{e.time_s:10.3f} s  {e.source:<{width}}  {e.kind:<16} {e.text}")
    print(f"{len(events)} entries")
    return 0
