"""The CLI's progress bars: one per stage, with the stage's unit, closed at its total or
when the run ends."""

from __future__ import annotations

import pytest

from infra.progress import StageBars, bar


def test_one_bar_a_stage_closed_at_its_total() -> None:
    with StageBars({"shap": "state"}, default_unit="episode") as progress:
        progress("shap", 3, 10)
        progress("shap", 10, 10)
        progress("closed_loop", 1, 4)
        shap, loop = progress.bars["shap"], progress.bars["closed_loop"]
        assert (shap.n, shap.total, shap.unit) == (10, 10, "state")
        assert (loop.n, loop.unit) == (1, "episode")
        assert shap.disable and not loop.disable, "a finished stage's bar closes"
    assert loop.disable, "the run's end closes the rest"


def test_bars_close_when_the_run_fails() -> None:
    with pytest.raises(RuntimeError), StageBars({}, default_unit="step") as progress:
        progress("ingest", 1, 5)
        raise RuntimeError
    assert progress.bars["ingest"].disable


def test_a_bar_counts_its_unit() -> None:
    with bar(5, "record", "drive") as b:
        b.update(2)
        assert (b.n, b.total, b.unit, b.desc) == (2, 5, "drive", "record")
