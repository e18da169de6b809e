"""What commands write: JSON documents, new files, and human output fit for pipes.

The convention (docs/cli.md, README):

* ``--json`` prints one JSON document on stdout and nothing else there (the
  human output is not printed; notes and progress go to stderr);
  ``--json-out FILE`` writes the same document to a new file and keeps the
  human output on stdout. Every document's first key is ``schema``, a name
  with a version (``capsule-actors.run/1``); its keys are listed in
  docs/cli.md, and ``tests/test_cli_json.py`` holds the two to each other.
* Every file or directory a command writes is checked before any work (so a
  long computation is not lost to a typo at the end) and created exclusively
  without following a link (``O_CREAT | O_EXCL | O_NOFOLLOW``): nothing on
  disk is ever replaced, and a symlink, dangling or not, is refused.
* Human output on a terminal may use rich; into a pipe or file it is plain
  text, one record per line, never wrapped and without box drawing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from capsule_actors.errors import BadInput

SCHEMA_PREFIX = "capsule-actors."
# O_NOFOLLOW refuses a link as the last component; O_EXCL already does with
# O_CREAT, O_NOFOLLOW says so where a reader looks.
_NEW_FILE_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
_NEW_FILE_MODE = 0o644


def schema_name(command: str, version: int = 1) -> str:
    """``capsule-actors.<command>/<version>``, the ``schema`` of a JSON document."""
    assert command and " " not in command, command
    assert version >= 1, version
    return f"{SCHEMA_PREFIX}{command}/{version}"


# ------------------------------------------------------------------ JSON


def add_json_options(parser: argparse.ArgumentParser, what: str) -> None:
    """``--json`` (stdout) and ``--json-out FILE`` (a new file) for ``what``."""
    parser.add_argument("--json", action="store_true",
                        help=f"print {what} as one JSON document on stdout instead of the "
                             "human output (keys: docs/cli.md)")
    parser.add_argument("--json-out", metavar="FILE", default=None,
                        help=f"also write {what} as JSON to FILE, a new file (never "
                             "overwritten, never through a symlink)")


def check_json_out(args: argparse.Namespace) -> None:
    """Refuse ``--json-out`` before any work unless it can be created."""
    if getattr(args, "json_out", None) is not None:
        check_new_file(args.json_out, "--json-out")


def json_ready(obj: Any) -> Any:
    """``obj`` with numpy scalars/arrays as Python values and non-finite floats as None."""
    if isinstance(obj, dict):
        return {str(k): json_ready(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_ready(v) for v in obj]
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy array or scalar
        return json_ready(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_document(schema: str, payload: dict[str, Any]) -> dict[str, Any]:
    """``payload`` under its ``schema`` (first key), made JSON-ready."""
    assert schema.startswith(SCHEMA_PREFIX), schema
    assert "schema" not in payload, "payload must not carry its own schema key"
    return {"schema": schema, **json_ready(payload)}


def emit_json(args: argparse.Namespace, schema: str, payload: dict[str, Any]) -> bool:
    """Print and/or write the document as ``--json``/``--json-out`` ask.

    Returns whether the human output is to be skipped (``--json`` was given).
    """
    doc = json_document(schema, payload)
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    if getattr(args, "json_out", None) is not None:
        write_new_text(args.json_out, text, "--json-out")
    if getattr(args, "json", False):
        sys.stdout.write(text)
        return True
    return False


# ------------------------------------------------------------------ new files


def _parent(p: Path) -> Path:
    return p.parent if str(p.parent) else Path(".")


def check_new_file(path: str | Path, flag: str) -> Path:
    """Raise BadInput unless ``path`` can be created as a new file (no link, no file)."""
    p = Path(path)
    if p.is_symlink():
        raise BadInput(f"{flag}: {p} is a symbolic link (refusing to write through it)")
    if p.exists():
        raise BadInput(f"{flag}: {p} already exists (refusing to overwrite it)")
    if not _parent(p).is_dir():
        raise BadInput(f"{flag}: cannot write {p}: directory {_parent(p)} does not exist")
    return p


def check_output_dir(path: str | Path, flag: str, contents: Sequence[str] = ()) -> Path:
    """Raise BadInput unless ``path`` is (or can become) a real directory without ``contents``."""
    p = Path(path)
    if p.is_symlink():
        raise BadInput(f"{flag}: {p} is a symbolic link (refusing to write through it)")
    if p.exists() and not p.is_dir():
        raise BadInput(f"{flag}: {p} exists and is not a directory")
    if not p.exists() and not _parent(p).is_dir():
        raise BadInput(f"{flag}: directory {_parent(p)} does not exist")
    if p.exists():
        for name in contents:
            check_new_file(p / name, flag)
    return p


def make_output_dir(path: Path, flag: str) -> None:
    """Create ``path`` unless it is already a real directory (checked, not followed)."""
    try:
        os.mkdir(path)
    except FileExistsError:
        mode = os.lstat(path).st_mode
        if stat.S_ISLNK(mode):
            raise BadInput(f"{flag}: {path} is a symbolic link (refusing to write through "
                           "it)") from None
        if not stat.S_ISDIR(mode):
            raise BadInput(f"{flag}: {path} exists and is not a directory") from None
    except OSError as exc:
        raise BadInput(f"{flag}: cannot create {path} ({exc.strerror})") from None


@contextmanager
def open_new(path: str | Path, flag: str, binary: bool = False) -> Iterator[IO[Any]]:
    """Open ``path`` as a new file, exclusively, without following a link.

    Anything on disk already (file, link, directory) is one line of BadInput.
    """
    try:
        fd = os.open(path, _NEW_FILE_FLAGS, _NEW_FILE_MODE)
    except FileExistsError:
        what = "is a symbolic link" if os.path.islink(path) else "already exists"
        raise BadInput(f"{flag}: {path} {what} (refusing to overwrite it)") from None
    except OSError as exc:
        raise BadInput(f"{flag}: cannot write {path} ({exc.strerror})") from None
    mode = "wb" if binary else "w"
    with os.fdopen(fd, mode, **({} if binary else {"encoding": "utf-8"})) as fh:
        yield fh


def write_new_text(path: str | Path, text: str, flag: str) -> None:
    """Write ``text`` to a new file (see :func:`open_new`); OSError becomes BadInput."""
    with open_new(path, flag) as fh:
        try:
            fh.write(text)
        except OSError as exc:
            raise BadInput(f"{flag}: cannot write {path} ({exc.strerror})") from None


# ------------------------------------------------------------------ human output


def stdout_is_terminal() -> bool:
    """Whether stdout is a terminal (rich tables) rather than a pipe or file (plain lines)."""
    try:
        return sys.stdout.isatty()
    except (AttributeError, ValueError):
        return False


def print_table(title: str, columns: Sequence[str], rows: Sequence[Sequence[str]],
                file: IO[str] | None = None) -> None:
    """A table: rich on a terminal; else a title line, a header and one line per row,
    columns padded with spaces, never wrapped."""
    out = sys.stdout if file is None else file
    if file is None and stdout_is_terminal():
        from rich.console import Console
        from rich.table import Table
        from rich.text import Text

        table = Table(title=title)
        for c in columns:
            table.add_column(c)
        for row in rows:
            table.add_row(*(Text(cell) for cell in row))
        Console(highlight=False).print(table)
        return
    widths = [max([len(c)] + [len(r[i]) for r in rows]) for i, c in enumerate(columns)]
    print(title, file=out)
    for row in (list(columns), *rows):
        cells = [cell.ljust(w) for cell, w in zip(row, widths, strict=True)]
        print("  ".join(cells).rstrip(), file=out)
