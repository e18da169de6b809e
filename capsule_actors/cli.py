"""Command-line entry point: ``capsule-actors COMMAND ...``.

Each command lives in ``capsule_actors.commands.<name>`` and exposes
``add_parser(subparsers)`` (which must set ``func`` via ``set_defaults``) and
keeps heavy imports inside its run function so ``--help`` stays fast.
Expected errors (:class:`~capsule_actors.errors.CapsuleError`) become one line
on stderr and the error's exit code; anything else is a bug and keeps its
traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from capsule_actors import __version__
from capsule_actors.errors import CapsuleError

# Exit status when stdout's reader closed the pipe (the shell's 128 + SIGPIPE).
EXIT_BROKEN_PIPE = 141

# Order is the order shown in --help. A module that does not exist yet is
# skipped so partially built trees still run.
COMMAND_MODULES: tuple[str, ...] = (
    "run",
    "serve",
    "ctl",
    "replay",
    "info",
    "recover",
    "events",
    "export",
    "plot",
    "scenario",
    "faults",
    "device",
    "reproduce",
    "plan",
    "bench",
)


class _OneLineParser(argparse.ArgumentParser):
    """An argument error is one line on stderr and exit 2 (the usage is in ``--help``).

    Sub-parsers inherit the class (``add_subparsers`` uses ``type(parent)``).
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def import_optional(name: str) -> ModuleType | None:
    """Import module ``name``; ``None`` if that module itself does not exist yet.

    A missing dependency *inside* it still raises (that is a bug, not a partial tree).
    """
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="capsule-actors",
        description="Robot-assisted lens-capsule cleaning: simulate, run, record, replay.",
    )
    parser.add_argument("--version", action="version", version=f"capsule-actors {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = import_optional(f"capsule_actors.commands.{name}")
        if module is not None:
            module.add_parser(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        code = args.func(args)
        sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
    except BrokenPipeError:
        # The reader went away (``capsule-actors info F | head``): not an error
        # of ours. Point stdout at /dev/null so the exit flush stays quiet.
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except CapsuleError as exc:
        print(f"capsule-actors {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"capsule-actors {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
