from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]


def _small_viper():
    from analyzer.viper import ViperConfig

    return ViperConfig(iterations=2, rollouts=2, eval_episodes=2)


SMALL_VIPER = _small_viper()
"""A VIPER of seconds for test analyses (the defaults take about 20 s)."""
DATA = ROOT / "data"


@pytest.fixture(scope="session")
def paper_model() -> Path:
    path = DATA / "models" / "dqn_paper.zip"
    assert path.is_file(), f"the shipped model {path} is missing; run `make models`"
    return path


@pytest.fixture(scope="session")
def safe_gap_model() -> Path:
    path = DATA / "models" / "dqn_safe_gap.zip"
    assert path.is_file(), f"the shipped model {path} is missing; run `make models`"
    return path


@pytest.fixture(scope="session")
def analysis_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One small analysis of the shipped sample, shared by the service tests."""
    from analyzer.pipeline import AnalyzeConfig, analyze

    out = tmp_path_factory.mktemp("shared") / "analysis"
    return analyze(
        AnalyzeConfig(
            inputs=(DATA / "drives" / "sample.mcap",),
            out=out,
            background="40",
            closed_loop_episodes=2,
            viper=SMALL_VIPER,
        )
    )


@pytest.fixture(scope="session")
def vehicles_analysis_dir(tmp_path_factory: pytest.TempPathFactory, paper_model: Path) -> Path:
    """A small analysis of car-following drives recorded now (schema version 4): each step
    names the car in each observation row, so the analysis has per-vehicle values."""
    from analyzer.pipeline import AnalyzeConfig, analyze
    from recorder.record import RecordConfig, record

    base = tmp_path_factory.mktemp("vehicles")
    (r,) = record(RecordConfig(model=paper_model, out=base / "rec", drives=4, seed=1))
    return analyze(
        AnalyzeConfig(
            inputs=(r.path,),
            out=base / "analysis",
            background="40",
            closed_loop_episodes=0,
            timelines="none",
        )
    )
