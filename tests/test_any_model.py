"""Bring your own model: a DQN trained here by plain stable-baselines3 (not by shapdrive) on
highway-env with a Kinematics observation goes through record, analyze, serve and
/explain under its own names; and every input shapdrive cannot use is refused with the
reason, a non-zero exit and nothing written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from service.entry import main
from tests.conftest import SMALL_VIPER

pytestmark = [pytest.mark.xdist_group("any_model"), pytest.mark.slow]  # trains a DQN

ENV = "highway-fast-v0"
CONFIG = {
    "observation": {
        "type": "Kinematics",
        "vehicles_count": 3,
        "features": ["presence", "x", "y", "vx"],
    },
    "duration": 8,
    "vehicles_count": 8,
}
NAMES = [f"{r}_{c}" for r in ("ego", "v1", "v2") for c in ("presence", "x", "y", "vx")]
ACTIONS = ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"]
RERUN = Path(sys.executable).with_name("rerun")


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """highway-env's quickstart recipe, shrunk: plain SB3, a few hundred steps."""
    import gymnasium as gym
    import highway_env  # noqa: F401
    import torch
    from stable_baselines3 import DQN

    torch.manual_seed(0)
    env = gym.make(ENV, config=CONFIG)
    dqn = DQN(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [32, 32]},
        learning_rate=5e-4,
        buffer_size=1000,
        learning_starts=50,
        batch_size=32,
        gamma=0.8,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=50,
        seed=0,
        device="cpu",
    )
    dqn.learn(total_timesteps=200)
    path = tmp_path_factory.mktemp("byo") / "quickstart.zip"
    dqn.save(path)
    return path


