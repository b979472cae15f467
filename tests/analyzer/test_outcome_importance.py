"""The outcome-importance stage on the shipped sample: opt-in, held-out seeds, v(all) is
the DQN's own closed loop on them, the values add up, the split over workers changes no
byte, and Fig. 8 is drawn."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from analyzer import artefacts as art
from analyzer.pipeline import AnalyzeConfig, analyze, ingest, manifest, outcome_importance, shap
from analyzer.pipeline.stage import Run
from infra.seeding import episode_seeds
from tests.conftest import DATA

SAMPLE = DATA / "drives" / "sample.mcap"
K = 2


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("importance") / "analysis"
    cfg = AnalyzeConfig(
        inputs=(SAMPLE,),
        out=out,
        background="20",
        closed_loop_episodes=0,
        outcome_importance=K,
        timelines="none",
    )
    return Path(analyze(cfg))


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_the_analysis_has_the_values_their_coalitions_and_fig8(folder: Path) -> None:
    m = json.loads((folder / art.MANIFEST).read_text())
    o = m["outcome_importance"]
    assert o["episodes"] == K and o["kind"] == "features" and o["players"] == m["features"]
    assert o["method"] == "exact: all 32 coalitions" and o["coalitions"] == 32
    # ego_vy and front_vy are 0 on the background and on the road: 8 coalitions driven
    assert o["constant_players"] == ["ego_vy", "front_vy"] and o["coalitions_driven"] == 8
    for name in (
        art.OUTCOME_IMPORTANCE,
        art.OUTCOME_COALITIONS,
        "figures/fig8_outcome_importance.png",
    ):
        assert name in m["artefacts"]
    values = pq.read_table(folder / art.OUTCOME_IMPORTANCE).to_pandas()
    coal = pq.read_table(folder / art.OUTCOME_COALITIONS).to_pandas().set_index("coalition")
    assert sorted(coal.index) == list(range(32))
    for kind, column in (("return", "mean_return"), ("collision", "collision_rate")):
        v = values[values.kind == kind].set_index("player")
        assert list(v.index) == m["features"]
        # efficiency, against the coalitions' own table
        total = coal.loc[31, column] - coal.loc[0, column]
        assert v.value.sum() == pytest.approx(total, abs=1e-12)
        assert (v.se == 0).all() and v.loc[["ego_vy", "front_vy"]].value.eq(0).all()
        assert o["values"][kind] == pytest.approx(v.value.to_dict())
    assert o["max_efficiency_residual"] < 1e-12
    # v(C) is the mean of the coalition's episodes
    for _, row in coal.iterrows():
        assert row.mean_return == pytest.approx(np.mean(row.returns))
        assert row.collision_rate == np.mean(row.crashed)
    assert coal.loc[31].agreement == 1.0  # seeing everything is the DQN
    assert "outcome_importance_s" in m["timings"]


@pytest.mark.slow  # reads an analysis of the 40-drive sample
def test_the_episodes_are_held_out_and_v_all_is_the_dqns_closed_loop(folder: Path) -> None:
    from recorder.evaluate import run_episodes

    m = json.loads((folder / art.MANIFEST).read_text())
    seeds = m["outcome_importance"]["seeds"]
    assert seeds == episode_seeds(m["seed"], K, stream=outcome_importance.STREAM)
    assert set(seeds).isdisjoint(episode_seeds(m["seed"], 1000))  # the closed loop's, drives'
    dqn = run_episodes(str(folder / art.MODEL), seeds, m["env_config"], env_id=m["env_id"])
    coal = pq.read_table(folder / art.OUTCOME_COALITIONS).to_pandas().set_index("coalition")
    assert coal.loc[31].returns.tolist() == [e.returns["own"] for e in dqn]
    assert coal.loc[31].crashed.tolist() == [e.crashed for e in dqn]


@pytest.mark.slow  # analyses the 40-drive sample again
def test_the_split_over_workers_changes_no_byte(folder: Path, tmp_path: Path) -> None:
    """The analysis ran on 2 worker processes; the stage again on 1 writes the same
    bytes."""
    cfg = AnalyzeConfig(
        inputs=(SAMPLE,),
        out=tmp_path,
        background="20",
        closed_loop_episodes=0,
        outcome_importance=K,
        timelines="none",
        workers=1,
    )
    run = Run(cfg, tmp_path)
    data = ingest.run(run)
    result = outcome_importance.run(run, data, shap.run(run, data))
    assert result is not None and result.section["outcome_importance"]["coalitions_driven"] == 8
    for name in (art.OUTCOME_IMPORTANCE, art.OUTCOME_COALITIONS):
        assert (tmp_path / name).read_bytes() == (folder / name).read_bytes(), name


def test_it_is_opt_in(tmp_path: Path) -> None:
    cfg = AnalyzeConfig(inputs=(SAMPLE,), out=tmp_path, background="20", timelines="none")
    run = Run(cfg, tmp_path)
    assert cfg.outcome_importance == 0
    assert outcome_importance.run(run, None, None) is None  # type: ignore[arg-type]
    assert not list(tmp_path.iterdir()) and "outcome_importance_s" in run.timings
    with pytest.raises(ValueError, match="--outcome-importance must be >= 0"):
        dataclasses.replace(cfg, outcome_importance=-1)
    data = ingest.run(run)
    asked = dataclasses.replace(cfg, outcome_importance=3)
    assert manifest.analysis_id(asked, data) != manifest.analysis_id(cfg, data)
    assert "outcome_importance" not in cfg.id_settings()


def test_the_held_out_seeds_are_a_stream_of_their_own() -> None:
    held = episode_seeds(0, 5, stream=outcome_importance.STREAM)
    assert held[:2] == [2267433153, 1388106452]  # pinned: the analyses' episodes
    assert episode_seeds(0, 3, stream=23) == held[:3] and episode_seeds(0, 5, stream=0) != held
    assert episode_seeds(0, 5, stream=24) != held and episode_seeds(1, 5, stream=23) != held
    near = {s for seed in range(50) for s in episode_seeds(seed, 100)}
    assert near.isdisjoint(held)  # no closed loop of a nearby analysis seed drives them
    with pytest.raises(ValueError, match="stream must be >= 0"):
        episode_seeds(0, 2, stream=-1)
