"""``shapdrive compare``: an analysis against itself changes nothing; two models differ."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from analyzer.compare import ComparedAnalysis, compare, write_report
from tests.conftest import DATA, SMALL_VIPER


@pytest.fixture(scope="module")
def safe_gap_analysis(tmp_path_factory: pytest.TempPathFactory, safe_gap_model: Path) -> Path:
    from analyzer.pipeline import AnalyzeConfig, analyze
    from recorder.record import RecordConfig, record

    tmp = tmp_path_factory.mktemp("sg")
    record(RecordConfig(model=safe_gap_model, out=tmp / "drives", drives=8, seed=0))
    return analyze(
        AnalyzeConfig(
            inputs=(tmp / "drives",),
            out=tmp / "analysis",
            background="40",
            closed_loop_episodes=2,
            viper=SMALL_VIPER,
            timelines="none",
        )
    )


def test_against_itself(analysis_dir: Path) -> None:
    r = compare(analysis_dir, analysis_dir)
    assert all(v["change"] == 0 for feats in r["importance"].values() for v in feats.values())
    assert r["selection"]["added"] == [] and r["selection"]["removed"] == []
    assert all(g["disagreement"] == 0.0 for g in r["decision_regions"])
    assert {(g["x"], g["y"]) for g in r["decision_regions"]} == {
        ("d", "ego_vx"),
        ("d", "front_vx"),
        ("ego_vx", "front_vx"),
    }


def test_two_models(analysis_dir: Path, safe_gap_analysis: Path, tmp_path: Path) -> None:
    report = write_report(analysis_dir, safe_gap_analysis, tmp_path / "cmp")
    r = json.loads((report.parent / "compare.json").read_text())
    assert r["a"]["model_sha256"] != r["b"]["model_sha256"]
    a_imp = json.loads((analysis_dir / "manifest.json").read_text())["importance"]
    assert r["importance"]["Faster"]["d"]["a"] == a_imp["Faster"]["d"]
    assert any(g["disagreement"] > 0 for g in r["decision_regions"])
    # the disagreement is what the two forests say on that grid
    g = r["decision_regions"][0]
    a, b = ComparedAnalysis(analysis_dir), ComparedAnalysis(safe_gap_analysis)
    base = np.array([10.0, 20.0, 0.0, 20.0, 0.0])
    assert a.predict(base[None]).shape == (1,) and b.predict(base[None]).shape == (1,)
    assert 0 <= g["disagreement"] <= 1
    md = report.read_text()
    assert "## Driving" in md and "decision_regions.png" in md
    # both VIPER trees, as their analyses report them
    for key, folder in (("a", analysis_dir), ("b", safe_gap_analysis)):
        v = json.loads((folder / "fidelity.json").read_text())["viper"]
        assert r["fidelity"][key]["viper"]["depth"] == v["depth"]
        assert (
            r["fidelity"][key]["viper"]["closed_loop_collision_rate"]
            == (v["closed_loop"]["viper"]["collision_rate"])
        )
    assert "The VIPER tree" in md
    for png in ("importance.png", "thresholds.png", "decision_regions.png"):
        assert (report.parent / png).stat().st_size > 10_000
    th = r["thresholds"]["d"]
    assert th["a"]["splits"] > 0 and th["a"]["p10"] <= th["a"]["median"] <= th["a"]["p90"]


def test_service_compare(analysis_dir: Path, safe_gap_analysis: Path) -> None:
    from fastapi.testclient import TestClient

    from service.analysis import Analysis as Served
    from service.main import create_app
    from service.settings import Settings

    app = create_app(
        Settings(analysis=analysis_dir, compute="inline", compare_with=safe_gap_analysis),
        Served(analysis_dir),
    )
    with TestClient(app, base_url="http://127.0.0.1") as c:
        r = c.get("/compare")
        assert r.status_code == 200 and r.json()["b"]["folder"] == str(safe_gap_analysis)
    app = create_app(Settings(analysis=analysis_dir, compute="inline"), Served(analysis_dir))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        assert c.get("/compare").status_code == 404


def test_baselines_are_recorded_and_a_difference_warned(
    analysis_dir: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from analyzer.pipeline import AnalyzeConfig, analyze

    kmeans = analyze(
        AnalyzeConfig(
            inputs=(DATA / "drives" / "sample.mcap",),
            out=tmp_path / "kmeans",
            background="kmeans:5",
            closed_loop_episodes=0,
            timelines="none",
        )
    )
    same = compare(analysis_dir, analysis_dir)
    assert same["warnings"] == []
    assert same["baseline"]["a"] == same["baseline"]["b"]
    assert same["baseline"]["a"]["spec"] == "sample:40" and same["baseline"]["a"]["rows"] == 40

    with caplog.at_level("WARNING", logger="analyzer.compare"):
        report = write_report(analysis_dir, kmeans, tmp_path / "cmp")
    r = json.loads((report.parent / "compare.json").read_text())
    assert r["baseline"]["b"]["spec"] == "kmeans:5" and r["baseline"]["b"]["rows"] == 5
    (warning,) = r["warnings"]
    assert "different SHAP baselines (A: sample:40, 40 rows; B: kmeans:5, 5 rows)" in warning
    assert warning in caplog.text
    md = report.read_text()
    assert f"> **Warning**: {warning}." in md
    assert "SHAP baselines: A `sample:40` (40 rows), B `kmeans:5` (5 rows)" in md


def test_a_q_against_logits_is_warned(analysis_dir: Path, tmp_path: Path) -> None:
    """A DQN's values are in reward units, a PPO's in log-odds: the report says the
    numbers do not compare, and names each side's policy."""
    import shutil

    from recorder.schema import policy_outputs

    other = tmp_path / "as_ppo"
    shutil.copytree(analysis_dir, other)
    path = other / "manifest.json"
    m = json.loads(path.read_text())
    m["network"] = {**m.get("network", {}), "algo": "ppo"}
    m["outputs"] = policy_outputs("ppo", m["actions"])
    path.write_text(json.dumps(m))
    r = compare(analysis_dir, other)
    (warning,) = r["warnings"]
    assert "A explains Q values" in warning and "B explains logits" in warning
    assert r["a"]["label"].endswith(f", DQN ({m['model_sha256'][:8]})")
    assert ", PPO (" in r["b"]["label"]
    assert compare(other, other)["warnings"] == []


