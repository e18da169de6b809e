"""Imports point one way: a rule table (wing -> forbidden imports), checked on every import.

Every ``import`` and ``from ... import`` of a file counts, at module level or
inside a function, relative ones resolved; so does ``importlib.import_module``
or ``__import__`` with a constant name. ``from capsule_actors import lab``
counts as an import of ``capsule_actors.lab``. Each rule is also fed a
synthetic bad import to show that it can fail.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = "capsule_actors"
# Installed names of the top-level folders (setuptools package-dir, pyproject.toml).
FOLDERS = {"capsule_actors": f"{PKG}", "actors": f"{PKG}.actors", "drivers": f"{PKG}.drivers"}

BASE = tuple(f"{PKG}.{m}" for m in ("messages", "errors", "geometry", "kinematics", "safety",
                                    "media"))
WINGS = tuple(f"{PKG}.{w}" for w in ("sensing", "imaging", "calibration", "planning", "control",
                                    "procedure"))
LAB, ACTORS, DRIVERS, SIM = f"{PKG}.lab", f"{PKG}.actors", f"{PKG}.drivers", f"{PKG}.drivers.sim"
RUNTIME, COMMANDS = f"{PKG}.runtime", f"{PKG}.commands"
# The composition root, the command line's root and the service daemon: they assemble
# everything and may import anything.
COMPOSITION = (f"{PKG}.wiring", f"{PKG}.cli", f"{PKG}.service")
# Not pure: what the product's numerical core never imports.
IMPURE = ("anyio", "asyncio", "trio", "mcap", "serial", "socket", "threading", "logging")
# The runtime's public face for actors: the records the runtime itself emits
# (Tick, Drop) and nothing of the kernel, recorder or replay.
RUNTIME_PUBLIC = (f"{RUNTIME}.records",)
# Drivers that compose a bench from serial and simulated devices (not serial drivers).
DRIVER_COMPOSITION = (f"{DRIVERS}.bench_devices",)


@dataclass(frozen=True)
class Rule:
    """Modules under ``wing`` (and not under ``exempt``) never import ``forbidden``
    (a name or anything under it), except what ``allowed`` names explicitly."""

    wing: tuple[str, ...]
    forbidden: tuple[str, ...]
    why: str
    allowed: tuple[str, ...] = ()
    exempt: tuple[str, ...] = ()


RULES: dict[str, Rule] = {
    "base": Rule(BASE, (*WINGS, LAB, ACTORS, DRIVERS, RUNTIME, COMMANDS, *COMPOSITION, *IMPURE),
                 "base modules import only each other: every wing stands on them"),
    "product": Rule(WINGS, (LAB, ACTORS, DRIVERS, RUNTIME, COMMANDS, *COMPOSITION, *IMPURE),
                    "the product never sees the lab, the actors, the devices (so never the "
                    "simulated world and its truth) or the runtime; pure numpy/scipy"),
    "actors": Rule((ACTORS,), (DRIVERS, LAB, COMMANDS, *COMPOSITION, RUNTIME),
                   "actors are shells around the product: never the world, the lab or the "
                   "runtime's insides", allowed=RUNTIME_PUBLIC),
    "serial drivers": Rule((DRIVERS,), (SIM, LAB, ACTORS, RUNTIME, COMMANDS, *COMPOSITION),
                           "a real device never leans on the simulated world",
                           exempt=(SIM, *DRIVER_COMPOSITION)),
    "simulated world": Rule((SIM,), (LAB, ACTORS, RUNTIME, COMMANDS, *COMPOSITION),
                            "the world is devices and truth, not the procedure",
                            allowed=(f"{RUNTIME}.offload",)),  # V-scans rendered off the loop
    "runtime": Rule((RUNTIME,), (*WINGS, *BASE, LAB, ACTORS, DRIVERS, COMMANDS, *COMPOSITION),
                    "the runtime knows no domain: only the message base and the errors",
                    allowed=(f"{PKG}.messages", f"{PKG}.errors")),
    "lab": Rule((LAB,), (ACTORS, RUNTIME, COMMANDS, *COMPOSITION),
                "offline studies call the product's code, never the actors or the runtime"),
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    parts[0] = FOLDERS[parts[0]]
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module ``source`` (the text of ``module``) imports, wherever the import stands."""
    names: set[str] = set()
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in ("import_module", "__import__"):
                names.add(node.args[0].value)
    return names