@pytest.fixture(scope="module")
def recorded(model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("byo_drives")
    args = ["record", "--model", str(model), "--env", ENV, "--env-config", json.dumps(CONFIG)]
    assert main([*args, "--drives", "4", "--seed", "0", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def analysis(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from analyzer.pipeline import AnalyzeConfig, analyze

    out = tmp_path_factory.mktemp("byo_analysis") / "analysis"
    return analyze(
        AnalyzeConfig(
            inputs=(recorded,), out=out, background="16", closed_loop_episodes=2, viper=SMALL_VIPER
        )
    )


def test_mcap_carries_the_names_for_any_reader(recorded: Path) -> None:
    """mcap's own reader decodes the steps with the schema embedded in the file; the
    metadata names, units and ranges every field; rerun's checker accepts the file."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    (path,) = sorted(recorded.glob("*.mcap"))
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["shapdrive"]
        steps = [m for *_, m in reader.iter_decoded_messages(topics=["/drive/step"])]
    assert meta["schema_version"] == "4" and meta["env_id"] == ENV
    assert [o["name"] for o in json.loads(meta["outputs"])] == [f"q_{a}" for a in ACTIONS]
    assert json.loads(meta["policy"]) == {
        "algo": "dqn",
        "activation": "relu",
        "sizes": [[12, 32, 32, 5]],
    }
    assert json.loads(meta["features"]) == NAMES and json.loads(meta["actions"]) == ACTIONS
    specs = {s["name"]: s for s in json.loads(meta["feature_specs"])}
    assert specs["v1_x"]["physical"] == {"unit": "m", "low": -200.0, "high": 200.0}
    assert json.loads(meta["groups"])["v2"] == ["v2_presence", "v2_x", "v2_y", "v2_vx"]
    assert json.loads(meta["env_config"])["observation"]["vehicles_count"] == 3
    fields = [f.name for f in steps[0].DESCRIPTOR.fields]
    assert fields[3 : 3 + 12] == NAMES and f"q_{ACTIONS[0]}" in fields
    assert steps[0].ego_presence == 1.0 and -1.0 <= steps[0].v1_x <= 1.0
    r = subprocess.run(
        [str(RERUN), "mcap", "check", str(path)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr


def test_analysis_under_its_own_names(analysis: Path, model: Path) -> None:
    from analyzer.artefacts import AnalysisFolder
    from analyzer.columns import shap_column

    a = AnalysisFolder(analysis)
    m = a.manifest
    assert m.env_id == ENV and list(m.features) == NAMES and list(m.actions) == ACTIONS
    assert m.units["v1_vx"] == "1" and m.ranges["v1_vx"] == (-1.0, 1.0)
    assert m.groups["ego"] == NAMES[:4]
    steps = pq.read_table(analysis / "steps.parquet")
    for a_ in ACTIONS:
        assert shap_column(a_, "v2_x") in steps.column_names
    df = steps.to_pandas()
    for a_ in ACTIONS:  # efficiency: base + sum(phi) = Q on every row
        total = df[f"base_{a_}"] + sum(df[shap_column(a_, f)] for f in NAMES)
        np.testing.assert_allclose(total, df[f"q_{a_}"], atol=1e-5)
    assert "closed_loop" in json.loads((analysis / "fidelity.json").read_text())
    assert (analysis / "figures" / "fig4_importance.png").stat().st_size > 10_000


def test_timelines_use_the_names(analysis: Path) -> None:
    import rerun.chunk as rc

    files = sorted((analysis / "timelines").glob("*.rrd"))
    r = subprocess.run(
        [str(RERUN), "rrd", "verify", *map(str, files)], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    paths = {c.entity_path for c in rc.RrdReader(files[0]).stream()}
    assert {f"/features/{f}" for f in NAMES} <= paths
    assert {f"/q/{a}" for a in ACTIONS} | {f"/shap/{a}" for a in ACTIONS} <= paths


def test_served_under_its_own_names(analysis: Path) -> None:
    from fastapi.testclient import TestClient

    from service.analysis import Analysis
    from service.main import create_app
    from service.settings import Settings

    served = Analysis(analysis)
    app = create_app(Settings(analysis=analysis, compute="inline"), served)
    state = dict(served.artefacts.manifest.example)
    assert list(state) == NAMES  # in feature order, as the examples print it
    with TestClient(app, base_url="http://127.0.0.1") as c:
        spec = c.get("/openapi.json").json()["components"]["schemas"]["State"]
        assert list(spec["properties"]) == NAMES
        assert "normalised: -1..1 = -200..200 m" in spec["properties"]["v1_x"]["description"]
        r = c.post("/explain", json={"state": state, "contrast": "SLOWER"})
        assert r.status_code == 200, r.text
        e = r.json()
        assert set(e["q_values"]) == set(ACTIONS) and set(e["shap"]["IDLE"]) == set(NAMES)
        for a in ACTIONS:
            total = e["base_values"][a] + sum(e["shap"][a].values())
            assert total == pytest.approx(e["q_values"][a], abs=1e-9)
        assert e["contrast"]["other"] == "SLOWER"
        bad = c.post("/explain", json={"state": {**state, "v1_x": 2.0}})
        assert bad.status_code == 422 and "v1_x" in bad.text
        assert c.post("/explain", json={"state": {**state, "d": 1.0}}).status_code == 422
        drive = served.catalogue.steps.column("drive")[0].as_py()
        row = c.post("/explain", json={"drive": drive, "step": 0})
        assert row.status_code == 200 and set(row.json()["state"]) == set(NAMES)
        assert c.get("/model").json()["env_id"] == ENV


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--env", "car-following-v0"], "maps 12 inputs to 5 action scores.*5 features and 3"),
        ([], "not trained by `shapdrive train`.*--env"),
        (["--env", "highway-fsat-v0"], "not registered"),
        (["--env", ENV, "--env-config", '{"lanes_cont": 2}'], "did you mean 'lanes_count'"),
        (["--env", "parking-v0"], "not a Box"),
        (["--env", ENV, "--env-config", '{"action": {"type": "ContinuousAction"}}'], "Discrete"),
    ],
)
def test_bad_input_writes_nothing(
    model: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list, message: str
) -> None:
    import re

    out = tmp_path / "out"
    code = main(["record", "--model", str(model), *extra, "--drives", "1", "--out", str(out)])
    assert code == 2
    assert re.search(message, capsys.readouterr().err)
    assert not out.exists() or not any(out.iterdir())


@pytest.fixture(scope="module")
def sampled(recorded: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same drives with sampled values and the rows' exact group values."""
    from analyzer.pipeline import AnalyzeConfig, analyze

    out = tmp_path_factory.mktemp("byo_sampled") / "analysis"
    cfg = AnalyzeConfig(
        inputs=(recorded,),
        out=out,
        background="16",
        closed_loop_episodes=0,
        timelines="none",
        shap="groups",
        shap_tolerance=0.02,
    )
    return analyze(cfg)


def test_sampled_and_group_values_served(sampled: Path) -> None:
    from fastapi.testclient import TestClient

    from analyzer.artefacts import AnalysisFolder
    from analyzer.columns import group_shap_column, shap_se_column
    from service.analysis import Analysis
    from service.main import create_app
    from service.settings import Settings

    m = AnalysisFolder(sampled).manifest.raw
    assert m["shap"]["method"] == "groups" and list(m["shap"]["groups"]) == ["ego", "v1", "v2"]
    assert m["shap"]["sampling"]["tolerance"] == 0.02
    assert m["shap"]["max_efficiency_residual"] < 1e-9
    assert m["shap"]["max_group_efficiency_residual"] < 1e-9
    assert "between the 3 groups" in m["shap"]["interactions"]
    df = pq.read_table(sampled / "steps.parquet").to_pandas()
    for a in ACTIONS:
        assert shap_se_column(a, "v1_x") in df and group_shap_column(a, "v2") in df
        total = df[f"base_{a}"] + sum(df[group_shap_column(a, g)] for g in ("ego", "v1", "v2"))
        np.testing.assert_allclose(total, df[f"q_{a}"], atol=1e-5)
    inter = pq.read_table(sampled / "interactions.parquet")
    assert "v1__v2" in inter.column_names
    assert (sampled / "figures" / "fig4_groups.png").is_file()

    served = Analysis(sampled)
    with TestClient(
        create_app(Settings(analysis=sampled, compute="inline"), served),
        base_url="http://127.0.0.1",
    ) as c:
        drive = served.catalogue.steps.column("drive")[0].as_py()
        rec = c.post("/explain", json={"drive": drive, "step": 1}).json()
        assert set(rec["group_shap"]["IDLE"]) == {"ego", "v1", "v2"}
        assert set(rec["shap_se"]["IDLE"]) == set(NAMES)
        what_if = c.post("/explain", json={"state": rec["state"]}).json()
        for key in ("shap", "shap_se", "group_shap", "base_values", "q_values"):
            assert what_if[key] == rec[key], key  # the analyzer's own bits, live
        for a in ACTIONS:
            total = rec["base_values"][a] + sum(rec["group_shap"][a].values())
            assert total == pytest.approx(rec["q_values"][a], abs=1e-9)


def test_sampled_analysis_checks_its_own_error_bars(sampled: Path, tmp_path: Path) -> None:
    """The manifest carries the calibration the analysis measured (12 features: against
    their exact values); a sampled analysis from the earlier estimator is not served."""
    import shutil

    from service.analysis import Analysis, AnalysisError

    smp = json.loads((sampled / "manifest.json").read_text())["shap"]["sampling"]
    # 16 equal background rows: 80 walks / 16 rows = 5 rounds, rounded up to pairs
    assert smp["estimator"] == "row-permutation/1" and smp["min_rounds"] == 6
    assert smp["estimator_flag"] == "row-permutation" and smp["rounds_mean"] >= 6
    steps = pq.read_table(sampled / "steps.parquet", columns=["shap_rounds", "shap_se_reached"])
    rounds = steps.column("shap_rounds").to_numpy()
    assert rounds.mean() == pytest.approx(smp["rounds_mean"]) and rounds.min() >= 6
    reached = steps.column("shap_se_reached").to_numpy(zero_copy_only=False)
    assert smp["states_not_reached"] == int((~reached).sum())
    assert smp["evaluations"] > 0 and smp["seconds"] > 0
    cal = smp["calibration"]
    assert cal["checked"] and cal["players"] == "features" and cal["cells"] > 0
    assert cal["within_se"]["1"] <= cal["within_se"]["2"] <= cal["within_se"]["3"]
    old = tmp_path / "old"
    shutil.copytree(sampled, old)
    m = json.loads((old / "manifest.json").read_text())
    del m["shap"]["sampling"]["estimator"]
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(
        AnalysisError, match=r"earlier shapdrive.*remake it with `shapdrive analyze"
    ):
        Analysis(old)
    baseline = tmp_path / "baseline"
    shutil.copytree(sampled, baseline)
    m["shap"]["sampling"]["estimator"] = "rounds-t/1"  # made with --shap-estimator permutation
    (baseline / "manifest.json").write_text(json.dumps(m))
    sampler = Analysis(baseline).explanations.explainer(None)[1].sampler
    assert type(sampler).__name__ == "PermutationSampler" and sampler.min_rounds == 6
