"""The floors hold: no module of vpil_data or of the CLI imports from a floor above its own,
and no two packages import each other (directly or through others).

The imports are read from the source with ``ast`` (absolute and relative, ``import x`` and
``from x import y``, at the top of a file or inside a function), so nothing is imported to
check them. :data:`FLOORS` is the one place the floors are named; there is no exception list.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"vpil_data": ROOT / "vpil_data", "vpil_cli": ROOT / "cli"}  # import name -> folder

FLOORS: list[list[str]] = [
    # lowest first; a module imports from the floors below its own and from its own entry (its
    # package), never from another entry of its floor: those are side by side (sweeps never
    # imports demo)
    ["vpil_data", "vpil_data.errors", "vpil_data.builtin"],
    ["vpil_data.configs", "vpil_data.artifacts", "vpil_data.feedback", "vpil_data.nn"],
    ["vpil_data.envs"],
    ["vpil_data.formats"],
    ["vpil_data.rl", "vpil_data.mpe", "vpil_data.agreement"],
    ["vpil_data.kinds"],
    ["vpil_data.imitation"],
    ["vpil_data.report"],
    ["vpil_data.stages"],
    ["vpil_data.label"],
    ["vpil_data.api"],
    ["vpil_data.demo", "vpil_data.sweeps"],
    ["vpil_cli"],
]
"""Each entry names a module or a package (then every module in it). ``vpil_data`` alone is
the package's own ``__init__`` (its ``__version__``): every other module of vpil_data must be
placed by a longer entry, so a new package or top-level module has to be given a floor."""

FLOOR = {name: i for i, floor in enumerate(FLOORS) for name in floor}


def modules() -> dict[str, Path]:
    """Every module of vpil_data and the CLI by its dotted name (a package by its ``__init__``)."""
    found = {}
    for top, folder in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = (top, *path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


MODULES = modules()
PACKAGES = {name for name, path in MODULES.items() if path.name == "__init__.py"} | {
    ".".join((top, *p.relative_to(folder).parts)) for top, folder in SOURCES.items() for p in folder.rglob("*")
    if p.is_dir() and any(p.glob("*.py"))}  # namespace packages (rl/ has no __init__) too


def imports(name: str, path: Path) -> list[tuple[int, str]]:
    """(line, module) of every vpil_data / vpil_cli module ``name`` imports, anywhere in the file."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module
            for alias in node.names:  # `from pkg import sub` imports the module pkg.sub
                sub = f"{source}.{alias.name}"
                found.append((node.lineno, sub if sub in MODULES or sub in PACKAGES else source))
    return [(line, target) for line, target in found if target.split(".")[0] in SOURCES]


def entry_of(module: str) -> str | None:
    """The entry of :data:`FLOORS` that places ``module``: its longest dotted prefix named there."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in FLOOR and (prefix != "vpil_data" or module == "vpil_data"):
            return prefix
    return None


def floor_of(module: str) -> int | None:
    """The floor of ``module`` (0 the lowest), or None where no entry places it."""
    entry = entry_of(module)
    return None if entry is None else FLOOR[entry]


def package_of(module: str) -> str:
    """What a package-level loop is counted between: vpil_data's direct children, the CLI whole."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "vpil_data" else parts[0]


def test_every_module_has_a_floor():
    assert not [m for m in MODULES if floor_of(m) is None], "give these modules a floor in FLOORS"
    named = [name for floor in FLOORS for name in floor]
    assert len(named) == len(set(named)), "a module is on two floors"
    assert not [n for n in named if n not in MODULES and n not in PACKAGES], "FLOORS names what does not exist"


def test_no_import_runs_up_a_floor():
    upward = [f"{MODULES[name].relative_to(ROOT)}:{line} imports {target} (floor {floor_of(target)} > "
              f"{floor_of(name)})"
              for name, path in MODULES.items() for line, target in imports(name, path)
              if floor_of(target) is not None and floor_of(target) > floor_of(name)]
    assert not upward, "imports from a higher floor:\n" + "\n".join(upward)


def test_no_import_runs_across_a_floor():
    across = [f"{MODULES[name].relative_to(ROOT)}:{line} imports {target} ({entry_of(name)} and "
              f"{entry_of(target)} are side by side on floor {floor_of(name)})"
              for name, path in MODULES.items() for line, target in imports(name, path)
              if floor_of(target) == floor_of(name) and entry_of(target) != entry_of(name)]
    assert not across, "imports between entries of one floor:\n" + "\n".join(across)


def test_no_package_level_loop():
    edges: dict[str, set[str]] = {}
    where: dict[tuple[str, str], str] = {}
    for name, path in MODULES.items():
        for line, target in imports(name, path):
            a, b = package_of(name), package_of(target)
            if a != b:
                edges.setdefault(a, set()).add(b)
                where.setdefault((a, b), f"{path.relative_to(ROOT)}:{line}")

    def reaches(start: str, goal: str) -> bool:
        seen, todo = set(), [start]
        while todo:
            for b in edges.get(todo.pop(), ()):
                if b == goal:
                    return True
                if b not in seen:
                    seen.add(b)
                    todo.append(b)
        return False

    loops = [f"{a} <-> {b} ({where[(a, b)]})" for a in sorted(edges) for b in sorted(edges[a]) if reaches(b, a)]
    assert not loops, "package-level import loops:\n" + "\n".join(loops)


@pytest.mark.parametrize("source, expected", [
    ("from vpil_data.stages import train", "vpil_data.stages.train"),
    ("from vpil_data import api", "vpil_data.api"),
    ("from vpil_data import __version__", "vpil_data"),
    ("from . import plots", "vpil_data.report.plots"),
    ("from ..stages.base import Progress", "vpil_data.stages.base"),
    ("def f():\n    import vpil_data.sweeps.grid", "vpil_data.sweeps.grid"),
])
def test_imports_are_read(tmp_path, source, expected):
    """The reader sees each form of import (here as if written in vpil_data/report/tables.py)."""
    path = tmp_path / "tables.py"
    path.write_text(source + "\n")
    assert [target for _, target in imports("vpil_data.report.tables", path)] == [expected]
