"""``GET /crashes``, ``GET /drives/{id}/outcomes`` and a recorded step's ``outcomes`` in
``POST /explain``: the outcomes stage's Parquet rows, float for float, and an analysis
without outcomes still served, with empty answers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from analyzer.columns import crash_shap_column, outcome_shap_column
from recorder.envs.car_following import ACTIONS, FEATURES
from service.analysis import Analysis
from service.main import create_app
from service.settings import Settings

BRANCH = (
    "recorded",
    "return_to_go",
    "discounted_return",
    "crashed",
    "crash_step",
    "min_gap",
    "min_thw",
    "length",
)


@pytest.fixture(scope="module")
def client(analysis_dir: Path):
    analysis = Analysis(analysis_dir)
    with TestClient(
        create_app(Settings(analysis=analysis_dir, compute="inline"), analysis),
        base_url="http://127.0.0.1",
    ) as c:
        yield c


def rows(path: Path) -> list[dict]:
    return pq.read_table(path).to_pylist()


@pytest.fixture(scope="module")
def crashed(analysis_dir: Path) -> str:
    """The sample's one crashed drive."""
    (crash,) = rows(analysis_dir / "crashes.parquet")
    return crash["drive"]


def test_crashes_are_crashes_parquet(client: TestClient, analysis_dir: Path) -> None:
    got = client.get("/crashes").json()
    assert got == rows(analysis_dir / "crashes.parquet")
    # the sample's crash: going Faster at step 0 caused it, and Slower or Idle avoid it
    (c,) = got
    assert c["critical_step"] == 0 and c["chosen_action"] == "Faster"
    assert c["avoiding_actions"] == ["Slower", "Idle"] and c["replay_status"] == "exact"
    steps = client.get(f"/drives/{c['drive']}").json()["steps"]
    assert c["crash_step"] == steps[-1]["step"] and steps[-1]["collision"]


def test_a_drives_outcomes_are_the_parquet_rows(
    client: TestClient, analysis_dir: Path, crashed: str
) -> None:
    got = client.get(f"/drives/{crashed}/outcomes").json()
    assert got["id"] == crashed and got["players"] == list(FEATURES)
    assert got["crash"] == client.get("/crashes").json()[0]
    branches = [r for r in rows(analysis_dir / "outcomes.parquet") if r["drive"] == crashed]
    shapley = {r["step"]: r for r in rows(analysis_dir / "outcome_shap.parquet")}
    n = len(client.get(f"/drives/{crashed}").json()["steps"])
    assert [s["step"] for s in got["steps"]] == list(range(n))  # every step was branched
    for s in got["steps"]:
        want = {r["action"]: {k: r[k] for k in BRANCH} for r in branches if r["step"] == s["step"]}
        assert list(s["branches"]) == list(ACTIONS) and s["branches"] == want  # floats, exactly
        row = shapley[s["step"]]
        sh = s["shapley"]
        assert sh["outcome_shap"] == {f: row[outcome_shap_column(f)] for f in FEATURES}
        assert sh["crash_shap"] == {f: row[crash_shap_column(f)] for f in FEATURES}
        assert sh["outcome_shap_se"] is None and sh["crash_shap_se"] is None  # exact
        assert (sh["action_seeing_none"], sh["action_seeing_all"]) == (
            row["action_seeing_none"],
            row["action_seeing_all"],
        )
        # efficiency: the values add up to what seeing everything changed
        rtg = {a: b["return_to_go"] for a, b in s["branches"].items()}
        total = rtg[sh["action_seeing_all"]] - rtg[sh["action_seeing_none"]]
        assert sum(sh["outcome_shap"].values()) == pytest.approx(total, abs=1e-12)
    first = got["steps"][0]["branches"]
    assert [first[a]["crashed"] for a in ACTIONS] == [False, False, True]
    assert first["Faster"]["recorded"] and first["Faster"]["crash_step"] == n - 1
    assert first["Slower"]["crash_step"] is None and first["Slower"]["min_gap"] > 0


def test_a_drive_without_outcomes_unknown_or_bad(client: TestClient, crashed: str) -> None:
    other = next(d["id"] for d in client.get("/drives").json() if not d["collision"])
    assert client.get(f"/drives/{other}/outcomes").json() == {
        "id": other,
        "players": list(FEATURES),
        "crash": None,
        "steps": [],
    }
    r = client.get("/drives/nope/outcomes")
    assert r.status_code == 404 and "unknown drive 'nope'" in r.json()["detail"]
    assert client.get("/drives/a%20b/outcomes").status_code == 422
    assert client.get("/drives/..%2Fmanifest/outcomes").status_code in (404, 422)


