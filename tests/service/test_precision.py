"""A what-if's precision (issue 37): ``target_se`` in a request replaces a sampled
analysis' tolerance, the answer says what it reached, and a bad target is a 422; and a
recorded step's answer, kept by the event loop, is the bytes computed the first time."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.analysis import Analysis
from service.answers import AnswerCache
from service.compute import ProcessCompute
from service.jobs import explain_recorded, explain_states
from service.main import create_app
from service.settings import Settings
from tests.service.conftest import SAMPLED_MAX_ROUNDS as MAX_ROUNDS


@pytest.fixture(scope="module")
def sampled(sampled_dir: Path) -> Analysis:
    return Analysis(sampled_dir)


@pytest.fixture(scope="module")
def client(sampled: Analysis, sampled_dir: Path) -> TestClient:
    app = create_app(Settings(analysis=sampled_dir, compute="inline"), sampled)
    return TestClient(app, base_url="http://127.0.0.1")


def _state(a: Analysis, row: int = 4) -> dict[str, float]:
    return dict(zip(a.artefacts.features, a.catalogue.x[row].tolist(), strict=True))


def _largest_se(answer: dict) -> float:
    return max(max(by_feature.values()) for by_feature in answer["shap_se"].values())


def test_a_loose_target_stops_before_a_tight_one(client: TestClient, sampled: Analysis) -> None:
    state = _state(sampled)
    loose = client.post("/explain", json={"state": state, "target_se": 1e3}).json()
    assert loose["shap_method"] == "sampled" and loose["target_se"] == 1e3
    assert loose["reached"] is True and loose["warning"] is None
    assert _largest_se(loose) <= 1e3
    tight_se = 0.75 * _largest_se(loose)  # below what the fewest rounds reached
    tight = client.post("/explain", json={"state": state, "target_se": tight_se}).json()
    assert tight["target_se"] == tight_se
    assert loose["rounds"] < tight["rounds"] <= MAX_ROUNDS
    assert tight["reached"] is True and tight["warning"] is None
    assert _largest_se(tight) <= tight_se  # every SE beside its value, at most the target
    for action, values in tight["shap"].items():
        assert values.keys() == tight["shap_se"][action].keys()


def test_without_a_target_the_analysis_tolerance_applies(
    client: TestClient, sampled: Analysis
) -> None:
    got = client.post("/explain", json={"state": _state(sampled)}).json()
    sampler = sampled.explanations.explainer(None)[1].sampler
    assert sampler is not None
    assert got["target_se"] == sampler.tolerance
    assert got["reached"] is (_largest_se(got) <= sampler.tolerance)


def test_a_target_below_the_round_limit_is_answered_with_a_warning(
    client: TestClient, sampled: Analysis
) -> None:
    r = client.post("/explain", json={"state": _state(sampled), "target_se": 1e-12})
    assert r.status_code == 200
    got = r.json()
    assert got["reached"] is False and got["rounds"] == MAX_ROUNDS
    assert _largest_se(got) > 1e-12
    assert "1e-12 was not reached" in got["warning"] and f"{MAX_ROUNDS} rounds" in got["warning"]
    assert f"{_largest_se(got):.3g}" in got["warning"]  # the SE it did reach


def test_a_batch_and_a_recorded_step_take_a_target(client: TestClient, sampled: Analysis) -> None:
    states = [_state(sampled, 1), _state(sampled, 2)]
    batch = client.post("/explain/batch", json={"states": states, "target_se": 1e-12}).json()
    assert [e["reached"] for e in batch["explanations"]] == [False, False]
    drive = sampled.catalogue.first_drive
    stored = client.post("/explain", json={"drive": drive, "step": 1}).json()
    assert stored["rounds"] is None  # the steps table keeps no rounds
    assert stored["reached"] is (_largest_se(stored) <= stored["target_se"])
    asked = client.post("/explain", json={"drive": drive, "step": 1, "target_se": 1e-12}).json()
    assert asked["rounds"] == MAX_ROUNDS and asked["reached"] is False
    assert asked["recorded"] == stored["recorded"]


@pytest.mark.parametrize("bad", [0, -0.1, "0.1", True, [0.1], float("inf"), float("nan")])
def test_a_target_that_is_not_a_positive_number_is_422(
    client: TestClient, sampled: Analysis, bad: object
) -> None:
    state = _state(sampled)
    for path, body in (("/explain", {"state": state}), ("/explain/batch", {"states": [state]})):
        text = json.dumps({**body, "target_se": bad})  # inf and nan as JSON5's Infinity, NaN
        r = client.post(path, content=text, headers={"content-type": "application/json"})
        assert r.status_code == 422, r.text
        (err,) = r.json()["detail"]
        assert err["loc"] == ["body", "target_se"] and err["msg"]


def test_an_exact_analysis_says_its_values_are_exact(tiny_analysis_dir: Path) -> None:
    a = Analysis(tiny_analysis_dir)
    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), a)
    c = TestClient(app, base_url="http://127.0.0.1")
    state = _state(a)
    plain = c.post("/explain", json={"state": state}).json()
    asked = c.post("/explain", json={"state": state, "target_se": 0.01}).json()
    assert plain["shap_method"] == "exact" and plain["warning"] is None
    assert asked["shap_se"] is None and asked["reached"] is None and asked["target_se"] is None
    assert asked["warning"] == "the values are exact: target_se does not apply"
    assert asked["shap"] == plain["shap"]


def test_a_compute_process_samples_to_the_target(sampled: Analysis, sampled_dir: Path) -> None:
    """The target reaches the explainer in a compute process: its answers are the event
    loop's, to the byte, a loose and an unreachable target alike."""
    x = sampled.catalogue.x[3].tolist()
    jobs = [(x, None, None, False, 1e3), (x, None, None, False, 1e-12)]
    want = explain_states(sampled, jobs)

    async def run() -> list[bytes]:
        compute = ProcessCompute(sampled_dir, workers=1)
        await compute.start()
        try:
            return [await compute.submit("states", job) for job in jobs]
        finally:
            await compute.close()

    got = asyncio.run(run())
    assert got == want
    assert [json.loads(b)["reached"] for b in got] == [True, False]


