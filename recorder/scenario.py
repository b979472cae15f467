"""What a scenario's data means: feature and action names, units and ranges, made here.

This is where names are made. A recording carries them in its metadata
(:func:`ScenarioSpec.to_metadata`), every later stage reads them from there, then from the
analysis manifest; nothing past the recorder imports a scenario.

:func:`describe` names the data of any env that shapdrive can explain:

1. an env that describes itself (``car-following-v0``, ``cut-in-v0``: their
   ``scenario_features()`` and ``scenario_actions()``);
2. highway-env's ``Kinematics`` observation: one feature per (row, column) in
   stable-baselines3's flattening order (row-major), named ``<row>_<column>`` with rows
   ``ego, v1, v2, ...``; a normalised column carries the physical range it maps onto;
3. any other flat ``Box``: ``obs_0, obs_1, ...``, with the Box bounds where finite
   (2 and 3: :mod:`recorder.features`).

Actions are the action type's own names (highway-env's DiscreteMetaAction:
``LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER``), else ``action_0, ...``. Names are
identifiers (``[A-Za-z][A-Za-z0-9_]*``), not ``ego.x``: they become protobuf fields,
Parquet and SQL columns, Python keyword names and Rerun entity paths, unquoted.

:func:`make_env` builds an env from an id and a config, and refuses, with the reason, an
id that is not registered, a config that names a class shapdrive does not import
(:mod:`recorder.class_paths`), a config key the env does not know, and spaces shapdrive
cannot explain (not a flat ``Box`` observation, not ``Discrete`` actions). The simulator
is imported where it is used: the service reads a :class:`ScenarioSpec` without it.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import json
import math
import re
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from infra.jsontypes import JsonMapping, JsonObject, JsonValue, as_object
from recorder.class_paths import refusal
from recorder.features import FeatureSpec, box_features, kinematics_features
from recorder.vehicle_rows import is_kinematics, row_mapper

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    import gymnasium as gym
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.common.action import ActionType
    from highway_env.envs.common.observation import ObservationType

    Env = gym.Env[np.ndarray, int]  # what make_env makes: a flat Box, Discrete actions
    HighwayType = type[ObservationType | ActionType]  # what an observation/action config names

NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")
"""A feature, action or reward-term name."""

RESERVED = frozenset(
    {
        "drive",
        "step",
        "t",
        "action",
        "greedy",
        "reward",
        "collision",
        "terminated",
        "truncated",
        "log_time",
        "DriveStep",
        "DriveEvent",
        "Action",
    }
)
"""Names the step message and the tables use for themselves."""


class ScenarioError(ValueError):
    """The env cannot be built or explained as asked; the message says what to do."""


@dataclass(frozen=True)
class ScenarioSpec:
    """Everything a recording says about its scenario (see :meth:`to_metadata`)."""

    env_id: str
    env_config: JsonObject
    features: tuple[FeatureSpec, ...]
    actions: tuple[str, ...]
    reward_terms: tuple[str, ...] = ()
    dt: float = 1.0
    """Seconds per policy step."""
    observation: JsonObject = field(default_factory=dict)
    """``type`` (``car-following``, ``cut-in``, ``Kinematics``, ``Box``) and ``shape``."""
    scene: bool = False
    """Whether the env has a highway-env road whose vehicles are recorded on ``/scene``."""
    vehicle_rows: tuple[str, ...] = ()
    """The groups (observation rows) whose vehicle's id each step records, in the step's
    ``vehicle_<row>`` fields (:mod:`recorder.vehicle_rows`); empty where rows cannot be
    mapped to vehicles, and in files before schema version 4."""

    def __post_init__(self) -> None:
        check_names([f.name for f in self.features], "feature")
        check_names(list(self.actions), "action")
        check_names(list(self.reward_terms), "reward term")
        names = {f.name for f in self.features}
        q = {f"q_{a}" for a in self.actions}
        terms = set(self.reward_terms)
        rows = {f"vehicle_{r}" for r in self.vehicle_rows}
        clash = (names & q) | (terms & names) | (terms & q) | (rows & (names | q | terms))
        if set(self.vehicle_rows) - set(self.groups):
            raise ScenarioError(
                f"vehicle rows {sorted(set(self.vehicle_rows) - set(self.groups))} are not "
                "groups of the features"
            )
        if clash:
            raise ScenarioError(f"names {sorted(clash)} are used twice in the step message")

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.features)

    @property
    def groups(self) -> dict[str, list[str]]:
        """``{group: [features]}``, in feature order; empty if no feature has a group."""
        out: dict[str, list[str]] = {}
        for f in self.features:
            if f.group is not None:
                out.setdefault(f.group, []).append(f.name)
        return out

    def to_metadata(self) -> dict[str, str]:
        """The scenario's part of the ``shapdrive`` MCAP metadata record (JSON values)."""
        return {
            "features": json.dumps(list(self.feature_names)),
            "feature_specs": json.dumps([f.to_dict() for f in self.features]),
            "actions": json.dumps(list(self.actions)),
            "reward_terms": json.dumps(list(self.reward_terms)),
            "env_id": self.env_id,
            "env_config": json.dumps(self.env_config, sort_keys=True),
            "observation": json.dumps(self.observation, sort_keys=True),
            "groups": json.dumps(self.groups),
            "dt": repr(float(self.dt)),
            "scene": json.dumps(self.scene),
            "vehicle_rows": json.dumps(list(self.vehicle_rows)),
        }

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str]) -> ScenarioSpec:
        """Inverse of :meth:`to_metadata`."""
        specs = tuple(FeatureSpec.from_dict(d) for d in json.loads(meta["feature_specs"]))
        names = json.loads(meta["features"])
        if [f.name for f in specs] != names:
            raise ScenarioError("the metadata's feature_specs and features disagree")
        return cls(
            env_id=meta["env_id"],
            env_config=json.loads(meta["env_config"]),
            features=specs,
            actions=tuple(json.loads(meta["actions"])),
            reward_terms=tuple(json.loads(meta.get("reward_terms", "[]"))),
            dt=float(meta.get("dt", "1.0")),
            observation=json.loads(meta.get("observation", "{}")),
            scene=bool(json.loads(meta.get("scene", "false"))),
            vehicle_rows=tuple(json.loads(meta.get("vehicle_rows", "[]"))),
        )