def _under(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def violations(rule: Rule, module: str, imported: set[str]) -> list[str]:
    if not _under(module, rule.wing) or _under(module, rule.exempt):
        return []
    # "from capsule_actors.x import y" also names "capsule_actors.x.y": judge the
    # deepest names only where y is a module of a forbidden wing.
    return sorted(f"{module} imports {name}" for name in imported
                  if _under(name, rule.forbidden) and not _under(name, rule.allowed)
                  and not _under(module, (name,)))


def _project_files() -> list[Path]:
    out: list[Path] = []
    for folder in FOLDERS:
        out += sorted((ROOT / folder).rglob("*.py"))
    return out


def _project_imports() -> dict[str, set[str]]:
    table = {}
    for path in _project_files():
        mod = _module_name(path)
        table[mod] = imports_of(path.read_text(encoding="utf-8"), mod, path.name == "__init__.py")
    return table


@pytest.fixture(scope="module")
def project() -> dict[str, set[str]]:
    return _project_imports()


@pytest.mark.parametrize("name", sorted(RULES))
def test_rule_holds(name: str, project: dict[str, set[str]]) -> None:
    rule = RULES[name]
    covered = [m for m in project if _under(m, rule.wing) and not _under(m, rule.exempt)]
    assert covered, f"rule {name!r} covers no module (a renamed wing?)"
    bad = [v for m in covered for v in violations(rule, m, project[m])]
    assert bad == [], f"{name}: {rule.why}"


# One synthetic offender per rule: an import inside a function, as a lazy
# import would hide it; the checker must flag it.
SYNTHETIC: dict[str, tuple[str, str]] = {
    "base": (f"{PKG}.geometry", "def f():\n    from capsule_actors.planning import tour\n"),
    "product": (f"{PKG}.sensing.tracker",
                "def f():\n    from capsule_actors.drivers.sim import truth\n"),
    "actors": (f"{ACTORS}.tracker", "def f():\n    import capsule_actors.lab.mapping\n"),
    "serial drivers": (f"{DRIVERS}.serial_robot",
                       "def f():\n    from .sim.world import SimWorld\n"),
    "simulated world": (f"{SIM}.world",
                        "def f():\n    importlib.import_module('capsule_actors.lab.mapping')\n"),
    "runtime": (f"{RUNTIME}.kernel", "def f():\n    from capsule_actors import procedure\n"),
    "lab": (f"{LAB}.mapping", "from ..runtime import kernel\n"),
}


@pytest.mark.parametrize("name", sorted(RULES))
def test_rule_flags_a_synthetic_bad_import(name: str) -> None:
    module, source = SYNTHETIC[name]
    found = violations(RULES[name], module, imports_of(source, module))
    assert found, f"rule {name!r} missed: {source!r}"


def test_every_rule_has_a_synthetic_offender() -> None:
    assert sorted(SYNTHETIC) == sorted(RULES)


def test_allowed_imports_are_not_flagged() -> None:
    src = "from capsule_actors.runtime.records import Tick\nfrom capsule_actors.messages import X\n"
    assert violations(RULES["actors"], f"{ACTORS}.procedure", imports_of(src, "x.y")) == []
    src = "from capsule_actors.messages import Message\n"
    assert violations(RULES["runtime"], f"{RUNTIME}.codec", imports_of(src, "x.y")) == []


def test_relative_imports_resolve() -> None:
    assert f"{PKG}.drivers.sim.world" in imports_of("from .sim.world import SimWorld\n",
                                                    f"{PKG}.drivers.serial_robot")
    assert f"{PKG}.runtime.kernel" in imports_of("from ..runtime import kernel\n",
                                                 f"{PKG}.lab.mapping")
    assert f"{PKG}.drivers.sim.truth" in imports_of("from . import truth\n", f"{PKG}.drivers.sim",
                                                    is_package=True)


def test_every_project_module_is_under_some_rule(project: dict[str, set[str]]) -> None:
    free = (*COMPOSITION, COMMANDS)
    roots = {PKG, ACTORS, DRIVERS}
    unruled = [m for m in project if m not in roots and not _under(m, free)
               and not any(_under(m, r.wing) for r in RULES.values())]
    assert unruled == []


# The runtime still names domain modules in two string tables (replay and the
# codec import them by name): known debt, listed so that a new one fails here
# and a removed one must be struck off.
RUNTIME_DOMAIN_STRINGS = {
    f"{RUNTIME}.codec": {f"{PKG}.procedure.machine", f"{PKG}.actors.planner"},
    f"{RUNTIME}.graph": {f"{ACTORS}.{m}" for m in ("acquisition", "tracker", "smoother",
                                                    "controller", "supervisor", "procedure",
                                                    "calibrator", "modeler", "planner")},
}


def domain_strings(source: str) -> set[str]:
    """Module names of the domain in the string constants of ``source`` ("m:attr" too)."""
    domain = (*WINGS, *BASE[1:], LAB, ACTORS, DRIVERS, COMMANDS, *COMPOSITION)
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            name = node.value.partition(":")[0]
            if _under(name, domain):
                out.add(name)
    return out


def test_runtime_names_no_domain_module_but_the_listed_tables() -> None:
    found = {}
    for path in sorted((ROOT / "capsule_actors" / "runtime").rglob("*.py")):
        names = domain_strings(path.read_text(encoding="utf-8"))
        if names:
            found[_module_name(path)] = names
    assert found == RUNTIME_DOMAIN_STRINGS
    assert domain_strings("X = ('capsule_actors.lab.mapping:f',)\n") == {f"{LAB}.mapping"}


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