def test_a_kept_recorded_answer_is_the_computed_bytes(
    client: TestClient, sampled: Analysis
) -> None:
    answers: AnswerCache = client.app.state.answers  # type: ignore[attr-defined]
    drive = sampled.catalogue.first_drive
    row = sampled.catalogue.recorded(drive, 2)
    body = {"drive": drive, "step": 2}
    first = client.post("/explain", json=body)  # the fast path
    hits = answers.hits
    again = client.post("/explain", json=body)
    routed = client.post("/explain", json={**body, "baseline": "analysis"})  # the route
    assert answers.hits == hits + 2
    uncached = explain_recorded(sampled, row, None, None, True)
    assert first.content == again.content == routed.content == uncached
    # a reference baseline's answer is not the analysis' and is not kept
    ref = {"reference": _state(sampled, 0)}
    other = client.post("/explain", json={**body, "baseline": ref})
    assert other.status_code == 200 and other.content != first.content
    assert answers.hits == hits + 2


def test_the_kept_answers_stay_within_their_budget() -> None:
    cache = AnswerCache(budget=100)
    for row in range(5):
        cache.put((row, None, True), bytes([row]) * 30)
    assert cache.bytes <= 100 and len(cache) == 3  # the two oldest went
    assert cache.get((0, None, True)) is None and cache.get((4, None, True)) == b"\x04" * 30
    cache.get((2, None, True))  # now the most recently used
    cache.put((5, "Idle", False), b"x" * 30)
    assert cache.get((3, None, True)) is None and cache.get((2, None, True)) is not None
    cache.put((6, None, True), b"y" * 101)  # larger than the whole budget: not kept
    assert cache.get((6, None, True)) is None and cache.bytes <= 100
    assert np.isclose(cache.bytes, 90)
