"""The single source of truth for feature and action names.

Every other artefact derives from these tuples: the env's observation order, the MCAP
step schema, the Parquet columns, the forest's ``feature_names_in_``, the API schema and
the Rerun entity paths. Change them here and nowhere else.
"""

from __future__ import annotations

from typing import Final

FEATURES: Final[tuple[str, ...]] = ("d", "ego_vx", "ego_vy", "front_vx", "front_vy")
"""The state of the paper's Sec. III-A, in observation order.

- ``d``: bumper-to-bumper longitudinal gap to the leader in the ego's lane [m];
- ``ego_vx``, ``ego_vy``: the ego's longitudinal and lateral velocity in the road frame [m/s];
- ``front_vx``, ``front_vy``: the leader's velocity in the road frame [m/s].
"""

FEATURE_UNITS: Final[dict[str, str]] = {
    "d": "m",
    "ego_vx": "m/s",
    "ego_vy": "m/s",
    "front_vx": "m/s",
    "front_vy": "m/s",
}

ACTIONS: Final[tuple[str, ...]] = ("Slower", "Idle", "Faster")
"""The discrete actions, by index: highway-env's longitudinal DiscreteMetaAction
(``{0: "SLOWER", 1: "IDLE", 2: "FASTER"}``)."""

REWARD_TERMS: Final[tuple[str, ...]] = ("r_c", "r_d", "r_v")
"""The terms of Eq. 5: collision, distance and speed."""

REWARD_VARIANTS: Final[tuple[str, ...]] = ("paper", "safe-gap")
"""``paper`` is Eq. 5b as published (gaps under 5 m go unpenalised); ``safe-gap``
penalises every gap ``0 <= d < 10``."""

ENV_ID: Final[str] = "car-following-v0"


def feature_index(name: str) -> int:
    """Position of a feature in the observation; a clear error for a wrong name."""
    try:
        return FEATURES.index(name)
    except ValueError:
        raise ValueError(f"unknown feature {name!r}; the features are {list(FEATURES)}") from None


def action_index(name: str) -> int:
    """Index of an action by name (case-insensitive); a clear error for a wrong name."""
    for i, a in enumerate(ACTIONS):
        if a.lower() == name.lower():
            return i
    raise ValueError(f"unknown action {name!r}; the actions are {list(ACTIONS)}")