def check_names(names: Sequence[str], what: str) -> None:
    """Raise :class:`ScenarioError` for a name that is not an identifier, reserved or twice."""
    seen = set()
    for n in names:
        if not isinstance(n, str) or not NAME.fullmatch(n):
            raise ScenarioError(
                f"{what} name {n!r} is not an identifier: use letters, digits and '_', "
                "starting with a letter, at most 64 characters"
            )
        if n in RESERVED:
            raise ScenarioError(f"{what} name {n!r} is reserved by the step message")
        if n in seen:
            raise ScenarioError(f"{what} name {n!r} appears twice")
        seen.add(n)


def identifier(text: str, prefix: str) -> str:
    """``text`` made into a name: other characters become '_', a leading digit is prefixed."""
    out = re.sub(r"[^A-Za-z0-9_]", "_", str(text)).strip("_") or prefix
    return out if out[0].isalpha() else f"{prefix}_{out}"


# -- building envs ----------------------------------------------------------------------


def registered(env_id: str) -> None:
    """Raise :class:`ScenarioError` naming the closest ids if ``env_id`` is not registered.

    An id from a file is never handed to gymnasium unchecked: ``gym.make("pkg.mod:id")``
    imports ``pkg.mod``, so an id with a module part is refused before anything else."""
    if ":" in env_id:
        module = env_id.partition(":")[0]
        raise ScenarioError(
            f"env id {env_id!r} names a module to import ({module!r}): shapdrive makes only "
            "registered envs and imports no module an env id names; pass the registered id "
            "(e.g. highway-fast-v0, car-following-v0)"
        )
    # lazy, as every simulator import here (module docstring); each registers its envs
    import gymnasium as gym
    import highway_env  # noqa: F401

    from recorder.envs import register_envs

    register_envs()

    if env_id in gym.registry:
        return
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    raise ScenarioError(
        f"env id {env_id!r} is not registered with gymnasium.{hint} Import the package "
        "that registers it, or pass a registered id (e.g. highway-fast-v0, car-following-v0)"
    )


def takes_config(env_id: str) -> bool:
    """Whether the env takes one ``config`` dict (highway-env's style)."""
    registered(env_id)  # shapdrive's and highway-env's envs, or a clear error
    return hasattr(_env_class(env_id), "default_config")


def _env_class(env_id: str) -> Callable[..., Env] | None:
    """The class (or creator function) a registered id's entry point names: any env's."""
    import gymnasium as gym  # lazy: the simulator

    entry = gym.spec(env_id).entry_point
    if not isinstance(entry, str):
        return entry
    module, _, attr = entry.partition(":")
    return getattr(importlib.import_module(module), attr)


