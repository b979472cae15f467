"""Drive and record: the car-following env, DQN training, evaluation and MCAP recording.

Importing this package registers ``car-following-v0`` with gymnasium (safe to repeat).
"""

from __future__ import annotations

from recorder.names import ACTIONS, ENV_ID, FEATURES


def register_env() -> None:
    """Register ``car-following-v0``; a second call is a no-op."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="recorder.env:CarFollowingEnv")


register_env()

__all__ = ["ACTIONS", "ENV_ID", "FEATURES", "register_env"]
