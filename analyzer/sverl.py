"""SVERL's performance game (Beechey, Smith and Şimşek, "Explaining Reinforcement Learning
with Shapley Values", ICML 2023), interventional: how much *seeing* each feature
contributes to how well the policy drives, over whole episodes.

For a coalition ``C`` of players seen, the policy acts with ``pi_C(s) = argmax_a v_a(C;
s)`` at every step (:mod:`analyzer.outcome_shapley`: the interventional value of the
coalition over the analysis' weighted background, the value function of the SHAP values).
The game's value ``v(C)`` is the mean return, and separately the collision rate, of K
seeded episodes driven so; every coalition drives the same K seeds (common random
numbers: the differences ``v(C + i) - v(C)`` are then free of the traffic's noise between
seeds). ``v(all)`` is the DQN's own performance on those seeds; ``v(empty)`` a fixed
action's (the one best on the background).

The Shapley values of this game are exact over all ``2^P`` coalitions up to
:data:`EXACT_PLAYERS` players, and permutation-sampled with standard errors beyond
(:func:`analyzer.outcome_shapley.sampled_values`, on the coalitions its permutations
visit, each driven once). Either way they sum to ``v(all) - v(empty)``.

Two errors are told apart: ``se``, the sampling error of the values given the K episodes
(0 when exact), and ``episode_se``, how much they would move with other seeds: the
values are linear in ``v``, a mean over episodes, so the per-episode values' spread gives
its standard error. :func:`drive_game` drives the coalitions a game needs (in this
process, :func:`coalition_episodes`, or a worker's, :func:`run_job`), and
:func:`performance_values` are the game's values.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from analyzer.outcome_shapley import exact_values, global_game, mask_index, sampled_values
from analyzer.sampling import t_correction
from infra.jsontypes import JsonObject
from recorder.qnet import MLP, load_qnet
from recorder.rollout import rollout
from recorder.scenario import make_env

if TYPE_CHECKING:
    import gymnasium as gym

EXACT_PLAYERS = 6
"""Exact enumeration up to this many players (2^6 = 64 coalitions); sampled beyond."""


class CoalitionPolicy:
    """``pi_C`` for one coalition ``mask`` over the features, as a driving policy
    (:func:`recorder.rollout.rollout`): it reports the DQN's Q-values, so that agreement
    (the share of steps on which ``pi_C`` takes the DQN's action) can be counted.

    Where the mixed rows are the state itself (every feature seen, or unseen but equal to
    the value every background row has), it takes the DQN's action (``argmax Q``, as
    ``v_a = sum_b w_b Q_a(s)``); seeing none otherwise, the action best on the
    background (``argmax base``); else the weighted mean of Q over the background rows
    with the seen features set to the state's (Eq. 9), in float64. Ties go to the lowest
    action index, as :func:`analyzer.outcome_shapley.coalition_actions`. So a coalition,
    and the same plus a player whose features are constant on the background, act alike
    wherever the state has that constant, to the bit (:func:`constant_players`)."""

    name = "coalition"

    def __init__(
        self, qnet: MLP, background: np.ndarray, weights: np.ndarray, mask: Sequence[bool]
    ) -> None:
        self.qnet = qnet
        self.bg = np.asarray(background, dtype=np.float32)
        w = np.asarray(weights, dtype=np.float64)
        self.w = w / w.sum()
        self.mask = np.asarray(mask, dtype=bool)
        if self.mask.shape != (self.bg.shape[1],):
            raise ValueError(f"mask must hold {self.bg.shape[1]} features, got {self.mask.shape}")
        self._fixed = self.bg.min(axis=0) == self.bg.max(axis=0)
        self._empty = int(np.argmax(self._value(self.bg)))

    def _value(self, rows: np.ndarray) -> np.ndarray:
        """``(A,)``: the coalition's value of each action over the weighted background."""
        value: np.ndarray = self.w @ self.qnet.outputs(rows).astype(np.float64)
        return value

    def reset(self, env: object, seed: int) -> None:
        pass

    def action(self, x: np.ndarray, q: np.ndarray) -> int:
        if (self.mask | (self._fixed & (x == self.bg[0]))).all():
            return int(np.argmax(q))
        if not self.mask.any():
            return self._empty
        mixed = self.bg.copy()
        mixed[:, self.mask] = x[self.mask]
        return int(np.argmax(self._value(mixed)))

    def act(self, obs: np.ndarray) -> tuple[int, np.ndarray]:
        x = np.asarray(obs, dtype=np.float32).reshape(-1)
        q = self.qnet.outputs(x)
        return self.action(x, q), q


