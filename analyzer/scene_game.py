"""Which car mattered, for any observation: the world-level vehicle game.

At a decision of a replayed drive, the players are the ``K`` other vehicles nearest the
ego (centre distance [m]; ties by the order the recorder first named them,
:class:`recorder.scene.VehicleIds`). ``v(C)`` is the policy's output on the observation
re-made from the same world with the players outside ``C`` removed; every other vehicle
(and obstacle) stays, and the ego is never a player. The exact Shapley values come from
the ``2^K`` coalition values (:func:`analyzer.shapley.shapley_matrix`, in the row order of
:func:`analyzer.shapley.coalitions`) and sum to ``v(all) - v(none)``. No background: a
car that is absent is absent from the world, whatever the observation's layout
(Kinematics rows, an occupancy grid, time-to-collision, lidar).

The observations are re-made without copying the env: the road's vehicle list is swapped
for the coalition's and the observation type observes, then the list and the type's
attributes are put back (:func:`swap_observations`). A sorted Kinematics observation is
made faster still (:func:`kinematics_observations`): its rows are computed once, by
highway-env's own code, and each coalition's observation is the nearest kept rows, as
``close_objects_to`` would list them. Observation types that keep state between calls
(frame stacks) or draw from the env's generator (shuffled rows) are refused
(:func:`unsupported`), so that a replay is never perturbed.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from analyzer.replay import TOLERANCE
from analyzer.shapley import coalitions, shapley_matrix

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.common.observation import KinematicObservation
    from highway_env.vehicle.objects import RoadObject

    from recorder.scene import VehicleIds

STATELESS = (
    "KinematicObservation",
    "OccupancyGridObservation",
    "TimeToCollisionObservation",
    "LidarObservation",
    "CarFollowingObservation",
    "CutInObservation",
)
"""Observation types whose ``observe()`` reads only the road as it is now: re-observing
changes nothing the next step reads (shapdrive's own keep ``last``, put back)."""

Outputs = Callable[[np.ndarray], np.ndarray]
"""``(n, M)`` float32 flat observations -> ``(n, O)`` outputs (scores, then V(s))."""


def unsupported(base: AbstractEnv) -> str | None:
    """Why the scene game cannot re-make this env's observation, or None."""
    obs_type = getattr(base, "observation_type", None)
    name = type(obs_type).__name__
    if name == "GrayscaleObservation":
        return (
            "the observation stacks rendered frames (GrayscaleObservation): re-making one "
            "needs each frame re-rendered from its own step, not built yet"
        )
    if name not in STATELESS:
        return f"the scene game cannot re-make a {name} observation (it knows {list(STATELESS)})"
    if name == "KinematicObservation" and getattr(obs_type, "order", "") == "shuffled":
        return (
            "the Kinematics rows are shuffled with the env's generator: re-observing would "
            "draw from it and change the replay"
        )
    return None


def players(base: AbstractEnv, ids: VehicleIds, k: int) -> list[RoadObject]:
    """The ``k`` other vehicles nearest the ego (fewer if the road has fewer), nearest
    first; ties by the recorded id's number (first seen first)."""
    ego = base.vehicle
    others = [v for v in base.road.vehicles if v is not ego]
    dist = [
        float(np.linalg.norm(np.asarray(v.position) - np.asarray(ego.position))) for v in others
    ]
    order = sorted(range(len(others)), key=lambda i: (dist[i], _number(ids(others[i]))))
    return [others[i] for i in order[:k]]


def _number(name: str) -> int:
    return int(name.rsplit("_", 1)[-1])


@contextlib.contextmanager
def without(base: AbstractEnv, gone: Sequence[RoadObject]) -> Iterator[None]:
    """The road with the vehicles ``gone`` removed (never the ego), put back on exit with
    the observation type's attributes (``observe()`` may keep what it saw)."""
    road, obs_type = base.road, base.observation_type
    kept, saved = road.vehicles, dict(vars(obs_type))
    drop = {id(v) for v in gone}
    if id(base.vehicle) in drop:
        raise ValueError("the ego cannot be removed from its own world")
    road.vehicles = [v for v in kept if id(v) not in drop]
    try:
        yield
    finally:
        road.vehicles = kept
        vars(obs_type).clear()
        vars(obs_type).update(saved)


def _flat(obs: object) -> np.ndarray:
    return np.asarray(obs, dtype=np.float32).reshape(-1)


def swap_observations(base: AbstractEnv, cars: Sequence[RoadObject]) -> np.ndarray:
    """``(2^K, M)`` float32: the observation of each coalition's world (row ``c`` keeps
    the players whose bit is set in ``c``), by the observation type itself."""
    masks = coalitions(len(cars))
    out = []
    for mask in masks:
        with without(base, [p for p, keep in zip(cars, mask, strict=True) if not keep]):
            out.append(_flat(base.observation_type.observe()))
    return np.stack(out)


def kinematics_observations(
    obs_type: KinematicObservation, cars: Sequence[RoadObject]
) -> np.ndarray:
    """``(2^K, N * F)`` float32, equal to :func:`swap_observations` for a Kinematics
    observation whose rows are not shuffled: every candidate row is computed once, by
    highway-env's code (``to_dict``, the feature selection, ``normalize_obs``: all
    elementwise, so a row does not depend on the others in its frame), and coalition ``c``
    keeps the first ``N - 1`` candidates it does not remove, in ``close_objects_to``'s
    order (a stable sort, so removing cars keeps the others' order)."""
    import pandas as pd  # lazy: loaded with highway-env by now

    env, ego = obs_type.env, obs_type.observer_vehicle
    n, feats = int(obs_type.vehicles_count), list(obs_type.features)
    close = list(  # the first N - 1 + K are all any coalition can show
        env.road.close_objects_to(
            ego,
            env.PERCEPTION_DISTANCE,
            count=None,
            see_behind=obs_type.see_behind,
            sort=obs_type.order == "sorted",
            vehicles_only=not obs_type.include_obstacles,
        )
    )[: n - 1 + len(cars)]
    origin = ego if not obs_type.absolute else None
    records = [ego.to_dict()] + [
        v.to_dict(origin, observe_intentions=obs_type.observe_intentions) for v in close
    ]
    df = pd.DataFrame.from_records(records)[feats]
    if obs_type.normalize:
        df = obs_type.normalize_obs(df)
    rows = df[feats].to_numpy(dtype=np.float64)
    masks = coalitions(len(cars))
    index = {id(p): j for j, p in enumerate(cars)}
    owner = np.asarray([index.get(id(v), -1) for v in close], dtype=np.int64)
    keep = np.ones((len(masks), len(close)), dtype=bool)
    mine = owner >= 0
    keep[:, mine] = masks[:, owner[mine]]
    rank = np.cumsum(keep, axis=1) - 1
    take = keep & (rank < n - 1)
    obs = np.zeros((len(masks), n, len(feats)), dtype=np.float64)
    obs[:, 0] = rows[0]
    c, j = np.nonzero(take)
    obs[c, 1 + rank[c, j]] = rows[1 + j]
    return obs.astype(np.float32).reshape(len(masks), -1)


def coalition_observations(base: AbstractEnv, cars: Sequence[RoadObject]) -> np.ndarray:
    """The fastest exact way for this observation type (see the module docstring)."""
    obs_type = base.observation_type
    if type(obs_type).__name__ == "KinematicObservation" and int(obs_type.vehicles_count) >= 2:
        return kinematics_observations(obs_type, cars)
    return swap_observations(base, cars)


def scene_values(v: np.ndarray) -> np.ndarray:
    """``(K, O)`` exact Shapley values from ``(2^K, O)`` coalition values in
    :func:`analyzer.shapley.coalitions` order."""
    k = len(v).bit_length() - 1
    phi: np.ndarray = shapley_matrix(k) @ v
    return phi


@dataclass(frozen=True)
class SceneStep:
    """One decision's game: the players' recorded ids (nearest first), their values
    ``(K, O)``, ``v(all)`` and ``v(none)`` ``(O,)``, in the outputs' units."""

    step: int
    vehicles: tuple[str, ...]
    values: np.ndarray
    v_all: np.ndarray
    v_none: np.ndarray

    @property
    def residual(self) -> float:
        """``max |sum of values - (v(all) - v(none))|`` over the outputs."""
        total = self.values.sum(axis=0) if len(self.vehicles) else 0.0
        return float(np.max(np.abs(total - (self.v_all - self.v_none)), initial=0.0))


def distinct_outputs(outputs: Outputs, obs: np.ndarray) -> np.ndarray:
    """``outputs(obs)`` as float64, each distinct observation evaluated once (coalitions
    that differ only in cars the observation does not show share it). Rows are compared
    by their bytes, and the network is batch-invariant (:mod:`recorder.affine`), so the
    values are the bits of a full batch."""
    keys = np.ascontiguousarray(obs, dtype=np.float32).view(np.uint32)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    v: np.ndarray = outputs(obs[first]).astype(np.float64)[inverse.reshape(-1)]
    return v


def play(
    base: AbstractEnv,
    ids: VehicleIds,
    k: int,
    outputs: Outputs,
    step: int,
    recorded: np.ndarray | None = None,
) -> SceneStep | None:
    """The game at the env's current decision, the ``2^K`` observations in one batch;
    None if the re-made observation with every player differs from ``recorded`` (the
    recorded flat state) by more than the replay's tolerance."""
    cars = players(base, ids, k)
    obs = coalition_observations(base, cars)
    if recorded is not None:
        diff = np.max(np.abs(obs[-1].astype(np.float64) - recorded), initial=0.0)
        if not diff <= TOLERANCE:
            return None
    v = distinct_outputs(outputs, obs)
    return SceneStep(step, tuple(ids(p) for p in cars), scene_values(v), v[-1], v[0])


def kendall_tau(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Kendall's tau-b of two rankings of the same cars (``scipy.stats.kendalltau``); None
    with fewer than 2 cars or where either side ties every pair."""
    from scipy.stats import kendalltau  # slow to import: once, at the first step compared

    if len(a) < 2:
        return None
    tau = float(kendalltau(np.asarray(a, np.float64), np.asarray(b, np.float64)).statistic)
    return None if np.isnan(tau) else tau
