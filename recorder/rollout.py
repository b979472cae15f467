"""One seeded episode, step by step: the loop shared by evaluation and recording."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from recorder.names import ACTIONS
from recorder.policies import Policy


@dataclass(frozen=True)
class Step:
    """One policy step: the state the policy saw, what it did and what followed.

    ``state`` is the decision state s_t [FEATURES]; ``q`` its Q-values (None if the
    policy has none); ``action`` the action sent (None for IDM); ``reward`` and
    ``terms`` Eq. 4-5 on ``next_state`` s_{t+1}; ``t`` the simulation time of s_t [s].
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
    scene: Any = None


def rollout(
    env: Any,
    policy: Policy,
    seed: int,
    *,
    epsilon: float = 0.0,
    capture: Callable[[Any], Any] | None = None,
) -> Iterator[Step]:
    """Run one episode from ``env.reset(seed=seed)`` and yield each step.

    With ``epsilon > 0`` a random action replaces the policy's at that rate, from a
    generator seeded by ``seed``; ``Step.greedy`` tells which. ``capture(env)`` is called
    at each decision state, and its result is stored in ``Step.scene``.
    """
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    rng = np.random.default_rng([seed, 2])
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed)
    base = env.unwrapped
    dt = 1.0 / base.config["policy_frequency"]
    index = 0
    while True:
        t = float(base.time)
        scene = capture(base) if capture else None
        action, q = policy.act(obs)
        greedy = True
        if epsilon > 0.0 and rng.random() < epsilon:
            action, greedy = int(rng.integers(len(ACTIONS))), False
        sent = 1 if action is None else action
        next_obs, reward, terminated, truncated, info = env.step(sent)
        yield Step(
            index=index,
            t=t,
            state=obs,
            q=q,
            action=action,
            greedy=greedy,
            reward=float(reward),
            terms=dict(info["rewards"]),
            crashed=bool(info["crashed"]),
            terminated=bool(terminated),
            truncated=bool(truncated),
            next_state=next_obs,
            scene=scene,
        )
        index += 1
        obs = next_obs
        if terminated or truncated:
            return
        assert abs(base.time - (t + dt)) < 1e-6
