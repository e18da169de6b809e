"""Reading a user's TOML file (scenario, devices): a regular file, bounded in size and
nesting, UTF-8, valid TOML.

Every failure is one line naming the file, raised as the caller's
:class:`~capsule_actors.errors.BadInput` subclass.
"""

from __future__ import annotations

import os
import stat
import tomllib
from pathlib import Path
from typing import Any

from capsule_actors.errors import BadInput


def nesting_depth(value: Any) -> int:
    """Containers (tables, arrays) on the deepest path of ``value``; a scalar is 0.

    Iterative, so a pathological value cannot exhaust the stack here.
    """
    deepest = 0
    stack: list[tuple[Any, int]] = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        children = (node.values() if isinstance(node, dict)
                    else node if isinstance(node, list) else None)
        if children is None:
            continue
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in children)
    return deepest


def read_toml_file(p: Path, *, where: str, max_bytes: int, kind: str, max_depth: int,
                   error: type[BadInput] = BadInput, missing: str = "no such file") -> Any:
    """The TOML table in ``p``; ``where`` prefixes every message, ``kind`` names
    what the file should be ("a scenario") in the size message. ``max_depth``:
    the deepest nesting of tables and arrays the file's schema has (the root
    table counts 1); anything deeper is refused, never parsed into a stack
    overflow."""
    try:
        # O_NONBLOCK so a FIFO named by mistake does not wait for a writer.
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise error(f"{where}: {missing}") from None
    except OSError as exc:
        raise error(f"{where}: cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise error(f"{where}: not a regular file")
    os.set_blocking(fd, True)
    with os.fdopen(fd, "rb") as stream:
        raw = stream.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise error(f"{where}: larger than {max_bytes} bytes; not {kind}")
    deep = error(f"{where}: tables or arrays nested deeper than {max_depth} levels; not {kind}")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise error(f"{where}: not UTF-8 ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: not valid TOML ({exc})") from None
    except RecursionError:  # tomllib recurses per nesting level: far deeper than any schema
        raise deep from None
    if nesting_depth(data) > max_depth:
        raise deep
    return data
