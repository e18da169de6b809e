"""The pure numerical core must not import async, I/O or driver code."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = ("anyio", "asyncio", "mcap", "serial", "capsule_actors.drivers",
             "capsule_actors.actors", "capsule_actors.runtime", "capsule_actors.lab")
# Modules of capsule_actors/ that are not pure algorithms.
NOT_PURE = {"cli.py", "__init__.py", "messages.py", "errors.py", "wiring.py"}
# The product's domain subpackages (pure, like the base modules).
PRODUCT_PACKAGES = ("sensing", "imaging", "calibration", "planning", "control", "procedure")


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_algorithm_modules_are_pure() -> None:
    offenders = []
    paths = sorted((ROOT / "capsule_actors").glob("*.py"))
    for pkg in PRODUCT_PACKAGES:
        paths += sorted((ROOT / "capsule_actors" / pkg).glob("*.py"))
    assert len(paths) > 20
    for path in paths:
        if path.name in NOT_PURE:
            continue
        for name in _imports(path):
            if any(name == bad or name.startswith(bad + ".") for bad in FORBIDDEN):
                offenders.append(f"{path.name} imports {name}")
    assert offenders == []


def test_no_top_level_actors_or_drivers_module_installed() -> None:
    import importlib.util

    import capsule_actors.actors
    import capsule_actors.drivers

    assert capsule_actors.actors.__name__ == "capsule_actors.actors"
    spec = importlib.util.find_spec("drivers")
    # Running from the checkout puts the repo root on sys.path, so a
    # namespace lookup can succeed there; what must never exist is an
    # installed top-level package.
    assert spec is None or spec.origin is None or str(ROOT) in str(spec.origin)
