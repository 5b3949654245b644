"""The package's layout rules, checked on its source: imports point one way, privates stay home.

Read with ``ast`` (no import side effects): every ``import``/``from ... import`` anywhere in a
module counts, including those inside functions, since a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
import functools
from collections.abc import Iterator
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "roamcal"


def module_name(path: Path) -> str:
    """Return the dotted name of a module file under roamcal/."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def type_only_lines(tree: ast.Module) -> set[int]:
    """Return the lines of imports under ``if TYPE_CHECKING:`` (annotations only, never run)."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            lines.update(n.lineno for stmt in node.body for n in ast.walk(stmt)
                         if isinstance(n, ast.Import | ast.ImportFrom))
    return lines


@functools.cache
def parsed(path: Path) -> ast.Module:
    """Return a module's syntax tree, parsed once for every rule (the tests only read it)."""
    return ast.parse(path.read_text(encoding="utf-8"))


@functools.cache
def imports(path: Path, *, runtime_only: bool = False) -> tuple[tuple[str, list[str], int], ...]:
    """Return (imported module, imported names, line) for every import in a file (read once)."""
    return tuple(_imports(path, runtime_only))


def _imports(path: Path, runtime_only: bool) -> Iterator[tuple[str, list[str], int]]:
    tree = parsed(path)
    here = module_name(path)
    package = here if path.name == "__init__.py" else here.rpartition(".")[0]
    skip = type_only_lines(tree) if runtime_only else set()
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")
                parent = parent[:len(parent) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            yield base, [a.name for a in node.names], node.lineno


def internal_targets(mod: str, names: list[str]) -> list[str]:
    """Return the roamcal modules an import statement depends on."""
    if not mod.startswith("roamcal"):
        return []
    out = []
    for name in names:  # `from roamcal.io import csv` imports the module roamcal.io.csv
        sub = f"{mod}.{name}"
        if sub in MODULES:
            out.append(sub)
    if not out or mod in MODULES:
        out.append(mod)
    return [m for m in out if m in MODULES]


def graph(*, runtime_only: bool = False) -> dict[str, set[str]]:
    """Return module → the roamcal modules it imports.

    A package's own ``__init__`` is not counted as a dependency of its submodules (Python
    loads it first anyway). ``runtime_only`` leaves out imports made only for annotations.
    """
    edges: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod, path in MODULES.items():
        for target, names, _ in imports(path, runtime_only=runtime_only):
            for dep in internal_targets(target, names):
                if dep != mod and not mod.startswith(dep + "."):
                    edges[mod].add(dep)
    return edges


def test_no_import_cycles() -> None:
    """No cycle among the imports that run (annotation-only imports may point sideways)."""
    edges = graph(runtime_only=True)
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(edges[m]):
            if state.get(d) == 1:
                cycles.append([*stack[stack.index(d):], d])
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_private_name_imported_across_modules() -> None:
    bad = []
    for mod, path in MODULES.items():
        for target, names, line in imports(path):
            if target.startswith("roamcal"):
                bad += [f"{mod}:{line} imports {target}.{n}" for n in names
                        if n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)


def test_no_private_attribute_of_another_roamcal_module() -> None:
    bad = []
    for mod, path in MODULES.items():
        tree = parsed(path)
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("roamcal"):
                for a in node.names:
                    if f"{node.module}.{a.name}" in MODULES:
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("roamcal") and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and node.attr.startswith("_")
                    and not node.attr.startswith("__")):
                bad.append(f"{mod}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(("library", "allowed"), [
    ("click", ("roamcal.cli",)),
    ("rosbags", ("roamcal.io",)),
    # mcap: the log readers, and the estimate.mcap writer (a report output)
    ("mcap", ("roamcal.io", "roamcal.report.foxglove")),
    ("mcap_ros2", ("roamcal.io", "roamcal.report.foxglove")),
])
def test_third_party_boundaries(library: str, allowed: tuple[str, ...]) -> None:
    users = sorted({mod for mod, path in MODULES.items() for target, _, _ in imports(path)
                    if target.split(".")[0] == library})
    outside = [m for m in users if not any(m == a or m.startswith(a + ".") for a in allowed)]
    assert not outside, f"{library} imported outside {allowed}: {outside}"


def test_only_the_cli_sits_above_batch() -> None:
    edges = graph()
    users = sorted(m for m, deps in edges.items()
                   if any(d == "roamcal.batch" or d.startswith("roamcal.batch.") for d in deps)
                   and not m.startswith("roamcal.batch"))
    assert users == ["roamcal.cli"]


def test_report_and_models_do_not_import_the_use_cases() -> None:
    """The per-run writers and the sensor models sit below pipeline, track and the graphs."""
    edges = graph()
    above = ("roamcal.pipeline", "roamcal.track", "roamcal.cli", "roamcal.batch",
             "roamcal.vehicle", "roamcal.attitude", "roamcal.inspect")
    bad = [f"{m} -> {d}" for m, deps in edges.items()
           if m.startswith(("roamcal.report", "roamcal.models", "roamcal.io", "roamcal.config"))
           for d in deps if d.startswith(above)]
    assert not bad, "\n".join(bad)


def test_bench_scripts_import_what_exists() -> None:
    """bench/ is not run by the suite; its imports of roamcal must still resolve."""
    import importlib

    missing = []
    for path in sorted((PACKAGE.parent / "bench").glob("*.py")):
        for node in ast.walk(parsed(path)):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("roamcal"):
                mod = importlib.import_module(node.module)
                for alias in node.names:
                    known = hasattr(mod, alias.name) or f"{node.module}.{alias.name}" in MODULES
                    if not known:
                        missing.append(f"{path.name}:{node.lineno} {node.module}.{alias.name}")
            elif isinstance(node, ast.Import):
                missing += [f"{path.name}:{node.lineno} {a.name}" for a in node.names
                            if a.name.startswith("roamcal") and a.name not in MODULES]
    assert not missing, "\n".join(missing)
