"""Any SB3 policy with discrete actions: a QR-DQN, a PPO and an A2C trained here by plain
sb3-contrib and stable-baselines3 (a few hundred steps) on highway-env's Kinematics
observation go through record, analyze, serve and /explain, each under the names of what
it outputs; its recorded actions are SB3's own deterministic ones; its exact values add
up to the explained output and equal a brute force. (A DQN: tests/test_any_model.py.)"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from service.entry import main
from tests.analyzer.oracles import exact_values, mlp64

pytestmark = [pytest.mark.xdist_group("any_algo"), pytest.mark.slow]  # trains 3 models

ENV = "highway-fast-v0"
CONFIG = {
    "observation": {"type": "Kinematics", "vehicles_count": 2, "features": ["x", "y", "vx"]},
    "duration": 10,
    "vehicles_count": 6,
}
NAMES = [f"{r}_{c}" for r in ("ego", "v1") for c in ("x", "y", "vx")]
ACTIONS = ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"]
ALGOS = ("qrdqn", "ppo", "a2c")
SCORE = {"qrdqn": "q", "ppo": "logit", "a2c": "logit"}


def _cls(algo: str):  # type: ignore[no-untyped-def]
    import stable_baselines3 as sb3
    from sb3_contrib import QRDQN

    return {"qrdqn": QRDQN, "ppo": sb3.PPO, "a2c": sb3.A2C}[algo]


@pytest.fixture(scope="module", params=ALGOS)
def algo(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture(scope="module")
def model(algo: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    import gymnasium as gym
    import highway_env  # noqa: F401
    import torch

    torch.manual_seed(0)
    env = gym.make(ENV, config=CONFIG)
    kwargs = {
        "qrdqn": {"learning_starts": 50, "buffer_size": 1000, "policy_kwargs": {"n_quantiles": 11}},
        "ppo": {"n_steps": 64, "batch_size": 32, "n_epochs": 2, "policy_kwargs": {"net_arch": [8]}},
        "a2c": {"n_steps": 8, "policy_kwargs": {"net_arch": {"pi": [24, 16], "vf": [16]}}},
    }[algo]
    sb3 = _cls(algo)("MlpPolicy", env, seed=0, device="cpu", **kwargs)
    sb3.learn(total_timesteps=256)
    path = tmp_path_factory.mktemp(f"byo_{algo}") / f"{algo}.zip"
    sb3.save(path)
    return path


@pytest.fixture(scope="module")
def recorded(model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("drives")
    args = ["record", "--model", str(model), "--env", ENV, "--env-config", json.dumps(CONFIG)]
    assert main([*args, "--drives", "3", "--seed", "0", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def analysis(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from analyzer.pipeline import AnalyzeConfig, analyze
    from analyzer.viper import ViperConfig

    out = tmp_path_factory.mktemp("analysis") / "analysis"
    viper = ViperConfig(iterations=2, rollouts=2, eval_episodes=2, depth_sweep=False)
    return analyze(
        AnalyzeConfig(
            inputs=(recorded,),
            out=out,
            background="12",
            closed_loop_episodes=2,
            viper=viper,
            timelines="1",
        )
    )


def test_recorded_under_the_names_of_its_outputs(algo: str, recorded: Path, model: Path) -> None:
    """The metadata names the policy and each output; every recorded action is the one
    SB3's predict(deterministic=True) takes on the recorded state."""
    from analyzer.ingest import load

    ds = load([recorded])
    assert ds.policy["algo"] == algo
    names = [o["name"] for o in ds.outputs]
    score = SCORE[algo]
    assert names[:5] == [f"{score}_{a}" for a in ACTIONS]
    if algo == "qrdqn":
        assert names[5:] == [f"quantile_std_{a}" for a in ACTIONS]
    else:
        assert names[5:] == ["value", *(f"p_{a}" for a in ACTIONS)]
        p = np.column_stack([ds.steps.column(f"p_{a}").to_numpy() for a in ACTIONS])
        np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-5)
    sb3 = _cls(algo).load(model, device="cpu")  # unpickles: this test wrote the file
    x = ds.states().astype(np.float32)
    want, _ = sb3.predict(x.reshape(len(x), 2, 3), deterministic=True)
    assert np.array_equal(ds.steps.column("action").to_numpy(), want)
    assert np.array_equal(np.argmax(ds.scores(), axis=1), want)


