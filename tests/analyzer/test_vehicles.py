"""Per-vehicle values: ``vehicles.parquet`` against a float64 brute force over the groups
(the observation rows as players), its efficiency, the manifest's summary, the cars'
colours on the timeline, and older recordings without ids."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from analyzer.artefacts import AnalysisFolder
from analyzer.colors import diverging
from analyzer.pipeline import AnalyzeConfig
from analyzer.pipeline.runner import analyze
from analyzer.vehicles import CLASSES
from recorder.qnet import load_qnet
from recorder.record import RecordConfig, record
from tests.analyzer.oracles import group_brute_force, torch_relu_net
from tests.analyzer.test_timeline import columns

DATA = Path(__file__).resolve().parents[2] / "data"


def _analysis(out: Path, model: Path, drives: int, **kw: Any) -> AnalysisFolder:
    (r,) = record(RecordConfig(model=model, out=out / "rec", drives=drives, seed=4, **kw))
    cfg = AnalyzeConfig(
        inputs=(str(r.path),), out=str(out / "a"), closed_loop_episodes=0, timelines="1"
    )
    return AnalysisFolder(Path(analyze(cfg)))


@pytest.fixture(scope="module")
def cut_in(tmp_path_factory: pytest.TempPathFactory) -> AnalysisFolder:
    return _analysis(tmp_path_factory.mktemp("ci"), DATA / "models" / "dqn_cut_in.zip", 2)


@pytest.fixture(scope="module")
def kinematics(tmp_path_factory: pytest.TempPathFactory) -> AnalysisFolder:
    return _analysis(
        tmp_path_factory.mktemp("k"),
        DATA / "models" / "dqn_highway_fast.zip",
        2,
        env_id="highway-fast-v0",
        env_config={"duration": 8},
    )


def _f32(folder: AnalysisFolder) -> Any:
    """The network as the policy runs it (float32, torch), its outputs as float64."""
    return torch_relu_net(load_qnet(folder.path("model.zip")).qnet, torch.float32)


def check_against_brute_force(folder: AnalysisFolder) -> None:
    m = folder.manifest
    rows, features, actions = m.vehicle_rows, m.features, m.actions
    groups = [[features.index(f) for f in m.groups[r]] for r in rows]
    steps = pq.read_table(folder.path("steps.parquet")).to_pandas()
    veh = pq.read_table(folder.path("vehicles.parquet")).to_pandas()
    assert len(veh) == len(steps) * len(actions) * len(rows)
    x = steps[list(features)].to_numpy(np.float64)
    bg, w = folder.read_background()
    want, base = group_brute_force(_f32(folder), x, bg, w, groups)
    got = veh.value.to_numpy().reshape(len(steps), len(actions), len(rows))
    # the coalition values are float32 network outputs, summed in another order here
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    # efficiency: every row, the ego's own included, adds up to the recorded output minus
    # the base, within 1e-9
    scores = steps[list(m.score_columns)].to_numpy(np.float64)
    bases = steps[[f"base_{a}" for a in actions]].to_numpy(np.float64)
    np.testing.assert_allclose(bases, np.broadcast_to(base, bases.shape), rtol=0, atol=2e-6)
    np.testing.assert_allclose(got.sum(axis=2), scores - bases, rtol=0, atol=1e-9)
    assert veh.se.isna().all()  # group values are enumerated: exact
    # each row's vehicle is the one the step names
    for k, r in enumerate(rows):
        ids = veh.vehicle.to_numpy().reshape(len(steps), len(actions), len(rows))[:, 0, k]
        assert [None if v is None else v for v in ids] == steps[f"vehicle_{r}"].tolist()
    assert m.raw["vehicles"]["max_efficiency_residual"] < 1e-9


@pytest.mark.slow  # records and analyses cut-in-v0 drives, checked by brute force
def test_cut_in_vehicle_values_are_exact(cut_in: AnalysisFolder) -> None:
    check_against_brute_force(cut_in)


@pytest.mark.slow  # records and analyses highway-fast-v0 drives
def test_kinematics_vehicle_values_are_exact(kinematics: AnalysisFolder) -> None:
    assert kinematics.manifest.raw["shap"]["method"] == "groups"
    check_against_brute_force(kinematics)


@pytest.mark.slow  # records and analyses cut-in-v0 drives
def test_most_influential_summary(cut_in: AnalysisFolder) -> None:
    """Recounted from the tables: the largest |value| among the other cars' rows, its
    class from the scene's geometry."""
    m = cut_in.manifest
    steps = pq.read_table(cut_in.path("steps.parquet")).to_pandas()
    veh = pq.read_table(cut_in.path("vehicles.parquet")).to_pandas()
    scene = pq.read_table(cut_in.path("scene.parquet")).to_pandas()
    pos = {(r.drive, r.step, r.vehicle): (r.role, r.x, r.y) for r in scene.itertuples()}
    summary = m.raw["vehicles"]["most_influential"]
    for a in m.actions:
        counts = dict.fromkeys(CLASSES, 0)
        others = veh[(veh.action == a) & (veh.row != "ego") & veh.vehicle.notna()]
        for (drive, step), g in others.groupby(["drive", "step"]):
            top = g.loc[g.value.abs().idxmax()]
            role, x, y = pos[(drive, step, top.vehicle)]
            _, ex, ey = pos[(drive, step, "car_0")]
            c = (
                "leader"
                if role == "leader"
                else "behind"
                if x < ex
                else ("adjacent" if abs(y - ey) > 2.0 else "ahead")
            )
            counts[c] += 1
        assert summary[a]["counts"] == counts
        assert summary[a]["steps"] == sum(counts.values()) <= len(steps)
        assert sum(summary[a][c] for c in CLASSES) == pytest.approx(1.0)


