"""The project's import rules, in one table (:data:`LAYERS`), and no import circle.

- Data flows one way: infra <- recorder <- analyzer <- service. Infrastructure (atomic
  files, ids, URIs, seeds, threads, executors, flags, versions) imports no stage.
- Past the recorder, names are data: no analyzer or service module imports a scenario's
  code (its names), and the service imports neither highway-env nor gymnasium.
- Only analyzer/artefacts.py names the analysis folder's files.
- Inside the analyzer's pipeline, a stage imports only earlier stages
  (tests/analyzer/test_pipeline.py).
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO_MODULES = ("recorder.envs",)

LAYERS: dict[str, set[str]] = {
    "infra": set(),
    "recorder": {"infra"},
    "analyzer": {"infra", "recorder"},
    "service": {"infra", "recorder", "analyzer"},
}
"""Each package and the project packages it may import besides itself."""

PACKAGES = tuple(LAYERS)

MAX_LINES = 620
"""About 600: a module past it usually does two jobs (STYLE.md)."""


def project_files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


@pytest.mark.parametrize("package", ["analyzer", "service"])
def test_no_scenario_imports_past_the_recorder(package: str) -> None:
    bad = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        found = sorted(
            m
            for m in imports(path)
            if any(m == s or m.startswith(s + ".") for s in SCENARIO_MODULES)
        )
        if found:
            bad[str(path.relative_to(ROOT))] = found
    assert not bad, f"modules that import a scenario's names: {bad}"


def test_the_service_does_not_import_highway_env() -> None:
    bad = [
        str(p.relative_to(ROOT))
        for p in sorted((ROOT / "service").rglob("*.py"))
        if any(m == "highway_env" or m.startswith("highway_env.") for m in imports(p))
    ]
    assert not bad


def test_the_analysis_folder_is_read_through_one_module() -> None:
    """Only analyzer/artefacts.py names the folder's files; the readers go through it."""
    names = ('"steps.parquet"', '"manifest.json"', '"surrogate_trees.npz"', '"background.parquet"')
    offenders = []
    for package in ("analyzer", "service"):
        for path in sorted((ROOT / package).rglob("*.py")):
            if path.name == "artefacts.py":
                continue
            text = path.read_text()
            offenders += [f"{path.relative_to(ROOT)}: {n}" for n in names if n in text]
    assert not offenders


# -- import circles ------------------------------------------------------------------------


def module_name(path: Path, root: Path = ROOT) -> str:
    """``analyzer/forest/flat.py`` -> ``analyzer.forest.flat``; a package's ``__init__.py``
    is the package."""
    parts = path.resolve().relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(paths: Iterable[Path], root: Path = ROOT) -> dict[str, set[str]]:
    """Which of the modules at ``paths`` each one imports, wherever in its body the import
    sits: at the top, in a function, under ``if TYPE_CHECKING``, all alike.

    ``from p import x`` is an edge to ``p.x`` when that is one of the modules, else to
    ``p``; ``import p.q`` to the longest of ``p.q``, ``p`` that is one. Relative imports
    are resolved. A parent package run before its submodules is not an edge: a module's
    own package always is, and that is no circle unless the package imports it back
    through another module, which the package's own edges show.
    """
    paths = list(paths)
    names = {module_name(p, root): p for p in paths}
    graph: dict[str, set[str]] = {}
    for name, path in names.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        out: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, *([base] if base else [])])
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in names else base for a in node.names
                ]
            else:
                continue
            for t in targets:
                while t and t not in names:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    out.add(t)
        graph[name] = out
    return graph


