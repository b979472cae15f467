"""Fixtures shared by the suite, and its two tiers.

``make test-fast`` (``pytest -m "not slow"``) runs the tests that build the tiny inputs they
need: those here that start with ``tiny_`` (:mod:`tests.synthetic`) or their own in the
test. ``make test`` runs every test, the ``slow`` ones too: those that train a model, start
Ray, a browser or a served process, build the manual, analyse the 40-drive sample or take
more than a few seconds alone (each marked where it is defined, with the reason), and
those that read the session analyses of the sample below (:data:`SESSION_ANALYSES`: a
test asking for one is marked ``slow`` here, so that the rule cannot drift from the
fixtures)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from analyzer.viper import ViperConfig
from tests import synthetic

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]


SMALL_VIPER = ViperConfig(iterations=2, rollouts=2, eval_episodes=2)
"""A VIPER for test analyses: two iterations of two rollouts (the defaults: five of eight)."""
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
    made = analyze(
        AnalyzeConfig(
            inputs=(DATA / "drives" / "sample.mcap",),
            out=out,
            background="40",
            closed_loop_episodes=2,
            viper=SMALL_VIPER,
        )
    )
    return Path(made)


@pytest.fixture(scope="session")
def vehicles_analysis_dir(tmp_path_factory: pytest.TempPathFactory, paper_model: Path) -> Path:
    """A small analysis of car-following drives recorded now (schema version 4): each step
    names the car in each observation row, so the analysis has per-vehicle values."""
    from analyzer.pipeline import AnalyzeConfig, analyze
    from recorder.record import RecordConfig, record

    base = tmp_path_factory.mktemp("vehicles")
    (r,) = record(RecordConfig(model=paper_model, out=base / "rec", drives=4, seed=1))
    made = analyze(
        AnalyzeConfig(
            inputs=(Path(r.path),),
            out=base / "analysis",
            background="40",
            closed_loop_episodes=0,
            timelines="none",
        )
    )
    return Path(made)


@pytest.fixture(scope="session")
def v1_analysis_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An analysis of the sample as first shipped (``tests/data/drives/sample_v1.mcap``,
    schema version 1, no vehicle ids): what an old recording opens as. SHAP, the forest and
    one timeline; no closed loop, VIPER or outcomes."""
    from analyzer.pipeline import AnalyzeConfig, analyze

    made = analyze(
        AnalyzeConfig(
            inputs=(ROOT / "tests" / "data" / "drives" / "sample_v1.mcap",),
            out=tmp_path_factory.mktemp("v1") / "analysis",
            background="40",
            closed_loop_episodes=0,
            viper=ViperConfig(enabled=False),
            outcomes="none",
            timelines="1",
        )
    )
    return Path(made)


SESSION_ANALYSES = frozenset({"analysis_dir", "vehicles_analysis_dir", "v1_analysis_dir"})
"""The fixtures above that analyse the 40-drive sample or record drives for minutes."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark ``slow`` every test that uses a session analysis, however indirectly."""
    for item in items:
        if SESSION_ANALYSES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def tiny_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three drives of at most ten steps by the shipped model, one of them a crash, recorded
    once a run: a schema-version-4 MCAP file, with vehicle ids (:mod:`tests.synthetic`)."""
    return synthetic.shared(tmp_path_factory, "recording", synthetic.tiny_recording)


@pytest.fixture(scope="session")
def tiny_analysis_dir(tmp_path_factory: pytest.TempPathFactory, tiny_recording: Path) -> Path:
    """A small analysis of :func:`tiny_recording`, made once a run: every stage, one
    closed-loop episode and VIPER iteration, one timeline. Read it only; copy it
    (``shutil.copytree``) to change it."""
    return synthetic.shared(
        tmp_path_factory,
        "analysis",
        lambda folder: synthetic.tiny_analysis(tiny_recording, folder / "analysis"),
    )
