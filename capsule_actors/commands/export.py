"""``capsule-actors export FILE --topic T [--format csv|jsonl] [-o OUT]``: one topic as a table.

Columns: ``log_time_s`` (from the run's start), ``sequence``, then the
message's fields; ``bytes`` fields (samples, voxels) as their length in a
``<field>_bytes`` column, nested values as compact JSON. Without ``-o`` the
table goes to stdout; an output file is never overwritten.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys

FORMATS = ("csv", "jsonl")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="one topic of a recording as CSV or JSON lines",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", help="MCAP recording")
    p.add_argument("--topic", required=True,
                   help="channel topic, e.g. distance_estimate (`info FILE` lists them)")
    p.add_argument("--format", choices=FORMATS, default="csv",
                   help="csv (a header row, then one row per message) or jsonl (one JSON "
                        "object per message); default csv")
    p.add_argument("-o", "--out", default=None, metavar="OUT",
                   help="write here, a new file (never overwritten, never through a symlink); "
                        "default stdout")
    p.set_defaults(func=run)


def render(columns: list[str], rows: list[list[object]], fmt: str) -> str:
    buf = io.StringIO()
    if fmt == "csv":
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows(rows)
    else:
        for row in rows:
            buf.write(json.dumps(dict(zip(columns, row, strict=True))) + "\n")
    return buf.getvalue()


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_new_file, write_new_text
    from capsule_actors.commands._progress import activity
    from capsule_actors.commands._timeline import table
    from capsule_actors.runtime.reading import read_recording

    if args.out is not None:
        check_new_file(args.out, "-o")
    with activity(args, f"reading {args.file}"):
        columns, rows = table(read_recording(args.file), args.topic)
    text = render(columns, rows, args.format)
    if args.out is None:
        sys.stdout.write(text)
    else:
        write_new_text(args.out, text, "-o")
        print(f"wrote {len(rows)} rows of {args.topic} to {args.out}", file=sys.stderr)
    return 0
