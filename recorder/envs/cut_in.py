"""``cut-in-v0``: vehicles in the adjacent lanes cut in close in front of the ego.

Three lanes; the ego starts in the middle one at 25 m/s with highway-env's full
DiscreteMetaAction (``LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER``). In each adjacent
lane, with probability ``cut_in_probability``, a *cutter* starts 3-20 m ahead of the ego
behind a slow blocker; its MOBIL, made aggressive (politeness 0, any gain, any braking it
imposes on the ego while the gap behind it stays at least ``cutter_min_gap``), cuts into
the ego's lane in the first seconds. Background traffic (IDM with MOBIL) fills the rest.

The state is designed like the paper's: 12 named features in physical units, few enough
for exact SHAP (2^12 coalitions). ``ego_vx`` [m/s] is the ego's speed along its lane,
``lane`` its lane index (0 is the leftmost); ``front_d`` [m] and ``front_dv`` [m/s] are the
gap to the nearest vehicle ahead in the ego's lane (highway-env counts a vehicle within 1 m
of the lane's edge as in it) and its speed relative to the ego (positive: pulling away);
``left_d``, ``left_dv`` and ``left_vy`` the same in the left lane, with the lateral speed
towards the ego's lane [m/s] (positive: cutting in), and ``right_*`` likewise;
``left_rear_d``, ``right_rear_d`` [m] the gaps from the nearest vehicle behind, what a lane
change has to respect. With no vehicle within ``sensor_range`` (100 m) a gap reads
``sensor_range`` and the relative speeds 0; where there is no lane, gaps read 0 (blocked).

The reward is Eq. 4-5 with the safe-gap distance term by default (``reward`` "paper" gives
Eq. 5b as published), plus ``r_l = -1`` for a lane-change action, on the state after the
action: ``r = 1.0 r_c + 0.42 r_d + 0.16 r_v + 0.2 r_l``. Eq. 4's distance and speed weights
are kept; the collision and lane-change weights were chosen on the variants that
docs/scenarios.md lists.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar, Final

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.observation import ObservationType
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from recorder.envs.common import ShapdriveEnv, check_action, check_positive, check_reward_weights
from recorder.features import Bounds, FeatureSpec
from recorder.reward import RewardConfig, lane_term, reward_terms
from recorder.road import SENSOR_RANGE, gap_between, road_velocity

if TYPE_CHECKING:  # highway-env's aliases (untyped): (from, to, index) and int | np.ndarray
    from highway_env.envs.common.action import Action
    from highway_env.road.road import LaneIndex

ENV_ID: Final[str] = "cut-in-v0"

FEATURES: Final[tuple[str, ...]] = (
    "ego_vx",
    "lane",
    "front_d",
    "front_dv",
    "left_d",
    "left_dv",
    "left_vy",
    "right_d",
    "right_dv",
    "right_vy",
    "left_rear_d",
    "right_rear_d",
)

TARGET_SPEEDS: tuple[float, ...] = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0)
"""The ego's set-points [m/s]: from 0, as car-following's, it can match any leader; up to
25 m/s, the speed IDM/MOBIL aims at here (a speed limit): with 30 m/s allowed, the DQN
drove faster and crashed more often (docs/scenarios.md, cut-in-v0)."""

LANE_ACTIONS = ("LANE_LEFT", "LANE_RIGHT")


def feature_specs(sensor_range: float = SENSOR_RANGE, lanes: int = 3) -> tuple[FeatureSpec, ...]:
    vmax = float(Vehicle.MAX_SPEED)
    gap: Bounds = {"unit": "m", "low": 0.0, "high": float(sensor_range)}
    rel: Bounds = {"unit": "m/s", "low": -2 * vmax, "high": 2 * vmax}
    lat: Bounds = {"unit": "m/s", "low": -vmax, "high": vmax}
    out = [
        FeatureSpec(
            "ego_vx",
            unit="m/s",
            low=-vmax,
            high=vmax,
            description="the ego's speed along its lane",
            group="ego",
        ),
        FeatureSpec(
            "lane",
            unit="1",
            low=0.0,
            high=float(lanes - 1),
            description="the ego's lane index (0 is the leftmost)",
            group="ego",
        ),
        FeatureSpec(
            "front_d",
            **gap,
            description="gap to the nearest vehicle ahead in the lane",
            group="front",
        ),
        FeatureSpec(
            "front_dv",
            **rel,
            description="its speed relative to the ego's (+: away)",
            group="front",
        ),
    ]
    for side in ("left", "right"):
        out += [
            FeatureSpec(
                f"{side}_d",
                **gap,
                description=f"gap to the nearest vehicle ahead, {side} lane",
                group=side,
            ),
            FeatureSpec(
                f"{side}_dv", **rel, description="its speed relative to the ego's", group=side
            ),
            FeatureSpec(
                f"{side}_vy",
                **lat,
                description="its lateral speed towards the ego's lane (+: in)",
                group=side,
            ),
        ]
    out += [
        FeatureSpec(
            f"{side}_rear_d",
            **gap,
            description=f"gap from the nearest vehicle behind, {side} lane",
            group=f"{side}_rear",
        )
        for side in ("left", "right")
    ]
    assert tuple(f.name for f in out) == FEATURES
    return tuple(out)


class CutterVehicle(IDMVehicle):  # type: ignore[misc, unused-ignore]  # highway-env: untyped
    """An IDM driver whose MOBIL is made aggressive: it changes lanes whenever it gains
    (politeness 0, any gain) and the gap behind it in the target lane is at least
    ``min_gap`` [m], however hard its new follower must then brake (MOBIL's own safety
    criterion would keep it out of any gap under about 40 m at 25 m/s)."""

    POLITENESS = 0.0
    LANE_CHANGE_MIN_ACC_GAIN = 0.05  # [m/s2]
    LANE_CHANGE_DELAY = 0.5  # [s]
    min_gap = 8.0

    def mobil(self, lane_index: LaneIndex) -> bool:
        new_preceding, new_following = self.road.neighbour_vehicles(self, lane_index)
        if new_following is not None:
            lane = self.road.network.get_lane(lane_index)
            if gap_between(new_following, self, lane) < self.min_gap:
                return False
        if new_preceding is not None:
            lane = self.road.network.get_lane(lane_index)
            if gap_between(self, new_preceding, lane) < self.min_gap:
                return False
        old_preceding, _ = self.road.neighbour_vehicles(self)
        gain = self.acceleration(self, new_preceding) - self.acceleration(self, old_preceding)
        return bool(gain >= self.LANE_CHANGE_MIN_ACC_GAIN)


class CutInObservation(ObservationType):  # type: ignore[misc, unused-ignore]  # untyped
    """The 12 features of :data:`FEATURES`, float32, clipped to their ranges."""

    def __init__(self, env: CutInEnv, sensor_range: float) -> None:
        super().__init__(env)
        self.sensor_range = float(sensor_range)
        specs = feature_specs(self.sensor_range, int(env.config["lanes_count"]))
        self.low = np.array([f.low for f in specs], dtype=np.float32)
        self.high = np.array([f.high for f in specs], dtype=np.float32)

    def space(self) -> spaces.Box:
        return spaces.Box(low=self.low, high=self.high, shape=(len(FEATURES),), dtype=np.float32)

    def _front(self, lane_index: LaneIndex) -> Vehicle | None:
        """The nearest vehicle ahead in a lane, within the sensor range, or None."""
        env = self.env
        front, _ = env.road.neighbour_vehicles(env.vehicle, lane_index)
        lane = env.road.network.get_lane(lane_index)
        if front is None or gap_between(env.vehicle, front, lane) > self.sensor_range:
            return None
        return front

    def _rear(self, lane_index: LaneIndex) -> Vehicle | None:
        """The nearest vehicle behind in a lane, within the sensor range, or None."""
        env = self.env
        _, rear = env.road.neighbour_vehicles(env.vehicle, lane_index)
        lane = env.road.network.get_lane(lane_index)
        if rear is None or gap_between(rear, env.vehicle, lane) > self.sensor_range:
            return None
        return rear

    def rows(self) -> dict[str, Vehicle | None]:
        """The vehicle each group of features describes (None: none in range, or no lane)."""
        env = self.env
        own = env.vehicle.lane_index
        out: dict[str, Vehicle | None] = {"ego": env.vehicle, "front": self._front(own)}
        for side, delta in (("left", -1), ("right", 1)):
            k = own[2] + delta
            inside = 0 <= k < int(env.config["lanes_count"])
            idx = (own[0], own[1], k)
            out[side] = self._front(idx) if inside else None
            out[f"{side}_rear"] = self._rear(idx) if inside else None
        return out

    def _ahead(
        self, lane_index: LaneIndex, ego_v: float, sign: float
    ) -> tuple[float, float, float]:
        """(gap, relative speed, lateral speed towards the ego's lane) ahead in a lane."""
        env = self.env
        ego = env.vehicle
        lane = env.road.network.get_lane(lane_index)
        front, _ = env.road.neighbour_vehicles(ego, lane_index)
        if front is None:
            return self.sensor_range, 0.0, 0.0
        d = gap_between(ego, front, lane)
        if d > self.sensor_range:
            return self.sensor_range, 0.0, 0.0
        v = road_velocity(front, lane)
        return d, float(v[0] - ego_v), float(sign * v[1])

    def _behind(self, lane_index: LaneIndex) -> float:
        env = self.env
        ego = env.vehicle
        lane = env.road.network.get_lane(lane_index)
        _, rear = env.road.neighbour_vehicles(ego, lane_index)
        if rear is None:
            return self.sensor_range
        return min(gap_between(rear, ego, lane), self.sensor_range)

    def observe(self) -> np.ndarray:
        env = self.env
        if env.road is None or env.vehicle is None:
            return np.zeros(len(FEATURES), dtype=np.float32)
        ego = env.vehicle
        own = ego.lane_index
        lane = env.road.network.get_lane(own)
        ego_v = float(road_velocity(ego, lane)[0])
        lanes = int(env.config["lanes_count"])
        obs = [ego_v, float(own[2]), *self._ahead(own, ego_v, 1.0)[:2]]
        rear = []
        for delta, sign in ((-1, 1.0), (1, -1.0)):  # left, right
            k = own[2] + delta
            if 0 <= k < lanes:
                idx = (own[0], own[1], k)
                obs += list(self._ahead(idx, ego_v, sign))
                rear.append(self._behind(idx))
            else:  # no lane there: blocked
                obs += [0.0, 0.0, 0.0]
                rear.append(0.0)
        obs += rear
        self.last = np.clip(np.asarray(obs, dtype=np.float64), self.low, self.high).astype(
            np.float32
        )
        return self.last


class CutInEnv(ShapdriveEnv):
    """Cut-ins in front of the ego on a 3-lane highway; reward Eq. 4-5 plus a lane-change
    term, on the state after the action.

    Config keys beyond highway-env's rendering and timing keys: ``reward``,
    ``reward_weights`` (``collision``, ``distance``, ``speed``, ``lane_change``),
    ``gap_range``, ``speed_range``, ``sensor_range`` as in car-following-v0;
    ``cut_in_probability`` (0.75), the chance of a cutter in each adjacent lane;
    ``cutter_min_gap`` (8 m), the smallest gap behind it that a cutter cuts into;
    ``vehicles_count`` (4), background vehicles. Unknown keys raise ``ValueError``.
    """

    ENV_ID: ClassVar[str] = ENV_ID
    OBSERVATION_KIND: ClassVar[str] = "cut-in"

    @classmethod
    def own_config(cls) -> dict[str, object]:
        return {
            "action": {
                "type": "DiscreteMetaAction",
                "longitudinal": True,
                "lateral": True,
                "target_speeds": list(TARGET_SPEEDS),
            },
            "lanes_count": 3,
            "vehicles_count": 4,
            "simulation_frequency": 10,
            "policy_frequency": 1,
            "duration": 30,
            "reward": "safe-gap",
            "reward_weights": {
                "collision": 1.0,
                "distance": 0.42,
                "speed": 0.16,
                "lane_change": 0.2,
            },
            "gap_range": [5.0, 10.0],
            "speed_range": [15.0, 30.0],
            "sensor_range": SENSOR_RANGE,
            "cut_in_probability": 0.75,
            "cutter_min_gap": 8.0,
        }

    def _validate(self) -> None:
        c = self.config
        check_reward_weights(c["reward_weights"], ("collision", "distance", "speed", "lane_change"))
        self.reward_config = RewardConfig.from_env_config(c)
        check_action(c["action"], ENV_ID, lateral=True)
        check_positive(c, "sensor_range", "cutter_min_gap")
        if int(c["lanes_count"]) != 3:
            raise ValueError(f"cut-in-v0 has 3 lanes (got lanes_count {c['lanes_count']})")
        if not 0.0 <= float(c["cut_in_probability"]) <= 1.0:
            raise ValueError(f"cut_in_probability must be in [0, 1], got {c['cut_in_probability']}")
        if int(c["vehicles_count"]) < 0:
            raise ValueError("vehicles_count must be >= 0")

    def make_observation(self) -> CutInObservation:
        return CutInObservation(self, self.config["sensor_range"])

    def _create_road(self) -> None:
        self.road = Road(
            network=RoadNetwork.straight_road_network(3, speed_limit=30),
            np_random=self.np_random,
            record_history=self.config["show_trajectories"],
        )

    def _create_vehicles(self) -> None:
        rng = self.np_random
        road = self.road
        lane_of = {k: road.network.get_lane(("0", "1", k)) for k in range(3)}
        taken: list[tuple[int, float]] = []

        def free(k: int, x: float, room: float = 12.0) -> bool:
            return all(lk != k or abs(lx - x) >= room for lk, lx in taken)

        def add(cls: type[IDMVehicle], k: int, x: float, speed: float, **kw: object) -> IDMVehicle:
            lane = lane_of[k]
            v = cls(road, lane.position(x, 0.0), lane.heading_at(x), speed, **kw)
            road.vehicles.append(v)
            taken.append((k, x))
            return v

        x0 = 60.0
        ego_lane = lane_of[1]
        ego = self.action_type.vehicle_class(
            road, ego_lane.position(x0, 0.0), ego_lane.heading_at(x0), 25.0
        )
        ego.target_speed = 25.0
        self.controlled_vehicles = [ego]
        road.vehicles.append(ego)
        taken.append((1, x0))
        leader_v = float(rng.uniform(22.0, 27.0))
        add(
            IDMVehicle,
            1,
            x0 + float(rng.uniform(35.0, 70.0)),
            leader_v,
            target_speed=leader_v,
            enable_lane_change=False,
        )
        for k in (0, 2):
            if rng.uniform() < float(self.config["cut_in_probability"]):
                x = x0 + float(rng.uniform(3.0, 20.0))
                v = float(rng.uniform(21.0, 26.0))
                cutter = add(CutterVehicle, k, x, v, target_speed=28.0)
                cutter.min_gap = float(self.config["cutter_min_gap"])
                slow = float(rng.uniform(14.0, 19.0))
                blocker_x = x + float(rng.uniform(15.0, 30.0))
                add(IDMVehicle, k, blocker_x, slow, target_speed=slow, enable_lane_change=False)
        for _ in range(int(self.config["vehicles_count"])):
            for _try in range(20):
                k = int(rng.integers(3))
                x = x0 + float(rng.uniform(-80.0, 120.0))
                if free(k, x) and abs(x - x0) >= 12.0:
                    v = float(rng.uniform(20.0, 27.0))
                    other = add(IDMVehicle, k, x, v, target_speed=v)
                    other.randomize_behavior()
                    break

    def scenario_features(self) -> tuple[FeatureSpec, ...]:
        """The names the recorder writes (see :mod:`recorder.scenario`)."""
        return feature_specs(self.config["sensor_range"], int(self.config["lanes_count"]))

    def scenario_actions(self) -> tuple[str, ...]:
        return tuple(self.action_type.actions[i] for i in range(len(self.action_type.actions)))

    def scenario_rows(self) -> dict[str, Vehicle | None]:
        """The vehicle each group of features describes now (see ``CutInObservation.rows``)."""
        rows: dict[str, Vehicle | None] = self.observation_type.rows()
        return rows

    def _lane_change(self, action: Action | None) -> bool:
        if action is None:
            return False
        try:
            return self.action_type.actions[int(action)] in LANE_ACTIONS
        except (KeyError, TypeError, ValueError):
            return False

    def _terms(self, obs: np.ndarray, action: Action | None) -> dict[str, float]:
        d, v = float(obs[FEATURES.index("front_d")]), float(obs[FEATURES.index("ego_vx")])
        terms = reward_terms(d, v, bool(self.vehicle.crashed), self.reward_config)
        terms["r_l"] = lane_term(self._lane_change(action))
        return terms

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"])