def default_config(env_id: str) -> dict[str, object]:
    """The env's default config (highway-env style), or {} for other envs."""
    env_class = _env_class(env_id) if takes_config(env_id) else None
    if env_class is None or not hasattr(env_class, "default_config"):
        return {}
    config: dict[str, object] = env_class.default_config()
    return config


def validate_config(env_id: str, config: JsonMapping) -> None:
    """Raise :class:`ScenarioError` for a key the env does not know.

    highway-env's ``configure`` accepts any key silently (a misspelled weight would be 0):
    top-level keys are checked against the env's ``default_config()``, and the keys of
    ``observation`` and ``action`` against their type's constructor.
    """
    if not config:
        return
    defaults = default_config(env_id)
    if not defaults:
        return  # keyword arguments: gym.make checks them
    check_keys(env_id, config, defaults)
    for key, factory in (("observation", "observation_factory"), ("action", "action_factory")):
        sub = config.get(key)
        if not isinstance(sub, Mapping):
            continue
        given = defaults.get(key)
        cls = _highway_type(key, factory, {**(given if isinstance(given, Mapping) else {}), **sub})
        if cls is None:
            continue
        params = inspect.signature(cls.__init__).parameters
        known = {p for p in params if p not in ("self", "env", "kwargs")} | {"type"}
        check_keys(f"{key} ({cls.__name__})", sub, known)


def check_keys(what: str, config: Mapping[str, object], known: Collection[str]) -> None:
    """Raise :class:`ScenarioError` naming each unknown key and its closest known key."""
    unknown = [k for k in config if k not in known]
    if not unknown:
        return
    hints = []
    for key in unknown:
        close = difflib.get_close_matches(key, list(known), n=1)
        hints.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    raise ScenarioError(
        f"unknown {what} config key(s): {', '.join(hints)}. Known keys: {sorted(known)}"
    )


def _highway_type(key: str, factory: str, config: JsonMapping) -> HighwayType | None:
    """The highway-env observation or action class a config names, if it is one."""
    try:  # lazy: the simulator
        if key == "observation":
            from highway_env.envs.common import observation as mod
        else:
            from highway_env.envs.common import action as mod
    except ImportError:  # pragma: no cover - highway-env is a dependency
        return None
    name = str(config.get("type", ""))
    candidates = {
        "observation": {
            "Kinematics": "KinematicObservation",
            "TimeToCollision": "TimeToCollisionObservation",
            "OccupancyGrid": "OccupancyGridObservation",
            "KinematicsGoal": "KinematicsGoalObservation",
            "AttributesObservation": "AttributesObservation",
            "LidarObservation": "LidarObservation",
            "ExitObservation": "ExitObservation",
            "GrayscaleObservation": "GrayscaleObservation",
        },
        "action": {
            "DiscreteMetaAction": "DiscreteMetaAction",
            "DiscreteAction": "DiscreteAction",
            "ContinuousAction": "ContinuousAction",
        },
    }[key]
    cls_name = candidates.get(name)
    if cls_name is None:
        return None
    return getattr(mod, cls_name, None)


def make_env(
    env_id: str,
    config: JsonMapping | None = None,
    *,
    allow_classes: Iterable[str] = (),
    **kwargs: Any,  # gym.make's keyword arguments: gymnasium types them Any
) -> Env:
    """``gym.make`` with the checks :func:`describe` relies on; raises :class:`ScenarioError`.

    ``config`` is the env's config dict for highway-env-style envs, else the keyword
    arguments of ``gym.make``. Every env shapdrive makes comes through here, so this is
    where a config from a file is kept from importing code: ``allow_classes`` are the
    class paths, beyond highway-env's and shapdrive's, that the user named itself
    (``--allow-class``; never read from a file).
    """
    import gymnasium as gym  # lazy: the simulator

    config = dict(config or {})
    check_classes(config, allow_classes)
    registered(env_id)
    validate_config(env_id, config)
    try:
        if takes_config(env_id):
            env = gym.make(env_id, config=config, **kwargs)
        else:
            env = gym.make(env_id, **{**config, **kwargs})
    except TypeError as e:
        raise ScenarioError(f"{env_id} does not take this config: {e}") from None
    check_spaces(env, env_id)
    return env


def check_classes(config: JsonMapping, allow_classes: Iterable[str] = ()) -> None:
    """Raise :class:`ScenarioError` if ``config`` names a class outside highway-env's and
    shapdrive's vehicles and lanes and ``allow_classes`` (:mod:`recorder.class_paths`)."""
    reason = refusal(config, allow_classes)
    if reason is not None:
        raise ScenarioError(reason)


