"""One seeded episode, step by step: the loop shared by evaluation and recording."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from recorder.road import ego_metrics
from recorder.scene import Scene

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    import gymnasium as gym
    from highway_env.envs.common.abstract import AbstractEnv


class Driver(Protocol):
    """What :func:`rollout` puts in the ego's seat (:mod:`recorder.policies`, or the
    analyzer's surrogate policies)."""

    def reset(self, env: gym.Env[np.ndarray, int], seed: int) -> None:
        """Called after each ``env.reset``, with the episode's seed."""

    def act(self, obs: np.ndarray) -> tuple[int | None, np.ndarray | None]:
        """The action index (None if the policy ignores actions) and its Q-values, if any."""


Capture = Callable[["AbstractEnv", np.ndarray], Scene]
"""``(env unwrapped, flat state) -> scene``, called at each decision state."""


@dataclass(frozen=True)
class Step:
    """One policy step: the state the policy saw, what it did and what followed.

    ``state`` is the decision state s_t, flattened (float32); ``q`` its Q-values (None if
    the policy has none); ``action`` the action sent (None for IDM); ``reward`` and
    ``terms`` the env's reward on ``next_state`` s_{t+1}; ``t`` the simulation time of
    s_t [s]; ``speed`` [m/s] and ``gap`` [m] the ego's speed along its lane and its gap to
    the leader after the step (None without a highway-env road, or with no leader).
    """

    index: int
    t: float
    state: np.ndarray
    q: np.ndarray | None
    action: int | None
    greedy: bool
    reward: float
    terms: dict[str, float]
    crashed: bool
    terminated: bool
    truncated: bool
    next_state: np.ndarray
    scene: Scene | None = None
    speed: float | None = None
    gap: float | None = None


def _idle(base: AbstractEnv) -> int:
    """The action sent for a policy that ignores actions (IDM): IDLE where it exists."""
    indexes = getattr(getattr(base, "action_type", None), "actions_indexes", None) or {}
    return int(indexes.get("IDLE", 0))


def action_count(env: gym.Env[np.ndarray, int]) -> int:
    """The number of actions of an env with ``Discrete`` actions (as ``make_env`` checks)."""
    from gymnasium import spaces  # lazy: the simulator, loaded with the env by now

    space = env.action_space
    if not isinstance(space, spaces.Discrete):
        raise TypeError(f"expected Discrete actions, got {type(space).__name__}")
    return int(space.n)


def _flat(obs: npt.ArrayLike) -> np.ndarray:
    return np.asarray(obs, dtype=np.float32).reshape(-1)


def rollout(
    env: gym.Env[np.ndarray, int],
    policy: Driver,
    seed: int,
    *,
    epsilon: float = 0.0,
    capture: Capture | None = None,
    dt: float = 1.0,
) -> Iterator[Step]:
    """Run one episode from ``env.reset(seed=seed)`` and yield each step.

    With ``epsilon > 0`` a random action replaces the policy's at that rate, from a
    generator seeded by ``seed``; ``Step.greedy`` tells which. ``capture(env, state)`` is
    called at each decision state (``env`` unwrapped, ``state`` the flat observation), and
    its result is stored in ``Step.scene``. ``t`` is the env's own clock where it has one
    (highway-env), else ``index * dt``.
    """
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    rng = np.random.default_rng([seed, 2])
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed)
    base: AbstractEnv = env.unwrapped
    clock = hasattr(base, "time") and isinstance(getattr(base, "config", None), dict)
    if clock:
        dt = 1.0 / base.config["policy_frequency"]
    n_actions = action_count(env)
    idle = _idle(base)
    index = 0
    while True:
        t = float(base.time) if clock else index * dt
        state = _flat(obs)
        scene = capture(base, state) if capture else None
        action, q = policy.act(state)
        greedy = True
        if epsilon > 0.0 and rng.random() < epsilon:
            action, greedy = int(rng.integers(n_actions)), False
        sent = idle if action is None else action
        next_obs, reward, terminated, truncated, info = env.step(sent)
        speed, gap = ego_metrics(base)
        yield Step(
            index=index,
            t=t,
            state=state,
            q=q,
            action=action,
            greedy=greedy,
            reward=float(reward),
            terms={k: float(v) for k, v in (info.get("rewards") or {}).items()},
            crashed=bool(info.get("crashed", False)),
            terminated=bool(terminated),
            truncated=bool(truncated),
            next_state=_flat(next_obs),
            scene=scene,
            speed=speed,
            gap=gap,
        )
        index += 1
        obs = next_obs
        if terminated or truncated:
            return
        if clock:
            assert abs(base.time - (t + dt)) < 1e-6
