"""The HTTP API: values against the analyzer's own code and files, every error, security."""

from __future__ import annotations

import asyncio
import json
import shutil
from pathlib import Path

import httpx
import numpy as np
import pyarrow.parquet as pq
import pytest
from fastapi.testclient import TestClient

from analyzer.columns import base_column, shap_column
from analyzer.forest import FlatForest, load_skops
from analyzer.shapley import MLPShapley
from recorder.envs.car_following import ACTIONS, FEATURES
from recorder.qnet import load_qnet
from service.analysis import Analysis, AnalysisError
from service.main import create_app
from service.settings import Settings

PAPER_STATE = {"d": 11.56, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 21.17, "front_vy": 0.0}


@pytest.fixture(scope="module")
def analysis(tiny_analysis_dir: Path) -> Analysis:
    return Analysis(tiny_analysis_dir)


@pytest.fixture(scope="module")
def client(analysis: Analysis, tiny_analysis_dir: Path):
    with TestClient(
        create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), analysis),
        base_url="http://127.0.0.1",
    ) as c:
        yield c


@pytest.fixture(scope="module")
def steps(tiny_analysis_dir: Path):
    return pq.read_table(tiny_analysis_dir / "steps.parquet").to_pandas()


@pytest.fixture(scope="module")
def sample_client(analysis_dir: Path):
    """A client of the 40-drive sample's analysis, for the tests that pick its rows."""
    with TestClient(
        create_app(Settings(analysis=analysis_dir, compute="inline"), Analysis(analysis_dir)),
        base_url="http://127.0.0.1",
    ) as c:
        yield c


@pytest.fixture(scope="module")
def sample_steps(analysis_dir: Path):
    return pq.read_table(analysis_dir / "steps.parquet").to_pandas()


def test_the_lifespan_freezes_the_loaded_heap(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    """Once serving, the analysis' objects are out of the collector's generations, so a
    full collection (157 ms over torch's objects, the p99 of /explain under load) no
    longer walks them (infra.heap)."""
    import gc

    gc.unfreeze()
    assert gc.get_freeze_count() == 0
    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), analysis)
    try:
        with TestClient(app, base_url="http://127.0.0.1") as c:
            assert c.get("/healthz").status_code == 200
            assert gc.get_freeze_count() > 0
            assert id(analysis.artefacts.forest) not in {id(o) for o in gc.get_objects()}
    finally:
        gc.unfreeze()


def random_states(n: int, seed: int = 0) -> list[dict[str, float]]:
    rng = np.random.default_rng(seed)
    cols = [
        rng.uniform(1, 60, n),
        rng.uniform(10, 30, n),
        rng.uniform(-1, 1, n),
        rng.uniform(10, 30, n),
        rng.uniform(-1, 1, n),
    ]
    return [dict(zip(FEATURES, map(float, row), strict=True)) for row in zip(*cols, strict=True)]


def test_health_model_docs(client: TestClient, analysis: Analysis) -> None:
    assert client.get("/healthz").json() == {
        "status": "ok",
        "analysis_id": analysis.analysis_id,
        "compute": {"mode": "inline", "processes": 0, "expected": 0, "restarts": 0},
    }
    m = client.get("/model").json()
    assert m["features"] == list(FEATURES) and m["selection"]["selected"] == [
        "d",
        "ego_vx",
        "front_vx",
    ]
    assert "open_loop" in m["fidelity"] and m["importance"]["Faster"]["d"] > 0
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    assert set(spec["components"]["schemas"]["State"]["properties"]) == set(FEATURES)


def test_what_if_against_the_analyzer_code(client: TestClient, tiny_analysis_dir: Path) -> None:
    r = client.post("/explain", json={"state": PAPER_STATE, "contrast": "Slower"})
    assert r.status_code == 200
    e = r.json()
    x = np.array([[PAPER_STATE[f] for f in FEATURES]])
    q = load_qnet(tiny_analysis_dir / "model.zip").qnet.outputs(x.astype(np.float32))[0]
    assert [e["q_values"][a] for a in ACTIONS] == q.astype(np.float64).tolist()
    assert e["action"] == ACTIONS[int(np.argmax(q))]
    bg = pq.read_table(tiny_analysis_dir / "background.parquet").to_pandas()
    ref = MLPShapley(
        load_qnet(tiny_analysis_dir / "model.zip").qnet.linears(),
        bg[list(FEATURES)].to_numpy(),
        bg.weight.to_numpy(),
    ).explain(x)
    for k, a in enumerate(ACTIONS):
        assert [e["shap"][a][f] for f in FEATURES] == ref.values[0, k].tolist()
        total = e["base_values"][a] + sum(e["shap"][a].values())
        assert total == pytest.approx(e["q_values"][a], abs=1e-9)
    c = e["contrast"]
    assert c["other"] == "Slower" and c["action"] == e["action"]
    for f in FEATURES:
        assert c["shap"][f] == pytest.approx(e["shap"][e["action"]][f] - e["shap"]["Slower"][f])
    assert e["provenance"]["source"] is None and len(e["provenance"]["model_sha256"]) == 64


