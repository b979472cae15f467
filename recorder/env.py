"""``car-following-v0``: the paper's car-following task on highway-env.

One lane, two other vehicles, 15 Hz simulation, 1 Hz policy, 40 s episodes: the setup
the paper's authors published. The ego observes ``[d, ego_vx, ego_vy, front_vx,
front_vy]`` (:data:`recorder.names.FEATURES`) and chooses Slower, Idle or Faster.

Conventions:

- ``d`` is the bumper-to-bumper gap along the lane to the nearest vehicle ahead in the
  ego's lane [m]. It is negative when the bodies overlap, which only happens on a
  collision, and is clipped to ``[-sensor_range, sensor_range]``.
- With no leader within ``sensor_range`` (default 100 m), ``d = sensor_range`` and the
  leader's velocity equals the ego's: a free road reads as a far leader at our speed,
  which asks for no reaction.
- Velocities are in the road frame (along and across the lane) [m/s], clipped to
  highway-env's ``[-40, 40]``.
- The ego's target speeds are 0 to 30 m/s in steps of 5 m/s. highway-env's default
  [20, 25, 30] m/s cannot go below 20 m/s, so an ego behind a slower leader rams it
  however often it brakes; from 0 m/s the ego can match any leader. The step sets the
  braking authority: at a 1 Hz policy, each Slower lowers the set-point one step, so
  2.5 m/s steps shed only about 2.5 m/s per second. Measured here, all 5 crashes in
  100 episodes of a safe-gap DQN with 2.5 m/s steps came in the first 5 s, braking all
  the way behind a leader that slowed from 22.5 to 18 m/s; 5 m/s steps double the
  authority.
"""

from __future__ import annotations

import difflib
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from highway_env import utils
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.highway_env import HighwayEnv
from highway_env.vehicle.kinematics import Vehicle

from recorder.names import FEATURES
from recorder.reward import RewardConfig, reward_terms, total_reward

TARGET_SPEEDS: tuple[float, ...] = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0)
"""The ego's cruise-control set-points [m/s]: 0 to 30 in steps of 5."""

SENSOR_RANGE = 100.0
"""Default range within which a leader is seen [m]."""

# highway-env keys whose meaning this env replaces; setting them is an error, not a no-op.
_REMOVED_KEYS = (
    "observation",
    "collision_reward",
    "right_lane_reward",
    "high_speed_reward",
    "lane_change_reward",
    "reward_speed_range",
    "normalize_reward",
)


def leader_state(env: HighwayEnv, sensor_range: float) -> tuple[float, np.ndarray, Any]:
    """The gap [m] to the leader, its road-frame velocity [m/s] and the leader itself.

    With no leader within range: ``(sensor_range, ego velocity, None)``.
    """
    ego = env.vehicle
    road = env.road
    lane = road.network.get_lane(ego.lane_index)
    ego_v = road_velocity(ego, lane)
    front, _ = road.neighbour_vehicles(ego, ego.lane_index)
    if front is None:
        return sensor_range, ego_v, None
    s_ego = lane.local_coordinates(ego.position)[0]
    s_front = lane.local_coordinates(front.position)[0]
    gap = s_front - s_ego - (front.LENGTH + ego.LENGTH) / 2.0
    if gap > sensor_range:
        return sensor_range, ego_v, None
    return float(gap), road_velocity(front, lane), front


def road_velocity(vehicle: Vehicle, lane: Any) -> np.ndarray:
    """``[vx, vy]`` of a vehicle along and across ``lane`` at its position [m/s]."""
    s = lane.local_coordinates(vehicle.position)[0]
    rel = vehicle.heading - lane.heading_at(s)
    return np.array([vehicle.speed * np.cos(rel), vehicle.speed * np.sin(rel)])


class CarFollowingObservation(ObservationType):
    """The 5-feature state of the paper, in :data:`FEATURES` order, float32."""

    def __init__(self, env: CarFollowingEnv, sensor_range: float) -> None:
        super().__init__(env)
        self.sensor_range = float(sensor_range)
        vmax = Vehicle.MAX_SPEED
        self.low = np.array([-self.sensor_range, -vmax, -vmax, -vmax, -vmax], dtype=np.float32)
        self.high = np.array([self.sensor_range, vmax, vmax, vmax, vmax], dtype=np.float32)

    def space(self) -> spaces.Box:
        return spaces.Box(low=self.low, high=self.high, shape=(len(FEATURES),), dtype=np.float32)

    def observe(self) -> np.ndarray:
        env = self.env
        if env.road is None or env.vehicle is None:
            return np.zeros(len(FEATURES), dtype=np.float32)
        gap, front_v, _ = leader_state(env, self.sensor_range)
        lane = env.road.network.get_lane(env.vehicle.lane_index)
        ego_v = road_velocity(env.vehicle, lane)
        obs = np.array([gap, ego_v[0], ego_v[1], front_v[0], front_v[1]], dtype=np.float64)
        self.last = np.clip(obs, self.low, self.high).astype(np.float32)
        return self.last


