"""The manifest's models (:mod:`analyzer.manifest_schema`) are true of real manifests: a
tiny analysis made now validates and dumps back to its own bytes, every manifest version
shipped opens (migrated), a key outside the models is refused, and the published schema
and reference page are what the models generate.

The fixtures in ``tests/data/manifests/`` are one manifest per version and shape shipped.
The version-2 ones of 2026-12-22 are real: the manifests of tests/synthetic.py's tiny
analysis (a DQN's; one with ``--outcomes all --outcome-importance 2 --shap sampled``; a
PPO's of highway-fast), their input paths shortened. The older ones were written by hand
from the old writers (``git show`` of their commits: the old code cannot run against
today's recordings), with the values of the tiny DQN analysis:

- ``v1-2026-12-13-first.json``: 210e26b's ``analyze.py``, a list of ``files`` and no
  ``model_sha256``;
- ``v1-2026-12-13.json``: version 1's last writer (0e3f8bf^), with the artefacts' hashes;
- ``v2-2026-12-15.json``: 0e3f8bf, the scenario as data (``env_id``, ``feature_specs``)
  but ``shap.method`` still the exact method's description;
- ``v2-2026-12-15-sampled.json``: 952709d, ``--shap`` chose a method; a sampled analysis
  with the pooled-rows estimator (no ``estimator`` or ``calibration``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from pydantic import ValidationError

from analyzer import artefacts as art
from analyzer import manifest_reference as ref
from analyzer import manifest_schema as ms
from analyzer.table_io import write_json

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "data" / "manifests"
DOCS = ROOT / "docs"
ALL = sorted(p.name for p in FIXTURES.glob("*.json"))
CURRENT = [n for n in ALL if n.startswith("v2-2026-12-22")]


def dumped(data: object) -> str:
    """The bytes every JSON artefact is written as (:func:`analyzer.table_io.write_json`)."""
    return json.dumps(data, indent=2, sort_keys=True) + "\n"


def test_there_is_a_fixture_of_each_version() -> None:
    versions = {json.loads((FIXTURES / n).read_text())["analysis_version"] for n in ALL}
    assert versions == {"1", ms.SCHEMA_VERSION}
    assert set(ms.MIGRATIONS) == {"1"}


@pytest.mark.parametrize("name", ALL)
def test_every_version_shipped_opens(name: str) -> None:
    m = ms.load_manifest(FIXTURES / name)
    assert m.analysis_version == ms.SCHEMA_VERSION
    assert m.shap.method in ms.SHAP_METHODS
    assert [f.name for f in m.feature_specs] == m.features
    assert set(m.example_state) <= set(m.features)
    assert m.selection.selected and set(m.importance) == set(m.actions)


@pytest.mark.parametrize("name", CURRENT)
def test_a_current_manifest_dumps_back_to_its_bytes(name: str) -> None:
    text = (FIXTURES / name).read_text()
    assert dumped(ms.load_manifest(json.loads(text)).dump()) == text


def test_version_1_is_migrated_without_the_scenario_code() -> None:
    """Version 1 was car-following's alone: the migration names it and gives its features'
    units and ranges from data, which are the scenario's own."""
    from recorder.envs.car_following import feature_specs

    m = ms.load_manifest(FIXTURES / "v1-2026-12-13.json")
    assert m.env_id == "car-following-v0"
    assert [f.dump() for f in m.feature_specs] == [f.to_dict() for f in feature_specs()]
    assert m.shap.description.startswith("exact interventional")
    assert m.shap.interaction_players == "features" and m.shap.groups == {}
    assert m.example_state["d"] == 11.56
    first = ms.load_manifest(FIXTURES / "v1-2026-12-13-first.json")
    assert first.artefacts == {} and first.model_sha256 == ""


def test_an_older_sampled_analysis_opens_and_its_explainer_is_refused() -> None:
    import numpy as np

    from analyzer.explainer import Explainer

    m = ms.load_manifest(FIXTURES / "v2-2026-12-15-sampled.json")
    assert m.shap.sampling is not None and m.shap.sampling.estimator is None
    layers = [(np.ones((5, 3), np.float32), np.zeros(3, np.float32))]
    with pytest.raises(ValueError, match=r"earlier shapdrive.*pooled rows"):
        Explainer.from_manifest(layers, np.zeros((1, 5)), None, m)


