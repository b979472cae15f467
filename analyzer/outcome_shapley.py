"""Shapley values of what happened: how much *seeing* each feature at a step contributed to
the outcome that followed, and, over whole episodes, to the policy's performance.

Both games play the policy with some features hidden. With the players ``C`` seen, the
**coalition policy** is ``pi_C(s) = argmax_a v_a(C; s)``: the action with the highest
interventional value of the coalition (Eq. 9, the same value function over the weighted
background that the SHAP values use; ties to the lowest action index). Seeing every
feature is the DQN itself, ``pi_all = argmax_a Q(s, a)``; seeing none, the action best on
the background's average, ``argmax_a base_a``.

- **Local** (at a recorded step ``t``): ``u_t(C) = B(t, pi_C(s_t))``, the branch outcome
  (:mod:`analyzer.replay`) of the action the coalition would take, once with the
  return-to-go and once with the crash indicator. Its Shapley values sum to
  ``u_t(all) - u_t(empty)`` (efficiency, to float64 rounding), and cost nothing beyond
  the A branches: every coalition takes one of the A actions.
- **Global** (Beechey, Smith and Şimşek's SVERL performance game, interventional):
  ``v(C)`` is the mean return (or the collision rate) over K seeded episodes in which the
  policy acts with ``pi_C`` at every step (:func:`global_game`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from math import factorial

import numpy as np

from analyzer.sampling import t_correction
from analyzer.shapley import coalitions


def coalition_actions(v: np.ndarray) -> np.ndarray:
    """``(..., K)``: ``pi_C`` for coalition values ``v (..., K, A)``; ties to the lowest
    action index (``argmax``)."""
    actions: np.ndarray = np.argmax(v, axis=-1)
    return actions


def local_values(v: np.ndarray, outcome: np.ndarray) -> np.ndarray:
    """Exact local outcome Shapley values ``(n, P)`` from every coalition's values
    ``v (n, 2^P, A)`` and each action's branch outcome ``outcome (n, A)``."""
    v = np.asarray(v, dtype=np.float64)
    k = v.shape[1]
    p = int(np.log2(k))
    if 2**p != k:
        raise ValueError(f"v must hold 2^P coalitions, got {k}")
    u = np.take_along_axis(np.asarray(outcome, float), coalition_actions(v), axis=1)  # (n, K)
    return shapley_of(u)


def shapley_of(u: np.ndarray) -> np.ndarray:
    """``(..., P)`` Shapley values of games given by every coalition's value ``u (..., 2^P)``
    (coalition ``k`` is bitmask ``k``), as weighted sums of marginal differences ``u(S + i)
    - u(S)``: a player that never changes the value gets exactly 0 (a difference of equal
    numbers), which a sum of the signed terms would leave at 1e-17."""
    u = np.asarray(u, dtype=np.float64)
    k = u.shape[-1]
    p = int(np.log2(k))
    sizes = np.array([bin(c).count("1") for c in range(k)])
    weight = np.array([factorial(t) * factorial(p - t - 1) / factorial(p) for t in range(p)])
    out = np.zeros((*u.shape[:-1], p))
    for i in range(p):
        without = np.flatnonzero((np.arange(k) >> i) & 1 == 0)
        diff = u[..., without | (1 << i)] - u[..., without]
        out[..., i] = diff @ weight[sizes[without]]
    return out


@dataclass(frozen=True)
class SampledGame:
    """Permutation-sampled Shapley values of a game and their standard errors (``(P,)``
    each), from ``rounds`` antithetic permutations (replicates; the same t-corrected SE as
    :mod:`analyzer.sampling`)."""

    values: np.ndarray
    se: np.ndarray
    rounds: int


def sampled_values(
    game: Callable[[np.ndarray], np.ndarray], players: int, rounds: int, seed: int
) -> SampledGame:
    """Shapley values of ``game`` (coalition masks ``(k, P)`` bool -> values ``(k,)``) by
    antithetic permutation sampling: each permutation and its reverse walk from the empty
    coalition to the full one, so that every replicate's values sum to ``v(all) -
    v(empty)`` exactly."""
    if rounds < 2:
        raise ValueError(f"need at least 2 permutations for a standard error, got {rounds}")
    rng = np.random.default_rng([seed, 31])
    reps = np.zeros((rounds, players))
    for r in range(rounds):
        perm = rng.permutation(players)
        for order in (perm, perm[::-1]):
            masks = np.zeros((players + 1, players), dtype=bool)
            for k, j in enumerate(order):
                masks[k + 1 :, j] = True
            u = game(masks)
            reps[r, order] += np.diff(u) / 2.0
    mean = reps.mean(axis=0)
    se = reps.std(axis=0, ddof=1) / np.sqrt(rounds) * t_correction(rounds - 1)
    return SampledGame(mean, se, rounds)


def exact_values(game: Callable[[np.ndarray], np.ndarray], players: int) -> np.ndarray:
    """Shapley values ``(P,)`` of ``game`` by enumerating its 2^P coalitions."""
    return shapley_of(np.asarray(game(coalitions(players)), dtype=np.float64))


def mask_index(masks: np.ndarray) -> np.ndarray:
    """The bitmask index of each coalition mask ``(k, P)``: row ``k`` of
    :func:`analyzer.shapley.coalitions`."""
    masks = np.asarray(masks, dtype=bool)
    index: np.ndarray = (masks * (1 << np.arange(masks.shape[1]))).sum(axis=1)
    return index


def global_game(
    episode_outcomes: Callable[[Sequence[int]], Sequence[float] | np.ndarray], players: int
) -> Callable[[np.ndarray], np.ndarray]:
    """The SVERL performance game: ``episode_outcomes(coalition indexes)`` returns, for each
    coalition, the mean outcome of the seeded episodes driven by its policy ``pi_C``; this
    wraps it as a game over masks, each coalition's episodes driven once."""
    cache: dict[int, float] = {}

    def game(masks: np.ndarray) -> np.ndarray:
        idx = [int(i) for i in mask_index(masks)]
        todo = sorted({i for i in idx if i not in cache})
        if todo:
            for i, value in zip(todo, episode_outcomes(todo), strict=True):
                cache[i] = float(value)
        return np.asarray([cache[i] for i in idx])

    return game