def test_surrogate_against_sklearn(sample_client: TestClient, analysis_dir: Path) -> None:
    e = sample_client.post("/explain", json={"state": PAPER_STATE}).json()
    rf = load_skops(analysis_dir / "surrogate.skops")
    xs = np.array([[PAPER_STATE[f] for f in ("d", "ego_vx", "front_vx")]])
    proba = rf.predict_proba(xs)[0]
    s = e["surrogate"]
    assert [s["votes"][ACTIONS[c]] for c in rf.classes_] == pytest.approx(proba.tolist(), abs=1e-12)
    assert s["action"] == ACTIONS[rf.classes_[int(np.argmax(proba))]]
    assert s["agrees"] == (s["action"] == e["action"])
    tree = rf.estimators_[0].tree_
    path = rf.estimators_[0].decision_path(xs).indices[:-1]  # internal nodes
    names = ["d", "ego_vx", "front_vx"]
    assert [r["feature"] for r in s["rule"]] == [names[tree.feature[n]] for n in path]
    assert [r["threshold"] for r in s["rule"]] == pytest.approx([tree.threshold[n] for n in path])
    assert s["text"].startswith(s["rule_action"] + " because ")
    assert s["raw_text"].startswith(s["rule_action"] + " because ")
    assert "d = 11.56" in s["raw_text"]


def _raw_box(rule: list[dict]) -> dict[str, tuple[float | None, float | None]]:
    """Each feature's (largest '>', smallest '<=') threshold of a raw path, by a loop."""
    box: dict[str, tuple[float | None, float | None]] = {}
    for r in rule:
        lo, hi = box.get(r["feature"], (None, None))
        if r["op"] == ">":
            lo = r["threshold"] if lo is None or r["threshold"] > lo else lo
        else:
            hi = r["threshold"] if hi is None or r["threshold"] < hi else hi
        box[r["feature"]] = (lo, hi)
    return box


def test_rules_come_merged_beside_the_raw_path(sample_client: TestClient, sample_steps) -> None:
    """Forest and VIPER rules: one interval per feature, in first-test order, the raw
    path's box, holding the row's value, with the manifest's unit; ``text`` reads the
    intervals, ``raw_text`` the tests; both are in the OpenAPI schema."""
    units = {s["name"]: s["unit"] for s in sample_client.get("/model").json()["feature_specs"]}
    rows = [sample_steps.iloc[k] for k in (0, 57, 123, 300)]
    answers = [sample_client.post("/explain", json={"state": PAPER_STATE}).json()] + [
        sample_client.post("/explain", json={"drive": r.drive, "step": int(r.step)}).json()
        for r in rows
    ]
    merged_some = False
    for e in answers:
        for rule in (e["surrogate"], e["surrogate"]["viper"]):
            box = _raw_box(rule["rule"])
            got = rule["rule_intervals"]
            assert [i["feature"] for i in got] == list(box)  # first-test order
            merged_some |= len(got) < len(rule["rule"])
            for i in got:
                assert (i["low"], i["high"]) == box[i["feature"]]
                assert not i["low_inclusive"] and i["high_inclusive"]
                v = float(np.float32(e["state"][i["feature"]]))
                assert i["value"] == v
                assert (i["low"] is None or v > i["low"]) and (i["high"] is None or v <= i["high"])
                assert i["unit"] == units[i["feature"]] and not i["normalised"]
                assert i["text"].endswith(f" {units[i['feature']]}")
                assert i["feature"] in i["text"] and f"{i['feature']} =" not in i["text"]
            action = rule.get("rule_action", rule["action"])
            texts = [i["text"] for i in got]
            joined = texts[0] if len(texts) == 1 else ", ".join(texts[:-1]) + " and " + texts[-1]
            assert rule["text"] == f"{action} because {joined}"
            assert rule["raw_text"].count(" = ") == len(rule["rule"])
    assert merged_some  # some path tests a feature twice
    schemas = sample_client.get("/openapi.json").json()["components"]["schemas"]
    assert {"low", "high", "unit", "text"} <= set(schemas["RuleInterval"]["properties"])
    for model in ("Surrogate", "ViperRule"):
        assert {"rule", "rule_intervals", "raw_text"} <= set(schemas[model]["properties"])


