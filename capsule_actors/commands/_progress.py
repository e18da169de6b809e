"""Progress of long work: on a terminal only (rich, on stderr), silent otherwise.

Shown when stderr is a terminal and ``--no-progress`` was not given (every
command accepts it, see ``cli.build_parser``); a pipe, a file or CI sees
nothing, so stdout and stderr stay machine-readable.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any


def wanted(args: argparse.Namespace) -> bool:
    """Whether to show progress: stderr is a terminal and ``--no-progress`` is absent."""
    if getattr(args, "no_progress", False):
        return False
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


@contextmanager
def activity(args: argparse.Namespace, text: str) -> Iterator[None]:
    """A spinner with ``text`` and the elapsed time while the block runs (work of unknown size)."""
    if not wanted(args):
        yield
        return
    from rich.console import Console

    with Console(stderr=True).status(text, spinner="dots"):
        yield


def bar(args: argparse.Namespace) -> Any:
    """A rich Progress (description, bar, done/total, elapsed) on stderr; disabled
    (prints nothing) unless :func:`wanted`."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("{task.description}"), BarColumn(),
               TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn())
    return Progress(*columns, console=Console(stderr=True), disable=not wanted(args),
                    transient=True)
