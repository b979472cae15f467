"""The names of the analysis tables' columns, one function each, so that the stage that
writes a column and every reader of it spell it the same way (the files themselves are
named in :mod:`analyzer.artefacts`)."""

from __future__ import annotations


def q_column(action: str) -> str:
    """Q(s, action), as recorded (the MCAP step field of the same name)."""
    return f"q_{action}"


def shap_column(action: str, feature: str) -> str:
    return f"shap_{action}_{feature}"


def shap_se_column(action: str, feature: str) -> str:
    """The standard error of a sampled ``shap_<action>_<feature>``."""
    return f"shap_se_{action}_{feature}"


SHAP_ROUNDS = "shap_rounds"
"""The sampling rounds a step's sampled values took (sampled analyses only)."""

SHAP_SE_REACHED = "shap_se_reached"
"""Whether every standard error of the step got to the target SE (False: it stopped at
``--shap-rounds``); sampled analyses only."""


def group_shap_column(action: str, group: str) -> str:
    """The exact Shapley value of a group of features (groups as players)."""
    return f"group_shap_{action}_{group}"


def vehicle_column(row: str) -> str:
    """The id of the vehicle filling observation row (feature group) ``row`` at the step,
    null for none: the recording's ``vehicle_<row>`` field (schema version 4 on)."""
    return f"vehicle_{row}"


def outcome_shap_column(player: str) -> str:
    """The local outcome Shapley value of a player (feature or group) for the return-to-go."""
    return f"outcome_shap_{player}"


def crash_shap_column(player: str) -> str:
    """The same for the crash indicator (1 = crashed): positive pushed it towards a crash."""
    return f"crash_shap_{player}"


def outcome_shap_se_column(player: str) -> str:
    """The standard error of a sampled ``outcome_shap_<player>``."""
    return f"{outcome_shap_column(player)}_se"


def crash_shap_se_column(player: str) -> str:
    """The standard error of a sampled ``crash_shap_<player>``."""
    return f"{crash_shap_column(player)}_se"


def value_shap_column(player: str) -> str:
    """The Shapley value of a feature (or, in ``value_shap.parquet``'s group columns, a
    group) for the critic's V(s)."""
    return f"value_shap_{player}"


def value_shap_se_column(feature: str) -> str:
    """The standard error of a sampled ``value_shap_<feature>``."""
    return f"value_shap_se_{feature}"


def value_group_shap_column(group: str) -> str:
    """The exact Shapley value of a group of features for V(s)."""
    return f"value_group_shap_{group}"


def base_column(action: str) -> str:
    return f"base_{action}"


def interaction_column(fi: str, fj: str) -> str:
    return f"{fi}__{fj}"
