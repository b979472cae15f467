"""Where the cars are: a snapshot of the road, and its ``foxglove.SceneUpdate``.

Coordinates are highway-env's world frame (x along the road, y across it) [m]; the
MCAP frame id is ``road``. One cube per vehicle, 1.5 m tall, so that the file opens in
Foxglove's 3D panel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from recorder.road import leader_state, sensor_range

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    import gymnasium as gym
    import numpy as np
    from highway_env.envs.common.abstract import AbstractEnv

ROLES = ("ego", "leader", "other")
COLORS = {
    "ego": (0.16, 0.47, 0.95, 1.0),
    "leader": (0.95, 0.55, 0.1, 1.0),
    "other": (0.6, 0.6, 0.6, 1.0),
}
FRAME_ID = "road"
HEIGHT = 1.5  # [m], for the 3D view only


@dataclass(frozen=True)
class VehicleState:
    """One vehicle at one instant: centre position [m], heading [rad], speed [m/s], size [m].

    ``id`` is the vehicle's identity for the whole drive (:class:`VehicleIds`); ``role``
    what it is to the ego at this step (``ego``, ``leader``, ``other``)."""

    id: str
    role: str
    x: float
    y: float
    heading: float
    speed: float
    length: float
    width: float


Scene = tuple[tuple[VehicleState, ...], list[str | None]]
"""One step's vehicles (:func:`snapshot`), and the id of the vehicle in each observation
row (None: no vehicle there)."""


class VehicleIds:
    """Names every object on one drive's road, once: ``car_0`` is the ego, then ``car_1``,
    ``car_2``, ... in the order they are first seen (the road's list at reset, then each
    vehicle as it enters). One instance per drive.

    Keyed by the object's ``id()``, holding the object itself so that a freed object's
    address cannot be reused for a newcomer while the drive lasts."""

    def __init__(self) -> None:
        self._names: dict[int, tuple[object, str]] = {}

    def __call__(self, obj: object) -> str:
        got = self._names.get(id(obj))
        if got is None:
            got = (obj, f"car_{len(self._names)}")
            self._names[id(obj)] = got
        return got[1]

    def name_all(self, base: AbstractEnv) -> None:
        """Name the ego first, then every object on the road not yet named, in road order."""
        self(base.vehicle)
        for v in (*base.road.vehicles, *getattr(base.road, "objects", ())):
            self(v)


def snapshot(
    env: gym.Env[np.ndarray, int], ids: VehicleIds | None = None
) -> tuple[VehicleState, ...]:
    """All vehicles on the road, named by ``ids`` (a fresh :class:`VehicleIds` if none);
    the ego first, then its leader (the nearest vehicle ahead in its lane, within the
    sensor range), if any, then the others in road order."""
    base: AbstractEnv = getattr(env, "unwrapped", env)
    ids = ids if ids is not None else VehicleIds()
    ids.name_all(base)
    ego = base.vehicle
    _, _, leader = leader_state(base, sensor_range(base))
    out = []
    for v in base.road.vehicles:
        role = "ego" if v is ego else "leader" if v is leader else "other"
        out.append(
            VehicleState(
                ids(v),
                role,
                float(v.position[0]),
                float(v.position[1]),
                float(v.heading),
                float(v.speed),
                float(v.LENGTH),
                float(v.WIDTH),
            )
        )
    out.sort(key=lambda s: ROLES.index(s.role))
    return tuple(out)


def scene_update(vehicles: tuple[VehicleState, ...], log_time_ns: int) -> SceneUpdate:
    """A ``foxglove.SceneUpdate`` with one cube entity per vehicle: the entity id is the
    vehicle's id, its first metadata entry the role (in every schema version)."""
    update = SceneUpdate()
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    for v in vehicles:
        e = update.entities.add()
        e.timestamp.seconds, e.timestamp.nanos = sec, nsec
        e.frame_id = FRAME_ID
        e.id = v.id
        meta = e.metadata.add()
        meta.key, meta.value = "role", v.role
        meta = e.metadata.add()
        meta.key, meta.value = "speed_mps", f"{v.speed:.3f}"
        cube = e.cubes.add()
        cube.pose.position.x, cube.pose.position.y, cube.pose.position.z = v.x, v.y, HEIGHT / 2
        cube.pose.orientation.z = math.sin(v.heading / 2)
        cube.pose.orientation.w = math.cos(v.heading / 2)
        cube.size.x, cube.size.y, cube.size.z = v.length, v.width, HEIGHT
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = COLORS[v.role]
    return update
