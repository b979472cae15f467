"""Drive and record: scenarios, DQN training, evaluation and MCAP recording.

Importing it does nothing else: shapdrive's envs (``car-following-v0``, ``cut-in-v0``) are
registered with gymnasium when :mod:`recorder.envs` is imported (as highway-env registers
its own), which every env this package builds does first (:func:`recorder.scenario.make_env`);
so ``gym.make("recorder.envs:car-following-v0")`` works without shapdrive's code.
"""
