"""``capsule-actors bench info FILE [--scan]``: how long ``info`` takes on a recording."""

from __future__ import annotations

import argparse
import time

TARGET_SUMMARY_S = 1.0  # issue #12: info on the full default run's recording
REPEATS = 3


def add_target(subparsers: argparse._SubParsersAction) -> None:
    from capsule_actors.commands._output import add_json_options

    parser = subparsers.add_parser(
        "info", help="time 'info FILE' from the summary section (and, with --scan, the scan)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("file", help="MCAP recording")
    parser.add_argument("--scan", action="store_true",
                        help="also time the full validated scan (the fallback)")
    add_json_options(parser, "the figures")
    parser.set_defaults(func=run)


def _best_of(fn, path: str) -> tuple[float, dict]:  # type: ignore[no-untyped-def]
    best_s, info = float("inf"), {}
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        info = fn(path)
        best_s = min(best_s, time.perf_counter() - t0)
    return best_s, info


def run(args: argparse.Namespace) -> int:
    import os

    from capsule_actors.commands._output import check_json_out, emit_json, schema_name
    from capsule_actors.commands.info import _scanned, summarize

    check_json_out(args)
    figures: dict[str, object] = {"file": args.file, "bytes": os.path.getsize(args.file)}
    summary_s, info = _best_of(summarize, args.file)
    figures.update({"source": info["source"], "messages": info["messages"],
                    "info_s": summary_s, "target_s": TARGET_SUMMARY_S})
    if args.scan:
        scan_s, _ = _best_of(_scanned, args.file)
        figures["scan_s"] = scan_s
    if emit_json(args, schema_name("bench.info"), figures):
        return 0
    print(f"{args.file}: {figures['bytes']} bytes, {info['messages']} messages")
    print(f"  info from the {info['source']}: {summary_s:.3f} s (best of {REPEATS}; "
          f"target < {TARGET_SUMMARY_S:g} s)")
    if args.scan:
        print(f"  info by a validated scan of the whole file: {figures['scan_s']:.1f} s")
    return 0