def test_a_key_outside_the_models_or_of_the_wrong_type_is_refused() -> None:
    raw = json.loads((FIXTURES / "v2-2026-12-22.json").read_text())
    with pytest.raises(ValidationError, match="shap_typo"):
        ms.load_manifest({**raw, "shap_typo": 1})
    with pytest.raises(ValidationError, match=r"baseline\.rows"):
        ms.load_manifest({**raw, "baseline": {**raw["baseline"], "rows": "ten"}})
    with pytest.raises(ms.UnknownVersion, match="version 3 is unknown"):
        ms.load_manifest({**raw, "analysis_version": "3"})


def test_numbers_keep_their_type() -> None:
    """An int the stage wrote stays an int and a float a float, so a manifest read and
    written again has the same bytes."""
    raw = json.loads((FIXTURES / "v2-2026-12-22.json").read_text())
    raw["step_seconds"], raw["baseline"]["base_values"]["Idle"] = 1, 0.5
    out = ms.load_manifest(raw).dump()
    assert out["step_seconds"] == 1 and isinstance(out["step_seconds"], int)
    assert isinstance(out["baseline"]["base_values"]["Idle"], float)


def test_a_section_dumps_only_what_its_stage_set() -> None:
    section = ms.Baseline(kind="sample", spec="10", rows=10, file="b", base_values={"a": 1.0})
    assert "requested" not in section.dump()
    section.requested = "sample:20"  # what was asked for, beyond the distinct states
    assert section.dump()["requested"] == "sample:20"
    with pytest.raises(ValidationError, match="requested"):
        section.requested = 20  # type: ignore[assignment]


def test_a_tiny_analysis_validates_section_by_section(tiny_analysis_dir: Path) -> None:
    """What the pipeline writes now: every key is a model's, and the dump is the file."""
    text = (tiny_analysis_dir / art.MANIFEST).read_text()
    raw = json.loads(text)
    m = ms.Manifest.model_validate(raw)
    assert dumped(m.dump()) == text
    for section in ms.SECTIONS:
        part = {k: raw[k] for k in section.model_fields if k in raw}
        assert section.model_validate(part).dump() == part, section.__name__
    assert set(raw) <= set(ms.Manifest.model_fields)


def test_the_folder_reads_the_typed_model(tiny_analysis_dir: Path, tmp_path: Path) -> None:
    folder = art.AnalysisFolder(tiny_analysis_dir)
    m = folder.manifest
    assert isinstance(m.model, ms.Manifest)
    assert m.shap.method == "exact" and m.baseline.rows == 10
    assert m.features == tuple(m.model.features) and m.policy_label == "DQN"
    bad = Path(shutil.copytree(tiny_analysis_dir, tmp_path / "bad"))
    raw = json.loads((bad / art.MANIFEST).read_text())
    del raw["baseline"]["spec"]
    write_json(raw, bad / art.MANIFEST)
    with pytest.raises(art.AnalysisFileError, match=r"baseline\.spec.*remake it with"):
        art.AnalysisFolder(bad)


def test_a_version_1_folder_opens_migrated(tmp_path: Path) -> None:
    shutil.copy(FIXTURES / "v1-2026-12-13.json", tmp_path / art.MANIFEST)
    m = art.AnalysisFolder(tmp_path).manifest
    assert m.model.analysis_version == "2" and m.units["d"] == "m"


def test_the_schema_is_closed_and_described() -> None:
    schema = ms.json_schema()
    assert schema["additionalProperties"] is False
    missing = [
        f"{where}.{name}"
        for where, defn in [("Manifest", schema), *schema["$defs"].items()]
        for name, prop in defn.get("properties", {}).items()
        if not prop.get("description")
    ]
    assert not missing
    assert all(d.get("description") for d in schema["$defs"].values())


def test_the_published_schema_and_page_are_up_to_date() -> None:
    """Regenerate them with ``python -m analyzer.manifest_reference`` when the models change."""
    assert (DOCS / ref.SCHEMA_FILE).read_text() == ref.schema_text()
    assert (DOCS / ref.REFERENCE_FILE).read_text() == ref.reference_markdown()