def test_values_add_up_and_equal_a_brute_force(algo: str, analysis: Path) -> None:
    from analyzer.artefacts import AnalysisFolder
    from analyzer.columns import shap_column, value_shap_column
    from recorder.qnet import load_policy

    folder = AnalysisFolder(analysis)
    m = folder.manifest
    assert m.algo == algo and m.raw["shap"]["method"] == "exact"
    assert m.raw["shap"]["max_efficiency_residual"] < 1e-9
    steps = pq.read_table(analysis / "steps.parquet").to_pandas()
    score = SCORE[algo]
    for a in ACTIONS:
        total = steps[f"base_{a}"] + sum(steps[shap_column(a, f)] for f in NAMES)
        assert np.abs(total - steps[f"{score}_{a}"]).max() < 1e-9
    net, _ = load_policy(analysis / "model.zip")
    states, weights = folder.read_background()
    x = steps[NAMES].to_numpy()[:4]
    phi = np.stack(
        [steps[[shap_column(a, f) for f in NAMES]].to_numpy()[:4] for a in ACTIONS], axis=1
    )
    want = exact_values(mlp64(net.scores.linears(), net.scores.activation), x, states, weights)
    np.testing.assert_allclose(phi, want, atol=1e-5, rtol=1e-4)
    if algo == "qrdqn":
        assert not (analysis / "value_shap.parquet").exists() and "value_shap" not in m.raw
        return
    v = pq.read_table(analysis / "value_shap.parquet").to_pandas()
    assert len(v) == len(steps) and m.raw["value_shap"]["max_efficiency_residual"] < 1e-9
    total = v["value_base"] + sum(v[value_shap_column(f)] for f in NAMES)
    assert np.abs(total - steps["value"]).max() < 1e-9
    assert net.value is not None
    want_v = exact_values(mlp64(net.value.linears(), net.value.activation), x, states, weights)
    got_v = v[[value_shap_column(f) for f in NAMES]].to_numpy()[:4]
    np.testing.assert_allclose(got_v, want_v[:, 0], atol=1e-5, rtol=1e-4)


def test_served_by_output_kind(algo: str, analysis: Path) -> None:
    from fastapi.testclient import TestClient

    from service.analysis import Analysis
    from service.main import create_app
    from service.settings import Settings

    served = Analysis(analysis)
    app = create_app(Settings(analysis=analysis, compute="inline"), served)
    score = SCORE[algo]
    with TestClient(app, base_url="http://127.0.0.1") as c:
        model = c.get("/model").json()
        assert model["score_kind"] == score
        assert model["policy"] == {"qrdqn": "QR-DQN"}.get(algo, algo.upper())
        drive = served.catalogue.steps.column("drive")[0].as_py()
        rec = c.post("/explain", json={"drive": drive, "step": 1})
        assert rec.status_code == 200, rec.text
        e = rec.json()
        assert e["score_kind"] == score and set(e["scores"]) == set(ACTIONS)
        assert (e["q_values"] is None) == (score == "logit")
        assert (e["logits"] is None) == (score == "q")
        recorded = served.artefacts.store.read_steps(filters=[("drive", "=", drive)])  # the Parquet
        row = recorded.filter(pc.equal(recorded.column("step"), 1)).to_pylist()[0]
        extra = {o["name"] for o in served.artefacts.manifest.outputs} - {
            f"{score}_{a}" for a in ACTIONS
        }
        assert set(e["outputs"]) == extra and (extra or algo == "dqn")
        for name, value in e["outputs"].items():  # recomputed: the recorded bits
            assert value == row[name], name
        for a in ACTIONS:
            assert e["scores"][a] == row[f"{score}_{a}"]
            total = e["base_values"][a] + sum(e["shap"][a].values())
            assert total == pytest.approx(e["scores"][a], abs=1e-9)
        posted = c.post("/explain", json={"state": e["state"]}).json()
        assert posted["shap"] == e["shap"] and posted["outputs"] == e["outputs"]
