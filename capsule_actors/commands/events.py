"""``capsule-actors events FILE [--kind K ...] [--json]``: what happened, in order.

The procedure's phases and steps (with their figures), every supervisor
decision, operator commands, switch changes, refused motions, failed fits,
actor restarts and inbox drops, with their log time from the run's start.
"""

from __future__ import annotations

import argparse


def _kind(text: str) -> str:
    """An argparse type: a known kind family, optionally ``FAMILY:SUBKIND``."""
    from capsule_actors.commands._timeline import KINDS

    if text.split(":", 1)[0] not in KINDS:
        raise argparse.ArgumentTypeError(
            f"unknown kind {text!r} (kinds: {', '.join(KINDS)}; e.g. safety:retract)")
    return text


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    p = subparsers.add_parser(
        "events", help="timeline of a recording: steps, safety decisions, faults, drops",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="MCAP recording")
    p.add_argument("--kind", action="append", default=None, metavar="K", type=_kind,
                   help="only entries whose kind is K or starts with K: (repeatable); kinds: "
                        "phase, step, safety, operator, switch, motion, fit, supervision, drop")
    add_json_options(p, "the timeline")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.commands._progress import activity
    from capsule_actors.commands._timeline import timeline
    from capsule_actors.runtime.reading import read_recording

    check_json_out(args)
    with activity(args, f"reading {args.file}"):
        events = timeline(read_recording(args.file))
    if args.kind:
        events = [e for e in events
                  if any(e.kind == k or e.kind.startswith(k + ":") for k in args.kind)]
    if emit_json(args, schema_name("events"), {"file": str(args.file),
                                                "events": [e.as_dict() for e in events]}):
        return 0
    width = max((len(e.source) for e in events), default=0)
    for e in events:
        print(f"{e.time_s:10.3f} s  {e.source:<{width}}  {e.kind:<16} {e.text}")
    print(f"{len(events)} entries")
    return 0
