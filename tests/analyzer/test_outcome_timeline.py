"""Branch outcomes on the Rerun timeline: the on-demand timeline of a crashed drive holds
what each action would have led to and its critical decision, read back with rerun's own
reader equal to ``outcomes.parquet``; ``rerun rrd verify`` passes; drives and analyses
without outcomes get none."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import rerun as rr

from analyzer import timeline as tl
from analyzer.artefacts import AnalysisFolder
from recorder.envs.car_following import ACTIONS

RERUN = Path(sys.executable).with_name("rerun")


@pytest.fixture(autouse=True)
def strict() -> None:
    rr.set_strict_mode(True)


def entities(path: Path) -> dict[str, dict[str, list]]:
    """entity -> {column -> values} of the temporal chunks, in step order; the static
    ones under ``<entity>:static``."""
    import rerun.chunk as rc

    out: dict[str, dict[str, list]] = {}
    for chunk in rc.RrdReader(path).stream():
        rb = chunk.to_record_batch()
        key = chunk.entity_path + (":static" if chunk.is_static else "")
        entity = out.setdefault(key, {})
        for name in rb.schema.names:
            entity.setdefault(name, []).extend(rb.column(name).to_pylist())
    for key, entity in out.items():
        if not key.endswith(":static"):
            order = np.argsort(entity["step"], kind="stable")
            for name, values in entity.items():
                entity[name] = [values[i] for i in order]
    return out


def verify(path: Path) -> None:
    r = subprocess.run(
        [str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def folder(analysis_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> AnalysisFolder:
    """A copy of the shared analysis, whose timelines the tests make on demand."""
    return AnalysisFolder(shutil.copytree(analysis_dir, tmp_path_factory.mktemp("o") / "a"))


def test_the_crashed_drives_timeline_has_its_outcomes(folder: AnalysisFolder) -> None:
    (crash,) = pq.read_table(folder.path("crashes.parquet")).to_pylist()
    drive = crash["drive"]
    assert not folder.timeline(drive).exists()  # beyond the first ten: made on demand
    path = tl.ensure_timeline(folder, drive)
    verify(path)
    got = entities(path)
    branches = pq.read_table(folder.path("outcomes.parquet")).to_pandas()
    branches = branches[branches.drive == drive]
    steps = pq.read_table(folder.path("steps.parquet")).to_pandas()
    t = steps[steps.drive == drive].set_index("step").t
    for a in ACTIONS:
        want = branches[branches.action == a].sort_values("step")
        rtg = got[f"/outcomes/return_to_go/{a}"]
        assert rtg["step"] == want.step.tolist()
        assert [v[0] for v in rtg["Scalars:scalars"]] == want.return_to_go.tolist()
        sim = [d.total_seconds() for d in rtg["sim_time"]]
        assert sim == pytest.approx(t.loc[want.step].tolist(), abs=1e-9)  # the same axes
        crashed = [v[0] for v in got[f"/outcomes/crashed/{a}"]["Scalars:scalars"]]
        assert crashed == want.crashed.astype(float).tolist()
        gaps = got[f"/outcomes/min_gap/{a}"]  # where the branch had a leader
        has_gap = want[want.min_gap.notna()]
        assert gaps["step"] == has_gap.step.tolist()
        assert [v[0] for v in gaps["Scalars:scalars"]] == has_gap.min_gap.tolist()
        assert got[f"/outcomes/return_to_go/{a}:static"]["SeriesLines:names"] == [[a]]
    # the critical step's marker sits on the chosen action's return-to-go there
    critical = got["/outcomes/return_to_go/critical"]
    chosen = branches[(branches.step == crash["critical_step"]) & branches.recorded]
    assert chosen.action.tolist() == [crash["chosen_action"]] == ["Faster"]
    assert critical["step"] == [crash["critical_step"]] == [0]
    assert critical["Scalars:scalars"] == [[float(chosen.return_to_go.iloc[0])]]
    assert got["/outcomes/return_to_go/crash"]["step"] == [crash["crash_step"]]
    log = got["/outcomes/critical"]
    assert log["step"] == [0, crash["crash_step"]]
    assert log["TextLog:level"] == [["WARN"], ["ERROR"]]
    assert "Slower, Idle would avoid it" in log["TextLog:text"][0][0]


def test_a_drive_without_outcomes_has_none(folder: AnalysisFolder) -> None:
    crashed = {r["drive"] for r in pq.read_table(folder.path("crashes.parquet")).to_pylist()}
    drives = pq.read_table(folder.path("steps.parquet")).column("drive").to_pylist()
    drive = next(d for d in reversed(drives) if d not in crashed)
    got = entities(tl.ensure_timeline(folder, drive))
    assert "/q/Faster" in got and not [e for e in got if e.startswith("/outcomes")]


def test_an_analysis_without_outcomes_still_makes_timelines(
    analysis_dir: Path, tmp_path: Path
) -> None:
    copy = Path(shutil.copytree(analysis_dir, tmp_path / "a"))
    (crash,) = pq.read_table(copy / "crashes.parquet").to_pylist()
    manifest = json.loads((copy / "manifest.json").read_text())
    for name in manifest.pop("outcomes")["tables"]:
        (copy / name).unlink()
        del manifest["artefacts"][name]
    (copy / "manifest.json").write_text(json.dumps(manifest))
    path = tl.ensure_timeline(AnalysisFolder(copy), crash["drive"])
    verify(path)
    got = entities(path)
    assert "/q/Faster" in got and not [e for e in got if e.startswith("/outcomes")]


@pytest.mark.slow  # analyses the 40-drive sample
def test_the_analysis_own_timelines_have_the_outcomes(tmp_path: Path) -> None:
    """The timelines ``analyze`` writes itself (``--timelines``) carry the outcomes too."""
    from analyzer.pipeline import AnalyzeConfig, analyze
    from tests.conftest import DATA

    cfg = AnalyzeConfig(
        inputs=(DATA / "drives" / "sample.mcap",),
        out=tmp_path / "a",
        background="20",
        closed_loop_episodes=0,
        timelines=33,  # the crashed drive is the 33rd
    )
    out = analyze(cfg)
    got = entities(out / "timelines" / "4e58ccbf-0-0032.rrd")
    assert "/outcomes/return_to_go/Faster" in got and "/outcomes/return_to_go/critical" in got
    assert not any(
        k.startswith("/outcomes") for k in entities(out / "timelines" / "4e58ccbf-0-0000.rrd")
    )
