"""``GET /summary``, ``GET /dependence/{feature}`` and the paged ``GET /drives``: every
number against the analysis' own files, read here with pyarrow and json (not through the
service), and every answer bounded whatever the steps."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from analyzer import faithfulness as fm
from analyzer.columns import interaction_column, shap_column
from analyzer.figures import strongest_interaction
from infra.seeding import FIGURE_STREAM, sample_rows
from service import summary
from service.analysis import Analysis
from service.main import create_app
from service.settings import Settings


@pytest.fixture(scope="module")
def analysis(analysis_dir: Path) -> Analysis:
    return Analysis(analysis_dir)


@pytest.fixture(scope="module")
def client(analysis: Analysis, analysis_dir: Path):
    with TestClient(
        create_app(Settings(analysis=analysis_dir, compute="inline"), analysis),
        base_url="http://127.0.0.1",
    ) as c:
        yield c


@pytest.fixture(scope="module")
def tables(analysis_dir: Path) -> dict:
    return {
        "steps": pq.read_table(analysis_dir / "steps.parquet").to_pandas(),
        "importance": pq.read_table(analysis_dir / "importance.parquet").to_pandas(),
        "interactions": pq.read_table(analysis_dir / "interactions.parquet").to_pandas(),
        "fidelity": json.loads((analysis_dir / "fidelity.json").read_text()),
        "faithfulness": json.loads((analysis_dir / "faithfulness.json").read_text()),
        "manifest": json.loads((analysis_dir / "manifest.json").read_text()),
    }


def interaction_means(tables: dict, rows: np.ndarray) -> dict[str, np.ndarray]:
    """Mean |interaction| per action over steps-table ``rows``, from the Parquet alone:
    the rows joined on (drive, step), not by position."""
    steps, inter, m = tables["steps"], tables["interactions"], tables["manifest"]
    keys = steps.iloc[rows][["drive", "step"]]
    feats = m["features"]
    out = {}
    for a in m["actions"]:
        sub = keys.merge(inter[inter.explained_action == a], on=["drive", "step"])
        assert len(sub) == len(rows)
        cols = [[interaction_column(i, j) for j in feats] for i in feats]
        out[a] = np.array([[np.abs(sub[c].to_numpy()).mean() for c in row] for row in cols])
    return out


def test_summary_equals_the_analysis_tables(client: TestClient, tables: dict) -> None:
    s = client.get("/summary").json()
    m = tables["manifest"]
    assert s["features"] == m["features"] and s["actions"] == m["actions"]
    assert s["steps"] == len(tables["steps"]) == m["steps"]
    for r in tables["importance"].itertuples():
        assert s["importance"]["mean_abs_shap"][r.action][r.feature] == r.mean_abs_shap
        assert s["importance"]["share_of_action"][r.action][r.feature] == r.share_of_action
    n = len(tables["steps"])
    want = interaction_means(tables, np.arange(n))  # the figure sample: every step here
    inter = s["interactions"]
    assert inter["players"] == "features" and inter["names"] == m["features"]
    assert inter["steps"] == inter["of"] == n
    for a in m["actions"]:
        got = np.array(inter["mean_abs"][a])
        np.testing.assert_allclose(got, want[a], rtol=1e-12, atol=0)
        np.testing.assert_array_equal(got, got.T)  # the index is symmetric
    f = tables["fidelity"]
    rows = {r["policy"]: r for r in s["fidelity"]["rows"]}
    assert rows["forest"]["open_loop_accuracy"] == f["open_loop"]["accuracy"]
    assert (
        rows["forest, all features"]["open_loop_accuracy"]
        == f["open_loop"]["accuracy_all_features"]
    )
    assert rows["VIPER tree"]["open_loop_accuracy"] == f["viper"]["open_loop"]["accuracy"]
    for name, closed in (
        ("DQN", f["closed_loop"]["dqn"]),
        ("forest", f["closed_loop"]["surrogate"]),
        ("VIPER tree", f["viper"]["closed_loop"]["viper"]),
        ("plain tree", f["viper"]["closed_loop"]["plain_tree"]),
    ):
        for k in summary.CLOSED_LOOP_FIELDS:
            assert rows[name]["closed_loop"][k] == closed[k], (name, k)
    assert s["fidelity"]["test_drives"] == f["open_loop"]["test_drives"]
    faith = tables["faithfulness"]
    assert s["faithfulness"]["curves"] == faith["curves"]
    assert s["faithfulness"]["means"] == faith["means"]
    assert s["faithfulness"]["steps_evaluated"] == faith["steps_evaluated"]
    per_drive = tables["steps"].groupby("drive")
    assert s["outcomes"]["drives"] == per_drive.ngroups == m["drives"]
    assert s["outcomes"]["collisions"] == int(per_drive.collision.last().sum())
    assert s["outcomes"]["mean_return"] == pytest.approx(per_drive.reward.sum().mean(), rel=1e-12)


def test_dependence_points_are_the_steps_values(client: TestClient, tables: dict) -> None:
    steps, m = tables["steps"], tables["manifest"]
    feats = m["features"]
    n = len(steps)
    inter = tables["interactions"]
    for action in ("Idle", "Faster"):
        # the partner as Fig. 5 picks it, on the interactions of every step (the sample)
        arr = np.stack(
            [
                inter[inter.explained_action == action][
                    [interaction_column(i, j) for j in feats]
                ].to_numpy()
                for i in feats
            ],
            axis=1,
        )
        for feature in ("d", "ego_vx"):
            d = client.get(f"/dependence/{feature}", params={"action": action}).json()
            assert d["feature"] == feature and d["action"] == action
            assert d["points"] == len(d["value"]) == min(summary.DEFAULT_POINTS, n)
            assert d["of"] == n and d["unit"] == ("m" if feature == "d" else "m/s")
            j = strongest_interaction(arr, feats.index(feature))
            assert d["colour_feature"] == (None if j is None else feats[j])
            assert d["colour_feature"] is not None  # d and ego_vx interact here
            keyed = steps.set_index(["drive", "step"])
            at = keyed.loc[list(zip(d["drive"], d["step"], strict=True))]
            assert d["value"] == at[feature].tolist()
            assert d["shap"] == at[shap_column(action, feature)].tolist()
            assert d["colour_value"] == at[d["colour_feature"]].tolist()
    # the default action is Fig. 5's (Faster), and fewer points are the first of more
    assert client.get("/dependence/d").json()["action"] == "Faster"
    few = client.get("/dependence/d", params={"points": 10}).json()
    more = client.get("/dependence/d", params={"points": 100}).json()
    assert few["points"] == 10 and more["points"] == 100
    pairs = [set(zip(x["drive"], x["step"], strict=True)) for x in (few, more)]
    assert pairs[0] < pairs[1]


def test_unknown_names_and_unbounded_requests_are_refused(client: TestClient) -> None:
    r = client.get("/dependence/gap")
    assert r.status_code == 404 and "unknown feature 'gap'" in r.text and "'ego_vx'" in r.text
    r = client.get("/dependence/d", params={"action": "Brake"})
    assert r.status_code == 422 and "unknown action 'Brake'" in r.text and "'Idle'" in r.text
    r = client.get("/dependence/d", params={"points": summary.MAX_POINTS + 1})
    assert r.status_code == 422 and "points" in r.text
    assert client.get("/drives", params={"limit": 0}).status_code == 422
    assert client.get("/drives", params={"offset": -1}).status_code == 422


def test_drives_are_paged(client: TestClient, tables: dict) -> None:
    full = client.get("/drives")
    listed = full.json()
    assert full.headers["x-total-count"] == str(len(listed)) == str(tables["manifest"]["drives"])
    pages = []
    for offset in range(0, len(listed), 7):
        r = client.get("/drives", params={"offset": offset, "limit": 7})
        assert r.headers["x-total-count"] == str(len(listed))
        pages += r.json()
    assert pages == listed and [d["id"] for d in listed] == sorted(d["id"] for d in listed)
    # the whole list, serialised once at load, is the bytes the validated route sends
    assert full.headers["content-type"] == "application/json"
    assert full.content == client.get("/drives", params={"limit": 10_000}).content
    per_drive = tables["steps"].groupby("drive")
    for d in listed:
        assert d["collision"] == bool(per_drive.collision.last()[d["id"]])
        assert d["return"] == pytest.approx(per_drive.reward.sum()[d["id"]], rel=1e-12)
    crashed = client.get("/drives", params={"collision": True})
    assert [d["id"] for d in crashed.json()] == [d["id"] for d in listed if d["collision"]]
    assert crashed.headers["x-total-count"] == str(len(crashed.json())) != "0"
    clean = client.get("/drives", params={"collision": False, "offset": 1, "limit": 2}).json()
    assert clean == [d for d in listed if not d["collision"]][1:3]
    assert client.get("/drives", params={"offset": len(listed)}).json() == []


def test_a_sampled_figure_set_is_served_from_its_sample(
    analysis_dir: Path, tables: dict, tmp_path: Path
) -> None:
    """Beyond 20,000 steps the figures draw a seeded sample: made to happen here by
    saying so in the manifest (100 of the 1,564 steps). The interaction means and the
    points are then those of exactly that sample."""
    folder = tmp_path / "sampled"
    shutil.copytree(analysis_dir, folder, ignore=shutil.ignore_patterns("timelines"))
    manifest = dict(tables["manifest"])
    n = manifest["steps"]
    manifest["figure_sample"] = {**manifest["figure_sample"], "steps": 100}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    served = Analysis(folder)
    rows = sample_rows(n, 100, manifest["seed"], FIGURE_STREAM)
    assert len(rows) == 100 and not (rows == np.arange(100)).all()
    with TestClient(
        create_app(Settings(analysis=folder, compute="inline"), served), base_url="http://127.0.0.1"
    ) as c:
        s = c.get("/summary").json()
        assert s["interactions"]["steps"] == s["dependence"]["steps"] == 100
        want = interaction_means(tables, rows)
        for a in manifest["actions"]:
            np.testing.assert_allclose(s["interactions"]["mean_abs"][a], want[a], rtol=1e-12)
        d = c.get("/dependence/d", params={"points": 5000}).json()
        assert d["points"] == d["of"] == 100
        keys = tables["steps"].iloc[rows]
        assert list(zip(d["drive"], d["step"], strict=True)) == list(
            zip(keys.drive, keys.step, strict=True)
        )


def test_the_endpoints_are_documented(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    ok = spec["paths"]["/summary"]["get"]["responses"]["200"]["content"]["application/json"]
    assert ok["schema"]["$ref"].endswith("/AnalysisSummary")
    dep = spec["paths"]["/dependence/{feature}"]["get"]
    assert {"404", "422"} <= set(dep["responses"])
    points = next(p for p in dep["parameters"] if p["name"] == "points")
    assert points["schema"]["maximum"] == summary.MAX_POINTS
    drives = {p["name"] for p in spec["paths"]["/drives"]["get"]["parameters"]}
    assert {"offset", "limit", "collision"} <= drives
    for name in ("AnalysisSummary", "Dependence", "Interactions", "FidelityRow"):
        assert spec["components"]["schemas"][name]["properties"], name


def test_without_interactions_nothing_is_coloured(
    analysis_dir: Path, tables: dict, tmp_path: Path
) -> None:
    """Sampled values without groups have no interactions table: the summary says so with
    null, and the dependence points are not coloured (as Fig. 5's panels)."""
    folder = tmp_path / "sampled"
    shutil.copytree(analysis_dir, folder, ignore=shutil.ignore_patterns("timelines"))
    manifest = json.loads(json.dumps(tables["manifest"]))
    manifest["shap"]["interaction_players"] = None
    manifest["shap"]["interactions_table"] = None
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with TestClient(
        create_app(Settings(analysis=folder, compute="inline"), Analysis(folder)),
        base_url="http://127.0.0.1",
    ) as c:
        s = c.get("/summary").json()
        assert s["interactions"] is None
        assert {v for by in s["dependence"]["strongest"].values() for v in by.values()} == {None}
        d = c.get("/dependence/d", params={"points": 10}).json()
        assert d["colour_feature"] is None and d["colour_value"] is None
        assert len(d["value"]) == len(d["shap"]) == 10


def test_the_page_names_every_faithfulness_metric() -> None:
    """The Analysis view names in words each metric the analyzer measures
    (``analyzer.faithfulness.HOW_TO_READ``'s keys; a deletion or insertion one for each
    order), so no mean is listed by its raw key unless the page has not learnt it yet."""
    js = (Path(__file__).resolve().parents[2] / "service" / "static" / "summary.js").read_text()
    table = js.split("const METRICS = {", 1)[1].split("\n};", 1)[0]
    named = set(re.findall(r"^\s+(\w+): \[", table, flags=re.M))
    assert named == set(fm.HOW_TO_READ)
    orders = js.split("const ORDERS = {", 1)[1].split("};", 1)[0]
    assert set(re.findall(r"(\w+): ", orders)) == set(fm.ORDERS)
