"""Output files of CLI commands: checked before any work, never overwritten.

Every command that writes a file the user named checks the path up front (so a
long computation is not lost to a typo at the end) and writes it exclusively
(so nothing already on disk is replaced), as ``run --out`` and ``recover -o``
do for recordings.
"""

from __future__ import annotations

from pathlib import Path

from capsule_actors.errors import BadInput


def check_new_file(path: str | Path, flag: str) -> Path:
    """Raise BadInput unless ``path`` can be created as a new file."""
    p = Path(path)
    if p.exists() or p.is_symlink():
        raise BadInput(f"{flag}: {p} already exists (refusing to overwrite it)")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise BadInput(f"{flag}: directory {parent} does not exist")
    return p


def check_output_dir(path: str | Path, flag: str, contents: tuple[str, ...] = ()) -> Path:
    """Raise BadInput unless ``path`` is (or can become) a directory without ``contents``."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise BadInput(f"{flag}: {p} exists and is not a directory")
    if not p.exists() and not (p.parent if str(p.parent) else Path(".")).is_dir():
        raise BadInput(f"{flag}: directory {p.parent} does not exist")
    for name in contents:
        if (p / name).exists():
            raise BadInput(f"{flag}: {p / name} already exists (refusing to overwrite it)")
    return p


def write_new_text(path: str | Path, text: str, flag: str) -> None:
    """Write ``text`` to a file that must not exist yet; OSError becomes BadInput."""
    try:
        with open(path, "x", encoding="utf-8") as fh:
            fh.write(text)
    except FileExistsError:
        raise BadInput(f"{flag}: {path} already exists (refusing to overwrite it)") from None
    except OSError as exc:
        raise BadInput(f"{flag}: cannot write {path} ({exc.strerror})") from None
