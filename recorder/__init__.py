"""Drive and record: scenarios, DQN training, evaluation and MCAP recording.

Importing it does nothing else: shapdrive's envs (``car-following-v0``, ``cut-in-v0``) are
registered with gymnasium by :func:`recorder.envs.register_envs`, which every env this
package builds calls first (:func:`recorder.scenario.make_env`); call it yourself before a
bare ``gym.make``.
"""
