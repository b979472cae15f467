"""Drive and record: scenarios, DQN training, evaluation and MCAP recording.

Importing this package registers shapdrive's envs with gymnasium (safe to repeat):
``car-following-v0`` (the paper's task) and ``cut-in-v0``.
"""

from __future__ import annotations

from recorder.envs import ENV_IDS, register_envs

register_envs()

__all__ = ["ENV_IDS", "register_envs"]