@dataclass(frozen=True)
class CoalitionEpisodes:
    """One coalition's K episodes, in seed order."""

    coalition: int
    """The coalition's bitmask over the players."""
    returns: np.ndarray
    """``(K,)``: each episode's return (the env's own reward)."""
    crashed: np.ndarray
    """``(K,)`` bool: whether it ended in a collision."""
    lengths: np.ndarray
    agreement: float
    """The share of all its steps on which ``pi_C`` took the DQN's action."""
    stayed: tuple[int, ...] = ()
    """The watched players whose features kept the background's constant in every state
    the policy saw (:func:`coalition_episodes`' ``watch``)."""


def coalition_episodes(
    env: gym.Env[np.ndarray, int],
    qnet: MLP,
    background: np.ndarray,
    weights: np.ndarray,
    mask: Sequence[bool],
    seeds: Sequence[int],
    coalition: int = 0,
    watch: Mapping[int, Sequence[int]] | None = None,
) -> CoalitionEpisodes:
    """Drive ``pi_C`` (:class:`CoalitionPolicy` of ``mask``) in ``env`` from each seed;
    ``watch`` maps players whose features are constant on the background to those
    features, to tell which of them kept that constant throughout."""
    policy = CoalitionPolicy(qnet, background, weights, mask)
    const = np.asarray(background, dtype=np.float32)[0]
    watched = watch or {}
    kept = {i: True for i in watched}
    returns, crashed, lengths = [], [], []
    agree = steps = 0
    for seed in seeds:
        total, n, crash = 0.0, 0, False
        for s in rollout(env, policy, int(seed)):
            total += s.reward
            n += 1
            crash = s.crashed
            assert s.q is not None  # a CoalitionPolicy reports the DQN's Q
            agree += int(s.action == int(np.argmax(s.q)))
            for i in kept:
                cols = list(watched[i])
                kept[i] = kept[i] and bool(np.array_equal(s.state[cols], const[cols]))
        returns.append(total)
        crashed.append(bool(crash))
        lengths.append(n)
        steps += n
    return CoalitionEpisodes(
        coalition,
        np.asarray(returns, dtype=np.float64),
        np.asarray(crashed, dtype=bool),
        np.asarray(lengths, dtype=np.int64),
        agree / steps if steps else 0.0,
        tuple(i for i, k in kept.items() if k),
    )


@dataclass(frozen=True)
class Coalition:
    """A coalition to drive: its bitmask over the players, the features it sees, and the
    players constant on the background to watch (:func:`constant_players`)."""

    coalition: int
    mask: tuple[bool, ...]
    watch: dict[int, tuple[int, ...]]


@dataclass(frozen=True)
class CoalitionJob:
    """One coalition's episodes, for a worker process (or a Ray task)."""

    coalition: Coalition
    seeds: tuple[int, ...]
    env_id: str
    env_config: JsonObject
    model: str
    background: np.ndarray
    weights: np.ndarray
    allow_classes: tuple[str, ...] = ()
    """``--allow-class``: see :func:`recorder.scenario.make_env`."""


@lru_cache(maxsize=4)
def _qnet(model: str) -> MLP:
    return load_qnet(model).qnet


def run_job(job: CoalitionJob) -> CoalitionEpisodes:
    """:func:`coalition_episodes` in whatever process runs it; its result depends only on
    the job, so the split of the jobs over processes does not change a bit."""
    env = make_env(job.env_id, dict(job.env_config), allow_classes=job.allow_classes)
    try:
        c = job.coalition
        return coalition_episodes(
            env,
            _qnet(job.model),
            job.background,
            job.weights,
            c.mask,
            job.seeds,
            c.coalition,
            c.watch,
        )
    finally:
        env.close()


def feature_mask(coalition: int, members: Sequence[Sequence[int]], m: int) -> tuple[bool, ...]:
    """The features seen by coalition ``coalition`` (bit ``i``: player ``i``, whose
    features are ``members[i]``) among ``m``."""
    mask = np.zeros(m, dtype=bool)
    for i, cols in enumerate(members):
        if coalition >> i & 1:
            mask[list(cols)] = True
    return tuple(bool(b) for b in mask)


def constant_players(
    background: np.ndarray, members: Sequence[Sequence[int]]
) -> dict[int, tuple[int, ...]]:
    """The players all of whose features have one value on every background row (on one
    lane, ``ego_vy`` and ``front_vy``), with their features. Where a state has that value
    too, seeing such a player changes no coalition's action (:class:`CoalitionPolicy`),
    so the episodes of ``C + i`` are those of ``C`` whenever ``C``'s kept it throughout:
    they are driven once (as exact Shapley values skip dummy features,
    :mod:`analyzer.shapley`)."""
    bg = np.asarray(background)
    fixed = bg.min(axis=0) == bg.max(axis=0)
    return {
        i: tuple(int(j) for j in cols) for i, cols in enumerate(members) if fixed[list(cols)].all()
    }


