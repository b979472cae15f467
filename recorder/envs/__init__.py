"""shapdrive's own highway-env scenarios, registered with gymnasium by :func:`register_envs`.

Each env describes its own state (``scenario_features``, ``scenario_actions``): named,
in physical units, small enough for exact SHAP.
"""

from __future__ import annotations

ENV_IDS = {
    "car-following-v0": "recorder.envs.car_following:CarFollowingEnv",
    "cut-in-v0": "recorder.envs.cut_in:CutInEnv",
}


def register_envs() -> None:
    """Register every env of :data:`ENV_IDS`; a second call is a no-op."""
    import gymnasium

    for env_id, entry in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry)
