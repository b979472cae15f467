"""Vehicle identity: every recorded id is one car for the whole drive, and the id recorded
for each observation row is the car the env's observation put there.

The oracle re-simulates each recorded drive (same seed, same actions) and finds, at every
step, the car behind each row from the observation's values alone (a Kinematics row's
position; a scenario row's gap), never through :mod:`recorder.vehicle_rows`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pytest

from analyzer.ingest import load
from infra.seeding import episode_seeds
from recorder.record import RecordConfig, record
from recorder.scenario import make_env

DATA = Path(__file__).resolve().parents[2] / "data"
HIGHWAY = DATA / "models" / "dqn_highway_fast.zip"
CUT_IN = DATA / "models" / "dqn_cut_in.zip"
SEED = 3


def _record(out: Path, model: Path, drives: int, **kw: Any) -> Any:
    (r,) = record(RecordConfig(model=model, out=out, drives=drives, seed=SEED, **kw))
    return load([r.path])


@pytest.fixture(scope="module")
def car_following(tmp_path_factory: pytest.TempPathFactory, paper_model: Path) -> Any:
    return _record(tmp_path_factory.mktemp("cf"), paper_model, 2)


@pytest.fixture(scope="module")
def cut_in(tmp_path_factory: pytest.TempPathFactory) -> Any:
    return _record(tmp_path_factory.mktemp("ci"), CUT_IN, 2)


KINEMATICS = {
    "sorted": {},
    # unnormalised: a normalised absolute x is clipped at 200 m, where the oracle loses it
    "shuffled, absolute, see_behind": {
        "observation": {
            "type": "Kinematics",
            "order": "shuffled",
            "absolute": True,
            "see_behind": True,
            "normalize": False,
        }
    },
}


@pytest.fixture(scope="module", params=list(KINEMATICS))
def kinematics(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Any:
    cfg = {"duration": 12, **KINEMATICS[request.param]}
    return _record(
        tmp_path_factory.mktemp("k"), HIGHWAY, 1, env_id="highway-fast-v0", env_config=cfg
    )


def _kinematics_rows(base: Any, obs: np.ndarray) -> list[tuple[float, float] | None]:
    """Each row's observed position [m] in the world frame (None: an empty row)."""
    ot = base.observation_type
    obs = np.asarray(obs, dtype=np.float64).reshape(ot.vehicles_count, -1)
    col = {f: i for i, f in enumerate(ot.features)}
    rng = ot.features_range
    ego = base.vehicle.position
    out: list[tuple[float, float] | None] = []
    for r, row in enumerate(obs):
        if r == 0:
            out.append((float(ego[0]), float(ego[1])))
            continue
        if row[col["presence"]] == 0:
            out.append(None)
            continue
        x, y = row[col["x"]], row[col["y"]]
        if ot.normalize:
            x = rng["x"][0] + (x + 1) / 2 * (rng["x"][1] - rng["x"][0])
            y = rng["y"][0] + (y + 1) / 2 * (rng["y"][1] - rng["y"][0])
        if not ot.absolute:
            x, y = x + ego[0], y + ego[1]
        out.append((float(x), float(y)))
    return out


def _by_position(base: Any, pos: tuple[float, float] | None, tol: float) -> Any:
    if pos is None:
        return None
    objs = [*base.road.vehicles, *base.road.objects]
    err = [float(np.hypot(o.position[0] - pos[0], o.position[1] - pos[1])) for o in objs]
    k = int(np.argmin(err))
    assert err[k] <= tol, f"no car at {pos} (nearest {err[k]:.3f} m away)"
    return objs[k]


def _gap(rear: Any, front: Any) -> float:
    return float(front.position[0] - rear.position[0] - (front.LENGTH + rear.LENGTH) / 2)


def _by_gap(base: Any, lane: int, gap: float, ahead: bool) -> list[Any]:
    """The cars in ``lane`` (0 leftmost, 4 m wide; highway-env counts a car within 1 m of
    its edge as in it) at bumper gap ``gap`` ahead or behind: one, or several where the
    observation clipped a negative gap (an overlap) to 0."""
    ego = base.vehicle
    out = []
    for v in base.road.vehicles:
        if v is ego or abs(v.position[1] - 4.0 * lane) > 3.0:
            continue
        g = _gap(ego, v) if ahead else _gap(v, ego)
        if abs(g - gap) <= 1e-3 or (gap == 0.0 and g <= 0.0):
            out.append(v)
    assert out, f"no car at gap {gap} in lane {lane}"
    return out