def coalitions_needed(players: int, rounds: int, seed: int) -> list[int]:
    """The coalitions whose episodes the values need: all ``2^P`` up to
    :data:`EXACT_PLAYERS`, else those :func:`sampled_values`' permutations visit (it draws
    them from its seed alone, so a walk with a game of zeros finds them)."""
    if players <= EXACT_PLAYERS:
        return list(range(2**players))
    seen: set[int] = set()

    def record(masks: np.ndarray) -> np.ndarray:
        seen.update(int(i) for i in mask_index(masks))
        return np.zeros(len(masks))

    sampled_values(record, players, rounds, seed)
    return sorted(seen)


def drive_game(
    needed: Sequence[int],
    members: Sequence[Sequence[int]],
    background: np.ndarray,
    drive: Callable[[list[Coalition]], list[CoalitionEpisodes]],
) -> tuple[dict[int, CoalitionEpisodes], dict[int, int]]:
    """The episodes of every coalition in ``needed``, driven by ``drive`` (in this process,
    on workers, as Ray tasks: the results are the same), each watching the players
    constant on the background. By rounds of how many of those players a coalition
    holds: ``C + j`` shares the episodes of ``C`` (the same to the bit) when they kept
    ``j``'s constant throughout, else it is driven. The coalitions without them are driven
    first, whether needed or not. Returns every coalition's episodes and, for those that
    share, whose (driven) episodes they are."""
    m = np.asarray(background).shape[1]
    const = constant_players(background, members)
    dummy = sum(1 << i for i in const)
    wanted = sorted(set(needed) | {c & ~dummy for c in needed})
    results: dict[int, CoalitionEpisodes] = {}
    shared: dict[int, int] = {}
    for level in sorted({(c & dummy).bit_count() for c in wanted}):
        todo = []
        for c in (c for c in wanted if (c & dummy).bit_count() == level):
            # C + j shares C's episodes if they kept j's constant (C known a round earlier)
            kept = [
                c & ~(1 << j)
                for j in const
                if c >> j & 1 and j in getattr(results.get(c & ~(1 << j)), "stayed", ())
            ]
            if kept:
                shared[c] = shared.get(kept[0], kept[0])
                results[c] = replace(results[kept[0]], coalition=c)
            else:
                todo.append(Coalition(c, feature_mask(c, members, m), const))
        results.update({r.coalition: r for r in drive(todo)} if todo else {})
    return results, shared


@dataclass(frozen=True)
class PerformanceValues:
    """The Shapley values of one performance game (``(P,)`` arrays)."""

    values: np.ndarray
    se: np.ndarray
    """The sampling error given the K episodes; 0 when exact."""
    episode_se: np.ndarray
    """The standard error over the K episodes (t-corrected as :mod:`analyzer.sampling`);
    NaN with a single episode."""
    v_all: float
    v_empty: float
    method: str


def performance_values(
    outcome: Mapping[int, np.ndarray], players: int, rounds: int, seed: int
) -> PerformanceValues:
    """The values of the game ``v(C) = mean(outcome[C])`` (``outcome[C]``: the ``(K,)``
    per-episode outcomes of coalition bitmask ``C``, for every coalition
    :func:`coalitions_needed` lists)."""
    k = len(next(iter(outcome.values())))

    def game_of(value: Mapping[int, float]) -> Callable[[np.ndarray], np.ndarray]:
        return global_game(lambda todo: [value[c] for c in todo], players)

    mean = {c: float(np.mean(o)) for c, o in outcome.items()}
    per_episode = [{c: float(o[e]) for c, o in outcome.items()} for e in range(k)]
    if players <= EXACT_PLAYERS:
        values = exact_values(game_of(mean), players)
        se = np.zeros(players)
        reps = np.asarray([exact_values(game_of(v), players) for v in per_episode])
        method = f"exact: all {2**players} coalitions"
    else:
        s = sampled_values(game_of(mean), players, rounds, seed)
        values, se = s.values, s.se
        reps = np.asarray(
            [sampled_values(game_of(v), players, rounds, seed).values for v in per_episode]
        )
        method = f"sampled: {rounds} antithetic permutations"
    if k >= 2:
        episode_se = reps.std(axis=0, ddof=1) / np.sqrt(k) * t_correction(k - 1)
    else:
        episode_se = np.full(players, np.nan)
    return PerformanceValues(values, se, episode_se, mean[2**players - 1], mean[0], method)