def test_counterfactuals_flip_the_forest(client: TestClient, tiny_analysis_dir: Path) -> None:
    rf = load_skops(tiny_analysis_dir / "surrogate.skops")
    e = client.post("/explain", json={"state": PAPER_STATE}).json()
    assert set(e["counterfactual"]) == set(ACTIONS) - {e["surrogate"]["action"]}
    for action, cf in e["counterfactual"].items():
        if cf is None:
            continue
        moved = dict(PAPER_STATE, **{cf["feature"]: cf["to_value"]})
        xs = np.array([[moved[f] for f in ("d", "ego_vx", "front_vx")]])
        assert ACTIONS[rf.predict(xs)[0]] == action
        assert cf["delta"] == pytest.approx(cf["to_value"] - cf["from_value"])


def test_recorded_step_equals_steps_parquet(
    sample_client: TestClient, sample_steps, analysis_dir
) -> None:
    row = sample_steps.iloc[123]
    e = sample_client.post("/explain", json={"drive": row.drive, "step": int(row.step)}).json()
    for a in ACTIONS:
        assert e["q_values"][a] == pytest.approx(float(row[f"q_{a}"]), abs=0)
        assert e["base_values"][a] == float(row[base_column(a)])
        for f in FEATURES:
            assert e["shap"][a][f] == float(row[shap_column(a, f)])
    assert e["recorded"]["action"] == row.action and e["recorded"]["t"] == row.t
    assert e["surrogate"]["action"] == row.surrogate_action
    p = e["provenance"]
    assert (p["drive"], p["step"]) == (row.drive, int(row.step)) and "sample.mcap" in p["source"]
    # the same state as a what-if gets the same bits: one implementation, batch-invariant
    what_if = sample_client.post("/explain", json={"state": e["state"]}).json()
    assert what_if["shap"] == e["shap"] and what_if["base_values"] == e["base_values"]


def test_batch_equals_single_calls(client: TestClient) -> None:
    states = random_states(25)
    batch = client.post("/explain/batch", json={"states": states}).json()["explanations"]
    assert len(batch) == 25
    for s, b in zip(states[:5], batch, strict=False):
        single = client.post("/explain", json={"state": s, "counterfactual": False}).json()
        assert single == b
    assert client.post("/explain/batch", json={"states": []}).json() == {"explanations": []}


def test_batch_cap(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    app = create_app(Settings(analysis=tiny_analysis_dir, batch_cap=3, compute="inline"), analysis)
    with TestClient(app, base_url="http://127.0.0.1") as c:
        r = c.post("/explain/batch", json={"states": random_states(4)})
    assert r.status_code == 413 and "cap of 3" in r.json()["detail"]


def test_reference_baseline(client: TestClient, tiny_analysis_dir: Path) -> None:
    ref = {"d": 20.0, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 20.0, "front_vy": 0.0}
    e = client.post("/explain", json={"state": PAPER_STATE, "baseline": {"reference": ref}})
    e = e.json()
    q_ref = load_qnet(tiny_analysis_dir / "model.zip").qnet.outputs(
        np.array([[ref[f] for f in FEATURES]], dtype=np.float32)
    )[0]
    assert [e["base_values"][a] for a in ACTIONS] == q_ref.astype(np.float64).tolist()
    assert e["baseline"].startswith("reference (d = 20")
    assert e["shap"]["Faster"]["ego_vx"] == 0.0  # equal to the reference: a dummy


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"state": {k: v for k, v in PAPER_STATE.items() if k != "d"}}, "d"),
        ({"state": {**PAPER_STATE, "speed": 3.0}}, "speed"),
        ({"state": {**PAPER_STATE, "ego_vx": "20"}}, "ego_vx"),
        ({"state": {**PAPER_STATE, "d": 1e9}}, "d"),
        ({"state": {**PAPER_STATE, "front_vx": -99.0}}, "front_vx"),
        ({"state": {**PAPER_STATE, "d": True}}, "d"),
        ({"drive": "../../etc/passwd", "step": 1}, "drive"),
        ({"drive": "x", "step": -1}, "step"),
        ({"state": PAPER_STATE, "contrast": "Brake"}, "contrast"),
    ],
)
def test_bad_input_is_422_naming_the_field(client: TestClient, body: dict, field: str) -> None:
    r = client.post("/explain", json=body)
    assert r.status_code == 422, r.text
    assert any(field in map(str, err["loc"]) for err in r.json()["detail"]), r.text


