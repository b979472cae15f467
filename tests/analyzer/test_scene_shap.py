"""The world-level vehicle game (``scene_shap.parquet``): its values against a brute force
that deep-copies the env for every coalition and removes the cars there, its efficiency,
the recorded vehicle ids, the replay left untouched, the refusal of too many players, an
observation it cannot re-make, and its Kendall tau against scipy's."""

from __future__ import annotations

import copy
import json
from itertools import combinations
from math import factorial
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.stats

from analyzer import artefacts as art
from analyzer import scene_game as sg
from analyzer.manifest_schema import SceneShapSection
from analyzer.pipeline import AnalyzeConfig
from analyzer.pipeline.runner import analyze
from analyzer.pipeline.scene_shap import SceneJob, scene_job
from analyzer.replay import DriveRecord
from analyzer.shapley import coalitions
from recorder.qnet import load_qnet
from recorder.record import RecordConfig, record
from recorder.scenario import make_env
from recorder.scene import VehicleIds
from service.entry import main

DATA = Path(__file__).resolve().parents[2] / "data"
HIGHWAY_MODEL = DATA / "models" / "dqn_highway_fast.zip"
ENV = "highway-fast-v0"


def _drive(config: dict, seed: int = 3, steps: int = 3):
    """A highway-fast env after ``steps`` IDLE decisions, its cars named as the recorder
    names them (every step); made by gymnasium itself, which takes observations shapdrive's
    networks do not (an occupancy grid is 3-D)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-fast-v0)

    env = gym.make(ENV, config=config)
    env.reset(seed=seed)
    ids = VehicleIds()
    ids.name_all(env.unwrapped)
    for _ in range(steps):
        env.step(1)
        ids.name_all(env.unwrapped)
    return env, ids


def brute_observations(env, cars) -> np.ndarray:
    """The naive way: for each coalition, a deep copy of the env with the players outside
    it removed there, observed there."""
    road = env.unwrapped.road.vehicles
    where = [next(i for i, v in enumerate(road) if v is p) for p in cars]
    out = []
    for mask in coalitions(len(cars)):
        twin = copy.deepcopy(env).unwrapped
        gone = {id(twin.road.vehicles[i]) for i, keep in zip(where, mask, strict=True) if not keep}
        twin.road.vehicles = [v for v in twin.road.vehicles if id(v) not in gone]
        out.append(np.asarray(twin.observation_type.observe(), np.float32).reshape(-1))
    return np.stack(out)


def brute_shapley(v: np.ndarray) -> np.ndarray:
    """Shapley's formula over subsets, written out (not analyzer.shapley's matrix)."""
    k = int(np.log2(len(v)))
    index = {tuple(np.flatnonzero(m)): c for c, m in enumerate(coalitions(k))}
    phi = np.zeros((k, *v.shape[1:]))
    for i in range(k):
        rest = [j for j in range(k) if j != i]
        for size in range(k):
            w = factorial(size) * factorial(k - size - 1) / factorial(k)
            for s in combinations(rest, size):
                phi[i] += w * (v[index[tuple(sorted((*s, i)))]] - v[index[s]])
    return phi


@pytest.mark.parametrize(("seed", "steps"), [(3, 3), (7, 1), (11, 5)])
def test_the_game_equals_a_brute_force_replay(seed: int, steps: int) -> None:
    """Kinematics: the fast rows and the swapped road equal a deep copy per coalition, the
    values equal Shapley's formula to 1e-12 and add up, the ego is never a player, and the
    env is left as it was (its next step is a copy's)."""
    env, ids = _drive({"duration": 10}, seed=seed, steps=steps)
    base = env.unwrapped
    policy = load_qnet(HIGHWAY_MODEL).policy
    cars = sg.players(base, ids, 5)
    assert len(cars) == 5 and base.vehicle not in cars
    dist = [np.linalg.norm(c.position - base.vehicle.position) for c in cars]
    assert dist == sorted(dist)
    before = copy.deepcopy(env)
    want = brute_observations(env, cars)
    assert np.array_equal(sg.kinematics_observations(base.observation_type, cars), want)
    assert np.array_equal(sg.swap_observations(base, cars), want)
    recorded = np.asarray(base.observation_type.observe(), np.float32).reshape(-1)
    assert np.array_equal(want[-1], recorded)  # every player kept: the real observation
    assert not np.array_equal(want[0], recorded)  # none kept: the rows change
    s = sg.play(base, ids, 5, policy.explained, steps, recorded.astype(np.float64))
    assert s is not None and s.vehicles == tuple(ids(c) for c in cars)
    v = policy.explained(want).astype(np.float64)
    np.testing.assert_allclose(s.values, brute_shapley(v), rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.values.sum(0), v[-1] - v[0], rtol=0, atol=1e-12)
    assert s.residual < 1e-12
    a = env.step(3)[0]
    b = before.step(3)[0]
    assert np.array_equal(a, b) and len(base.road.vehicles) == len(before.unwrapped.road.vehicles)


def test_eight_players_rows_equal_the_observation_itself() -> None:
    env, ids = _drive({"duration": 10}, seed=5, steps=2)
    base = env.unwrapped
    cars = sg.players(base, ids, 8)
    fast = sg.kinematics_observations(base.observation_type, cars)
    assert fast.shape == (256, 25)
    assert np.array_equal(fast, sg.swap_observations(base, cars))


@pytest.mark.parametrize(
    "observation",
    [
        {"type": "OccupancyGrid", "grid_size": [[-27.5, 27.5], [-27.5, 27.5]], "grid_step": [5, 5]},
        {"type": "TimeToCollision", "horizon": 5},
        {"type": "LidarObservation", "cells": 16},
    ],
    ids=["occupancy", "ttc", "lidar"],
)
def test_other_observations_are_re_made_as_a_copy_would(observation: dict) -> None:
    env, ids = _drive({"duration": 10, "observation": observation}, steps=2)
    base = env.unwrapped
    assert sg.unsupported(base) is None
    cars = sg.players(base, ids, 4)
    got = sg.coalition_observations(base, cars)
    assert np.array_equal(got, brute_observations(env, cars))
    assert not all(np.array_equal(got[0], g) for g in got[1:])  # removing cars shows


@pytest.mark.parametrize("env_id", ["car-following-v0", "cut-in-v0"])
def test_shapdrives_own_observations_are_re_made_as_a_copy_would(env_id: str) -> None:
    """Their observations keep ``last`` (the reward reads it): put back after the game."""
    env = make_env(env_id, {"vehicles_count": 4})
    env.reset(seed=1)
    ids = VehicleIds()
    for _ in range(2):
        ids.name_all(env.unwrapped)
        env.step(1)
    ids.name_all(env.unwrapped)
    base = env.unwrapped
    last = base.observation_type.last
    cars = sg.players(base, ids, 6)
    others = len(base.road.vehicles) - 1
    assert others >= 1 and len(cars) == min(6, others)  # fewer cars than K: K is those there
    got = sg.coalition_observations(base, cars)
    assert np.array_equal(got, brute_observations(env, cars))
    assert base.observation_type.last is last


def test_an_observation_it_cannot_re_make_says_why() -> None:
    config = {"duration": 4, "observation": {"type": "Kinematics", "order": "shuffled"}}
    env = make_env(ENV, config)
    assert "shuffled" in (sg.unsupported(env.unwrapped) or "")
    rec = DriveRecord("d", 0, *(np.zeros(1),) * 6)
    got = scene_job(SceneJob(ENV, config, str(HIGHWAY_MODEL), rec, (0,), 8))
    assert got.skipped and "shuffled" in got.skipped and got.steps == ()


def test_kendall_tau_is_scipys_tau_b() -> None:
    rng = np.random.default_rng(0)
    for n in (2, 3, 5, 8, 12):
        a, b = rng.normal(size=n), rng.normal(size=n)
        if n > 2:
            b[0] = b[-1]  # a tie
        assert sg.kendall_tau(a, b) == pytest.approx(scipy.stats.kendalltau(a, b).statistic)
    assert sg.kendall_tau([1.0], [2.0]) is None and sg.kendall_tau([1, 1], [1, 2]) is None


def test_thirteen_players_are_refused_with_the_cost(
    tiny_recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "analysis"
    assert main(["analyze", str(tiny_recording), "--out", str(out), "--scene-players", "13"]) == 2
    err = capsys.readouterr().err
    assert "--scene-players must be 1 to 12, got 13" in err and "8,192 observations" in err
    assert not list(tmp_path.iterdir())
    with pytest.raises(ValueError, match="--scene-shap must be one of"):
        AnalyzeConfig(inputs=(), out=tmp_path, scene_shap="sometimes")


def check_folder(folder: Path) -> dict:
    """The table against the scene and the section: every vehicle was on the road at its
    step and is not the ego; each step's values add up as the manifest says."""
    m = json.loads((folder / art.MANIFEST).read_text())
    sec = m["scene_shap"]
    SceneShapSection.model_validate({"scene_shap": sec})
    t = pq.read_table(folder / art.SCENE_SHAP).to_pandas()
    scene = pq.read_table(folder / art.SCENE).to_pandas()
    on_road = set(zip(scene.drive, scene.step, scene.vehicle, strict=True))
    egos = set(scene[scene.role == "ego"].vehicle)
    assert len(t) and all(k in on_road for k in zip(t.drive, t.step, t.vehicle, strict=True))
    assert not set(t.vehicle) & egos
    assert set(t.output) == set(sec["outputs"])
    covered = {(d, s) for d, steps in sec["covered"].items() for s in steps}
    assert set(zip(t.drive, t.step, strict=True)) <= covered
    per_step = t.groupby(["drive", "step", "output"]).vehicle.count()
    assert per_step.max() <= sec["players"]
    assert sec["max_efficiency_residual"] < 1e-9
    assert f"{art.SCENE_SHAP}" in m["artefacts"]
    return m


def test_the_tiny_analysis_has_scene_values(tiny_analysis_dir: Path) -> None:
    """The crash of the tiny recording (car-following: the shapdrive env's own
    observation), its cars named as the recorder named them."""
    m = check_folder(tiny_analysis_dir)
    sec = m["scene_shap"]
    assert sec["policy"] == "crashes" and sec["players"] == 8
    crashed = pq.read_table(tiny_analysis_dir / art.CRASHES).to_pandas().drive.tolist()
    assert sorted(sec["covered"]) == sorted(crashed)
    assert "scene_shap" not in json.dumps(m.get("flags", []))


@pytest.fixture(scope="module")
def kinematics(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scene")
    (r,) = record(
        RecordConfig(
            model=HIGHWAY_MODEL,
            out=out / "rec",
            drives=2,
            seed=4,
            env_id=ENV,
            env_config={"duration": 5},
        )
    )
    cfg = AnalyzeConfig(
        inputs=(Path(r.path),),
        out=out / "a",
        background="10",
        closed_loop_episodes=0,
        timelines="none",
        outcomes="none",
        scene_shap="all",
        workers=1,
    )
    return Path(analyze(cfg))


@pytest.mark.slow  # records and analyses highway-fast-v0 drives (groups SHAP)
def test_kinematics_scene_values_and_their_rank_agreement(kinematics: Path) -> None:
    """Every step of both drives, checked against the scene; each step's tau recomputed by
    scipy from the two tables, and within [-1, 1]."""
    m = check_folder(kinematics)
    sec = m["scene_shap"]
    assert sec["observation"].startswith("KinematicObservation")
    steps = pq.read_table(kinematics / art.STEPS).to_pandas()
    assert sum(map(len, sec["covered"].values())) == len(steps)
    t = pq.read_table(kinematics / art.SCENE_SHAP).to_pandas()
    veh = pq.read_table(kinematics / art.VEHICLES).to_pandas()
    taus = sec["kendall_tau"]
    found = [x for per in taus.values() for x in per.values() if x is not None]
    assert found and all(-1.0 <= x <= 1.0 for x in found)
    assert sec["mean_kendall_tau"] == pytest.approx(np.mean(found))
    checked = 0
    for row in steps.itertuples():
        tau = taus[row.drive][str(row.step)]
        mine = t[(t.drive == row.drive) & (t.step == row.step) & (t.output == f"q_{row.action}")]
        rows = veh[(veh.drive == row.drive) & (veh.step == row.step) & (veh.action == row.action)]
        both = mine.merge(rows, on="vehicle", suffixes=("_scene", "_rows"))
        if tau is None:
            continue
        want = scipy.stats.kendalltau(both.value_scene, both.value_rows).statistic
        assert tau == pytest.approx(want, abs=1e-12)
        checked += 1
    assert checked == len(found)


def test_a_changed_setting_enters_the_id(tmp_path: Path) -> None:
    base = AnalyzeConfig(inputs=(), out=tmp_path)
    assert "scene_shap" not in base.id_settings() and "scene_players" not in base.id_settings()
    assert (
        AnalyzeConfig(inputs=(), out=tmp_path, scene_players=4).id_settings()["scene_players"] == 4
    )
    assert (
        AnalyzeConfig(inputs=(), out=tmp_path, scene_shap="none").id_settings()["scene_shap"]
        == "none"
    )
