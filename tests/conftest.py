"""Shared fixtures. Runtime fixtures are prefixed ``runtime_`` to stay out of others' way."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def runtime_golden() -> Path:
    """The committed golden recording of the demo graph."""
    path = ROOT / "recordings" / "demo.mcap"
    assert path.is_file(), path
    return path
