"""Checks shared by shapdrive's envs: a misspelled or impossible setting is an error,
never a silent default."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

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


def check_reward_weights(weights: Mapping[str, Any], keys: Iterable[str]) -> None:
    keys = set(keys)
    if set(weights) != keys:
        raise ValueError(
            f"reward_weights must have exactly the keys {', '.join(sorted(keys))}; "
            f"got {sorted(weights)}"
        )


def check_action(action: Mapping[str, Any], env_id: str, lateral: bool) -> None:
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


def check_positive(config: Mapping[str, Any], *keys: str) -> None:
    for key in keys:
        if not float(config[key]) > 0:
            raise ValueError(f"{key} must be > 0, got {config[key]}")
