"""Analyses past one table's worth of steps: Parquet dataset folders that pandas, Polars
and DuckDB read as one table; SHAP whose memory does not grow with the steps; figures on
a seeded sample; the forest's bootstrap cap."""

from __future__ import annotations

import dataclasses
import json
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from analyzer import artefacts as art
from analyzer import table_io
from analyzer.pipeline import AnalyzeConfig, analyze, ingest, shap_sink
from analyzer.pipeline import shap as shap_stage
from analyzer.pipeline.stage import Run

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"


def config(out: Path, **kw) -> AnalyzeConfig:
    base = {
        "inputs": (SAMPLE,),
        "out": out,
        "closed_loop_episodes": 0,
        "background": "30",
        "timelines": "none",
    }
    return AnalyzeConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def whole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return analyze(config(tmp_path_factory.mktemp("whole") / "a"))


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same analysis with small row groups and parts, and small SHAP batches."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(table_io, "ROW_GROUP_ROWS", 128)
        mp.setattr(table_io, "PART_ROWS", 512)
        mp.setattr(shap_stage, "BATCH_STEPS", 100)
        return analyze(config(tmp_path_factory.mktemp("split") / "a"))


@pytest.mark.slow  # analyses the 40-drive sample, whole and split
def test_many_steps_are_a_dataset_folder(whole: Path, split: Path) -> None:
    m = json.loads((split / "manifest.json").read_text())
    assert m["tables"]["steps"] == "steps/" and m["tables"]["interactions"] == "interactions/"
    assert not (split / "steps.parquet").exists()
    parts = sorted(p.name for p in (split / "steps").iterdir())
    assert parts == [art.part_name(i) for i in range(len(parts))] and len(parts) == 4  # 1564 rows
    assert all(pq.ParquetFile(split / "steps" / p).metadata.num_rows <= 512 for p in parts)
    assert pq.ParquetFile(split / "steps" / parts[0]).metadata.row_group(0).num_rows == 128
    # the manifest tells the sizes the tables were written with
    assert (m["tables"]["row_group_rows"], m["tables"]["part_rows"]) == (128, 512)
    assert json.loads((whole / "manifest.json").read_text())["tables"]["steps"] == "steps.parquet"
    # the split analysis holds the same values as the whole one
    a = pq.read_table(whole / "steps.parquet")
    b = pq.read_table(split / "steps")
    assert a.equals(b)


@pytest.mark.slow  # analyses the 40-drive sample, whole and split
def test_pandas_polars_duckdb_read_the_folder_as_one_table(whole: Path, split: Path) -> None:
    import duckdb
    import pandas as pd
    import polars as pl

    expected = pd.read_parquet(whole / "steps.parquet")
    via_pandas = pd.read_parquet(split / "steps")
    via_polars = pl.read_parquet(split / "steps" / "*.parquet").to_pandas()
    via_duckdb = duckdb.sql(f"SELECT * FROM read_parquet('{split / 'steps'}/*.parquet')").df()
    for got in (via_pandas, via_polars, via_duckdb):
        got = got.sort_values(["drive", "step"]).reset_index(drop=True)
        assert list(got.columns) == list(expected.columns)
        np.testing.assert_array_equal(
            got["shap_Faster_d"].to_numpy(), expected["shap_Faster_d"].to_numpy()
        )
        assert (got["drive"].to_numpy() == expected["drive"].to_numpy()).all()


@pytest.mark.slow  # analyses the 40-drive sample, split
def test_the_service_reads_a_split_analysis(split: Path) -> None:
    from service.analysis import Analysis

    folder = art.AnalysisFolder(split)
    folder.verify()  # every part is hashed
    m = json.loads((split / "manifest.json").read_text())
    assert any(k.startswith("steps/part-") for k in m["artefacts"])
    drive = folder.drives()[3]
    steps, _ = folder.read_drive(drive)
    assert steps.num_rows > 0 and set(steps.column("drive").to_pylist()) == {drive}
    served = Analysis(split)  # verifies the hashes, loads the steps through the folder
    assert served.artefacts.features == folder.manifest.features


def test_shap_memory_does_not_grow_with_the_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    """Peak numpy memory of the SHAP stage at 4x the steps, in batches of 100 with a figure
    sample of 100: what it holds is per batch, not per step (the (n, A, M, M)
    interactions alone would be 4x)."""
    import tempfile

    monkeypatch.setattr(shap_stage, "BATCH_STEPS", 100)
    monkeypatch.setattr(shap_sink, "FIGURE_STEPS", 100)
    cfg = config(Path("unused"))
    with tempfile.TemporaryDirectory() as d:
        data = ingest.run(Run(cfg, Path(d)))

    def peak(n: int) -> int:
        ds = dataclasses.replace(data.ds, steps=data.ds.steps.slice(0, n))
        sub = dataclasses.replace(data, ds=ds, x=data.x[:n], q=data.q[:n], q_drift=0.0)
        with tempfile.TemporaryDirectory() as d:
            shap_stage.run(Run(cfg, Path(d)), sub)  # warm: kernels compiled, plans cached
            tracemalloc.start()
            tracemalloc.reset_peak()
            shap_stage.run(Run(cfg, Path(tempfile.mkdtemp(dir=d))), sub)
            size = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        return size

    small, big = peak(390), peak(1560)
    inter_bytes = (1560 - 390) * 3 * 25 * 8  # what holding the interactions would add
    assert big - small < 0.25 * inter_bytes, (small, big)


def test_figures_draw_a_seeded_sample() -> None:
    steps, sample = shap_sink.FIGURE_STEPS, shap_sink.figure_sample
    a, b = sample(10 * steps, 0), sample(10 * steps, 0)
    assert len(a) == steps and (a == b).all() and (np.diff(a) > 0).all()
    assert not (sample(10 * steps, 1) == a).all()
    assert (sample(50, 0) == np.arange(50)).all()


def test_the_forest_bootstrap_is_capped_only_beyond_its_size() -> None:
    from analyzer.distill import ForestConfig

    f = ForestConfig(max_samples=1000)
    assert f.sklearn_params(0, 999)["max_samples"] is None  # sklearn's default: all rows
    assert f.sklearn_params(0, 1000)["max_samples"] is None
    assert f.sklearn_params(0, 5000)["max_samples"] == 1000
    assert ForestConfig(max_samples=None).sklearn_params(0, 10**7)["max_samples"] is None
