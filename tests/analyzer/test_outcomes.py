"""The outcomes stage on the shipped sample: its tables agree with the recording, with each
other and with the definitions, and bad input is refused or reported, never guessed."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from analyzer import artefacts as art
from analyzer import columns
from analyzer.pipeline import AnalyzeConfig, ingest, outcomes, shap
from analyzer.pipeline.stage import Run
from tests.conftest import DATA

SAMPLE = DATA / "drives" / "sample.mcap"


def test_the_analysis_explains_the_samples_crash(analysis_dir: Path) -> None:
    m = json.loads((analysis_dir / art.MANIFEST).read_text())
    o = m["outcomes"]
    assert (o["policy"], o["drives"], o["replayed"], o["exact"]) == ("crashes", 40, 1, 1)
    assert o["crashes_explained"] == o["crashes_avoidable"] == 1
    assert o["statuses"] == {"exact": 1, "not replayed: no branched steps": 39}
    for table in (art.OUTCOMES, art.OUTCOME_SHAP, art.CRASHES):
        assert table in m["artefacts"]
    (crash,) = pq.read_table(analysis_dir / art.CRASHES).to_pylist()
    assert crash["critical_step"] == 0 and crash["chosen_action"] == "Faster"
    assert crash["avoiding_actions"] == ["Slower", "Idle"] and crash["replay_status"] == "exact"

    steps = pq.read_table(analysis_dir / art.STEPS).to_pandas()
    mine = steps[steps.drive == crash["drive"]]
    out = pq.read_table(analysis_dir / art.OUTCOMES).to_pandas()
    assert len(out) == len(mine) * 3 and o["branched_steps"] == len(mine)
    recorded = out[out.recorded]
    assert list(recorded.action) == list(mine.action)  # the recorded action's branch...
    for _, row in recorded.iterrows():  # ...is the recording
        want = mine[mine.step >= row.step].reward.sum()
        assert row.return_to_go == pytest.approx(want, abs=1e-9)
        assert row.crashed and row.crash_step == crash["crash_step"]
    first = out[out.step == 0].set_index("action")
    assert not first.loc["Slower"].crashed and not first.loc["Idle"].crashed
    assert first.loc["Slower"].length == 40  # to the env's horizon (duration 40)


def test_local_outcome_values_add_up(analysis_dir: Path) -> None:
    """Efficiency: the values sum to u(all) - u(empty), the outcome of the DQN's own action
    minus that of the action best on the background alone; dummies get exactly 0."""
    shapv = pq.read_table(analysis_dir / art.OUTCOME_SHAP).to_pandas()
    out = pq.read_table(analysis_dir / art.OUTCOMES).to_pandas()
    m = json.loads((analysis_dir / art.MANIFEST).read_text())
    features = m["features"]
    for _, row in shapv.iterrows():
        branch = out[(out.drive == row.drive) & (out.step == row.step)].set_index("action")
        total = sum(row[columns.outcome_shap_column(f)] for f in features)
        want = branch.loc[row.action_seeing_all].return_to_go
        want -= branch.loc[row.action_seeing_none].return_to_go
        assert total == pytest.approx(want, abs=1e-9)
        crash = sum(row[columns.crash_shap_column(f)] for f in features)
        assert crash == pytest.approx(
            float(branch.loc[row.action_seeing_all].crashed)
            - float(branch.loc[row.action_seeing_none].crashed),
            abs=1e-9,
        )
        for dummy in ("ego_vy", "front_vy"):  # 0 in every state on one lane
            assert row[columns.outcome_shap_column(dummy)] == 0.0
    assert m["outcomes"]["outcome_shap"]["max_efficiency_residual"] < 1e-9


@pytest.fixture(scope="module")
def explained(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("outcomes")
    cfg = AnalyzeConfig(inputs=(SAMPLE,), out=folder, background="20", timelines="none")
    run = Run(cfg, folder)
    data = ingest.run(run)
    return cfg, data, shap.run(run, data)


def stage(explained, tmp_path: Path, **settings) -> tuple[Run, outcomes.Outcomes | None]:
    cfg, data, values = explained
    run = Run(dataclasses.replace(cfg, out=tmp_path, **settings), tmp_path)
    return run, outcomes.run(run, data, values)


@pytest.mark.slow  # the outcome stage over the 40-drive sample, twice
def test_none_writes_nothing_and_n_adds_seeded_steps(explained, tmp_path: Path) -> None:
    run, result = stage(explained, tmp_path, outcomes="none")
    assert result is None and not list(tmp_path.iterdir()) and "outcomes_s" in run.timings
    a = tmp_path / "a"
    a.mkdir()
    run, result = stage(explained, a, outcomes=5)
    out = pq.read_table(a / art.OUTCOMES).to_pandas()
    assert result is not None and result.section["outcomes"]["branched_steps"] == 4 + 5
    assert out.drive.nunique() >= 2 and len(out) == 9 * 3
    b = tmp_path / "b"
    b.mkdir()
    stage(explained, b, outcomes=5)
    assert pq.read_table(b / art.OUTCOMES).equals(pq.read_table(a / art.OUTCOMES))  # seeded


def test_a_drive_that_does_not_replay_is_reported_not_explained(explained, tmp_path: Path) -> None:
    """A recording whose crashed drive lost its seed: it is not replayable, gets no
    outcomes, is listed with its status, and the run warns."""
    cfg, data, values = explained
    events = data.ds.events
    seeds = events.column("seed").to_pylist()
    drives = events.column("drive").to_pylist()
    crashed = "4e58ccbf-0-0032"
    cut = [None if d == crashed else s for d, s in zip(drives, seeds, strict=True)]
    events = events.set_column(events.schema.get_field_index("seed"), "seed", pa.array(cut))
    ds = dataclasses.replace(data.ds, events=events)
    run = Run(dataclasses.replace(cfg, out=tmp_path), tmp_path)
    result = outcomes.run(run, dataclasses.replace(data, ds=ds), values)
    assert result is not None and result.replayed[crashed].startswith("not replayable")
    (row,) = pq.read_table(tmp_path / art.CRASHES).to_pylist()
    assert row["critical_step"] is None and row["replay_status"].startswith("not replayable")
    assert pq.read_table(tmp_path / art.OUTCOMES).num_rows == 0
    assert any(crashed in w and "no outcomes" in w for w in run.warnings)


def test_a_bad_outcomes_value_names_the_choices(capsys: pytest.CaptureFixture) -> None:
    from service.entry import main

    with pytest.raises(SystemExit) as e:
        main(["analyze", str(SAMPLE), "--out", "/tmp/never", "--outcomes", "some"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--outcomes" in err and "crashes" in err and "none" in err


def test_the_branch_plan_is_the_policy() -> None:
    from analyzer.replay import DriveRecord

    def rec(n: int, crash: bool) -> DriveRecord:
        z = np.zeros(n)
        return DriveRecord("x", 0, z, np.zeros((n, 1)), z, z, z, np.r_[z[:-1], crash])

    records = {"a": rec(3, True), "b": rec(4, False), "c": rec(2, False)}
    assert outcomes.branch_plan(records, "crashes", 0) == {"a": (0, 1, 2)}
    assert outcomes.branch_plan(records, "all", 0) == {
        "a": (0, 1, 2),
        "b": (0, 1, 2, 3),
        "c": (0, 1),
    }
    plan = outcomes.branch_plan(records, 3, 0)
    assert plan["a"] == (0, 1, 2) and sum(len(v) for k, v in plan.items() if k != "a") == 3
    assert outcomes.branch_plan(records, 100, 0) == outcomes.branch_plan(records, "all", 0)
