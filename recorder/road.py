"""Measurements on a highway-env road, shared by the scenarios, the scene and evaluation.

Gaps are bumper to bumper along the lane [m]; velocities are in the road frame (along
and across the lane at the vehicle's position) [m/s].
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # highway-env is untyped: these name its classes (lazy: the simulator)
    import gymnasium as gym
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.road.lane import AbstractLane
    from highway_env.vehicle.kinematics import Vehicle

SENSOR_RANGE = 100.0
"""Default range within which a leader is seen [m]."""


def road_velocity(vehicle: Vehicle, lane: AbstractLane) -> np.ndarray:
    """``[vx, vy]`` of a vehicle along and across ``lane`` at its position [m/s]."""
    s = lane.local_coordinates(vehicle.position)[0]
    rel = vehicle.heading - lane.heading_at(s)
    return np.array([vehicle.speed * np.cos(rel), vehicle.speed * np.sin(rel)])


def gap_between(rear: Vehicle, front: Vehicle, lane: AbstractLane) -> float:
    """Bumper-to-bumper gap from ``rear`` to ``front`` along ``lane`` [m]."""
    s_rear = lane.local_coordinates(rear.position)[0]
    s_front = lane.local_coordinates(front.position)[0]
    return float(s_front - s_rear - (front.LENGTH + rear.LENGTH) / 2.0)


def leader_state(env: AbstractEnv, sensor_range: float) -> tuple[float, np.ndarray, Vehicle | None]:
    """The gap [m] to the leader in the ego's lane, its road-frame velocity [m/s] and the
    leader itself. With no leader within range: ``(sensor_range, ego velocity, None)``.
    """
    ego = env.vehicle
    road = env.road
    lane = road.network.get_lane(ego.lane_index)
    ego_v = road_velocity(ego, lane)
    front, _ = road.neighbour_vehicles(ego, ego.lane_index)
    if front is None:
        return sensor_range, ego_v, None
    gap = gap_between(ego, front, lane)
    if gap > sensor_range:
        return sensor_range, ego_v, None
    return gap, road_velocity(front, lane), front


def sensor_range(env: AbstractEnv) -> float:
    config = getattr(env, "config", None) or {}
    return float(config.get("sensor_range", SENSOR_RANGE))


def ego_metrics(env: gym.Env[np.ndarray, int]) -> tuple[float | None, float | None]:
    """``(speed along the lane [m/s], gap to the leader [m] or None)`` of a highway-env
    env's ego; ``(None, None)`` for an env without a road."""
    base: AbstractEnv = getattr(env, "unwrapped", env)
    if getattr(base, "road", None) is None or getattr(base, "vehicle", None) is None:
        return None, None
    rng = sensor_range(base)
    gap, _, leader = leader_state(base, rng)
    lane = base.road.network.get_lane(base.vehicle.lane_index)
    speed = float(road_velocity(base.vehicle, lane)[0])
    return speed, (gap if leader is not None else None)
