"""``capsule-actors recover FILE -o OUT``: salvage a recording whose writer died."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "recover", help="salvage an unfinished recording into a valid file",
        description="Copy every intact record of FILE (no footer, torn last chunk) into a "
                    "new finished MCAP file OUT. Never writes over its input or any file.")
    parser.add_argument("file", help="damaged MCAP recording")
    parser.add_argument("-o", "--output", required=True,
                        help="new file to write (must not exist; never through a symlink)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._output import check_new_file
    from capsule_actors.commands._progress import activity
    from capsule_actors.runtime.reading import recover_recording

    check_new_file(args.output, "-o")  # then written through O_EXCL (.partial, link)
    with activity(args, f"recovering {args.file}"):
        report = recover_recording(args.file, args.output)
    state = "had a footer" if report.had_footer else "had no footer"
    print(f"recovered {report.kept_messages} messages into {args.output} "
          f"(input {state}; stopped at: {report.stopped_because})")
    return 0
