"""Which vehicle fills each row of the observation, so that a value can be put on a car.

highway-env's Kinematics observation lists the nearest vehicles by distance: its row
``v1`` is a different car from one step to the next. Each recorded step says which
vehicle (by its drive-long id, :class:`recorder.scene.VehicleIds`) fills each row, in
the step message's ``vehicle_<row>`` fields (empty: no vehicle in that row).

- ``car-following-v0`` and ``cut-in-v0`` name the vehicle behind each of their rows
  themselves (``scenario_rows``: the ``ego``, the ``leader``; the ``front``, ``left``,
  ``right``, ``left_rear``, ``right_rear`` cars).
- Kinematics (with or without ``absolute``, either ``order``, ``see_behind``): the
  observation's own query, ``road.close_objects_to``, gives the vehicles in row order;
  with ``order="shuffled"`` the rows are then permuted by the env's generator, so each
  row is matched to the candidate whose observed values it holds (exactly: it is the
  same computation), without drawing from that generator.
- Any other observation (an occupancy grid, an image, a Box): rows cannot be mapped;
  :func:`row_mapper` returns None and the recorder says so once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, TypeGuard

import numpy as np

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.common.observation import KinematicObservation, ObservationType
    from highway_env.vehicle.objects import RoadObject

RowMap = Callable[["AbstractEnv", np.ndarray], list["RoadObject | None"]]
"""``(env.unwrapped, flat observation) -> [the object filling each row, or None]``."""

FIELD_PREFIX = "vehicle_"


def row_field(row: str) -> str:
    """The step field (and ``steps.parquet`` column) holding the id of the vehicle in ``row``."""
    return f"{FIELD_PREFIX}{row}"


def is_kinematics(obs_type: ObservationType | None) -> TypeGuard[KinematicObservation]:
    try:  # lazy: the service imports this module without the simulator
        from highway_env.envs.common.observation import KinematicObservation
    except ImportError:  # pragma: no cover
        return False
    return isinstance(obs_type, KinematicObservation)


def row_mapper(base: AbstractEnv, rows: Sequence[str]) -> RowMap | None:
    """How to map ``rows`` (the scenario's groups) to vehicles in this env, or None."""
    if not rows:
        return None
    if hasattr(base, "scenario_rows"):

        def own(env: AbstractEnv, obs: np.ndarray) -> list[RoadObject | None]:
            named = env.scenario_rows()
            return [named.get(r) for r in rows]

        return own
    obs_type: ObservationType | None = getattr(base, "observation_type", None)
    if is_kinematics(obs_type) and len(rows) == int(obs_type.vehicles_count):
        return lambda env, obs: kinematics_rows(env.observation_type, obs)
    return None


def kinematics_rows(obs_type: KinematicObservation, obs: np.ndarray) -> list[RoadObject | None]:
    """The objects in each row of a Kinematics observation ``obs`` (flat or 2-D) that
    ``obs_type`` just made: row 0 the observer, then what ``close_objects_to`` returned."""
    env = obs_type.env
    count = int(obs_type.vehicles_count)
    rows: list[RoadObject | None] = [obs_type.observer_vehicle] + [None] * (count - 1)
    if not env.road:
        return [None] * count
    close = env.road.close_objects_to(
        obs_type.observer_vehicle,
        env.PERCEPTION_DISTANCE,
        count=count - 1,
        see_behind=obs_type.see_behind,
        sort=obs_type.order == "sorted",
        vehicles_only=not obs_type.include_obstacles,
    )
    close = list(close[-count + 1 :]) if count > 1 else []
    if not close:
        return rows
    if obs_type.order != "shuffled":
        rows[1 : 1 + len(close)] = close
        return rows
    observed = np.asarray(obs, dtype=np.float32).reshape(count, -1)[1:]
    expected = _kinematics_values(obs_type, close)
    free = list(range(len(close)))
    for i, row in enumerate(observed):
        if not free:
            break
        err = [float(np.max(np.abs(expected[j] - row))) for j in free]
        best = int(np.argmin(err))
        if err[best] <= 1e-5:
            rows[1 + i] = close[free.pop(best)]
    return rows


def _kinematics_values(
    obs_type: KinematicObservation, vehicles: Sequence[RoadObject]
) -> np.ndarray:
    """The rows ``obs_type`` writes for ``vehicles``, through its own code (float32)."""
    import pandas as pd  # lazy: loaded with highway-env by now, a second otherwise

    origin = obs_type.observer_vehicle if not obs_type.absolute else None
    df = pd.DataFrame.from_records(
        [v.to_dict(origin, observe_intentions=obs_type.observe_intentions) for v in vehicles]
    )[obs_type.features]
    if obs_type.normalize:
        df = obs_type.normalize_obs(df)
    values: np.ndarray = df.to_numpy(dtype=np.float64).astype(np.float32)
    return values