@pytest.mark.slow  # records and analyses cut-in-v0 drives
def test_timeline_colours_cars_by_value(cut_in: AnalysisFolder) -> None:
    """The first drive's timeline: each car's box colour is the diverging colour of its
    value for the chosen action, on one scale for the drive, and its label the value."""
    steps = pq.read_table(cut_in.path("steps.parquet")).to_pandas()
    drive = steps.drive.iloc[0]
    d = steps[steps.drive == drive]
    veh = pq.read_table(cut_in.path("vehicles.parquet")).to_pandas()
    veh = veh[(veh.drive == drive) & veh.vehicle.notna()]
    chosen = veh.merge(d[["step", "action"]], on=["step", "action"])
    value = {(int(r.step), r.vehicle): r.value for r in chosen.itertuples()}
    scale = max(abs(v) for v in value.values())
    scene = pq.read_table(cut_in.path("scene.parquet")).to_pandas()
    scene = scene[scene.drive == drive].sort_values(["step", "vehicle"])
    boxes = columns(cut_in.timeline(drive))["/scene/vehicles"]
    signs = 0
    for k, (step, cars) in enumerate(scene.groupby("step")):
        rgba = [int(c) for c in boxes["Boxes2D:colors"][k]]
        labels = boxes["Boxes2D:labels"][k]
        for car, c, label in zip(cars.vehicle, rgba, labels, strict=True):
            rgb = ((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255)
            v = value.get((int(step), car))
            if v is None:
                assert label.endswith("unseen")
                continue
            assert rgb == diverging([v], scale)[0]
            assert label.endswith(f"{v:+.3f}")
            signs += (rgb[0] > rgb[2]) == (v > 0) or v == 0
    assert signs == len(value)


def test_diverging_scale_is_monotone_and_centred() -> None:
    vals = np.linspace(-2.0, 2.0, 41)
    rgb = np.array(diverging(vals.tolist(), 1.0), dtype=float)
    assert tuple(rgb[20]) == (247, 247, 247)  # 0 is the neutral colour
    red_minus_blue = rgb[:, 0] - rgb[:, 2]
    assert np.all(np.diff(red_minus_blue) >= 0)  # more positive: redder
    assert (rgb[:10] == rgb[0]).all() and (rgb[-10:] == rgb[-1]).all()  # clipped past scale


def test_old_recording_skips_vehicles_with_one_line(v1_analysis_dir: Path) -> None:
    analysis_dir = v1_analysis_dir
    m = json.loads((analysis_dir / "manifest.json").read_text())
    assert m["vehicle_rows"] == [] and m["vehicles"]["table"] is None
    (line,) = [w for w in m["warnings"] if w.startswith("vehicles:")]
    assert "schema version 4" in line
    assert not (analysis_dir / "vehicles.parquet").exists()
    assert (analysis_dir / "steps.parquet").exists() and (analysis_dir / "timelines").is_dir()
