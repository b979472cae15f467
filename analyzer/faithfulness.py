"""Is a SHAP explanation faithful to the network it explains? Deletion and insertion
curves (AOPC), and the XRL-Bench (Xiong et al. 2024) and OpenXAI (Agarwal et al. 2022)
metrics AIM, AUM, PGI and PGU.

**Removing a feature** uses the value function of the SHAP values themselves (Eq. 8,
interventional): ``v_a(S) = sum_b w_b Q_a(x_S, z_b)`` over the analysis' weighted
background, so a removed feature takes the background's values. ``v_a(all) = Q_a(x)``
and ``v_a(empty)`` is the base value.

For a step with the DQN's action ``a`` (its argmax) and an order of the features (SHAP:
``|phi_a|`` descending, ties by feature order), for k = 0..M:

- deletion ``D_k = v_a(all but the first k)``, ``deletion_aopc = mean_k (D_0 - D_k)``:
  high when the first features carry the value;
- insertion ``I_k = v_a(the first k)``, ``insertion_aopc = mean_k (I_k - I_0)``.

With ``k = min(3, M // 2)``: AIM (AUM) is whether the argmax of ``v(.)`` over actions is
still ``a`` once the top (bottom) k features are removed (faithful: low AIM, high AUM);
PGI (PGU) is the mean ``|Q_a(x) - Q_a(x')|`` with Gaussian noise of ``noise`` times each
feature's standard deviation added to the top k (to the rest) (faithful: high PGI, low
PGU).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from recorder.activations import NUMPY
from recorder.qnet import Linear

ORDERS = ("shap", "random", "forest")
"""The orders whose curves are measured: SHAP's, seeded random ones, the forest's."""

HOW_TO_READ = {
    "deletion_aopc": "mean drop of Q(a) as the top-k features are removed; higher: the "
    "order puts the features the value rests on first. Compare shap with random.",
    "insertion_aopc": "mean gain of Q(a) from the base value as the top-k features are put "
    "back; higher is better (for a Q that the features push down, both can be negative)",
    "aim": "share of steps whose argmax action is unchanged with the top k removed: lower "
    "is more faithful",
    "aum": "share unchanged with the bottom k removed: higher is more faithful",
    "pgi": "mean |Q(a) change| with noise on the top k: higher is more faithful",
    "pgu": "mean |Q(a) change| with noise on the rest: lower is more faithful",
}

QFn = Callable[[np.ndarray], np.ndarray]
"""``Q(states (n, M)) -> (n, A)``, float64."""


@dataclass(frozen=True)
class FaithfulnessConfig:
    """The settings; not in the paper, which measures no faithfulness."""

    max_steps: int = 500
    """Steps evaluated at most; beyond, a seeded sample of this many."""
    max_rows: int = 5_000_000
    """Network rows (coalitions x background rows, over all steps) at most: a wide network
    gets fewer steps (car-following's gets all 500)."""
    random_orders: int = 5
    """Seeded random orders a step, averaged into the ``*_random`` curves."""
    noise: float = 0.1
    """PGI/PGU noise, as a share of each feature's standard deviation (OpenXAI's 0.1)."""
    draws: int = 10
    """Noisy copies of a state for PGI and PGU."""
    top_k: int = 3
    """k of AIM, AUM, PGI and PGU (at most M // 2)."""


def mlp(layers: Sequence[Linear], activation: str = "relu") -> QFn:
    """The Q-network's forward pass in float64 GEMMs (``activation`` between its affine
    layers, :data:`recorder.activations.NUMPY`),
    for the many coalition rows a step needs; no batch-invariance is needed here, and
    GEMMs are faster on so many rows than the recorder's fixed-order product."""
    ws = [(m.weight.astype(np.float64).T.copy(), m.bias.astype(np.float64)) for m in layers]

    act = NUMPY[activation]

    def q(states: np.ndarray) -> np.ndarray:
        h = np.asarray(states, dtype=np.float64)
        for i, (w, b) in enumerate(ws):
            h = h @ w + b
            if i < len(ws) - 1:
                act(h)
        return h

    return q


def order_by(scores: np.ndarray) -> np.ndarray:
    """Feature indexes by ``scores`` descending, ties by feature order (a stable sort)."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")


def coalition_values(
    q: QFn, x: np.ndarray, masks: np.ndarray, background: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """``v(S)`` for each mask row ``S`` (True: kept at ``x``): ``(K, A)``."""
    masks = np.asarray(masks, dtype=bool)
    k, m = masks.shape
    b = len(background)
    rows = np.where(masks[:, None, :], x[None, None, :], background[None, :, :])
    out = q(rows.reshape(k * b, m)).reshape(k, b, -1)
    mean: np.ndarray = np.einsum("kba,b->ka", out, weights / weights.sum())
    return mean


def curve_masks(order: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Deletion and insertion masks ``(M + 1, M)`` for an order of the features."""
    rank = np.empty(m, dtype=np.int64)
    rank[order] = np.arange(m)
    k = np.arange(m + 1)[:, None]
    inserted = rank[None, :] < k
    return ~inserted, inserted


@dataclass(frozen=True)
class StepFaithfulness:
    deletion: dict[str, np.ndarray]  # curve name -> (M + 1,) D_k
    insertion: dict[str, np.ndarray]
    aim: bool
    aum: bool
    pgi: float
    pgu: float

    def aopc(self, kind: str, name: str) -> float:
        c = (self.deletion if kind == "deletion" else self.insertion)[name]
        return float(np.mean(c[0] - c)) if kind == "deletion" else float(np.mean(c - c[0]))


def step_faithfulness(
    q: QFn,
    x: np.ndarray,
    phi: np.ndarray,
    action: int,
    orders: dict[str, np.ndarray | list[np.ndarray]],
    background: np.ndarray,
    weights: np.ndarray,
    std: np.ndarray,
    cfg: FaithfulnessConfig,
    rng: np.random.Generator,
) -> StepFaithfulness:
    """All metrics of one step. ``orders`` maps a curve name to one order, or to several
    (averaged, the random orders); ``phi`` is ``phi_a`` ``(M,)``."""
    return block_faithfulness(
        q, x[None], phi[None], [action], [orders], background, weights, std, cfg, rng
    )[0]


def block_faithfulness(
    q: QFn,
    xs: np.ndarray,
    phis: np.ndarray,
    actions: list[int],
    orders: list[dict[str, np.ndarray | list[np.ndarray]]],
    background: np.ndarray,
    weights: np.ndarray,
    std: np.ndarray,
    cfg: FaithfulnessConfig,
    rng: np.random.Generator,
) -> list[StepFaithfulness]:
    """:func:`step_faithfulness` of several steps with two network calls in all: every
    coalition of every step in one batch, and every noisy copy in another. The noise is
    drawn step by step (PGI's, then PGU's), as one step at a time would draw it."""
    n, m = xs.shape
    k = max(0, min(cfg.top_k, m // 2))
    plans, masks, noisy = [], [], []
    for x, phi, o_map in zip(xs, phis, orders, strict=True):
        layout: list[tuple[str, int]] = []
        step_masks = []
        for name, o in o_map.items():
            many = o if isinstance(o, list) else [o]
            dels, ins = zip(*(curve_masks(np.asarray(oo), m) for oo in many), strict=True)
            step_masks += [*dels, *ins]
            layout.append((name, len(many)))
        top = order_by(np.abs(phi))
        without_top = np.ones(m, dtype=bool)
        without_top[top[:k]] = False
        without_bottom = np.ones(m, dtype=bool)
        without_bottom[top[m - k :]] = False
        step_masks.append(np.stack([without_top, without_bottom]))
        masks.append(np.concatenate(step_masks))
        for mask in (~without_top, without_top):  # noise on the top k, then on the rest
            eps = rng.standard_normal((cfg.draws, m)) * (cfg.noise * std)[None, :]
            noisy.append(x[None, :] + eps * mask[None, :])
        plans.append(layout)
    sizes = [len(mk) for mk in masks]
    b = len(background)
    # a step's orders share many coalitions (with 5 features there are only 32): each
    # distinct one is evaluated once
    uniques = [np.unique(mk, axis=0, return_inverse=True) for mk in masks]
    rows = np.concatenate(
        [
            np.where(u[:, None, :], x[None, None, :], background[None])
            for (u, _), x in zip(uniques, xs, strict=True)
        ]
    )
    w = weights / weights.sum()
    distinct = np.einsum("kba,b->ka", q(rows.reshape(-1, m)).reshape(len(rows), b, -1), w)
    parts, at = [], 0
    for u, inverse in uniques:
        parts.append(distinct[at : at + len(u)][inverse.reshape(-1)])
        at += len(u)
    values = np.concatenate(parts)
    q_noisy = q(np.concatenate([xs, *noisy]))
    q_x, q_noisy = q_noisy[:n], q_noisy[n:].reshape(n, 2, cfg.draws, -1)
    out = []
    start = 0
    for i, (layout, size, a) in enumerate(zip(plans, sizes, actions, strict=True)):
        v = values[start : start + size]
        start += size
        deletion: dict[str, np.ndarray] = {}
        insertion: dict[str, np.ndarray] = {}
        j = 0
        for name, count in layout:
            block = v[j : j + 2 * count * (m + 1), a].reshape(2, count, m + 1)
            deletion[name], insertion[name] = block[0].mean(0), block[1].mean(0)
            j += 2 * count * (m + 1)
        aim, aum = bool(np.argmax(v[j]) == a), bool(np.argmax(v[j + 1]) == a)
        pgi, pgu = (float(np.mean(np.abs(q_noisy[i, t, :, a] - q_x[i, a]))) for t in (0, 1))
        out.append(StepFaithfulness(deletion, insertion, aim, aum, pgi, pgu))
    return out


def mean_se(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    n = len(v)
    se = float(v.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0
    return {"mean": float(v.mean()) if n else float("nan"), "se": se, "n": n}


__all__ = [
    "FaithfulnessConfig",
    "StepFaithfulness",
    "block_faithfulness",
    "coalition_values",
    "curve_masks",
    "mean_se",
    "order_by",
    "step_faithfulness",
]
