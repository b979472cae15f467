"""Rerun timelines: the rerun checker passes, and rerun's own reader gives back the
analysis' numbers, for the timelines ``analyze`` writes and for those made on demand."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import rerun as rr

from analyzer import timeline as tl
from analyzer.artefacts import AnalysisFolder, UnknownDrive
from analyzer.columns import shap_column
from analyzer.pipeline import AnalyzeConfig
from recorder.envs.car_following import ACTIONS, FEATURES

RERUN = Path(sys.executable).with_name("rerun")
SAMPLE = Path(__file__).resolve().parents[2] / "data" / "drives" / "sample.mcap"


@pytest.fixture(autouse=True)
def strict() -> None:
    rr.set_strict_mode(True)


def columns(path: Path) -> dict[str, dict[str, list]]:
    """entity -> {column -> values} over the temporal chunks, in step order."""
    import rerun.chunk as rc

    out: dict[str, dict[str, list]] = {}
    for chunk in rc.RrdReader(path).stream():
        if chunk.is_static:
            continue
        rb = chunk.to_record_batch()
        entity = out.setdefault(chunk.entity_path, {})
        for name in rb.schema.names:
            entity.setdefault(name, []).extend(rb.column(name).to_pylist())
    for entity in out.values():
        order = np.argsort(entity["step"], kind="stable")
        for name, values in entity.items():
            entity[name] = [values[i] for i in order]
    return out


def verify(*files: Path) -> None:
    r = subprocess.run(
        [str(RERUN), "rrd", "verify", *map(str, files)], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr


def copy(analysis_dir: Path, to: Path) -> Path:
    """A copy to write into, so that the shared analysis stays as ``analyze`` left it."""
    return Path(shutil.copytree(analysis_dir, to / "analysis"))


@pytest.fixture(scope="module")
def made(analysis_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> AnalysisFolder:
    """A copy of the shared analysis, whose missing timelines the tests make on demand."""
    return AnalysisFolder(copy(analysis_dir, tmp_path_factory.mktemp("made")))


def drive_order(folder: Path) -> list[str]:
    return list(dict.fromkeys(pq.read_table(folder / "steps.parquet").column("drive").to_pylist()))


def test_analyze_writes_the_first_ten_outside_the_hashes(analysis_dir: Path) -> None:
    drives = drive_order(analysis_dir)
    assert len(drives) > 10, "the sample should hold more drives than the default writes"
    files = sorted((analysis_dir / "timelines").glob("*.rrd"))
    assert [f.stem for f in files] == drives[:10]
    verify(*files)
    m = json.loads((analysis_dir / "manifest.json").read_text())
    assert m["timelines"]["written"] == 10 and m["timelines"]["policy"] == "10"
    assert m["timelines"]["on_demand"] is True
    assert not [name for name in m["artefacts"] if name.startswith("timelines/")]


@pytest.mark.slow  # analyses the 40-drive sample, once a policy
@pytest.mark.parametrize(("policy", "count"), [("2", 2), ("none", 0), ("all", None)])
def test_timelines_option(policy: str, count: int | None, tmp_path: Path) -> None:
    from service.entry import main

    out = tmp_path / "analysis"
    args = ["analyze", str(SAMPLE), "--out", str(out), "--background", "8", "--episodes", "0"]
    assert main([*args, "--trees", "5", "--timelines", policy]) == 0
    files = sorted((out / "timelines").glob("*.rrd"))
    assert [f.stem for f in files] == drive_order(out)[:count]
    assert json.loads((out / "manifest.json").read_text())["timelines"]["written"] == len(files)
    assert len(files) == (count if count is not None else 40)


@pytest.mark.parametrize("bad", ["some", "-1", "1.5", ""])
def test_bad_timelines_value_exits_2(
    bad: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.entry import main

    with pytest.raises(SystemExit) as exc:
        main(["analyze", str(SAMPLE), "--out", str(tmp_path / "x"), "--timelines", bad])
    assert exc.value.code == 2
    assert "--timelines: timelines must be 'all', 'none' or a number" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("bad", [True, -3, "ten"])
def test_bad_timelines_setting(bad: object, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="'all', 'none' or a number of drives"):
        AnalyzeConfig(inputs=(SAMPLE,), out=tmp_path, timelines=bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("which", ["written by analyze", "made on demand"])
def test_read_back_equals_steps_parquet(which: str, made: AnalysisFolder) -> None:
    steps = pq.read_table(made.path("steps.parquet")).to_pandas()
    drive = steps.drive.iloc[0] if which == "written by analyze" else steps.drive.iloc[-1]
    assert made.timeline(drive).is_file() == (which == "written by analyze")
    path = tl.ensure_timeline(made, drive)
    assert path == made.timeline(drive)
    d = steps[steps.drive == drive].sort_values("step")
    cols = columns(path)
    for f in FEATURES:
        got = [v[0] for v in cols[f"/features/{f}"]["Scalars:scalars"]]
        assert got == d[f].astype(np.float64).tolist()
    for a in ACTIONS:
        got = [v[0] for v in cols[f"/q/{a}"]["Scalars:scalars"]]
        assert got == d[f"q_{a}"].astype(np.float64).tolist()
        bars = cols[f"/shap/{a}"]["BarChart:values"]
        want = d[[shap_column(a, f) for f in FEATURES]].to_numpy()
        got = np.array([b[0]["buffer"] for b in bars], dtype=np.float64)
        assert np.array_equal(got, want)
        for j, f in enumerate(FEATURES):  # one named series per feature, beside the bars
            series = [v[0] for v in cols[f"/phi/{a}/{f}"]["Scalars:scalars"]]
            assert series == want[:, j].tolist()
    chosen = np.array([b[0]["buffer"] for b in cols["/shap/chosen"]["BarChart:values"]])
    rows = [d[[shap_column(a, f) for f in FEATURES]].to_numpy()[i] for i, a in enumerate(d.action)]
    assert np.array_equal(chosen, np.array(rows))
    assert cols["/features/d"]["step"] == d.step.tolist()
    sim = [t.total_seconds() for t in cols["/features/d"]["sim_time"]]  # duration timeline
    assert sim == pytest.approx(d.t.tolist(), abs=1e-9)
    dqn = [v[0] for v in cols["/action/dqn"]["Scalars:scalars"]]
    assert dqn == [float(ACTIONS.index(a)) for a in d.action]


def test_scene_boxes_and_gap(tiny_analysis_dir: Path) -> None:
    steps = pq.read_table(tiny_analysis_dir / "steps.parquet").to_pandas()
    scene = pq.read_table(tiny_analysis_dir / "scene.parquet").to_pandas()
    drive = steps.drive.iloc[0]
    cols = columns(tiny_analysis_dir / "timelines" / f"{drive}.rrd")
    boxes = cols["/scene/vehicles"]
    first = scene[(scene.drive == drive) & (scene.step == 0)].sort_values("vehicle")
    centers = np.array(boxes["Boxes2D:centers"][0])
    ego = first[first.role == "ego"][["x", "y"]].to_numpy()[0]
    # relative to the ego, so that the view follows it
    np.testing.assert_allclose(centers, first[["x", "y"]].to_numpy() - ego, atol=1e-4)
    gap_labels = cols["/scene/gap"]["LineStrips2D:labels"]
    d0 = steps[(steps.drive == drive) & (steps.step == 0)].d.iloc[0]
    assert gap_labels[0] == [f"gap {d0:.1f} m"]  # the geometry agrees with the observed d


def test_disagreements_are_marked(made: AnalysisFolder) -> None:
    steps = pq.read_table(made.path("steps.parquet")).to_pandas()
    by = steps.groupby("drive").surrogate_agrees.all()
    assert (~by).any(), "the shared analysis should hold a drive with a disagreement"
    drive = by.index[~by.values][0]
    cols = columns(tl.ensure_timeline(made, drive))
    d = steps[steps.drive == drive]
    assert cols["/action/disagree"]["step"] == d[~d.surrogate_agrees].step.tolist()
    levels = cols["/log"]["TextLog:level"]
    assert sum(lv == ["WARN"] for lv in levels) == int((~d.surrogate_agrees).sum())


def test_timeline_command_and_unknown_drive(tiny_analysis_dir: Path, tmp_path: Path) -> None:
    from service.entry import main

    drive = pq.read_table(tiny_analysis_dir / "steps.parquet").column("drive")[0].as_py()
    assert main(["timeline", str(tiny_analysis_dir), "--drive", drive, "--out", str(tmp_path)]) == 0
    assert (tmp_path / f"{drive}.rrd").stat().st_size > 1000
    assert (
        main(["timeline", str(tiny_analysis_dir), "--drive", "nope", "--out", str(tmp_path)]) == 2
    )
    assert (
        main(["timeline", str(tiny_analysis_dir), "--drive", "../x", "--out", str(tmp_path)]) == 2
    )


def test_timeline_command_writes_only_the_missing(
    analysis_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from service.entry import main

    folder = copy(analysis_dir, tmp_path)
    drives = drive_order(folder)
    kept = folder / "timelines" / f"{drives[0]}.rrd"
    before = kept.stat().st_ino, kept.read_bytes()
    assert main(["timeline", str(folder)]) == 0
    assert f"({len(drives) - 10} written, 10 already there)" in capsys.readouterr().out
    assert sorted(f.stem for f in (folder / "timelines").glob("*.rrd")) == sorted(drives)
    assert (kept.stat().st_ino, kept.read_bytes()) == before  # left alone
    verify(*(folder / "timelines").glob("*.rrd"))
    assert main(["timeline", str(folder), "--drive", drives[0], "--overwrite"]) == 0
    assert "(1 written, 0 already there)" in capsys.readouterr().out
    assert kept.stat().st_ino != before[0]  # replaced
    verify(kept)
    assert not list((folder / "timelines").glob("*.part"))


def test_ensure_timeline_errors(made: AnalysisFolder) -> None:
    with pytest.raises(UnknownDrive, match=r"unknown drive 'nope'; the analysis has 40 drives"):
        tl.ensure_timeline(made, "nope")
    with pytest.raises(ValueError, match="drive"):
        tl.ensure_timeline(made, "../manifest")


def test_one_computation_for_concurrent_requests(
    tiny_analysis_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = AnalysisFolder(copy(tiny_analysis_dir, tmp_path))
    drive = drive_order(folder.folder)[-1]
    calls: list[str] = []
    real = tl.make_timeline

    def counted(*args):
        calls.append(args[1])
        return real(*args)

    monkeypatch.setattr(tl, "make_timeline", counted)
    got: list[Path] = []
    threads = [
        threading.Thread(target=lambda: got.append(tl.ensure_timeline(folder, drive)))
        for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [drive] and got == [folder.timeline(drive)] * 4


def test_unwritable_analysis_caches_elsewhere(
    tiny_analysis_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog
) -> None:
    """A file where ``timelines/`` should be stands for a read-only folder (chmod does not
    stop root); the timeline goes to ``$XDG_CACHE_HOME/shapdrive/timelines/<id>/``."""
    folder = copy(tiny_analysis_dir, tmp_path)
    shutil.rmtree(folder / "timelines")
    (folder / "timelines").write_text("not a folder")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    a = AnalysisFolder(folder)
    drive = drive_order(folder)[0]
    assert not tl.writable(folder / "timelines")
    with caplog.at_level("INFO", logger="analyzer.timeline"):
        path = tl.ensure_timeline(a, drive)
    want = tmp_path / "cache" / "shapdrive" / "timelines" / a.manifest.analysis_id
    assert path == want / f"{drive}.rrd"
    assert "is not writable" in caplog.text and str(path) in caplog.text
    verify(path)
    assert tl.ensure_timeline(a, drive) == path  # found in the cache, not remade
    assert tl.find_timeline(a, drive) == path

    monkeypatch.setattr(tl, "writable", lambda directory: False)  # a read-only folder
    (folder / "timelines").unlink()
    other = drive_order(folder)[1]
    assert tl.ensure_timeline(a, other) == want / f"{other}.rrd"
    assert not (folder / "timelines").exists()


def test_view_without_a_display_says_so(
    tiny_analysis_dir: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from service.entry import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(tiny_analysis_dir)]) == 2
    assert "no display" in capsys.readouterr().err
    out = tmp_path / "copy.rrd"
    assert main(["view", str(tiny_analysis_dir), "--save", str(out)]) == 0
    assert out.stat().st_size > 1000
