"""The analysis as a pipeline: the runner is the list of stages, a stage written as
docs/pipeline.md says lands in the manifest, and the manifest is merged, never patched."""

from __future__ import annotations

import ast
import json
import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from analyzer import artefacts as art
from analyzer import manifest_schema as ms
from analyzer.pipeline import (
    AnalyzeConfig,
    distill,
    fidelity,
    ingest,
    manifest,
    runner,
    selection,
    shap,
)
from analyzer.pipeline.stage import Run
from recorder.qnet import sha256_file
from tests.conftest import DATA

SAMPLE = DATA / "drives" / "sample.mcap"
SAMPLE_V1 = DATA.parent / "tests" / "data" / "drives" / "sample_v1.mcap"

ROOT = Path(__file__).resolve().parents[2]
PIPELINE = ROOT / "analyzer" / "pipeline"


def stage_modules() -> list[str]:
    """The modules that define a ``@stage`` function."""
    out = []
    for path in sorted(PIPELINE.glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and any(
                isinstance(d, ast.Call) and getattr(d.func, "id", "") == "stage"
                for d in node.decorator_list
            ):
                out.append(path.stem)
    return out


def build_order() -> list[str]:
    """The stage modules in the order ``runner.build`` calls them."""
    tree = ast.parse((PIPELINE / "runner.py").read_text())
    build = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "build")
    calls = [
        n.func.value.id
        for n in ast.walk(build)
        if isinstance(n, ast.Call)
        and isinstance(n.func, ast.Attribute)
        and isinstance(n.func.value, ast.Name)
    ]
    return [c for c in dict.fromkeys(calls) if c != "manifest"]


def test_the_runner_calls_every_stage_once_and_is_short() -> None:
    stages = stage_modules()
    order = build_order()
    assert sorted(order) == sorted(stages), (order, stages)
    assert len((PIPELINE / "runner.py").read_text().splitlines()) < 150


def test_stages_import_only_earlier_stages() -> None:
    """A stage reads the results of the stages before it in the runner, never after."""
    order = build_order()
    for k, name in enumerate(order):
        tree = ast.parse((PIPELINE / f"{name}.py").read_text())
        imported = {
            node.module.rsplit(".", 1)[-1]
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom)
            and node.module
            and node.module.startswith("analyzer.pipeline.")
        }
        later = imported & set(order[k:])
        assert not later, f"{name} imports a stage at or after it: {sorted(later)}"


def test_two_stages_writing_one_key_is_an_error(tmp_path: Path) -> None:
    run = Run(AnalyzeConfig(inputs=(), out=tmp_path), tmp_path)
    run.sections += [{"forest": {"a": 1}}, {"forest": {"b": 2}}]
    with pytest.raises(RuntimeError, match="forest"):
        manifest.build(run, "x")


def doc_blocks() -> list[str]:
    text = (ROOT / "docs" / "pipeline.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_a_stage_as_the_docs_write_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/pipeline.md's worked example, run through the real stages before it: its file
    is written and hashed, its section and its time are in the manifest."""
    blocks = doc_blocks()
    name = next(b for b in blocks if b.startswith("ACTION_SHARES"))
    model = next(b for b in blocks if "class ActionSharesSection" in b)
    code = next(b for b in blocks if '@stage("action_shares")' in b)
    line = next(b for b in blocks if "action_shares.run(" in b)
    assert "action_shares.run(run, data, forest)" in line
    monkeypatch.setattr(art, "ACTION_SHARES", name.split('"')[1], raising=False)
    models: dict[str, object] = dict(vars(ms))
    exec(compile(model, "docs/pipeline.md", "exec"), models)
    section = models["ActionSharesSection"]
    section.model_rebuild(_types_namespace=models)  # type: ignore[attr-defined]
    monkeypatch.setattr(ms, "ActionSharesSection", section, raising=False)
    extended = type("Manifest", (section, ms.Manifest), {"__module__": ms.__name__})
    extended.model_rebuild(_types_namespace=models)
    monkeypatch.setattr(manifest, "Manifest", extended)
    module = types.ModuleType("analyzer.pipeline.action_shares")
    monkeypatch.setitem(sys.modules, module.__name__, module)
    exec(compile(code, "docs/pipeline.md", "exec"), module.__dict__)

    cfg = AnalyzeConfig(
        inputs=(SAMPLE,), out=tmp_path, background="20", closed_loop_episodes=0, timelines="none"
    )
    run = Run(cfg, tmp_path)
    data = ingest.run(run)
    values = shap.run(run, data)
    forest = distill.run(run, data, selection.run(run, data, values))
    result = module.run(run, data, forest)
    fidelity.run(run, forest, None, None)  # the last key a manifest needs
    manifest.write(run, manifest.analysis_id(cfg, data))

    m = json.loads((tmp_path / art.MANIFEST).read_text())
    file = tmp_path / "action_shares.json"
    assert m["artefacts"]["action_shares.json"] == sha256_file(file)
    assert m["action_shares"] == result.shares == json.loads(file.read_text())
    assert "action_shares_s" in m["timings"] and "distill_s" in m["timings"]
    chosen = data.ds.steps.column("action").to_numpy()
    for k, a in enumerate(data.actions):
        assert result.shares[a]["dqn"] == pytest.approx(np.mean(chosen == k))
    assert sum(s["forest"] for s in result.shares.values()) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("sample", "expected"),
    [(SAMPLE, "7815c5bc7dbcaffe"), (SAMPLE_V1, "fda657e1284c448b")],
    ids=["sample", "sample_v1"],
)
def test_the_sample_keeps_its_analysis_id(tmp_path: Path, sample: Path, expected: str) -> None:
    """The id of the default analysis of the shipped sample and of the sample as first
    shipped: it hashes the model, the input's bytes and the settings that change a result,
    so it is the same on every machine; a change orphans every analysis and cache made
    before, so a refactor must keep it."""
    cfg = AnalyzeConfig(inputs=(sample,), out=tmp_path)
    data = ingest.run(Run(cfg, tmp_path))
    assert manifest.analysis_id(cfg, data) == expected


def test_the_runner_is_what_analyze_runs() -> None:
    from analyzer import pipeline

    assert pipeline.analyze is runner.analyze


def test_the_docs_show_the_runner_as_it_is() -> None:
    """docs/pipeline.md's listing of ``build`` is the runner's own source."""
    import inspect

    assert doc_blocks()[0] == inspect.getsource(runner.build)
