"""``shapdrive why``: the sample's crash told in words that match the tables, computed here
independently from the Parquet; a drive that did not crash, an analysis without outcomes,
a drive that did not replay and an unknown drive are said so."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from analyzer import artefacts as art
from analyzer.why import crash_story
from service.entry import main

CRASHED = "4e58ccbf-0-0032"


def sections(text: str) -> tuple[str, str, str]:
    """The branches, the SHAP reasons and the outcome reasons, in that order (the rules,
    last, left out)."""
    head, rest = text.split("\nWhy the DQN chose ", 1)
    reasons, outcome = rest.split("\nWhat seeing each ", 1)
    return head, reasons, outcome.split("\nAs rules, ", 1)[0]


def in_order(text: str, words: list[str]) -> bool:
    at = [text.find(f"\n  {w}") for w in words]
    return all(a >= 0 for a in at) and at == sorted(at)


def test_the_samples_crash_story(analysis_dir: Path) -> None:
    story = crash_story(art.AnalysisFolder(analysis_dir), CRASHED)
    assert story.status == 0
    text = story.text
    steps = pq.read_table(analysis_dir / art.STEPS).to_pandas()
    mine = steps[steps.drive == CRASHED]
    assert f"crashed at step {mine.step.max()} " in text
    assert "critical decision was at step 0" in text
    head, reasons, outcome = sections(text)
    assert "There the DQN chose Faster: " in head
    out = pq.read_table(analysis_dir / art.OUTCOMES).to_pandas()
    first = out[(out.drive == CRASHED) & (out.step == 0)].set_index("action")
    avoid = head.split("These would have avoided the crash:")[1]
    for a in ("Slower", "Idle"):  # the branches, with their return-to-go
        assert f"  {a}: return-to-go {first.loc[a].return_to_go:.2f}, no crash" in avoid
    assert f"Faster: return-to-go {first.loc['Faster'].return_to_go:.2f}, then a crash" in head

    # the top SHAP reasons of Q(Faster) at step 0, largest |phi| first, with units
    m = json.loads((analysis_dir / art.MANIFEST).read_text())
    units = {f["name"]: f["unit"] for f in m["feature_specs"]}
    state = mine[mine.step == 0].iloc[0]
    phi = {f: state[f"shap_Faster_{f}"] for f in m["features"]}
    top = sorted((f for f in phi if phi[f] != 0), key=lambda f: -abs(phi[f]))[:3]
    assert reasons.startswith("Faster at step 0") and in_order(reasons, top)
    for f in top:
        assert f"  {f} = {state[f]:.2f} {units[f]}: {phi[f]:+.3f}" in reasons

    # the top outcome-Shapley features of that step, by their share of the crash
    shapv = pq.read_table(analysis_dir / art.OUTCOME_SHAP).to_pandas()
    row = shapv[(shapv.drive == CRASHED) & (shapv.step == 0)].iloc[0]
    crash = {f: row[f"crash_shap_{f}"] for f in m["features"]}
    ret = {f: row[f"outcome_shap_{f}"] for f in m["features"]}
    best = sorted(
        (f for f in crash if crash[f] or ret[f]), key=lambda f: (-abs(crash[f]), -abs(ret[f]))
    )[:3]
    assert best[0] == "d" and in_order(outcome, best)
    for f in best:
        assert f"  {f}: {crash[f]:+.2f} of the crash" in outcome
        assert f"{ret[f]:+.2f} of the return-to-go" in outcome
    assert f"seeing nothing it would have chosen {row.action_seeing_none}" in outcome
    assert in_order(outcome, best) and "ego_vy" not in outcome  # a dummy is no reason


def test_the_story_ends_with_the_merged_rules(
    analysis_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """At the critical step: the VIPER tree's rule, then the forest's tree 0, each merged
    into intervals with units, as ``/explain`` gives them for that recorded step; the raw
    paths only with ``--raw-rule``."""
    from service.analysis import Analysis

    a = Analysis(analysis_dir)
    rows = [a.catalogue.recorded(CRASHED, 0)]
    e = a.explanations.describe(a.explanations.recorded_computed(rows), 0, counterfactual=False)
    forest, viper = e["surrogate"], e["surrogate"]["viper"]
    assert main(["why", str(analysis_dir), "--drive", CRASHED]) == 0
    rules = capsys.readouterr().out.split("\nAs rules, on the selected features at step 0:\n")[1]
    assert rules.splitlines() == [
        f"  the VIPER tree (it decides alone): {viper['text']}",
        f"  the forest's tree 0 (one vote of {a.artefacts.forest.n_trees}): {forest['text']}",
    ]
    assert " m/s" in rules and " = " not in rules
    assert main(["why", str(analysis_dir), "--drive", CRASHED, "--raw-rule"]) == 0
    rules = capsys.readouterr().out.split("\nAs rules, ")[1].splitlines()[1:]
    assert rules[1] == f"    its path, test by test: {viper['raw_text']}"
    assert rules[3] == f"    its path, test by test: {forest['raw_text']}"


def test_top_limits_the_reasons(analysis_dir: Path) -> None:
    text = crash_story(art.AnalysisFolder(analysis_dir), CRASHED, top=1).text
    _, reasons, outcome = sections(text)
    assert reasons.count("\n  ") == 1 and outcome.count("\n  ") == 1
    with pytest.raises(ValueError, match="--top must be >= 1"):
        crash_story(art.AnalysisFolder(analysis_dir), CRASHED, top=0)


def test_the_command(analysis_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["why", str(analysis_dir), "--drive", CRASHED]) == 0
    assert "There the DQN chose Faster" in capsys.readouterr().out
    ok = "4e58ccbf-0-0000"
    assert main(["why", str(analysis_dir), "--drive", ok]) == 0
    assert f"Drive {ok} did not crash: it drove 40 steps" in capsys.readouterr().out
    assert main(["why", str(analysis_dir), "--drive", "4e58ccbf-0-9999"]) == 2
    err = capsys.readouterr().err
    assert "unknown drive '4e58ccbf-0-9999'" in err and "4e58ccbf-0-0000" in err


def copy_of(analysis_dir: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "a"
    shutil.copytree(analysis_dir, folder, ignore=shutil.ignore_patterns("timelines"))
    return folder


def test_an_analysis_without_outcomes(
    analysis_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """As one made before the outcomes stage, or with --outcomes none."""
    folder = copy_of(analysis_dir, tmp_path)
    for name in (art.OUTCOMES, art.OUTCOME_SHAP, art.CRASHES):
        (folder / name).unlink()
    raw = json.loads((folder / art.MANIFEST).read_text())
    del raw["outcomes"]
    (folder / art.MANIFEST).write_text(json.dumps(raw))
    assert main(["why", str(folder), "--drive", CRASHED]) == 2
    err = capsys.readouterr().err
    assert f"Drive {CRASHED} crashed at step 3" in err and "has no outcomes" in err
    assert "--outcomes crashes" in err


def test_a_drive_that_did_not_replay(analysis_dir: Path, tmp_path: Path) -> None:
    folder = copy_of(analysis_dir, tmp_path)
    crashes = pq.read_table(folder / art.CRASHES)
    status = pa.array(["not replayable: the recording has no seed"] * crashes.num_rows)
    crashes = crashes.set_column(
        crashes.schema.get_field_index("replay_status"), "replay_status", status
    )
    pq.write_table(crashes, folder / art.CRASHES)
    story = crash_story(art.AnalysisFolder(folder), CRASHED)
    assert story.status == 2
    assert "replay was not exact (not replayable: the recording has no seed)" in story.text
