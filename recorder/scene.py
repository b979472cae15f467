"""Where the cars are: a snapshot of the road, and its ``foxglove.SceneUpdate``.

Coordinates are highway-env's world frame (x along the road, y across it) [m]; the
MCAP frame id is ``road``. One cube per vehicle, 1.5 m tall, so that the file opens in
Foxglove's 3D panel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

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
    """One vehicle at one instant: centre position [m], heading [rad], speed [m/s], size [m]."""

    id: str
    role: str
    x: float
    y: float
    heading: float
    speed: float
    length: float
    width: float


def snapshot(env: Any) -> tuple[VehicleState, ...]:
    """All vehicles on the road; the ego first, then its leader (the nearest vehicle ahead
    in its lane, within the sensor range), if any."""
    from recorder.road import leader_state, sensor_range

    base = getattr(env, "unwrapped", env)
    ego = base.vehicle
    _, _, leader = leader_state(base, sensor_range(base))
    out = []
    others = 0
    for v in base.road.vehicles:
        if v is ego:
            role, vid = "ego", "ego"
        elif v is leader:
            role, vid = "leader", "leader"
        else:
            role, vid = "other", f"other_{others}"
            others += 1
        out.append(
            VehicleState(
                vid,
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


def scene_update(vehicles: tuple[VehicleState, ...], log_time_ns: int) -> Any:
    """A ``foxglove.SceneUpdate`` with one cube entity per vehicle."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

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
