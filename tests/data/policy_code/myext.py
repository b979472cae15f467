"""A user's own feature extractor, as a training script defines one (tests of
recorder.policy_code)."""

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn


class Ext(BaseFeaturesExtractor):
    """Two layers over the flattened observation (highway-env's Kinematics is a matrix)."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 16, hidden: int = 32):
        super().__init__(observation_space, features_dim)
        n = int(np.prod(observation_space.shape))
        self.net = nn.Sequential(
            nn.Flatten(),
            nn.Linear(n, hidden),
            nn.Tanh(),
            nn.Linear(hidden, features_dim),
            nn.ReLU(),
        )

    def forward(self, obs):  # type: ignore[no-untyped-def]
        return self.net(obs)


class NotAnExtractor(nn.Module):
    """A module that is not a BaseFeaturesExtractor."""