def _scenario_rows(base: Any, obs: np.ndarray, features: tuple[str, ...]) -> dict[str, Any]:
    x = dict(zip(features, np.asarray(obs, dtype=np.float64).tolist(), strict=True))
    far = float(base.config["sensor_range"])
    if "d" in x:  # car-following: the leader, unless none is seen
        free = x["d"] == far and x["front_vx"] == x["ego_vx"]
        return {"ego": [base.vehicle], "leader": None if free else _by_gap(base, 0, x["d"], True)}
    lane = int(x["lane"])
    out = {"ego": [base.vehicle]}
    for row, k, ahead, d in (
        ("front", lane, True, x["front_d"]),
        ("left", lane - 1, True, x["left_d"]),
        ("right", lane + 1, True, x["right_d"]),
        ("left_rear", lane - 1, False, x["left_rear_d"]),
        ("right_rear", lane + 1, False, x["right_rear_d"]),
    ):
        out[row] = None if not 0 <= k < 3 or d >= far else _by_gap(base, k, d, ahead)
    return out


def check_drives(ds: Any) -> int:
    """Re-simulate every drive; returns the number of (step, row) pairs checked."""
    spec = ds.spec
    assert spec.vehicle_rows, "no vehicle rows recorded"
    checked = 0
    seeds = episode_seeds(SEED, int(ds.sources[0].metadata["drives_total"]))
    for drive in sorted(set(ds.steps.column("drive").to_pylist())):
        index = int(drive.rsplit("-", 1)[1])  # <sha8>-<seed>-<index>
        steps = ds.steps.filter(pc.equal(ds.steps.column("drive"), drive)).to_pylist()
        scene = ds.scene.filter(pc.equal(ds.scene.column("drive"), drive)).to_pylist()
        env = make_env(spec.env_id, spec.env_config)
        base = env.unwrapped
        obs, _ = env.reset(seed=seeds[index])
        name_of: dict[int, str] = {}  # id(object) -> the recorded id, fixed once seen
        for row in steps:
            state = np.array([row[f] for f in spec.feature_names], dtype=np.float32)
            np.testing.assert_array_equal(state, np.asarray(obs, np.float32).reshape(-1))
            here = [s for s in scene if s["step"] == row["step"]]
            assert len({s["vehicle"] for s in here}) == len(here) == len(base.road.vehicles)
            for v in base.road.vehicles:  # each car is at one recorded id's position
                (s,) = [
                    s
                    for s in here
                    if abs(s["x"] - v.position[0]) < 1e-6 and abs(s["y"] - v.position[1]) < 1e-6
                ]
                assert name_of.setdefault(id(v), s["vehicle"]) == s["vehicle"], "id changed"
                assert (s["role"] == "ego") == (v is base.vehicle)
            if spec.observation["type"] == "Kinematics":
                pos = _kinematics_rows(base, obs)
                put = {
                    g: None if p is None else [_by_position(base, p, 0.05)]
                    for g, p in zip(spec.vehicle_rows, pos, strict=True)
                }
            else:
                put = _scenario_rows(base, obs, spec.feature_names)
            for g in spec.vehicle_rows:
                want = None if put[g] is None else [name_of[id(v)] for v in put[g]]
                got = row[f"vehicle_{g}"]
                assert got == want if want is None else got in want, (drive, row["step"], g)
                checked += 1
            obs, *_ = env.step(int(row["action"]))
        env.close()
    assert len(set(name_of.values())) == len(name_of)  # one id per car
    return checked


def test_car_following_rows_name_the_leader(car_following: Any) -> None:
    assert car_following.spec.vehicle_rows == ("leader", "ego")
    assert check_drives(car_following) == 2 * car_following.steps.num_rows
    assert car_following.steps.column("vehicle_ego").unique().to_pylist() == ["car_0"]


def test_cut_in_rows_name_each_neighbour(cut_in: Any) -> None:
    rows = cut_in.spec.vehicle_rows
    assert set(rows) == {"ego", "front", "left", "right", "left_rear", "right_rear"}
    assert check_drives(cut_in) == len(rows) * cut_in.steps.num_rows
    filled = {g: cut_in.steps.column(f"vehicle_{g}").null_count for g in rows}
    assert filled["ego"] == 0 and any(n < cut_in.steps.num_rows for n in filled.values())


def test_kinematics_rows_are_the_observed_vehicles(kinematics: Any) -> None:
    rows = kinematics.spec.vehicle_rows
    assert rows == ("ego", "v1", "v2", "v3", "v4")
    assert check_drives(kinematics) == 5 * kinematics.steps.num_rows
    ids = {v for g in rows[1:] for v in kinematics.steps.column(f"vehicle_{g}").to_pylist()}
    assert len(ids - {None}) >= 4  # rows are filled by several different cars over time


def test_a_lidar_records_no_row_ids() -> None:
    """A lidar's rows are angular sectors, not vehicles (an occupancy grid is refused
    outright, as an image): no ids per row, said once, the scene kept."""
    from recorder.record import describe_env, ids_notice

    spec = describe_env("highway-fast-v0", {"observation": {"type": "LidarObservation"}})
    assert spec.scene and spec.vehicle_rows == ()
    notice = ids_notice(spec)
    assert notice is not None and "does not list vehicles by row" in notice
    assert ids_notice(describe_env("car-following-v0", {})) is None
