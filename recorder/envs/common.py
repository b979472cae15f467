"""Checks shared by shapdrive's envs: a misspelled or impossible setting is an error,
never a silent default."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, ClassVar, SupportsFloat

import numpy as np
from highway_env import utils
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import ObservationType
from highway_env.envs.highway_env import HighwayEnv

from recorder.reward import RewardConfig, total_reward
from recorder.scenario import check_keys

if TYPE_CHECKING:  # highway-env's alias of an action: int | np.ndarray (untyped)
    from highway_env.envs.common.action import Action

REMOVED_KEYS = (
    "observation",
    "collision_reward",
    "right_lane_reward",
    "high_speed_reward",
    "lane_change_reward",
    "reward_speed_range",
    "normalize_reward",
)
"""highway-env keys whose meaning shapdrive's envs replace; setting them is an error."""

ACTION_CONFIG_KEYS = frozenset({"type", "longitudinal", "lateral", "target_speeds"})


def check_reward_weights(weights: Mapping[str, object], keys: Iterable[str]) -> None:
    keys = set(keys)
    if set(weights) != keys:
        raise ValueError(
            f"reward_weights must have exactly the keys {', '.join(sorted(keys))}; "
            f"got {sorted(weights)}"
        )


def check_action(action: Mapping[str, object], env_id: str, lateral: bool) -> None:
    """A DiscreteMetaAction, with or without lane changes as the env needs, and target
    speeds that are at least 2, increasing and evenly spaced (highway-env assumes it)."""
    extra = set(action) - ACTION_CONFIG_KEYS
    if extra:
        raise ValueError(
            f"unknown action config keys {sorted(extra)}; allowed: {sorted(ACTION_CONFIG_KEYS)}"
        )
    if (
        action.get("type") != "DiscreteMetaAction"
        or bool(action.get("lateral", True)) != lateral
        or not action.get("longitudinal", True)
    ):
        kind = "with lane changes (lateral True)"
        if not lateral:
            kind = "longitudinal-only (lateral False)"
        raise ValueError(f"{env_id} takes a DiscreteMetaAction {kind}")
    speeds = np.asarray(action.get("target_speeds"), dtype=float)
    steps = np.diff(speeds) if speeds.ndim == 1 else np.zeros(0)
    if speeds.ndim != 1 or speeds.size < 2 or not np.allclose(steps, steps[0]) or steps[0] <= 0:
        raise ValueError(
            "action.target_speeds must be at least 2 increasing, evenly spaced speeds [m/s] "
            f"(highway-env assumes even spacing), got {speeds.tolist()}"
        )


def check_positive(config: Mapping[str, object], *keys: str) -> None:
    for key in keys:
        value = config[key]
        if not (isinstance(value, SupportsFloat | str) and float(value) > 0):
            raise ValueError(f"{key} must be > 0, got {value}")


class ShapdriveEnv(HighwayEnv):  # type: ignore[misc, unused-ignore]  # highway-env: untyped
    """What shapdrive's envs share: a validated config (unknown keys raise, a partial
    ``action`` dict refines the current one), their own observation type, and the reward
    as named terms (Eq. 4-5) computed once on the state after the action.

    A subclass gives ``ENV_ID``, ``OBSERVATION_KIND``, :meth:`own_config`,
    :meth:`_validate` (which sets ``self.reward_config``), :meth:`make_observation`,
    :meth:`_terms`, :meth:`scenario_features` and :meth:`scenario_actions`.
    """

    ENV_ID: ClassVar[str] = ""
    OBSERVATION_KIND: ClassVar[str] = ""
    reward_config: RewardConfig

    @classmethod
    def own_config(cls) -> dict[str, object]:
        raise NotImplementedError

    @classmethod
    def default_config(cls) -> dict[str, object]:
        config: dict[str, object] = super().default_config()
        for key in REMOVED_KEYS:
            config.pop(key, None)
        utils.update_config(config, cls.own_config())
        return config

    def configure(self, config: dict[str, object] | None) -> None:
        if config:
            check_keys(self.ENV_ID, config, self.default_config())
            if "action" in config:  # a partial action dict refines the current one
                action = config["action"]
                if not isinstance(action, Mapping):
                    raise ValueError(f"action must be an object of action config keys: {action!r}")
                config = {**config, "action": {**self.config["action"], **action}}
        super().configure(config)
        self._validate()

    def _validate(self) -> None:
        raise NotImplementedError

    def make_observation(self) -> ObservationType:
        raise NotImplementedError

    def define_spaces(self) -> None:
        self.observation_type = self.make_observation()
        self.action_type = action_factory(self, self.config["action"])
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def features(self) -> np.ndarray:
        """The current state, float32, in the env's feature order."""
        state: np.ndarray = self.observation_type.observe()
        return state

    def _terms(self, obs: np.ndarray, action: Action | None) -> dict[str, float]:
        raise NotImplementedError

    def _rewards(self, action: Action | None) -> dict[str, float]:
        # step() has just observed the state after the action: reuse it
        obs = getattr(self.observation_type, "last", None)
        return self._terms(self.features() if obs is None else obs, action)

    def _reward(self, action: Action | None) -> float:
        return total_reward(self._rewards(action), self.reward_config)

    def _info(self, obs: np.ndarray, action: Action | None = None) -> dict[str, object]:
        terms = self._terms(obs, action)
        return {
            "speed": float(self.vehicle.speed),
            "crashed": bool(self.vehicle.crashed),
            "action": action,
            "rewards": terms,
            **terms,
        }

    def _is_terminated(self) -> bool:
        return bool(self.vehicle.crashed)
