"""The drivers that :mod:`recorder.evaluate` and :mod:`recorder.record` put in the ego's seat.

A policy maps the state [FEATURES] to an action index, and may return the Q-values it
chose by. ``idm`` swaps the ego for highway-env's IDM controller, the rule-based anchor.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from recorder.names import ACTIONS, action_index

CONSTANT_POLICIES = {"idle": "Idle", "slower": "Slower", "faster": "Faster"}
BUILTIN_POLICIES = ("idm", "random", *CONSTANT_POLICIES)


class Policy(Protocol):
    name: str

    def reset(self, env: object, seed: int) -> None:
        """Called after each ``env.reset``, with the episode's seed."""

    def act(self, obs: np.ndarray) -> tuple[int | None, np.ndarray | None]:
        """The action index (None if the policy ignores actions) and its Q-values, if any."""


class DQNPolicy:
    """Greedy on the Q-network: ``argmax_a Q(s, a)``, from one forward pass."""

    def __init__(self, path: str | Path) -> None:
        from recorder.qnet import load_qnet

        self.model = load_qnet(path)
        self.name = Path(path).stem

    def reset(self, env: object, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        q = self.model.qnet.q_values(obs)
        return int(np.argmax(q)), q


class ConstantPolicy:
    def __init__(self, action: str) -> None:
        self.action = action_index(action)
        self.name = action.lower()

    def reset(self, env: object, seed: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> tuple[int, None]:
        return self.action, None


class RandomPolicy:
    """Uniform over the actions, seeded per episode so that results do not depend on workers."""

    name = "random"

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)

    def reset(self, env: object, seed: int) -> None:
        self.rng = np.random.default_rng([seed, 1])

    def act(self, obs: np.ndarray) -> tuple[int, None]:
        return int(self.rng.integers(len(ACTIONS))), None


class IDMPolicy:
    """highway-env's IDM drives the ego; the meta action it is sent is ignored."""

    name = "idm"

    def reset(self, env: object, seed: int) -> None:
        from highway_env.vehicle.behavior import IDMVehicle

        base = env.unwrapped  # type: ignore[attr-defined]
        old = base.vehicle
        idm = IDMVehicle.create_from(old)
        idm.enable_lane_change = False
        base.road.vehicles[base.road.vehicles.index(old)] = idm
        base.vehicle = idm

    def act(self, obs: np.ndarray) -> tuple[None, None]:
        return None, None


def make_policy(spec: str) -> Policy:
    """``idm``, ``random``, ``idle``, ``slower``, ``faster``, or the path of an SB3 DQN zip."""
    key = spec.lower()
    if key == "idm":
        return IDMPolicy()
    if key == "random":
        return RandomPolicy()
    if key in CONSTANT_POLICIES:
        return ConstantPolicy(CONSTANT_POLICIES[key])
    if spec.endswith(".zip") or Path(spec).exists():
        return DQNPolicy(spec)
    raise ValueError(
        f"unknown policy {spec!r}: give a DQN .zip path or one of {list(BUILTIN_POLICIES)}"
    )
