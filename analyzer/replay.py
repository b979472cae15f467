"""Outcomes by replay: re-simulate a recorded drive, try every action at its decisions,
and see what would have happened.

A recording holds the real future, and the simulator, the env config and each drive's
seed are known, so "could it have avoided the crash?" has a factual answer:

- **Replay.** A drive is re-simulated from ``make_env(env_id, env_config)`` and
  ``reset(seed=<its recorded seed>)``, applying the recorded actions. It is *exact* if
  every re-simulated state equals the recorded one (max abs difference <=
  :data:`TOLERANCE`) and the terminal flags match; else it *diverged at step k*, or it is
  *not replayable* (no seed; the reason is given). A drive that is not exact gets no
  outcomes, never wrong ones.
- **Branch outcome** ``B(t, a)``: from the env state at decision ``t`` (a
  ``copy.deepcopy`` of the replayed env, which branches a highway-env drive exactly), take
  action ``a``, then follow the greedy DQN until the env ends the episode itself (a crash,
  or its ``duration``: the horizon the recording was made with). Recorded: the
  undiscounted return-to-go from ``t`` (the reward of step ``t`` included), the
  discounted one with the model's gamma, whether and at which step it crashes, and the
  smallest gap and time headway where the scenario has a leader.
- **Critical decision** of a crashed drive: the last step ``t*`` at which some action
  other than the chosen one avoids the crash (its branch does not crash), with those
  actions. Every later step is past the point of no return for a single deviation.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from recorder.road import ego_metrics

if TYPE_CHECKING:
    import gymnasium as gym

TOLERANCE = 1e-6
"""A replayed state must equal the recorded one to this (float32 observations)."""

MIN_SPEED = 0.5
"""Headways are measured only where the ego moves faster than this [m/s]."""

EXACT = "exact"


@dataclass(frozen=True)
class Branch:
    """``B(t, a)``: what taking ``action`` at step ``t`` would have led to."""

    step: int
    action: int
    return_to_go: float
    discounted_return: float
    crashed: bool
    crash_step: int | None
    """The step whose action was followed by the crash (None: no crash)."""
    min_gap: float | None
    """The smallest bumper-to-bumper gap to the leader after each step [m]."""
    min_thw: float | None
    """The smallest time headway, gap / speed, where the ego moves [s]."""
    length: int
    """Steps from ``t`` to the end."""


@dataclass(frozen=True)
class DriveRecord:
    """What a replay needs of one recorded drive (arrays over its T steps, in order)."""

    drive: str
    seed: int | None
    actions: np.ndarray
    states: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    rewards: np.ndarray
    collision: np.ndarray

    @property
    def crashed(self) -> bool:
        return bool(len(self.collision) and self.collision[-1])


@dataclass(frozen=True)
class Replayed:
    """One drive's replay: its status and, if exact, the branches of the steps asked for
    (``branches[t][a]`` is ``B(t, a)`` for every action ``a``)."""

    drive: str
    status: str
    max_abs_diff: float | None
    branches: dict[int, tuple[Branch, ...]]

    @property
    def exact(self) -> bool:
        return self.status == EXACT


Greedy = Callable[[np.ndarray], int]
"""The policy followed after the branching action: flattened observation -> action."""

Visit = Callable[["gym.Env[np.ndarray, int]", int], None]
"""``visit(env, t)``: called with the replayed env at decision ``t`` (its state checked
against the recording, the recorded action not yet applied); it must leave the env as it
found it."""


def _flat(obs: npt.ArrayLike) -> np.ndarray:
    return np.asarray(obs, dtype=np.float32).reshape(-1)


def branch(
    env: gym.Env[np.ndarray, int], step: int, action: int, greedy: Greedy, gamma: float
) -> Branch:
    """``B(step, action)`` from ``env`` (left untouched: the branch runs on a deep copy)."""
    env = copy.deepcopy(env)
    total = discounted = 0.0
    weight = 1.0
    gaps: list[float] = []
    headways: list[float] = []
    a, k = action, step
    while True:
        obs, reward, terminated, truncated, info = env.step(a)
        total += float(reward)
        discounted += weight * float(reward)
        weight *= gamma
        speed, gap = ego_metrics(env)
        if gap is not None:
            gaps.append(gap)
            if speed is not None and speed > MIN_SPEED:
                headways.append(gap / speed)
        crashed = bool(info.get("crashed", False))
        if terminated or truncated:
            return Branch(
                step=step,
                action=action,
                return_to_go=total,
                discounted_return=discounted,
                crashed=crashed,
                crash_step=k if crashed else None,
                min_gap=min(gaps) if gaps else None,
                min_thw=min(headways) if headways else None,
                length=k - step + 1,
            )
        a = greedy(_flat(obs))
        k += 1


def replay(
    env: gym.Env[np.ndarray, int],
    record: DriveRecord,
    greedy: Greedy,
    gamma: float,
    steps: Collection[int] = (),
    tolerance: float = TOLERANCE,
    visit: Visit | None = None,
) -> Replayed:
    """Re-simulate ``record`` in ``env`` (made by ``make_env`` for the recording's env and
    config) and branch every action at each step in ``steps``. Branches are kept only if
    the whole drive replays exactly. ``visit(env, t)``, if given, is called at every
    decision whose state matched (:mod:`analyzer.pipeline.scene_shap`); what it saw
    counts only if the whole drive replays exactly, as the branches."""
    if record.seed is None:
        return Replayed(record.drive, "not replayable: the recording has no seed", None, {})
    obs, _ = env.reset(seed=int(record.seed))
    from gymnasium import spaces  # lazy: the simulator, loaded with the env by now

    space = env.action_space
    assert isinstance(space, spaces.Discrete)  # make_env checks it
    n_actions = int(space.n)
    wanted = set(int(t) for t in steps)
    branches: dict[int, tuple[Branch, ...]] = {}
    worst = 0.0
    for t in range(len(record.actions)):
        diff = float(np.max(np.abs(_flat(obs).astype(np.float64) - record.states[t])))
        worst = max(worst, diff)
        if not diff <= tolerance:
            return Replayed(record.drive, f"diverged at step {t}", worst, {})
        if visit is not None:
            visit(env, t)
        if t in wanted:
            branches[t] = tuple(branch(env, t, a, greedy, gamma) for a in range(n_actions))
        obs, _, terminated, truncated, _ = env.step(int(record.actions[t]))
        if bool(terminated) != bool(record.terminated[t]) or bool(truncated) != bool(
            record.truncated[t]
        ):
            return Replayed(record.drive, f"diverged at step {t}", worst, {})
    return Replayed(record.drive, EXACT, worst, branches)


@dataclass(frozen=True)
class Crash:
    """A crashed drive's story: where it crashed, and the last decision that could have
    avoided it by itself."""

    drive: str
    crash_step: int
    critical_step: int | None
    """``t*``; None when no single deviation at any step avoids the crash."""
    chosen_action: int | None
    """The action taken at ``t*``."""
    avoiding_actions: tuple[int, ...]
    """The other actions at ``t*`` whose branch does not crash."""


def critical_decision(record: DriveRecord, replayed: Replayed) -> Crash:
    """The critical decision of a crashed drive, from the branches of all its steps."""
    crash_step = len(record.actions) - 1
    for t in sorted(replayed.branches, reverse=True):
        chosen = int(record.actions[t])
        avoid = tuple(
            b.action for b in replayed.branches[t] if b.action != chosen and not b.crashed
        )
        if avoid:
            return Crash(record.drive, crash_step, t, chosen, avoid)
    return Crash(record.drive, crash_step, None, None, ())
