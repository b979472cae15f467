"""cut-in-v0: gymnasium's checker, the observation on hand-built scenes, the reward on
hand-worked states, and cut-ins that really happen."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from recorder.envs import register_envs
from recorder.envs.cut_in import ENV_ID, FEATURES, CutInEnv, CutterVehicle

register_envs()


def make(**config) -> CutInEnv:
    env = gym.make(ENV_ID, config=config)
    env.reset(seed=0)
    return env.unwrapped


def place(env: CutInEnv, ego: tuple, others: list[tuple]) -> None:
    """A hand-built scene: (lane, x [m], speed [m/s], heading [rad]) per vehicle."""
    vehicles = [v for v in env.road.vehicles if v is not env.vehicle]
    assert len(vehicles) >= len(others)
    placed = [env.vehicle, *vehicles[: len(others)]]
    for v, (lane, x, speed, heading) in zip(placed, [ego, *others], strict=True):
        ln = env.road.network.get_lane(("0", "1", lane))
        v.position = ln.position(x, 0.0)
        v.speed, v.heading = speed, heading
        v.lane_index = v.target_lane_index = ("0", "1", lane)
        v.lane = ln
    env.road.vehicles = placed


def obs(env: CutInEnv) -> dict[str, float]:
    return dict(zip(FEATURES, env.observation_type.observe().tolist(), strict=True))


def test_check_env_passes() -> None:
    check_env(gym.make(ENV_ID).unwrapped, skip_render_check=True)


def test_spaces_names_and_defaults() -> None:
    env = make()
    assert env.observation_space.shape == (12,) and env.action_space.n == 5
    assert env.scenario_actions() == ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
    assert [f.name for f in env.scenario_features()] == list(FEATURES)
    assert env.config["lanes_count"] == 3 and env.config["reward"] == "safe-gap"
    assert env.vehicle.target_speeds.tolist() == [0.0, 5.0, 10.0, 15.0, 20.0, 25.0]
    assert env.vehicle.lane_index[2] == 1


def test_observation_of_a_hand_built_scene() -> None:
    env = make()
    ego_len = env.vehicle.LENGTH
    place(
        env,
        (1, 100.0, 25.0, 0.0),
        [
            (1, 130.0, 20.0, 0.0),  # leader, 30 m ahead (centres)
            (0, 110.0, 24.0, 0.1),  # left, ahead, heading right: cutting in
            (2, 90.0, 26.0, 0.0),  # right, behind
        ],
    )
    o = obs(env)
    assert o["ego_vx"] == pytest.approx(25.0) and o["lane"] == 1.0
    assert o["front_d"] == pytest.approx(30.0 - ego_len, abs=1e-4)
    assert o["front_dv"] == pytest.approx(-5.0, abs=1e-5)
    assert o["left_d"] == pytest.approx(10.0 - ego_len, abs=1e-4)
    assert o["left_vy"] == pytest.approx(24.0 * np.sin(0.1), abs=1e-5)  # towards the ego
    assert o["left_dv"] == pytest.approx(24.0 * np.cos(0.1) - 25.0, abs=1e-5)
    assert o["right_d"] == 100.0 and o["right_dv"] == 0.0  # nobody ahead: far, same speed
    assert o["right_rear_d"] == pytest.approx(10.0 - ego_len, abs=1e-4)
    assert o["left_rear_d"] == 100.0


def test_a_missing_lane_reads_blocked() -> None:
    env = make()
    place(env, (0, 100.0, 25.0, 0.0), [(1, 150.0, 25.0, 0.0)])
    o = obs(env)
    assert o["lane"] == 0.0
    assert (o["left_d"], o["left_dv"], o["left_vy"], o["left_rear_d"]) == (0.0, 0.0, 0.0, 0.0)
    assert o["right_d"] == pytest.approx(50.0 - env.vehicle.LENGTH, abs=1e-4)


def test_reward_on_hand_worked_states() -> None:
    """r = 1.0 r_c + 0.42 r_d + 0.16 r_v + 0.2 r_l, safe-gap r_d by default."""
    env = make()
    place(env, (1, 100.0, 25.0, 0.0), [(1, 113.0, 25.0, 0.0)])  # gap 13 - 5 = 8 m
    env.observation_type.observe()
    lane_left = env.action_type.actions_indexes["LANE_LEFT"]
    idle = env.action_type.actions_indexes["IDLE"]
    d = 13.0 - env.vehicle.LENGTH
    terms = env._rewards(lane_left)
    assert terms == pytest.approx(
        {"r_c": 0.0, "r_d": -1 / (d + 1), "r_v": 10 / 15, "r_l": -1.0}, abs=1e-6
    )
    want = 0.42 * (-1 / (d + 1)) + 0.16 * (10 / 15) - 0.2
    assert env._reward(lane_left) == pytest.approx(want, abs=1e-6)
    assert env._rewards(idle)["r_l"] == 0.0
    paper = make(reward="paper")
    place(paper, (1, 100.0, 25.0, 0.0), [(1, 108.0, 25.0, 0.0)])  # gap 3 m: free in Eq. 5b
    paper.observation_type.observe()
    assert paper._rewards(idle)["r_d"] == 0.0


def test_cutters_cut_in_within_seconds() -> None:
    """With the ego holding its lane, a cutter becomes the vehicle ahead of it within 3 s
    in a good share of seeded episodes, at a short gap."""
    env = gym.make(ENV_ID)
    base = env.unwrapped
    idle = base.action_type.actions_indexes["IDLE"]
    gaps = []
    for seed in range(20):
        o, _ = env.reset(seed=seed)
        for _ in range(3):
            front, _ = base.road.neighbour_vehicles(base.vehicle, base.vehicle.lane_index)
            if isinstance(front, CutterVehicle):
                gaps.append(float(o[FEATURES.index("front_d")]))
                break
            o, *_ = env.step(idle)
    assert len(gaps) >= 5, f"only {len(gaps)} of 20 episodes had a cut-in within 3 s"
    assert max(gaps) < 20.0


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"lanes_count": 2}, "3 lanes"),
        ({"cutin_probability": 0.5}, "did you mean 'cut_in_probability'"),
        ({"cut_in_probability": 2.0}, "cut_in_probability"),
        ({"action": {"lateral": False}}, "with lane changes"),
        ({"reward_weights": {"collision": 1, "distance": 1, "speed": 1}}, "lane_change"),
    ],
)
def test_bad_config_is_an_error(config: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gym.make(ENV_ID, config=config)
