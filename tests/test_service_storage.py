"""Storage checks behind ``start`` refusals: a full disk, an unwritable directory."""

from __future__ import annotations

from pathlib import Path

from capsule_actors.service.service import storage_problem


def test_room_enough_is_no_problem(tmp_path: Path) -> None:
    assert storage_problem(tmp_path, 1) == ""
    assert list(tmp_path.iterdir()) == []  # the probe file is gone


def test_a_full_disk_is_one_line(tmp_path: Path) -> None:
    why = storage_problem(tmp_path, 1 << 62)
    assert why.startswith("disk nearly full: ")
    assert "\n" not in why


def test_a_directory_that_cannot_be_written(tmp_path: Path) -> None:
    missing = tmp_path / "gone"
    why = storage_problem(missing, 1)
    assert why.startswith(f"runs directory {missing} is not writable")