def test_fast_path_answers_exactly_as_the_route(client: TestClient) -> None:
    """A plain what-if body takes the fast path; the same request with an explicit default
    option goes through FastAPI's route. The bytes must be the same."""
    for state in [*random_states(12, seed=7), {**PAPER_STATE, "d": 12, "ego_vx": 20}]:
        fast = client.post("/explain", json={"state": state})
        routed = client.post("/explain", json={"state": state, "counterfactual": True})
        assert fast.status_code == routed.status_code == 200
        assert fast.content == routed.content
        assert fast.headers["content-type"] == routed.headers["content-type"]
        assert fast.headers["content-length"] == routed.headers["content-length"]
    text = client.get("/metrics").text
    assert 'route="/explain",status="200"' in text


def test_fast_path_answers_a_recorded_step_exactly_as_the_route(
    client: TestClient, analysis: Analysis
) -> None:
    """A plain recorded-step body takes the fast path (FastExplain), the same with an
    explicit default goes through the route: the same bytes, and what the route refuses
    (an unknown step, a float step, an id with a path in it) is refused the same way."""
    drive = analysis.catalogue.first_drive
    for step in (0, 1, len(analysis.catalogue.drive_rows[drive]) - 1):
        fast = client.post("/explain", json={"drive": drive, "step": step})
        routed = client.post("/explain", json={"drive": drive, "step": step, "contrast": None})
        assert fast.status_code == routed.status_code == 200
        assert fast.content == routed.content
        assert fast.json()["provenance"]["drive"] == drive
        assert fast.json()["provenance"]["step"] == step
    for body, status in (
        ({"drive": drive, "step": len(analysis.catalogue.drive_rows[drive])}, 404),
        ({"drive": "no-such-drive", "step": 0}, 404),
        ({"drive": drive, "step": 1.0}, 422),
        ({"drive": drive, "step": True}, 422),
        ({"drive": "../x", "step": 0}, 422),
        ({"drive": drive, "step": 2**63}, 404),
    ):
        r = client.post("/explain", json=body)
        assert r.status_code == status, (body, r.text)
    text = client.get("/metrics").text
    assert 'route="/explain",status="200"' in text


def test_fast_path_reads_a_body_in_pieces(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), analysis)
    body = json.dumps({"state": PAPER_STATE}).encode()
    pieces = [body[:10], body[10:30], body[30:]]

    async def run() -> tuple[int, bytes]:
        out: dict = {"body": b""}
        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": "POST",
            "scheme": "http",
            "path": "/explain",
            "raw_path": b"/explain",
            "query_string": b"",
            "root_path": "",
            "headers": [
                (b"host", b"127.0.0.1"),
                (b"content-type", b"application/json; charset=utf-8"),
            ],
            "client": ("127.0.0.1", 1),
            "server": ("127.0.0.1", 2),
        }
        queue = [
            {"type": "http.request", "body": p, "more_body": i < len(pieces) - 1}
            for i, p in enumerate(pieces)
        ]

        async def receive() -> dict:
            return queue.pop(0)

        async def send(msg: dict) -> None:
            if msg["type"] == "http.response.start":
                out["status"] = msg["status"]
            else:
                out["body"] += msg.get("body", b"")

        async with app.router.lifespan_context(app):
            await app(scope, receive, send)
        return out["status"], out["body"]

    status, got = asyncio.run(run())
    with TestClient(app, base_url="http://127.0.0.1") as c:
        want = c.post("/explain", json={"state": PAPER_STATE, "counterfactual": True}).content
    assert status == 200 and got == want


