"""``car-following-v0``: the paper's car-following task on highway-env.

One lane, two other vehicles, 15 Hz simulation, 1 Hz policy, 40 s episodes: the setup
the paper's authors published. The ego observes ``[d, ego_vx, ego_vy, front_vx,
front_vy]`` (:data:`FEATURES`) and chooses Slower, Idle or Faster.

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
  2.5 m/s steps shed only about 2.5 m/s per second, too little behind a braking leader
  (docs/scenarios.md); 5 m/s steps double the authority.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar, Final

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.observation import ObservationType
from highway_env.vehicle.kinematics import Vehicle

from recorder.envs.common import ShapdriveEnv, check_action, check_positive, check_reward_weights
from recorder.features import Bounds, FeatureSpec
from recorder.reward import REWARD_VARIANTS, RewardConfig, reward_terms, total_reward
from recorder.road import SENSOR_RANGE, leader_state, road_velocity

if TYPE_CHECKING:  # highway-env's alias of an action: int | np.ndarray (untyped)
    from highway_env.envs.common.action import Action

ENV_ID: Final[str] = "car-following-v0"

FEATURES: Final[tuple[str, ...]] = ("d", "ego_vx", "ego_vy", "front_vx", "front_vy")
"""The state of the paper's Sec. III-A, in observation order.

- ``d``: bumper-to-bumper longitudinal gap to the leader in the ego's lane [m];
- ``ego_vx``, ``ego_vy``: the ego's longitudinal and lateral velocity in the road frame [m/s];
- ``front_vx``, ``front_vy``: the leader's velocity in the road frame [m/s].
"""

ACTIONS: Final[tuple[str, ...]] = ("Slower", "Idle", "Faster")
"""The discrete actions, by index: highway-env's longitudinal DiscreteMetaAction
(``{0: "SLOWER", 1: "IDLE", 2: "FASTER"}``), named as in the paper."""

TARGET_SPEEDS: tuple[float, ...] = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0)
"""The ego's cruise-control set-points [m/s]: 0 to 30 in steps of 5."""


def feature_specs(sensor_range: float = SENSOR_RANGE) -> tuple[FeatureSpec, ...]:
    """The 5 features with their units and the ranges a what-if state may take: gaps within
    the sensor range [m], speeds within highway-env's +-40 m/s (outside them the network
    extrapolates). Their groups name the vehicle each describes: the gap and the leader's
    velocity its ``leader`` row, the ego's velocity its ``ego`` row."""
    vmax = float(Vehicle.MAX_SPEED)
    speed: Bounds = {"unit": "m/s", "low": -vmax, "high": vmax}
    return (
        FeatureSpec(
            "d",
            unit="m",
            low=0.0,
            high=float(sensor_range),
            description="bumper-to-bumper gap to the leader in the ego's lane "
            "(the sensor range when none is seen; negative only in a collision)",
            group="leader",
        ),
        FeatureSpec(
            "ego_vx", **speed, description="the ego's velocity along the lane", group="ego"
        ),
        FeatureSpec(
            "ego_vy", **speed, description="the ego's velocity across the lane", group="ego"
        ),
        FeatureSpec(
            "front_vx", **speed, description="the leader's velocity along the lane", group="leader"
        ),
        FeatureSpec(
            "front_vy", **speed, description="the leader's velocity across the lane", group="leader"
        ),
    )


class CarFollowingObservation(ObservationType):  # type: ignore[misc, unused-ignore]  # untyped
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


class CarFollowingEnv(ShapdriveEnv):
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

    ENV_ID: ClassVar[str] = ENV_ID
    OBSERVATION_KIND: ClassVar[str] = "car-following"

    @classmethod
    def own_config(cls) -> dict[str, object]:
        return {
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
        }

    def _validate(self) -> None:
        c = self.config
        check_reward_weights(c["reward_weights"], ("collision", "distance", "speed"))
        self.reward_config = RewardConfig.from_env_config(c)
        check_action(c["action"], ENV_ID, lateral=False)
        check_positive(c, "sensor_range")
        osr = c["other_speed_range"]
        if osr is not None and not (len(osr) == 2 and 0 <= float(osr[0]) <= float(osr[1])):
            raise ValueError(f"other_speed_range must be None or [low, high] m/s, got {osr}")
        if int(c["lanes_count"]) < 1 or int(c["vehicles_count"]) < 0:
            raise ValueError("lanes_count must be >= 1 and vehicles_count >= 0")

    def make_observation(self) -> CarFollowingObservation:
        return CarFollowingObservation(self, self.config["sensor_range"])

    def _create_vehicles(self) -> None:
        super()._create_vehicles()
        osr = self.config["other_speed_range"]
        if osr is None:
            return
        for v in self.road.vehicles:
            if v not in self.controlled_vehicles:
                v.speed = v.target_speed = float(self.np_random.uniform(osr[0], osr[1]))

    def scenario_features(self) -> tuple[FeatureSpec, ...]:
        """The names the recorder writes (see :mod:`recorder.scenario`)."""
        return feature_specs(self.config["sensor_range"])

    def scenario_actions(self) -> tuple[str, ...]:
        return ACTIONS

    def scenario_rows(self) -> dict[str, Vehicle | None]:
        """The vehicle each group of features describes now (None: no leader in range)."""
        _, _, leader = leader_state(self, float(self.config["sensor_range"]))
        return {"ego": self.vehicle, "leader": leader}

    @staticmethod
    def rescore(next_states: Sequence[np.ndarray], crashed: Sequence[bool]) -> dict[str, float]:
        """The return of a drive under each reward variant, from the states after each
        action: the reward does not change the dynamics, so one drive can be scored by
        Eq. 5 as published and by ``safe-gap``."""
        out = {}
        for variant in REWARD_VARIANTS:
            cfg = RewardConfig(variant=variant)
            out[variant] = sum(
                total_reward(reward_terms(float(x[0]), float(x[1]), bool(c), cfg), cfg)
                for x, c in zip(next_states, crashed, strict=True)
            )
        return out

    def _terms(self, obs: np.ndarray, action: Action | None) -> dict[str, float]:
        d, v = float(obs[0]), float(obs[1])
        return reward_terms(d, v, bool(self.vehicle.crashed), self.reward_config)
