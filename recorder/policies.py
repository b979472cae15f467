"""The drivers that :mod:`recorder.evaluate` and :mod:`recorder.record` put in the ego's seat.

A policy maps the flattened observation to an action index, and may return the Q-values
it chose by. ``idm`` swaps the ego for highway-env's IDM controller (with MOBIL lane
changes where the env's actions include lane changes), the rule-based anchor.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from recorder.policy_code import build_policy, extractor_class_path, find_class, load_modules
from recorder.qnet import check_sizes, load_qnet
from recorder.rollout import Driver, action_count
from recorder.sb3_zip import ExtractorRefused, read_zip
from recorder.scenario import action_names

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    import gymnasium as gym
    from highway_env.envs.common.abstract import AbstractEnv
    from stable_baselines3.common.policies import BasePolicy

CONSTANT_POLICIES = ("idle", "slower", "faster")
BUILTIN_POLICIES = ("idm", "random", *CONSTANT_POLICIES)


class Policy(Driver, Protocol):
    """A :class:`recorder.rollout.Driver` with a name, for tables and file names."""

    name: str


def env_action_names(env: gym.Env[np.ndarray, int]) -> tuple[str, ...]:
    """The env's action names, as the recorder names them (:mod:`recorder.scenario`)."""
    base: AbstractEnv = env.unwrapped
    hook = getattr(base, "scenario_actions", None)
    return tuple(hook()) if hook else action_names(base, action_count(env))


class ModelPolicy:
    """Greedy on an SB3 model's action scores (a DQN's Q-values, a QR-DQN's mean
    quantiles, a PPO's or A2C's logits: what ``predict(deterministic=True)`` takes), from
    one forward pass on the flattened observation (SB3 flattens row-major, as here)."""

    def __init__(self, path: str | Path, inputs: int | None = None, outputs: int | None = None):
        self.model = load_qnet(path, inputs=inputs, outputs=outputs, against="the env")
        self.name = Path(path).stem

    def recorded(self, obs: np.ndarray) -> np.ndarray:
        """Every recorded output of one state, float32, in the order of
        :func:`recorder.schema.policy_outputs`: the scores, then ``V(s)`` and the
        probabilities (PPO, A2C) or the quantiles' spread (QR-DQN)."""
        return self.model.policy.recorded(np.asarray(obs, dtype=np.float32).reshape(-1))

    def reset(self, env: gym.Env[np.ndarray, int], seed: int) -> None:
        inputs, outputs = int(np.prod(env.observation_space.shape or ())), action_count(env)
        env_id = env.spec.id if env.spec is not None else "the env"
        check_sizes(self.model.qnet.sizes, inputs, outputs, env_id, self.model.path)

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        q = self.model.qnet.outputs(np.asarray(obs, dtype=np.float32).reshape(-1))
        return int(np.argmax(q)), q


class ExtractorPolicy:
    """Greedy on an SB3 model whose policy has its own feature extractor (the user's code
    named by ``--policy-code``, or SB3's NatureCNN): SB3's own ``predict(deterministic=
    True)`` on the policy :mod:`recorder.policy_code` builds for the env's spaces."""

    def __init__(self, path: str | Path, policy_code: Sequence[str] = ()) -> None:
        self.zip = read_zip(path, extractor=True)
        self.policy_code = tuple(policy_code)
        self.name = Path(path).stem
        self.policy: BasePolicy | None = None
        named = extractor_class_path(self.zip)
        if named is not None:  # a missing class is said now, before any episode
            find_class(named, load_modules(self.policy_code), self.zip.path)

    def reset(self, env: gym.Env[np.ndarray, int], seed: int) -> None:
        if self.policy is None:
            self.policy = build_policy(
                self.zip, env.observation_space, env.action_space, self.policy_code
            )

    def act(self, obs: np.ndarray) -> tuple[int, None]:
        assert self.policy is not None  # reset first, as rollout does
        shape = self.policy.observation_space.shape or (-1,)
        action, _ = self.policy.predict(np.reshape(obs, shape), deterministic=True)
        return int(np.asarray(action).reshape(-1)[0]), None


class ConstantPolicy:
    """Always the same action, found by name (case-insensitive) among the env's actions."""

    def __init__(self, action: str) -> None:
        self.action_name = action
        self.name = action.lower()
        self.action: int | None = None

    def reset(self, env: gym.Env[np.ndarray, int], seed: int) -> None:
        names = [a.lower() for a in env_action_names(env)]
        if self.action_name.lower() not in names:
            raise ValueError(
                f"policy {self.name!r}: the env has no action {self.action_name!r}; "
                f"its actions are {list(env_action_names(env))}"
            )
        self.action = names.index(self.action_name.lower())

    def act(self, obs: np.ndarray) -> tuple[int, None]:
        assert self.action is not None, "reset() first"
        return self.action, None


class RandomPolicy:
    """Uniform over the actions, seeded per episode so that results do not depend on workers."""

    name = "random"

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)
        self.n = 1

    def reset(self, env: gym.Env[np.ndarray, int], seed: int) -> None:
        self.rng = np.random.default_rng([seed, 1])
        self.n = action_count(env)

    def act(self, obs: np.ndarray) -> tuple[int, None]:
        return int(self.rng.integers(self.n)), None


class IDMPolicy:
    """highway-env's IDM drives the ego, with its MOBIL lane changes on where the env's
    actions include lane changes; the meta action it is sent is ignored."""

    name = "idm"

    def reset(self, env: gym.Env[np.ndarray, int], seed: int) -> None:
        from highway_env.vehicle.behavior import IDMVehicle  # lazy: seconds of start-up

        base: AbstractEnv = env.unwrapped
        old = base.vehicle
        idm = IDMVehicle.create_from(old)
        idm.enable_lane_change = bool(getattr(base.action_type, "lateral", False))
        base.road.vehicles[base.road.vehicles.index(old)] = idm
        base.vehicle = idm

    def act(self, obs: np.ndarray) -> tuple[None, None]:
        return None, None


def make_policy(spec: str, policy_code: Sequence[str] = ()) -> Policy:
    """``idm``, ``random``, ``idle``, ``slower``, ``faster``, or the path of an SB3 zip
    (one with its own feature extractor built from ``policy_code``)."""
    key = spec.lower()
    if key == "idm":
        return IDMPolicy()
    if key == "random":
        return RandomPolicy()
    if key in CONSTANT_POLICIES:
        return ConstantPolicy(key)
    if spec.endswith(".zip") or Path(spec).exists():
        try:
            return ModelPolicy(spec)
        except ExtractorRefused:  # read again, with its extractor: the rare case
            return ExtractorPolicy(spec, policy_code)
    raise ValueError(
        f"unknown policy {spec!r}: give an SB3 model .zip path or one of {list(BUILTIN_POLICIES)}"
    )