def test_the_report_prints_merged_rules_as_why_does(
    tiny_analysis_dir: Path, tmp_path: Path
) -> None:
    """The rules section: each side's surrogates (the VIPER tree, then the forest's tree 0)
    at A's example state, each feature's tests merged into one interval with its unit,
    the same text ``why`` prints (:func:`analyzer.why.surrogate_rules`)."""
    from analyzer.artefacts import AnalysisFolder
    from analyzer.why import surrogate_rules

    report = write_report(tiny_analysis_dir, tiny_analysis_dir, tmp_path / "cmp")
    r = json.loads((report.parent / "compare.json").read_text())
    folder = AnalysisFolder(tiny_analysis_dir)
    state = folder.manifest.example
    want = [x.text() for x in surrogate_rules(folder, state)]
    assert [x["rule"] for x in r["rules"]["a"]] == want == [x["rule"] for x in r["rules"]["b"]]
    assert r["rules"]["a"][0]["tree"].startswith("the VIPER tree")
    md = report.read_text()
    section = md.split("## Rules at the example state")[1].split("## ")[0]
    assert "d = 11.56 m" in section
    for text in want:
        assert "- A, " in section and text in section
        # merged: a feature appears once a rule, with its unit
        tests = text.split(" because ")[1].replace(" and ", ", ").split(", ")
        names = [w for t in tests for w in t.split() if w in folder.manifest.features]
        assert len(names) == len(set(names))
        assert all(t.endswith(("m", "m/s")) for t in tests)
    assert "p10 / median / p90" not in md
