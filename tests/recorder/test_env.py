"""car-following-v0: spaces, registration, config validation, observations in built scenes."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from recorder.envs import register_envs
from recorder.envs.car_following import (
    ENV_ID,
    FEATURES,
    SENSOR_RANGE,
    TARGET_SPEEDS,
    CarFollowingEnv,
)

register_envs()


def make(**config) -> CarFollowingEnv:
    env = gym.make(ENV_ID, config=config)
    env.reset(seed=0)
    return env.unwrapped


def place(
    env: CarFollowingEnv, ego_x: float, ego_v: float, others: list[tuple[float, float]]
) -> None:
    """A hand-built scene on the single lane: the ego and other vehicles at (x [m], v [m/s])."""
    ego = env.vehicle
    ego.position = np.array([ego_x, 0.0])
    ego.speed = ego.target_speed = ego_v
    ego.heading = 0.0
    kept = [v for v in env.road.vehicles if v is not ego][: len(others)]
    assert len(kept) == len(others)
    for v, (x, speed) in zip(kept, others, strict=True):
        v.position = np.array([x, 0.0])
        v.speed = v.target_speed = speed
        v.heading = 0.0
    env.road.vehicles = [ego, *kept]


def test_check_env_passes() -> None:
    env = gym.make(ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)


def test_registration_is_idempotent() -> None:
    register_envs()
    register_envs()
    assert ENV_ID in gym.registry and "cut-in-v0" in gym.registry


def _fresh(code: str) -> None:
    """Run ``code`` in a fresh interpreter that turns every warning into an error."""
    r = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr


def test_importing_recorder_registers_nothing() -> None:
    """``import recorder`` has no side effects: a fresh interpreter sees no shapdrive env
    until :mod:`recorder.envs` is imported (which every env the package builds does)."""
    _fresh(
        "import gymnasium as gym, recorder, recorder.qnet, recorder.scenario; "
        "assert not {'car-following-v0', 'cut-in-v0'} & set(gym.registry), 'registered'; "
        "from recorder.scenario import make_env; make_env('car-following-v0', {}); "
        "assert 'car-following-v0' in gym.registry"
    )


def test_importing_recorder_envs_registers_both() -> None:
    """As highway-env does: importing the envs package registers its ids, twice is once."""
    _fresh(
        "import gymnasium as gym, importlib, recorder.envs; "
        "assert {'car-following-v0', 'cut-in-v0'} <= set(gym.registry); "
        "importlib.reload(recorder.envs); recorder.envs.register_envs()"
    )


def test_gymnasium_module_id_form_makes_both() -> None:
    """``gym.make("recorder.envs:<id>")`` imports the module, then makes the id."""
    _fresh(
        "import gymnasium as gym; "
        "a = gym.make('recorder.envs:car-following-v0'); b = gym.make('recorder.envs:cut-in-v0'); "
        "assert type(a.unwrapped).__name__ == 'CarFollowingEnv', a.unwrapped; "
        "assert type(b.unwrapped).__name__ == 'CutInEnv', b.unwrapped"
    )


def test_an_id_registered_first_elsewhere_is_kept() -> None:
    """Another path registered the id first: importing the package neither warns nor
    replaces it."""
    _fresh(
        "import gymnasium as gym; "
        "gym.register(id='car-following-v0', entry_point='recorder.envs.cut_in:CutInEnv'); "
        "import recorder.envs; "
        "assert gym.spec('car-following-v0').entry_point == 'recorder.envs.cut_in:CutInEnv'; "
        "assert gym.spec('cut-in-v0').entry_point == 'recorder.envs.cut_in:CutInEnv'"
    )


def test_spaces_and_defaults() -> None:
    env = make()
    assert env.observation_space.shape == (len(FEATURES),)
    assert env.observation_space.dtype == np.float32
    assert env.action_space.n == 3
    c = env.config
    assert (c["lanes_count"], c["vehicles_count"]) == (1, 2)
    assert (c["simulation_frequency"], c["policy_frequency"], c["duration"]) == (15, 1, 40)
    assert c["reward_weights"] == {"collision": 0.42, "distance": 0.42, "speed": 0.16}
    assert TARGET_SPEEDS[0] == 0.0 and TARGET_SPEEDS[-1] == 30.0 and len(TARGET_SPEEDS) == 7
    assert list(env.vehicle.target_speeds) == list(TARGET_SPEEDS)


def test_safe_gap_variant_through_gym_make() -> None:
    env = gym.make(ENV_ID, config={"reward": "safe-gap"})
    assert env.unwrapped.reward_config.variant == "safe-gap"


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"rewrd": "paper"}, "did you mean 'reward'"),
        ({"reward": "tailgate"}, "unknown reward variant"),
        ({"reward_weights": {"collision": 1.0, "distanse": 0.5, "speed": 0.1}}, "reward_weights"),
        ({"collision_reward": -1}, "unknown car-following-v0 config key"),
        ({"observation": {"type": "Kinematics"}}, "unknown car-following-v0 config key"),
        ({"action": {"type": "DiscreteMetaAction", "lateral": True}}, "longitudinal-only"),
        ({"action": {"type": "DiscreteMetaAction", "target_speeds": [0, 5, 20]}}, "evenly spaced"),
        ({"sensor_range": 0}, "sensor_range"),
    ],
)
def test_bad_config_is_an_error(config: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        gym.make(ENV_ID, config=config)


def test_bad_config_on_reset_is_an_error() -> None:
    env = gym.make(ENV_ID)
    with pytest.raises(ValueError, match="did you mean 'duration'"):
        env.reset(seed=0, options={"config": {"duraton": 10}})


def test_observation_with_leader() -> None:
    env = make()
    place(env, ego_x=100.0, ego_v=20.0, others=[(120.0, 22.0), (200.0, 25.0)])
    obs = env.features()
    # bumper to bumper: 120 - 100 - (5 + 5) / 2 = 15 m
    np.testing.assert_allclose(obs, [15.0, 20.0, 0.0, 22.0, 0.0], atol=1e-5)


def test_observation_in_road_frame() -> None:
    env = make()
    place(env, ego_x=100.0, ego_v=20.0, others=[(140.0, 22.0)])
    env.vehicle.heading = 0.1
    obs = env.features()
    np.testing.assert_allclose(obs[1:3], [20 * np.cos(0.1), 20 * np.sin(0.1)], atol=1e-5)


def test_observation_without_leader() -> None:
    env = make()
    place(env, ego_x=100.0, ego_v=18.0, others=[])
    np.testing.assert_allclose(env.features(), [SENSOR_RANGE, 18.0, 0.0, 18.0, 0.0], atol=1e-5)


def test_leader_beyond_sensor_range_reads_as_absent() -> None:
    env = make(sensor_range=50.0)
    place(env, ego_x=100.0, ego_v=18.0, others=[(170.0, 25.0)])
    np.testing.assert_allclose(env.features(), [50.0, 18.0, 0.0, 18.0, 0.0], atol=1e-5)


def test_vehicle_behind_is_not_a_leader() -> None:
    env = make()
    place(env, ego_x=100.0, ego_v=18.0, others=[(80.0, 25.0)])
    assert env.features()[0] == pytest.approx(SENSOR_RANGE)


def test_just_collided() -> None:
    env = make()
    # ego at 25 m/s, 1 m behind a leader at 15 m/s: contact within the step
    place(env, ego_x=100.0, ego_v=25.0, others=[(106.0, 15.0)])
    obs, reward, terminated, truncated, info = env.step(1)
    assert info["crashed"] and terminated and not truncated
    assert info["r_c"] == -1.0
    assert obs[0] <= 0.5  # in contact: no gap left
    expected = 0.42 * -1.0 + 0.42 * info["r_d"] + 0.16 * info["r_v"]
    assert reward == pytest.approx(expected)


def test_reward_is_eq5_on_the_state_after_the_action() -> None:
    env = make()
    # both at 20 m/s, 7 m apart: the gap stays inside 5 < d < 10 for one step
    place(env, ego_x=100.0, ego_v=20.0, others=[(112.0, 20.0)])
    obs, reward, terminated, _, info = env.step(1)
    d, v = float(obs[0]), float(obs[1])
    assert 5.0 < d < 10.0 and not terminated
    assert info["r_d"] == pytest.approx(-1.0 / (d + 1.0), rel=1e-6)
    assert info["r_v"] == pytest.approx((v - 15.0) / 15.0, rel=1e-6)
    assert reward == pytest.approx(0.42 * info["r_d"] + 0.16 * info["r_v"], rel=1e-6)


def test_truncates_at_duration() -> None:
    env = gym.make(ENV_ID, config={"duration": 3})
    env.reset(seed=0)
    place(env.unwrapped, ego_x=100.0, ego_v=10.0, others=[])
    flags = [env.step(1)[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_target_speeds_reach_below_a_slow_leader() -> None:
    """The default [20, 25, 30] m/s rams a 12 m/s leader while braking; ours stops short."""
    outcomes = {}
    for speeds in ([20.0, 25.0, 30.0], list(TARGET_SPEEDS)):
        env = make(action={"type": "DiscreteMetaAction", "target_speeds": speeds})
        place(env, ego_x=100.0, ego_v=20.0, others=[(160.0, 12.0)])
        crashed = False
        for _ in range(40):
            *_, terminated, truncated, info = env.step(0)  # Slower, always
            crashed |= info["crashed"]
            if terminated or truncated:
                break
        outcomes[speeds[0]] = (crashed, env.vehicle.target_speed)
    assert outcomes[20.0] == (True, 20.0)  # crashed at the lowest set-point
    assert outcomes[0.0][0] is False


def test_same_seed_same_traffic() -> None:
    a, b = gym.make(ENV_ID), gym.make(ENV_ID)
    oa, _ = a.reset(seed=123)
    ob, _ = b.reset(seed=123)
    np.testing.assert_array_equal(oa, ob)
    for act in [0, 1, 2, 2, 1, 0]:
        np.testing.assert_array_equal(a.step(act)[0], b.step(act)[0])


def test_version1_specs_are_car_followings() -> None:
    """Version-1 files are completed from a frozen copy of car-following's features
    (recorder/schema.py): it must still describe the env as it is, but for the groups
    (the vehicle each feature describes), which version 4 added."""
    from recorder.envs.car_following import feature_specs
    from recorder.schema import version1_feature_specs

    for sensor in (100.0, 60.0):
        now = [f.to_dict() for f in feature_specs(sensor)]
        assert [d.pop("group") for d in now] == ["leader", "ego", "ego", "leader", "leader"]
        assert version1_feature_specs(sensor) == now