class CarFollowingEnv(HighwayEnv):
    """The paper's car-following env; reward Eq. 4-5 on the state after the action.

    Config keys beyond highway-env's rendering and timing keys:

    - ``reward``: ``"paper"`` or ``"safe-gap"``;
    - ``reward_weights``: ``{"collision": 0.42, "distance": 0.42, "speed": 0.16}`` (Eq. 4);
    - ``gap_range``: ``[5, 10]`` m (Eq. 5b); ``speed_range``: ``[15, 30]`` m/s (Eq. 5c);
    - ``sensor_range``: 100 m;
    - ``other_speed_range``: ``None`` (highway-env's 21-24 m/s) or ``[low, high]`` m/s, the
      initial and target speed of the other vehicles, e.g. ``[12, 18]`` for slow traffic.

    Unknown keys raise ``ValueError``: a misspelled weight must never silently be 0.
    """

    ACTION_CONFIG_KEYS: ClassVar[frozenset[str]] = frozenset(
        {"type", "longitudinal", "lateral", "target_speeds"}
    )

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        for key in _REMOVED_KEYS:
            config.pop(key, None)
        utils.update_config(
            config,
            {
                "action": {
                    "type": "DiscreteMetaAction",
                    "longitudinal": True,
                    "lateral": False,
                    "target_speeds": list(TARGET_SPEEDS),
                },
                "lanes_count": 1,
                "vehicles_count": 2,
                "vehicles_density": 1,
                "simulation_frequency": 15,
                "policy_frequency": 1,
                "duration": 40,
                "reward": "paper",
                "reward_weights": {"collision": 0.42, "distance": 0.42, "speed": 0.16},
                "gap_range": [5.0, 10.0],
                "speed_range": [15.0, 30.0],
                "sensor_range": SENSOR_RANGE,
                "other_speed_range": None,
            },
        )
        return config

    def configure(self, config: dict | None) -> None:
        if config:
            validate_config_keys(config, self.default_config())
            if "action" in config:  # a partial action dict refines the current one
                config = {**config, "action": {**self.config["action"], **config["action"]}}
        super().configure(config)
        self._validate()

    def _validate(self) -> None:
        c = self.config
        if set(c["reward_weights"]) != {"collision", "distance", "speed"}:
            raise ValueError(
                "reward_weights must have exactly the keys collision, distance, speed; "
                f"got {sorted(c['reward_weights'])}"
            )
        self.reward_config = RewardConfig.from_env_config(c)
        action = c["action"]
        extra = set(action) - self.ACTION_CONFIG_KEYS
        if extra:
            raise ValueError(
                f"unknown action config keys {sorted(extra)}; "
                f"allowed: {sorted(self.ACTION_CONFIG_KEYS)}"
            )
        if (
            action.get("type") != "DiscreteMetaAction"
            or action.get("lateral", True)
            or not action.get("longitudinal", True)
        ):
            raise ValueError(
                "car-following-v0 takes a longitudinal-only DiscreteMetaAction "
                "(type 'DiscreteMetaAction', lateral False)"
            )
        speeds = np.asarray(action.get("target_speeds", TARGET_SPEEDS), dtype=float)
        steps = np.diff(speeds)
        if speeds.ndim != 1 or speeds.size < 2 or not np.allclose(steps, steps[0]) or steps[0] <= 0:
            raise ValueError(
                "action.target_speeds must be at least 2 increasing, evenly spaced speeds [m/s] "
                f"(highway-env assumes even spacing), got {speeds.tolist()}"
            )
        if not float(c["sensor_range"]) > 0:
            raise ValueError(f"sensor_range must be > 0 m, got {c['sensor_range']}")
        osr = c["other_speed_range"]
        if osr is not None and not (len(osr) == 2 and 0 <= float(osr[0]) <= float(osr[1])):
            raise ValueError(f"other_speed_range must be None or [low, high] m/s, got {osr}")
        if int(c["lanes_count"]) < 1 or int(c["vehicles_count"]) < 0:
            raise ValueError("lanes_count must be >= 1 and vehicles_count >= 0")

    def define_spaces(self) -> None:
        self.observation_type = CarFollowingObservation(self, self.config["sensor_range"])
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        osr = self.config["other_speed_range"]
        if osr is None:
            return
        for v in self.road.vehicles:
            if v not in self.controlled_vehicles:
                v.speed = v.target_speed = float(self.np_random.uniform(osr[0], osr[1]))

    def features(self) -> np.ndarray:
        """The current state in :data:`FEATURES` order (float32)."""
        return self.observation_type.observe()

    def _rewards(self, action: Any) -> dict[str, float]:
        # step() has just observed the state after the action: reuse it
        obs = getattr(self.observation_type, "last", None)
        obs = self.features() if obs is None else obs
        return self._terms(obs)

    def _terms(self, obs: np.ndarray) -> dict[str, float]:
        d, v = float(obs[0]), float(obs[1])
        return reward_terms(d, v, bool(self.vehicle.crashed), self.reward_config)

    def _reward(self, action: Any) -> float:
        return total_reward(self._rewards(action), self.reward_config)

    def _info(self, obs: np.ndarray, action: Any = None) -> dict:
        terms = self._terms(obs)
        info = {
            "speed": float(self.vehicle.speed),
            "crashed": bool(self.vehicle.crashed),
            "action": action,
            "rewards": terms,
        }
        info.update(terms)
        return info

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed)


def validate_config_keys(config: dict, defaults: dict) -> None:
    """Raise ``ValueError`` naming each unknown key and its closest known key."""
    unknown = [k for k in config if k not in defaults]
    if not unknown:
        return
    hints = []
    for key in unknown:
        close = difflib.get_close_matches(key, list(defaults), n=1)
        hints.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    raise ValueError(
        f"unknown car-following-v0 config key(s): {', '.join(hints)}. "
        f"Known keys: {sorted(defaults)}"
    )
