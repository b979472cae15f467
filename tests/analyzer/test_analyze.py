"""The analysis folder end to end: files, readers, invariants, determinism, refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from analyzer.columns import base_column, interaction_column, shap_column
from analyzer.pipeline import AnalyzeConfig, analyze
from tests.conftest import SMALL_VIPER

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
FEATURES = ("d", "ego_vx", "ego_vy", "front_vx", "front_vy")
ACTIONS = ("Slower", "Idle", "Faster")


def config(out: Path, **kw) -> AnalyzeConfig:
    base = {"inputs": (SAMPLE,), "out": out, "closed_loop_episodes": 4, "background": "50"}
    base["viper"] = SMALL_VIPER
    return AnalyzeConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def analysis(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return analyze(config(tmp_path_factory.mktemp("an") / "analysis"))


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_files(analysis: Path) -> None:
    names = {p.name for p in analysis.iterdir()}
    assert {
        "manifest.json",
        "steps.parquet",
        "background.parquet",
        "importance.parquet",
        "interactions.parquet",
        "fidelity.json",
        "surrogate.skops",
        "surrogate_trees.npz",
        "model.zip",
        "figures",
    } <= names
    figs = {p.name for p in (analysis / "figures").iterdir()}
    assert {
        "fig3_training.png",
        "fig4_importance.png",
        "fig5_dependence.png",
        "fig6_tree.png",
    } <= figs
    assert not list(analysis.parent.glob(".*tmp")), "the temporary folder must be gone"


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_manifest(analysis: Path) -> None:
    m = json.loads((analysis / "manifest.json").read_text())
    assert m["features"] == list(FEATURES) and m["actions"] == list(ACTIONS)
    assert m["inputs"][0]["steps"] == m["steps"] >= 1000
    assert len(m["inputs"][0]["sha256"]) == 64 and len(m["model_sha256"]) == 64
    assert m["baseline"]["rows"] == 50 and m["baseline"]["kind"] == "sample"
    assert m["shap"]["max_efficiency_residual"] < 1e-9
    assert m["env_config"]["reward"] == "paper"
    for key in ("selection", "forest", "fidelity", "timings", "package_versions"):
        assert m[key]
    assert m["forest"]["params"]["n_estimators"] == 100


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_selection_drops_the_lateral_velocities(analysis: Path) -> None:
    m = json.loads((analysis / "manifest.json").read_text())
    assert m["selection"]["selected"] == ["d", "ego_vx", "front_vx"]
    assert m["selection"]["dropped"] == ["ego_vy", "front_vy"]
    imp = pq.read_table(analysis / "importance.parquet").to_pandas()
    dropped = imp[imp.feature.isin(["ego_vy", "front_vy"])]
    assert (dropped.mean_abs_shap == 0).all() and not dropped.selected.any()


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_steps_parquet_columns_and_efficiency(analysis: Path) -> None:
    df = pq.read_table(analysis / "steps.parquet").to_pandas()
    for col in (
        "drive",
        "step",
        "t",
        *FEATURES,
        "action",
        "reward",
        "collision",
        "surrogate_action",
        *(f"q_{a}" for a in ACTIONS),
        *(base_column(a) for a in ACTIONS),
        *(shap_column(a, f) for a in ACTIONS for f in FEATURES),
    ):
        assert col in df.columns, col
    assert set(df.action) <= set(ACTIONS) and set(df.surrogate_action) <= set(ACTIONS)
    for a in ACTIONS:
        total = df[base_column(a)] + sum(df[shap_column(a, f)] for f in FEATURES)
        np.testing.assert_allclose(total, df[f"q_{a}"], atol=1e-5)
        assert (df[shap_column(a, "ego_vy")] == 0).all()
    # the recorded action is the argmax of the recorded Q
    q = df[[f"q_{a}" for a in ACTIONS]].to_numpy()
    assert (np.asarray(ACTIONS)[q.argmax(1)] == df.action.to_numpy()).all()


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_interactions_rows_sum_to_phi(analysis: Path) -> None:
    steps = pq.read_table(analysis / "steps.parquet").to_pandas()
    inter = pq.read_table(analysis / "interactions.parquet").to_pandas()
    assert len(inter) == 3 * len(steps)
    for a in ACTIONS:
        sub = inter[inter.explained_action == a].reset_index(drop=True)
        for fi in FEATURES:
            row = sum(sub[interaction_column(fi, fj)] for fj in FEATURES)
            np.testing.assert_allclose(row, steps[shap_column(a, fi)], atol=1e-9)


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_parquet_reads_in_duckdb(analysis: Path) -> None:
    import duckdb

    con = duckdb.connect()
    n, acc = con.execute(
        f"select count(*), avg((action = surrogate_action)::int) from "
        f"'{analysis / 'steps.parquet'}'"
    ).fetchone()
    assert n >= 1000 and 0.5 < acc <= 1.0
    rows = con.execute(f"select sum(weight) from '{analysis / 'background.parquet'}'").fetchone()
    assert rows[0] == pytest.approx(1.0)


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_fidelity(analysis: Path) -> None:
    fid = json.loads((analysis / "fidelity.json").read_text())
    ol, cl = fid["open_loop"], fid["closed_loop"]
    assert 0.8 < ol["accuracy"] <= 1.0 and 0.8 < ol["accuracy_all_features"] <= 1.0
    assert np.sum(ol["selected"]["confusion"]) == ol["selected"]["n"] > 0
    assert set(ol["selected"]["precision"]) == set(ACTIONS)
    for who in ("surrogate", "dqn"):
        assert 0.0 <= cl[who]["collision_rate"] <= 1.0
        assert isinstance(cl[who]["mean_return"], float)
    assert 0.0 < cl["agreement"] <= 1.0 and cl["dqn"]["agreement"] == 1.0


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_split_is_by_drive(analysis: Path) -> None:
    df = pq.read_table(analysis / "steps.parquet").to_pandas()
    per_drive = df.groupby("drive").split.nunique()
    assert (per_drive == 1).all() and set(df.split) == {"train", "test"}


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_surrogate_files_agree(analysis: Path) -> None:
    from analyzer.forest import FlatForest, load_skops

    df = pq.read_table(analysis / "steps.parquet").to_pandas()
    x = df[["d", "ego_vx", "front_vx"]].to_numpy()
    rf = load_skops(analysis / "surrogate.skops")
    flat = FlatForest.load_npz(analysis / "surrogate_trees.npz")
    np.testing.assert_allclose(flat.proba(x), rf.predict_proba(x), atol=1e-12)
    pred = np.asarray(ACTIONS)[rf.classes_[rf.predict_proba(x).argmax(1)]]
    assert (pred == df.surrogate_action.to_numpy()).all()


@pytest.mark.slow  # analyses the 40-drive sample
def test_same_seed_same_steps_parquet(analysis: Path, tmp_path: Path) -> None:
    again = analyze(config(tmp_path / "again", closed_loop_episodes=0))
    assert (again / "steps.parquet").read_bytes() == (analysis / "steps.parquet").read_bytes()
    assert (again / "background.parquet").read_bytes() == (
        analysis / "background.parquet"
    ).read_bytes()


@pytest.mark.slow  # analyses the 40-drive sample
def test_other_baselines(tmp_path: Path) -> None:
    km = analyze(config(tmp_path / "km", background="kmeans:8", closed_loop_episodes=0))
    bg = pq.read_table(km / "background.parquet").to_pandas()
    assert len(bg) == 8 and bg.weight.sum() == pytest.approx(1.0) and (bg.ego_vy == 0).all()
    ref = "reference:d=20,ego_vx=20,ego_vy=0,front_vx=20,front_vy=0"
    rf = analyze(config(tmp_path / "ref", background=ref, closed_loop_episodes=0))
    df = pq.read_table(rf / "steps.parquet").to_pandas()
    from recorder.qnet import load_qnet

    q_ref = load_qnet(rf / "model.zip").qnet.outputs(
        np.array([[20, 20, 0, 20, 0]], dtype=np.float32)
    )[0]
    for k, a in enumerate(ACTIONS):  # one-row baseline: base value = Q(reference)
        assert df[base_column(a)].iloc[0] == pytest.approx(float(q_ref[k]), abs=1e-6)


@pytest.mark.slow  # analyses the 40-drive sample
def test_analysis_of_a_recovered_part(tmp_path: Path) -> None:
    part = tmp_path / "cut.mcap.part"
    data = SAMPLE.read_bytes()
    part.write_bytes(data[: int(len(data) * 0.6)])
    out = analyze(config(tmp_path / "an", inputs=(part,), closed_loop_episodes=0))
    m = json.loads((out / "manifest.json").read_text())
    assert m["inputs"][0]["recovered"] and "recovered" in m["warnings"][0]
    assert 0 < m["steps"] < 1564


@pytest.mark.parametrize("bad", ["foreign", "corrupt"])
def test_bad_input_leaves_no_output(tmp_path: Path, bad: str) -> None:
    from mcap.writer import Writer

    p = tmp_path / f"{bad}.mcap"
    if bad == "foreign":
        with open(p, "wb") as f:
            w = Writer(f)
            w.start()
            w.finish()
    else:
        p.write_bytes(b"this is not an mcap file")
    out = tmp_path / "out" / "analysis"
    with pytest.raises(ValueError):
        analyze(config(out, inputs=(p,)))
    assert not out.exists()
    assert not any((tmp_path / "out").iterdir())  # no temporary folder left either


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_existing_output_needs_overwrite(analysis: Path) -> None:
    with pytest.raises(FileExistsError, match="--overwrite"):
        analyze(config(analysis))
