"""shapdrive's own highway-env scenarios, registered with gymnasium when this package is
imported (:func:`register_envs`), as highway-env registers its own.

So gymnasium's ``gym.make("recorder.envs:car-following-v0")`` (import the module, then
make the id) works, while ``import recorder`` still registers nothing. Each env
describes its own state (``scenario_features``, ``scenario_actions``): named, in physical
units, small enough for exact SHAP.
"""

from __future__ import annotations

import gymnasium

ENV_IDS = {
    "car-following-v0": "recorder.envs.car_following:CarFollowingEnv",
    "cut-in-v0": "recorder.envs.cut_in:CutInEnv",
}


def register_envs() -> None:
    """Register every env of :data:`ENV_IDS` that gymnasium does not know yet: a second
    call, or one after another path registered an id, changes nothing and warns nothing."""
    for env_id, entry in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry)


register_envs()