def test_non_finite_is_422(client: TestClient) -> None:
    raw = json.dumps({"state": PAPER_STATE}).replace("11.56", "NaN")
    r = client.post("/explain", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and "d" in r.text


@pytest.mark.parametrize(
    "body", [{}, {"state": PAPER_STATE, "drive": "a", "step": 1}, {"drive": "a"}]
)
def test_one_form_only(client: TestClient, body: dict) -> None:
    assert client.post("/explain", json=body).status_code == 422


def test_unknown_drive_or_step_is_404(client: TestClient, steps) -> None:
    assert client.post("/explain", json={"drive": "nope", "step": 0}).status_code == 404
    r = client.post("/explain", json={"drive": steps.drive[0], "step": 10_000})
    assert r.status_code == 404 and "has no step 10000" in r.json()["detail"]
    assert client.get("/drives/nope").status_code == 404
    assert client.get("/drives/..%2F..%2Fetc").status_code in (404, 422)


def test_body_limit_is_413(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    app = create_app(
        Settings(analysis=tiny_analysis_dir, max_body_bytes=2048, compute="inline"), analysis
    )
    with TestClient(app, base_url="http://127.0.0.1") as c:
        r = c.post("/explain/batch", json={"states": random_states(40)})
        assert r.status_code == 413 and "limit of 2048 bytes" in r.text
        assert c.post("/explain", json={"state": PAPER_STATE}).status_code == 200


def test_drives(client: TestClient, steps) -> None:
    listed = client.get("/drives").json()
    assert len(listed) == steps.drive.nunique()
    first = listed[0]
    assert first["steps"] == int((steps.drive == first["id"]).sum())
    d = client.get(f"/drives/{first['id']}").json()
    sub = steps[steps.drive == first["id"]]
    assert [s["step"] for s in d["steps"]] == sub.step.tolist()
    assert d["steps"][3]["shap"]["Idle"]["d"] == float(sub.iloc[3][shap_column("Idle", "d")])


def test_metrics(client: TestClient) -> None:
    client.get("/healthz")
    text = client.get("/metrics").text
    assert "shapdrive_requests_total" in text and 'route="/healthz"' in text


def test_loopback_by_default_and_key_required_elsewhere(tiny_analysis_dir: Path) -> None:
    assert Settings().host == "127.0.0.1"
    with pytest.raises(ValueError, match="API key"):
        create_app(Settings(analysis=tiny_analysis_dir, host="0.0.0.0"))


def test_api_key(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    app = create_app(
        Settings(analysis=tiny_analysis_dir, host="0.0.0.0", api_key="s3cret", compute="inline"),
        analysis,
    )
    with TestClient(app, base_url="http://127.0.0.1") as c:
        assert c.get("/healthz").status_code == 200
        assert c.get("/model").status_code == 401
        assert c.post("/explain", json={"state": PAPER_STATE}).status_code == 401
        assert c.get("/model", headers={"X-API-Key": "wrong"}).status_code == 401
        assert c.get("/model", headers={"X-API-Key": "s3cret"}).status_code == 200
        assert c.get("/model", headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_cors_off_by_default(client: TestClient, analysis: Analysis, tiny_analysis_dir) -> None:
    h = {"Origin": "http://evil.example"}
    assert "access-control-allow-origin" not in client.get("/healthz", headers=h).headers
    app = create_app(
        Settings(analysis=tiny_analysis_dir, cors_origins=["http://ok.example"], compute="inline"),
        analysis,
    )
    with TestClient(app, base_url="http://127.0.0.1") as c:
        r = c.get("/healthz", headers={"Origin": "http://ok.example"})
        assert r.headers["access-control-allow-origin"] == "http://ok.example"


def test_concurrent_answers_equal_sequential(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), analysis)
    states = random_states(60, seed=3)

    async def run() -> tuple[list, list]:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as c:
            seq = [(await c.post("/explain", json={"state": s})).json() for s in states]
            conc = await asyncio.gather(*(c.post("/explain", json={"state": s}) for s in states))
            return seq, [r.json() for r in conc]

    seq, conc = asyncio.run(run())
    assert all("shap" in r for r in conc)
    assert seq == conc


def test_fails_fast_on_a_missing_or_altered_analysis(
    tmp_path: Path, tiny_analysis_dir: Path
) -> None:
    with pytest.raises(AnalysisError, match="does not exist"):
        Analysis(tmp_path / "nothing")
    bad = tmp_path / "bad"
    shutil.copytree(tiny_analysis_dir, bad)
    (bad / "surrogate_trees.npz").unlink()
    with pytest.raises(AnalysisError, match="lacks"):
        Analysis(bad)
    shutil.rmtree(bad)
    shutil.copytree(tiny_analysis_dir, bad)
    with open(bad / "steps.parquet", "r+b") as f:
        f.seek(100)
        f.write(b"\x00\x01\x02")
    with pytest.raises(AnalysisError, match="sha256"):
        Analysis(bad)


def test_flat_forest_is_what_the_service_uses(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    ff = FlatForest.load_npz(tiny_analysis_dir / "surrogate_trees.npz")
    assert ff.feature_names == analysis.artefacts.forest.feature_names


def test_timeline_rrd(client: TestClient, tiny_analysis_dir: Path, steps) -> None:
    drive = steps.drive.iloc[0]
    r = client.get(f"/drives/{drive}/timeline.rrd")
    assert r.status_code == 200
    assert r.content == (tiny_analysis_dir / "timelines" / f"{drive}.rrd").read_bytes()
    assert client.get("/drives/nope/timeline.rrd").status_code == 404
    assert client.get("/drives/..%2Fmanifest/timeline.rrd").status_code in (404, 422)


def test_missing_timeline_is_made_on_demand(tmp_path: Path, tiny_analysis_dir: Path, steps) -> None:
    import subprocess
    import sys

    folder = Path(shutil.copytree(tiny_analysis_dir, tmp_path / "analysis"))
    drive = steps.drive.iloc[-1]  # beyond the first 10, which analyze wrote
    path = folder / "timelines" / f"{drive}.rrd"
    assert not path.exists()
    with TestClient(
        create_app(Settings(analysis=folder, compute="inline")), base_url="http://127.0.0.1"
    ) as c:
        r = c.get(f"/drives/{drive}/timeline.rrd")
        assert r.status_code == 200
        assert r.content == path.read_bytes()  # made, cached, and served from the cache
        assert c.get(f"/drives/{drive}/timeline.rrd").content == r.content
        assert c.get("/drives/nope/timeline.rrd").status_code == 404
        assert c.get("/drives/a%20b/timeline.rrd").status_code == 422
    rerun = Path(sys.executable).with_name("rerun")
    v = subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert v.returncode == 0, v.stderr


def test_documented_timeline_commands_keep_the_analysis_servable(
    tmp_path: Path, tiny_analysis_dir: Path, steps
) -> None:
    """#16.2: analyze, then `shapdrive timeline DIR` (and with --overwrite), then serve."""
    from service.entry import main

    folder = Path(shutil.copytree(tiny_analysis_dir, tmp_path / "analysis"))
    assert main(["timeline", str(folder)]) == 0
    assert main(["timeline", str(folder), "--overwrite"]) == 0
    assert len(list((folder / "timelines").glob("*.rrd"))) == steps.drive.nunique()
    with TestClient(
        create_app(Settings(analysis=folder, compute="inline")), base_url="http://127.0.0.1"
    ) as c:
        assert c.get("/healthz").status_code == 200
        assert c.get(f"/drives/{steps.drive.iloc[-1]}/timeline.rrd").status_code == 200


def test_timeline_hashes_of_older_manifests_are_ignored(
    tmp_path: Path, tiny_analysis_dir: Path
) -> None:
    """Older manifests hashed timelines/*.rrd; they are a cache now, so a rewritten or
    missing one does not make the analysis 'altered'."""
    folder = Path(shutil.copytree(tiny_analysis_dir, tmp_path / "analysis"))
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["artefacts"]["timelines/rewritten.rrd"] = "0" * 64
    manifest["artefacts"]["timelines/gone.rrd"] = "1" * 64
    (folder / "manifest.json").write_text(json.dumps(manifest))
    (folder / "timelines" / "rewritten.rrd").write_bytes(b"not what was hashed")
    Analysis(folder)  # verifies every hashed file
    (folder / "steps.parquet").write_bytes(b"altered")  # a hashed file still counts
    with pytest.raises(AnalysisError, match="altered"):
        Analysis(folder)


@pytest.mark.parametrize("path", ["/docs", "/redoc"])
def test_docs_pages_need_nothing_from_elsewhere(client: TestClient, path: str) -> None:
    """The docs pages name no http(s) URL: every script, style and icon is this server's,
    and is served; the inline start-up script is allowed by its hash, nothing else."""
    import base64
    import hashlib
    import re

    r = client.get(path)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert not re.search(r"https?:", r.text), re.findall(r"https?:[^\"' ]*", r.text)
    refs = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert len(refs) >= 2 and all(ref.startswith("/static/docs/") for ref in refs)
    for ref in refs:
        asset = client.get(ref)
        assert asset.status_code == 200 and len(asset.content) > 1000, ref
    csp = r.headers["content-security-policy"]
    assert "default-src 'none'" in csp and "http" not in csp and "'unsafe-eval'" not in csp
    scripts = re.findall(r"<script>(.*?)</script>", r.text, flags=re.S)
    assert len(scripts) == (1 if path == "/docs" else 0)
    for body in scripts:
        digest = base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
        assert f"'sha256-{digest}'" in csp
    script_src = next(d for d in csp.split(";") if d.strip().startswith("script-src"))
    assert "'unsafe-inline'" not in script_src
    assert client.get("/static/docs/../manifest.json").status_code == 404
    assert client.get("/static/docs/swagger-initializer.js").status_code == 404


def test_docs_behind_the_api_key_as_before(analysis: Analysis, tiny_analysis_dir: Path) -> None:
    """With a key, the docs pages and the schema need it; their static files, which hold
    no data, do not (a browser cannot send the key for a script tag)."""
    app = create_app(
        Settings(analysis=tiny_analysis_dir, api_key="s3cret", compute="inline"), analysis
    )
    with TestClient(app, base_url="http://127.0.0.1") as c:
        for path in ("/docs", "/redoc", "/openapi.json"):
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers={"X-API-Key": "s3cret"}).status_code == 200, path
        for name in ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js"):
            assert c.get(f"/static/docs/{name}").status_code == 200, name


def test_a_dqn_analysis_from_before_outputs_were_named_still_serves(
    tiny_analysis_dir: Path, tmp_path: Path
) -> None:
    """A manifest without ``network`` and ``outputs`` (written before issue 24) is a
    DQN's: it loads, and /explain answers with its Q-values as before."""
    old = tmp_path / "old"
    shutil.copytree(tiny_analysis_dir, old)
    manifest = json.loads((old / "manifest.json").read_text())
    assert manifest.pop("outputs")[0]["name"] == "q_Slower" and manifest.pop("network")
    (old / "manifest.json").write_text(json.dumps(manifest))
    served = Analysis(old)
    with TestClient(
        create_app(Settings(analysis=old, compute="inline"), served), base_url="http://127.0.0.1"
    ) as c:
        drive = served.catalogue.steps.column("drive")[0].as_py()
        e = c.post("/explain", json={"drive": drive, "step": 0})
        assert e.status_code == 200, e.text
        body = e.json()
        assert body["score_kind"] == "q" and body["q_values"] == body["scores"]
        assert body["logits"] is None and body["outputs"] == {}
        assert c.get("/model").json()["policy"] == "DQN"


def test_model_marks_the_features_that_never_vary(
    client: TestClient, tiny_analysis_dir: Path, steps, tmp_path: Path
) -> None:
    """Ingest stores each feature's recorded [min, max] in the manifest; ``/model`` gives
    them and the constant features (car-following's lateral speeds) with their value; an
    analysis made before ingest stored them gets the same from its steps at load."""
    want = {f: [float(steps[f].min()), float(steps[f].max())] for f in FEATURES}
    manifest = json.loads((tiny_analysis_dir / "manifest.json").read_text())
    assert manifest["recorded_ranges"] == want
    m = client.get("/model").json()
    assert m["recorded_ranges"] == want
    assert m["constant_features"] == {"ego_vy": 0.0, "front_vy": 0.0}
    old = tmp_path / "old"
    shutil.copytree(tiny_analysis_dir, old, ignore=shutil.ignore_patterns("timelines"))
    del manifest["recorded_ranges"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    a = Analysis(old)
    assert a.catalogue.recorded_ranges == {f: tuple(r) for f, r in want.items()}
    assert a.catalogue.constant == {"ego_vy": 0.0, "front_vy": 0.0}
