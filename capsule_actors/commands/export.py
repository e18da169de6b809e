"""``capsule-actors export``: a recording's topic as a table, or the whole run for Foxglove.

``export FILE --topic T [--format csv|jsonl] [-o OUT]``: one topic as a
table. Columns: ``log_time_s`` (from the run's start), ``sequence``, then the
message's fields; ``bytes`` fields (samples, voxels) as their length in a
``<field>_bytes`` column, nested values as compact JSON. Without ``-o`` the
table goes to stdout.

``export FILE --foxglove -o OUT.mcap``: the run in Foxglove's well-known
schemas (transforms, 3D scene, point clouds, B-scans, A-scan M-mode, JSON
signals, logs; docs/visualisation.md), computed from the recording alone. A
recording without some calibration result names what is missing on one
line (stderr) and exports the rest.

``export --layout -o layout.json``: a Foxglove layout for those topics.

An output file is never overwritten.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys

FORMATS = ("csv", "jsonl")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="one topic as CSV/JSON lines, or the run for "
                                             "Foxglove (--foxglove, --layout)",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", nargs="?", default=None, help="MCAP recording")
    p.add_argument("--topic", default=None,
                   help="channel topic, e.g. distance_estimate (`info FILE` lists them)")
    p.add_argument("--format", choices=FORMATS, default="csv",
                   help="csv (a header row, then one row per message) or jsonl (one JSON "
                        "object per message); default csv")
    p.add_argument("--foxglove", action="store_true",
                   help="the whole run in Foxglove's schemas (needs -o OUT.mcap; "
                        "docs/visualisation.md)")
    p.add_argument("--layout", action="store_true",
                   help="write a Foxglove layout for --foxglove exports and --live (needs -o)")
    p.add_argument("-o", "--out", default=None, metavar="OUT",
                   help="write here, a new file (never overwritten, never through a symlink); "
                        "default stdout (--topic only)")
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


def _mode(args: argparse.Namespace) -> str:
    from capsule_actors.errors import BadInput

    modes = [m for m, on in (("topic", args.topic is not None), ("foxglove", args.foxglove),
                             ("layout", args.layout)) if on]
    if len(modes) != 1:
        raise BadInput("give exactly one of --topic T, --foxglove, --layout")
    mode = modes[0]
    if mode == "layout":
        if args.file is not None:
            raise BadInput("--layout takes no recording (it describes the exported topics)")
    elif args.file is None:
        raise BadInput(f"--{mode}: which recording? (export FILE --{mode} ...)")
    if mode != "topic" and args.out is None:
        raise BadInput(f"--{mode} writes a file: give -o OUT")
    return mode


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_new_file

    mode = _mode(args)
    if args.out is not None:
        check_new_file(args.out, "-o")
    if mode == "layout":
        return _layout(args.out)
    if mode == "foxglove":
        return _foxglove(args, args.file, args.out)
    return _table(args)


def _table(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import write_new_text
    from capsule_actors.commands._progress import activity
    from capsule_actors.commands._timeline import table
    from capsule_actors.runtime.reading import read_recording

    with activity(args, f"reading {args.file}"):
        columns, rows = table(read_recording(args.file), args.topic)
    text = render(columns, rows, args.format)
    if args.out is None:
        sys.stdout.write(text)
    else:
        write_new_text(args.out, text, "-o")
        print(f"wrote {len(rows)} rows of {args.topic} to {args.out}", file=sys.stderr)
    return 0


def _foxglove(args: argparse.Namespace, path: str, out: str) -> int:
    from capsule_actors.commands._foxglove import TOPICS, export_recording
    from capsule_actors.commands._output import open_new
    from capsule_actors.commands._progress import activity
    from capsule_actors.errors import BadInput
    from capsule_actors.runtime.reading import read_recording

    with activity(args, f"reading {path}"):
        rec = read_recording(path)
    if not any(ch.topic in TOPICS for ch in rec.channels.values()):
        raise BadInput(f"{path}: none of the procedure's topics ({', '.join(TOPICS[:4])}, ...) "
                       "is recorded; nothing to export")
    with activity(args, f"converting to {out}"), open_new(out, "-o", binary=True) as fh:
        try:
            report = export_recording(rec, fh)
        except OSError as exc:
            raise BadInput(f"-o: cannot write {out} ({exc.strerror or exc})") from None
    if report.missing:
        print(f"capsule-actors export: {path}: not in the recording: "
              f"{', '.join(report.missing)}; exported the rest", file=sys.stderr)
    print(f"wrote {report.messages_out} Foxglove messages on {len(report.topics)} topics "
          f"(from {report.messages_in} recorded) to {out}", file=sys.stderr)
    return 0


def _layout(out: str) -> int:
    from capsule_actors.commands._foxglove_layout import layout_json
    from capsule_actors.commands._output import write_new_text

    write_new_text(out, layout_json(), "-o")
    print(f"wrote a Foxglove layout to {out}", file=sys.stderr)
    return 0
