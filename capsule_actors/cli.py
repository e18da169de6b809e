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
    "campaign",
    "completion",
)
NO_PROGRESS_HELP = "no progress display (progress is shown only on a terminal, on stderr)"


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


def version_text() -> str:
    """``capsule-actors VERSION`` and, when known, the git revision recordings store."""
    from capsule_actors.runtime.kernel import git_revision

    rev = git_revision()
    return f"capsule-actors {__version__}" + (f" (git {rev})" if rev else "")


class _VersionAction(argparse.Action):
    """``--version``: computed only when asked (it runs git)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str | None = None) -> None:
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        print(version_text())
        parser.exit(0)


def subparsers_of(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The sub-commands of ``parser`` by name (empty for a leaf)."""
    out: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            out.update(action.choices)
    return out


def _leaves(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    subs = subparsers_of(parser)
    if not subs:
        return [parser]
    return [leaf for sub in subs.values() for leaf in _leaves(sub)]


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="capsule-actors",
        description="Robot-assisted lens-capsule cleaning: simulate, run, record, replay. "
                    "Machine-readable output: --json (stdout) or --json-out FILE on every "
                    "command that has any (docs/cli.md).",
    )
    parser.add_argument("--version", action=_VersionAction,
                        help="print the version and the git revision (when known) and exit")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        module = import_optional(f"capsule_actors.commands.{name}")
        if module is not None:
            module.add_parser(subparsers)
    # One flag everywhere, so scripts can pass it to any command.
    for leaf in _leaves(parser):
        if "--no-progress" not in leaf._option_string_actions:
            leaf.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    if "_ARGCOMPLETE" in os.environ:  # a shell asking for completions (`completion SHELL`)
        import argcomplete

        argcomplete.autocomplete(parser)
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
