"""Reading a user's TOML file (scenario, devices): a regular file, bounded, UTF-8, valid TOML.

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


def read_toml_file(p: Path, *, where: str, max_bytes: int, kind: str,
                   error: type[BadInput] = BadInput, missing: str = "no such file") -> Any:
    """The TOML table in ``p``; ``where`` prefixes every message, ``kind`` names
    what the file should be ("a scenario") in the size message."""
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
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise error(f"{where}: not UTF-8 ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: not valid TOML ({exc})") from None