def find_cycle(graph: Mapping[str, Iterable[str]]) -> list[str] | None:
    """One import circle of ``graph`` as ``[a, b, ..., a]``, or None if it is acyclic."""
    done: set[str] = set()
    path: list[str] = []
    on_path: set[str] = set()

    def visit(node: str) -> list[str] | None:
        path.append(node)
        on_path.add(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt in on_path:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in done and (found := visit(nxt)) is not None:
                return found
        path.pop()
        on_path.discard(node)
        done.add(node)
        return None

    for start in sorted(graph):
        if start not in done and (found := visit(start)) is not None:
            return found
    return None


def test_import_graph_sees_a_circle_through_a_function(tmp_path: Path) -> None:
    """The helper itself: a circle closed by an import inside a function is one."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.b import g\n\n\ndef f():\n    return g()\n")
    (pkg / "b.py").write_text("def g():\n    from . import a\n\n    return a\n")
    (pkg / "c.py").write_text("import pkg.a\nfrom pkg import b\n")
    graph = import_graph(sorted(pkg.glob("*.py")), root=tmp_path)
    assert graph == {
        "pkg": set(),
        "pkg.a": {"pkg.b"},
        "pkg.b": {"pkg.a"},
        "pkg.c": {"pkg.a", "pkg.b"},
    }
    assert find_cycle(graph) == ["pkg.a", "pkg.b", "pkg.a"]
    (pkg / "b.py").write_text("def g():\n    return 1\n")
    assert find_cycle(import_graph(sorted(pkg.glob("*.py")), root=tmp_path)) is None


def test_the_forest_has_no_import_circle() -> None:
    """The forest's modules import one way: shared arrays and kernels at the bottom, the
    counterfactual search (functions over a ``FlatForest``) at the top."""
    graph = import_graph(sorted((ROOT / "analyzer" / "forest").glob("*.py")))
    forest = "analyzer.forest"
    assert {f"{forest}.arrays", f"{forest}.persist"} <= graph[f"{forest}.flat"]
    assert f"{forest}.flat" in graph[f"{forest}.counterfactuals"]
    assert find_cycle(graph) is None, f"an import circle: {' -> '.join(find_cycle(graph) or [])}"


def test_packages_import_one_way() -> None:
    graph = import_graph(project_files())
    bad = {
        m: sorted(
            t for t in targets if t.split(".")[0] not in LAYERS[m.split(".")[0]] | {m.split(".")[0]}
        )
        for m, targets in graph.items()
    }
    bad = {m: t for m, t in bad.items() if t}
    assert not bad, f"imports against the layers {LAYERS}: {bad}"


def test_the_project_has_no_import_circle() -> None:
    cycle = find_cycle(import_graph(project_files()))
    assert cycle is None, f"an import circle: {' -> '.join(cycle or [])}"


def test_the_service_loads_without_the_simulator() -> None:
    """What the service imports at start: none of the simulator, and its request schemas
    not even torch (``python -c "import service.schemas"`` stays light)."""
    import subprocess
    import sys

    code = (
        "import sys, service.schemas; assert 'gymnasium' not in sys.modules, 'schemas'; "
        "assert 'torch' not in sys.modules, 'schemas pulled torch'; "
        "import service.main; bad = [m for m in ('gymnasium', 'highway_env') if m in sys.modules]; "
        "assert not bad, bad"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_no_module_does_two_jobs_by_length() -> None:
    long = {
        str(p.relative_to(ROOT)): n
        for p in project_files()
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def lazy_imports_without_a_reason(source: str) -> list[int]:
    """The lines of imports inside a function with no comment between the function's
    ``def`` and the import's last line: a lazy import must say why (start-up time, an
    optional dependency, a worker process)."""
    lines = source.splitlines()
    bare = []
    for fn in ast.walk(ast.parse(source)):
        if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import | ast.ImportFrom):
                    said = lines[fn.lineno - 1 : node.end_lineno]
                    if not any("#" in line for line in said):
                        bare.append(node.lineno)
    return sorted(set(bare))


def test_every_lazy_import_says_why() -> None:
    bare = [
        f"{p.relative_to(ROOT)}:{n}"
        for p in project_files()
        for n in lazy_imports_without_a_reason(p.read_text())
    ]
    assert not bare, f"imports inside functions without a comment saying why: {bare}"


def test_the_lazy_import_check_sees_one_without_a_reason() -> None:
    source = "def f():\n    import json  # lazy: a reason\n    import re\ndef g():\n    import os\n"
    assert lazy_imports_without_a_reason(source) == [5]
