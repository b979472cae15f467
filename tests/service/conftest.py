"""Fixtures of the service's tests beyond the suite's (``tests/conftest.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

SAMPLED_MAX_ROUNDS = 32
"""The sampled analysis' round limit: a target it cannot reach stops here."""


@pytest.fixture(scope="session")
def sampled_dir(tmp_path_factory: pytest.TempPathFactory, tiny_recording: Path) -> Path:
    """The tiny recording analysed with sampled values (the paper's 5 features are exact
    by default): SHAP and the forest only, in a few seconds."""
    from analyzer.pipeline import AnalyzeConfig, analyze  # lazy: numba's kernels load
    from analyzer.viper import ViperConfig  # lazy: as above

    made = analyze(
        AnalyzeConfig(
            inputs=(tiny_recording,),
            out=tmp_path_factory.mktemp("sampled") / "analysis",
            background="10",
            shap="sampled",
            shap_max_rounds=SAMPLED_MAX_ROUNDS,
            closed_loop_episodes=0,
            viper=ViperConfig(enabled=False),
            outcomes="none",
            timelines="none",
            workers=1,
        )
    )
    return Path(made)