def check_spaces(env: Env, env_id: str) -> tuple[gym.spaces.Box, gym.spaces.Discrete]:
    """A flat (1-D or 2-D, flattened row-major) ``Box`` observation and ``Discrete`` actions."""
    from gymnasium import spaces  # lazy: the simulator

    obs, act = env.observation_space, env.action_space
    if not isinstance(obs, spaces.Box):
        raise ScenarioError(
            f"{env_id}'s observation space is {type(obs).__name__}, not a Box: shapdrive "
            "explains an MLP on a flat vector of features (e.g. highway-env's Kinematics "
            "observation); configure a Box observation"
        )
    if len(obs.shape) not in (1, 2):
        raise ScenarioError(
            f"{env_id}'s observation is a Box of shape {obs.shape}: shapdrive explains a "
            "flat vector (1-D, or 2-D rows of features as Kinematics gives), not an image"
        )
    if not isinstance(act, spaces.Discrete):
        raise ScenarioError(
            f"{env_id}'s action space is {type(act).__name__}, not Discrete: a DQN needs "
            "discrete actions (highway-env: DiscreteMetaAction)"
        )
    return obs, act


# -- naming ------------------------------------------------------------------------------


def describe(env: Env, env_id: str) -> ScenarioSpec:
    """Name the data of a built (and reset) env; see the module docstring."""
    base: AbstractEnv = env.unwrapped
    obs_space, act_space = check_spaces(env, env_id)
    shape, n_actions = tuple(int(s) for s in obs_space.shape), int(act_space.n)
    config = as_object(json_safe(getattr(base, "config", {}) or {}), "the env's config")
    if hasattr(base, "scenario_features"):
        features = tuple(base.scenario_features())
        actions = tuple(base.scenario_actions())
        kind = str(getattr(base, "OBSERVATION_KIND", env_id))
    elif is_kinematics(getattr(base, "observation_type", None)):
        features = kinematics_features(base.observation_type)
        actions = action_names(base, n_actions)
        kind = "Kinematics"
    else:
        features = box_features(obs_space)
        actions = action_names(base, n_actions)
        kind = "Box"
    if len(features) != math.prod(shape):
        raise ScenarioError(
            f"{env_id} observes {math.prod(shape)} values but {len(features)} features are named"
        )
    if len(actions) != n_actions:
        raise ScenarioError(f"{env_id} has {n_actions} actions but {len(actions)} are named")
    scene = getattr(base, "road", None) is not None and hasattr(base, "vehicle")
    groups = list(dict.fromkeys(f.group for f in features if f.group is not None))
    mapped = scene and row_mapper(base, groups) is not None
    return ScenarioSpec(
        env_id=env_id,
        env_config=config,
        features=features,
        actions=actions,
        reward_terms=reward_terms(base),
        dt=step_seconds(env),
        observation={"type": kind, "shape": list(shape)},
        scene=scene,
        vehicle_rows=tuple(groups) if mapped else (),
    )


def action_names(base: AbstractEnv, n: int) -> tuple[str, ...]:
    """The action type's own names where it has them (DiscreteMetaAction), else action_i."""
    actions = getattr(getattr(base, "action_type", None), "actions", None)
    if isinstance(actions, Mapping) and sorted(actions) == list(range(n)):
        return tuple(identifier(actions[i], "action") for i in range(n))
    return tuple(f"action_{i}" for i in range(n))


def reward_terms(base: AbstractEnv) -> tuple[str, ...]:
    """The names of the env's reward terms (highway-env's ``_rewards`` dict), if any."""
    fn = getattr(base, "_rewards", None)
    if fn is None or getattr(base, "road", None) is None:
        return ()
    try:
        terms = fn(0)
    except (NotImplementedError, AttributeError, TypeError, KeyError):
        return ()
    return tuple(identifier(k, "r") for k in terms)


def step_seconds(env: Env) -> float:
    """Seconds per policy step: highway-env's ``1 / policy_frequency``; else the render
    frame time if the env states one; else 1."""
    config = getattr(env.unwrapped, "config", None)
    if isinstance(config, Mapping) and config.get("policy_frequency"):
        return 1.0 / float(config["policy_frequency"])
    fps = (getattr(env, "metadata", None) or {}).get("render_fps")
    return 1.0 / float(fps) if fps else 1.0


def json_safe(value: object) -> JsonValue:
    """Config values as plain JSON (numpy arrays and scalars, tuples, classes as paths)."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)
