"""``capsule-actors replay FILE --verify [--speed X]``: exact replay of a recording."""

from __future__ import annotations

import argparse
import math


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay", help="re-run every recorded actor on its recorded inbox",
        description="Re-feed every recorded actor its recorded inbox in recorded order; with "
                    "--verify first check every channel's hash chain (any edited, dropped, "
                    "inserted or reordered message, input or output), then compare each "
                    "output with the recorded one byte for byte (exit 0 all match, 1 on the "
                    "first tampered message or divergence, 2 on a bad file).")
    parser.add_argument("file", help="MCAP recording")
    parser.add_argument("--verify", action="store_true",
                        help="check the hash chains, compare outputs with the recording "
                             "(exit 1 on a tampered message or divergence)")
    parser.add_argument("--speed", type=float, default=None, metavar="X",
                        help="pace at X times recorded time (default: as fast as possible)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from capsule_actors.commands._progress import activity
    from capsule_actors.errors import BadInput, VerificationFailed
    from capsule_actors.runtime.reading import read_recording
    from capsule_actors.runtime.replay import replay_recording

    if args.speed is not None and not (math.isfinite(args.speed) and args.speed > 0):
        raise BadInput(f"--speed must be a finite number > 0, got {args.speed}")
    with activity(args, f"{'verifying' if args.verify else 'replaying'} {args.file}"):
        report = replay_recording(read_recording(args.file), speed=args.speed,
                                  check_chain=args.verify)
    if report.chain is not None:
        print(report.chain.describe())
    consumed = sum(report.consumed.values())
    compared = sum(report.outputs_compared.values())
    if report.divergence is not None:
        if args.verify:
            raise VerificationFailed(report.divergence.describe())
        print(f"replayed {consumed} consumptions; {report.divergence.describe()}")
        return 0
    verb = "verified" if args.verify else "replayed"
    restarts = sum(report.restarts.values())
    print(f"{verb}: {len(report.consumed)} actors, {consumed} consumptions, "
          f"{compared} outputs identical, {restarts} restarts re-enacted")
    return 0
