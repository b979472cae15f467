"""Names made from the scenario: Kinematics rows and columns, action types' own names,
units and ranges; and the envs shapdrive refuses, with the reason."""

from __future__ import annotations

import numpy as np
import pytest

from recorder.features import FeatureSpec
from recorder.record import describe_env
from recorder.scenario import ScenarioError, ScenarioSpec, check_names, make_env


def test_kinematics_names_follow_sb3_flattening() -> None:
    """highway-fast-v0's default observation: 5 rows x [presence, x, y, vx, vy], flattened
    row-major, as SB3's FlattenExtractor does: obs.reshape(-1)[k] is feature k."""
    spec = describe_env("highway-fast-v0", {})
    rows = ["ego", "v1", "v2", "v3", "v4"]
    cols = ["presence", "x", "y", "vx", "vy"]
    assert spec.feature_names == tuple(f"{r}_{c}" for r in rows for c in cols)
    assert spec.actions == ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
    assert spec.observation == {"type": "Kinematics", "shape": [5, 5]}
    assert spec.groups == {r: [f"{r}_{c}" for c in cols] for r in rows}
    by = {f.name: f for f in spec.features}
    # normalised columns carry the physical range they map onto (highway-env's defaults)
    assert (by["v1_x"].low, by["v1_x"].high) == (-1.0, 1.0)
    assert by["v1_x"].physical == {"unit": "m", "low": -200.0, "high": 200.0}
    assert by["v2_vx"].physical == {"unit": "m/s", "low": -80.0, "high": 80.0}
    assert by["ego_y"].physical["high"] == 12.0  # 3 lanes of 4 m
    assert by["v3_presence"].physical is None and by["v3_presence"].high == 1.0
    assert "relative to the ego" in by["v1_x"].description
    assert "relative" not in by["ego_x"].description
    assert spec.reward_terms == (
        "collision_reward",
        "right_lane_reward",
        "high_speed_reward",
        "on_road_reward",
    )
    # the names index the flattened observation the env returns
    env = make_env("highway-fast-v0")
    obs, _ = env.reset(seed=3)
    flat = obs.reshape(-1)
    assert flat[spec.feature_names.index("ego_presence")] == 1.0
    assert flat[spec.feature_names.index("v1_x")] == obs[1, 1]


def test_kinematics_config_changes_the_names() -> None:
    config = {
        "observation": {
            "type": "Kinematics",
            "vehicles_count": 3,
            "features": ["presence", "x", "vx", "cos_h"],
            "normalize": False,
        },
        "action": {"type": "DiscreteMetaAction", "lateral": False},
    }
    spec = describe_env("highway-fast-v0", config)
    assert spec.feature_names[:5] == ("ego_presence", "ego_x", "ego_vx", "ego_cos_h", "v1_presence")
    assert len(spec.features) == 12
    by = {f.name: f for f in spec.features}
    assert by["v1_x"].unit == "m" and by["v1_x"].physical is None and by["v1_x"].low is None
    assert (by["v2_cos_h"].low, by["v2_cos_h"].high) == (-1.0, 1.0)
    assert spec.actions == ("SLOWER", "IDLE", "FASTER")


def test_car_following_keeps_its_names() -> None:
    spec = describe_env("car-following-v0", {})
    assert spec.feature_names == ("d", "ego_vx", "ego_vy", "front_vx", "front_vy")
    assert spec.actions == ("Slower", "Idle", "Faster")
    assert [f.unit for f in spec.features] == ["m", "m/s", "m/s", "m/s", "m/s"]
    assert (spec.features[0].low, spec.features[0].high) == (0.0, 100.0)
    assert spec.reward_terms == ("r_c", "r_d", "r_v") and spec.dt == 1.0 and spec.scene


def test_any_box_env_gets_generic_names() -> None:
    spec = describe_env("CartPole-v1", {})
    assert spec.feature_names == ("obs_0", "obs_1", "obs_2", "obs_3")
    assert spec.actions == ("action_0", "action_1")
    assert spec.features[0].low == pytest.approx(-4.8) and spec.features[1].low is None
    assert not spec.scene and spec.dt == pytest.approx(0.02)


def test_metadata_round_trip() -> None:
    spec = describe_env("highway-fast-v0", {})
    back = ScenarioSpec.from_metadata(spec.to_metadata())
    assert back == spec
    assert all(isinstance(v, str) for v in spec.to_metadata().values())


@pytest.mark.parametrize(
    ("env_id", "config", "message"),
    [
        ("highway-fsat-v0", {}, "not registered.*'highway-fast-v0'"),
        ("highway-fast-v0", {"lanes_cont": 2}, "did you mean 'lanes_count'"),
        (
            "highway-fast-v0",
            {"observation": {"type": "Kinematics", "vehicle_count": 3}},
            "did you mean 'vehicles_count'",
        ),
        ("car-following-v0", {"rewrd": "paper"}, "did you mean 'reward'"),
        (
            "highway-fast-v0",
            {"observation": {"type": "OccupancyGrid"}},
            "not an image",
        ),
        ("parking-v0", {}, "not a Box"),
        ("highway-fast-v0", {"action": {"type": "ContinuousAction"}}, "not Discrete"),
    ],
)
def test_envs_shapdrive_refuses(env_id: str, config: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        describe_env(env_id, config)


def test_names_must_be_identifiers() -> None:
    with pytest.raises(ScenarioError, match="not an identifier"):
        check_names(["ego.x"], "feature")
    with pytest.raises(ScenarioError, match="reserved"):
        check_names(["step"], "feature")
    with pytest.raises(ScenarioError, match="twice"):
        check_names(["a", "a"], "feature")
    with pytest.raises(ScenarioError, match="used twice"):
        ScenarioSpec("x", {}, (FeatureSpec("q_A"),), ("A",))


def test_feature_label() -> None:
    f = FeatureSpec("v1_x", low=-1.0, high=1.0, physical={"unit": "m", "low": -200, "high": 200})
    assert f.label() == "v1_x [normalised: -1..1 = -200..200 m]"
    assert FeatureSpec("d", unit="m").label() == "d [m]"
    assert np.isfinite(FeatureSpec.from_dict(f.to_dict()).low)