def test_explain_of_a_recorded_step_has_its_outcomes(
    client: TestClient, crashed: str, analysis_dir: Path
) -> None:
    per_drive = client.get(f"/drives/{crashed}/outcomes").json()["steps"]
    for k in (0, 2):
        e = client.post("/explain", json={"drive": crashed, "step": k}).json()
        assert e["outcomes"] == per_drive[k]
    e = client.post("/explain", json={"drive": crashed, "step": 0}).json()
    o = e["outcomes"]
    rtg = {r["action"]: r for r in rows(analysis_dir / "outcomes.parquet") if r["step"] == 0}
    for a in ACTIONS:
        for k in ("return_to_go", "discounted_return", "crashed", "crash_step", "min_gap"):
            assert o["branches"][a][k] == rtg[a][k]
    assert o["branches"][e["recorded"]["action"]]["recorded"]
    assert o["shapley"]["outcome_shap"]["d"] < 0  # seeing the short gap made it go Faster
    # a reference baseline changes the Q-value SHAP, not what happened
    ref = dict(e["state"], d=30.0)
    with_ref = client.post(
        "/explain", json={"drive": crashed, "step": 0, "baseline": {"reference": ref}}
    ).json()
    assert with_ref["outcomes"] == o and with_ref["shap"] != e["shap"]
    other = next(d["id"] for d in client.get("/drives").json() if not d["collision"])
    assert client.post("/explain", json={"drive": other, "step": 0}).json()["outcomes"] is None
    what_if = client.post("/explain", json={"state": e["state"]}).json()
    assert "outcomes" not in what_if and what_if["shap"] == e["shap"]  # unchanged


def test_the_openapi_documents_them(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    ok = spec["paths"]["/crashes"]["get"]["responses"]["200"]["content"]["application/json"]
    assert ok["schema"]["items"]["$ref"].endswith("/Crash")
    op = spec["paths"]["/drives/{drive_id}/outcomes"]["get"]
    assert op["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "/DriveOutcomes"
    )
    (param,) = op["parameters"]
    assert param["schema"]["pattern"] and param["schema"]["maxLength"] == 128
    assert set(schemas["BranchOutcome"]["properties"]) == set(BRANCH)
    assert "outcomes" in schemas["Explanation"]["properties"]


def without_outcomes(analysis_dir: Path, to: Path) -> Path:
    """A copy of the analysis as one made before the outcomes stage: no tables, no
    manifest section, no hashes of them."""
    folder = Path(shutil.copytree(analysis_dir, to / "analysis"))
    manifest = json.loads((folder / "manifest.json").read_text())
    for name in manifest.pop("outcomes")["tables"]:
        (folder / name).unlink()
        del manifest["artefacts"][name]
    (folder / "manifest.json").write_text(json.dumps(manifest))
    return folder


def test_an_analysis_without_outcomes_still_serves(
    tmp_path: Path, analysis_dir: Path, crashed: str
) -> None:
    folder = without_outcomes(analysis_dir, tmp_path)
    with TestClient(
        create_app(Settings(analysis=folder, compute="inline")), base_url="http://127.0.0.1"
    ) as c:
        assert c.get("/crashes").json() == []
        assert c.get(f"/drives/{crashed}/outcomes").json() == {
            "id": crashed,
            "players": [],
            "crash": None,
            "steps": [],
        }
        assert c.get("/drives/nope/outcomes").status_code == 404
        e = c.post("/explain", json={"drive": crashed, "step": 0})
        assert e.status_code == 200 and e.json()["outcomes"] is None
        assert c.get(f"/drives/{crashed}").status_code == 200


def test_crashes_are_paged_by_cursor(analysis_dir: Path) -> None:
    """``/crashes`` pages as ``/drives`` does: the sample's crash written again under 23
    drive ids (in shuffled order), walked 5 at a time by cursor, is every one by id."""
    import random

    import pyarrow as pa

    from analyzer.artefacts import AnalysisFolder
    from service.outcomes import Outcomes

    (crash,) = rows(analysis_dir / "crashes.parquet")
    ids = [f"d{k:03d}" for k in range(23)]
    random.Random(0).shuffle(ids)
    table = pa.Table.from_pylist([{**crash, "drive": d} for d in ids])
    m = AnalysisFolder(analysis_dir).manifest
    o = Outcomes(m.actions, m.outcome_players, None, None, table)
    got, cursor, pages = [], None, 0
    while True:
        total, page, cursor = o.crashes_page(cursor, 5)
        assert total == 23 and len(page) == (5 if cursor else 23 - 5 * pages)
        got += page
        pages += 1
        if cursor is None:
            break
        assert cursor == f"d{5 * pages:03d}"
    assert [c["drive"] for c in got] == sorted(ids) and pages == 5
    assert o.crashes_page("d0105", 5)[1][0]["drive"] == "d011"  # between ids: the next


def test_the_crashes_endpoint_pages(client: TestClient) -> None:
    r = client.get("/crashes", params={"limit": 1})
    assert r.status_code == 200 and r.headers["X-Total-Count"] == "1"
    assert "X-Next-Cursor" not in r.headers and len(r.json()) == 1
    assert client.get("/crashes", params={"cursor": "zzz"}).json() == []
    for bad in ({"limit": 0}, {"limit": 10_001}, {"cursor": "../x"}):
        assert client.get("/crashes", params=bad).status_code == 422, bad
