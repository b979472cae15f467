"""Rerun timelines: the rerun checker passes, and rerun's own reader gives back the
analysis' numbers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import rerun as rr

from analyzer.artefacts import shap_column
from recorder.envs.car_following import ACTIONS, FEATURES

RERUN = Path(sys.executable).with_name("rerun")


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


def test_every_drive_has_a_verified_timeline(analysis_dir: Path) -> None:
    drives = sorted(set(pq.read_table(analysis_dir / "steps.parquet").column("drive").to_pylist()))
    files = sorted((analysis_dir / "timelines").glob("*.rrd"))
    assert [f.stem for f in files] == drives
    r = subprocess.run(
        [str(RERUN), "rrd", "verify", *map(str, files)], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr


def test_read_back_equals_steps_parquet(analysis_dir: Path) -> None:
    steps = pq.read_table(analysis_dir / "steps.parquet").to_pandas()
    drive = steps.drive.iloc[0]
    d = steps[steps.drive == drive].sort_values("step")
    cols = columns(analysis_dir / "timelines" / f"{drive}.rrd")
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
    chosen = np.array([b[0]["buffer"] for b in cols["/shap/chosen"]["BarChart:values"]])
    rows = [d[[shap_column(a, f) for f in FEATURES]].to_numpy()[i] for i, a in enumerate(d.action)]
    assert np.array_equal(chosen, np.array(rows))
    assert cols["/features/d"]["step"] == d.step.tolist()
    sim = [t.total_seconds() for t in cols["/features/d"]["sim_time"]]  # duration timeline
    assert sim == pytest.approx(d.t.tolist(), abs=1e-9)
    dqn = [v[0] for v in cols["/action/dqn"]["Scalars:scalars"]]
    assert dqn == [float(ACTIONS.index(a)) for a in d.action]


def test_scene_boxes_and_gap(analysis_dir: Path) -> None:
    steps = pq.read_table(analysis_dir / "steps.parquet").to_pandas()
    scene = pq.read_table(analysis_dir / "scene.parquet").to_pandas()
    drive = steps.drive.iloc[0]
    cols = columns(analysis_dir / "timelines" / f"{drive}.rrd")
    boxes = cols["/scene/vehicles"]
    first = scene[(scene.drive == drive) & (scene.step == 0)].sort_values("vehicle")
    centers = np.array(boxes["Boxes2D:centers"][0])
    np.testing.assert_allclose(centers, first[["x", "y"]].to_numpy(), rtol=1e-6)
    gap_labels = cols["/scene/gap"]["LineStrips2D:labels"]
    d0 = steps[(steps.drive == drive) & (steps.step == 0)].d.iloc[0]
    assert gap_labels[0] == [f"gap {d0:.1f} m"]  # the geometry agrees with the observed d


def test_disagreements_are_marked(analysis_dir: Path) -> None:
    steps = pq.read_table(analysis_dir / "steps.parquet").to_pandas()
    by = steps.groupby("drive").surrogate_agrees.all()
    assert (~by).any(), "the shared analysis should hold a drive with a disagreement"
    drive = by.index[~by.values][0]
    cols = columns(analysis_dir / "timelines" / f"{drive}.rrd")
    d = steps[steps.drive == drive]
    assert cols["/action/disagree"]["step"] == d[~d.surrogate_agrees].step.tolist()
    levels = cols["/log"]["TextLog:level"]
    assert sum(lv == ["WARN"] for lv in levels) == int((~d.surrogate_agrees).sum())


def test_timeline_command_and_unknown_drive(analysis_dir: Path, tmp_path: Path) -> None:
    from service.entry import main

    drive = pq.read_table(analysis_dir / "steps.parquet").column("drive")[0].as_py()
    assert main(["timeline", str(analysis_dir), "--drive", drive, "--out", str(tmp_path)]) == 0
    assert (tmp_path / f"{drive}.rrd").stat().st_size > 1000
    assert main(["timeline", str(analysis_dir), "--drive", "nope", "--out", str(tmp_path)]) == 2
    assert main(["timeline", str(analysis_dir), "--drive", "../x", "--out", str(tmp_path)]) == 2


def test_view_without_a_display_says_so(
    analysis_dir: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from service.entry import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(analysis_dir)]) == 2
    assert "no display" in capsys.readouterr().err
    out = tmp_path / "copy.rrd"
    assert main(["view", str(analysis_dir), "--save", str(out)]) == 0
    assert out.stat().st_size > 1000
