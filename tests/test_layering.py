"""Past the recorder, names are data: no analyzer or service module imports a scenario's
code (its names), and the service does not import highway-env."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO_MODULES = ("recorder.envs", "recorder.names")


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
