"""The JSON keys docs/cli.md documents, and a check of a document against them.

docs/cli.md has one table per schema under a ``### `capsule-actors.X/N` ``
heading; each row's first cell is a key path (`` `a.b[].<name>.*` ``), the
second *always* or the condition under which the key is present. A document
matches when every key it has is documented (or is an ancestor of a
documented key) and every *always* key is present.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path
from typing import Any

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
_HEADING = re.compile(r"^### `(capsule-actors\.[a-z.]+/\d+)`")
_ROW = re.compile(r"^\| `([^`]+)` \| ([^|]+) \|")

Pattern = tuple[str, ...]


@cache
def documented() -> dict[str, list[tuple[Pattern, bool]]]:
    """Schema -> [(key pattern as segments, always present)] from docs/cli.md."""
    out: dict[str, list[tuple[Pattern, bool]]] = {}
    current = None
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = _HEADING.match(line)
        if m:
            current = m.group(1)
            out[current] = []
            continue
        if line.startswith("## "):
            current = None
        row = _ROW.match(line)
        if current is not None and row:
            out[current].append((_segments(row.group(1)), row.group(2).strip() == "always"))
    return out


def _segments(key: str) -> Pattern:
    """``a.b[].<name>.*`` -> ("a", "b[]", "<name>", "*"); a ``<...>`` may contain dots."""
    return tuple(re.findall(r"<[^>]+>|[^.]+", key))


def paths(doc: Any, prefix: Pattern = ()) -> set[Pattern]:
    """Every key path of ``doc``: objects by key, lists of objects through ``[]``."""
    out: set[Pattern] = set()
    if isinstance(doc, dict):
        for key, value in doc.items():
            here = (*prefix, str(key))
            out.add(here)
            out |= paths(value, here)
    elif isinstance(doc, list) and prefix:
        for item in doc:
            if isinstance(item, dict):
                out |= paths(item, (*prefix[:-1], prefix[-1] + "[]"))
    return out


def _seg_match(pattern: str, key: str) -> bool:
    if pattern.startswith("<"):
        return not key.endswith("[]") or pattern.endswith("[]")
    return pattern == key


def matches(pattern: Pattern, path: Pattern) -> bool:
    """Whether ``path`` is a key ``pattern`` documents (``*`` last: one or more segments)."""
    if pattern and pattern[-1] == "*":
        head = pattern[:-1]
        return len(path) > len(head) and all(
            _seg_match(p, k) for p, k in zip(head, path, strict=False))
    return len(pattern) == len(path) and all(
        _seg_match(p, k) for p, k in zip(pattern, path, strict=True))


def _ancestor(path: Pattern, pattern: Pattern) -> bool:
    """``path`` is an object holding what ``pattern`` documents (a proper prefix of it)."""
    star = pattern[-1] == "*"
    head = pattern[:-1] if star else pattern
    if len(path) > len(head) or (len(path) == len(head) and not star):
        return False  # (``a.*``: ``a`` itself is the object holding the keys)
    *inner, last = path
    p_last = head[len(inner)]
    return all(_seg_match(p, k) for p, k in zip(head, inner, strict=False)) and (
        _seg_match(p_last, last) or (p_last.endswith("[]") and p_last[:-2] == last))


def problems(doc: dict[str, Any]) -> list[str]:
    """What differs between ``doc`` and docs/cli.md (empty: it matches)."""
    schema = doc.get("schema")
    table = documented().get(schema)
    if table is None:
        return [f"schema {schema!r} has no table in docs/cli.md"]
    found = paths(doc)
    out = []
    for path in sorted(found):
        if not any(matches(p, path) or _ancestor(path, p) for p, _ in table):
            out.append(f"{schema}: key {'.'.join(path)} is not in docs/cli.md")
    for pattern, always in table:
        if always and not any(matches(pattern, path) for path in found):
            out.append(f"{schema}: docs/cli.md lists {'.'.join(pattern)} (always) but the "
                       "output lacks it")
    return out


def assert_documented(doc: dict[str, Any]) -> None:
    """Fail with every difference between ``doc`` and its docs/cli.md table."""
    diff = problems(doc)
    assert not diff, "\n".join(diff)
