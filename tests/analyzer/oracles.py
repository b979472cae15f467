"""Test oracles, straight from the definitions: slow, plainly exact, and used only to
check the fast kernels (the exact SHAP kernel, the forest's counterfactual sweep)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from math import factorial
from typing import Any

import numpy as np

from analyzer.forest import Counterfactual, FlatForest
from analyzer.forest.counterfactuals import _candidates, _with_column
from analyzer.forest.kernels import _reachable_splits
from analyzer.shapley import coalitions
from recorder.qnet import as_linear


def brute_force(
    f: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    background: np.ndarray,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference implementation, straight from the definitions, in float64.

    ``f`` maps ``(n, M)`` float64 to ``(n, A)``. Returns ``(phi (n, A, M), Phi (n, A, M, M),
    base (A,))``. Slow: for tests only.
    """
    x = np.asarray(x, dtype=np.float64)
    bg = np.asarray(background, dtype=np.float64)
    w = np.full(len(bg), 1 / len(bg)) if weights is None else np.asarray(weights) / np.sum(weights)
    n, m = x.shape
    masks = coalitions(m)

    def v(xi: np.ndarray, mask: np.ndarray) -> np.ndarray:
        mixed = np.where(mask[None, :], xi[None, :], bg)
        return (np.asarray(f(mixed)) * w[:, None]).sum(axis=0)

    phi = np.zeros((n, 0, m))
    inter = np.zeros((n, 0, m, m))
    base = v(x[0], np.zeros(m, bool)) if n else np.zeros(0)
    a = len(base)
    phi = np.zeros((n, a, m))
    inter = np.zeros((n, a, m, m))
    for r in range(n):
        vals = {int(np.dot(mask, 1 << np.arange(m))): v(x[r], mask) for mask in masks}
        for i in range(m):
            for s, val in vals.items():
                if s >> i & 1:
                    continue
                size = bin(s).count("1")
                wt = factorial(size) * factorial(m - size - 1) / factorial(m)
                phi[r, :, i] += wt * (vals[s | 1 << i] - val)
            for j in range(m):
                if j == i:
                    continue
                for s, val in vals.items():
                    if s >> i & 1 or s >> j & 1:
                        continue
                    size = bin(s).count("1")
                    wt = factorial(size) * factorial(m - size - 2) / (2 * factorial(m - 1))
                    delta = vals[s | 1 << i | 1 << j] - vals[s | 1 << i] - vals[s | 1 << j] + val
                    inter[r, :, i, j] += wt * delta
            inter[r, :, i, i] = phi[r, :, i] - (inter[r, :, i].sum(axis=1) - inter[r, :, i, i])
    return phi, inter, base


def counterfactual_reference(
    self: FlatForest,
    x: Any,
    target: int,
    features: Sequence[str] | None = None,
    bounds: Mapping[str, tuple[float, float]] | None = None,
) -> Counterfactual | None:
    """The tests' reference for ``counterfactuals.counterfactual``: slow, plainly exact.

    Along one feature, with the others fixed, the forest is constant between
    consecutive thresholds of that feature on the nodes ``x`` can reach by moving it, so
    the nearest point of every such interval is one of its ends (the float32 values
    just at or just above a threshold) or a bound. All candidates are evaluated in one
    batch; the smallest ``|delta|`` wins, ties going to the first feature in
    ``features`` (default: all, in order) and then to the lower value.
    """
    row = np.asarray(x, dtype=np.float64).reshape(-1)
    if row.shape != (self.n_features,):
        raise ValueError(f"x must have {self.n_features} values, got shape {np.shape(x)}")
    if not np.isfinite(row).all():
        raise ValueError(f"x must be finite for a counterfactual, got {row.tolist()}")
    if not 0 <= target < self.n_classes:
        raise ValueError(f"target must be a class index in [0, {self.n_classes}), got {target}")
    names = tuple(self.feature_names if features is None else features)
    bounds = dict(bounds or {})
    for name in (*names, *bounds):
        if name not in self.feature_names:
            raise ValueError(f"unknown feature {name!r}; the features are {self.feature_names}")
    if int(self.predict(row)[0]) == target:
        return None

    owners: list[tuple[str, int, np.ndarray]] = []
    row32 = row.astype(np.float32)
    for name in names:
        j = self.feature_names.index(name)
        # Thresholds on unreachable nodes never matter; skipping them cuts the batch.
        reach = _reachable_splits(*self.tree_arrays(), self.roots, row32, j)
        cands = _candidates(self.threshold[reach], bounds.get(name))
        if cands.size:
            owners.append((name, j, cands))
    if not owners:
        return None
    batch = np.concatenate([_with_column(row, j, c) for _, j, c in owners])
    hits = self.predict(batch) == target

    best: Counterfactual | None = None
    start = 0
    for name, j, cands in owners:
        hit = hits[start : start + cands.size]
        start += cands.size
        if not hit.any():
            continue
        ok = cands[hit]
        k = int(np.argmin(np.abs(ok - row[j])))
        if best is None or abs(ok[k] - row[j]) < abs(best.delta):
            to = float(ok[k])
            best = Counterfactual(name, float(row[j]), to, to - float(row[j]))
    return best


ACTIVATIONS64: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "relu": lambda h: np.maximum(h, 0.0),
    "tanh": np.tanh,
    "elu": lambda h: np.where(h > 0, h, np.expm1(np.minimum(h, 0.0))),
    "leaky_relu": lambda h: np.where(h > 0, h, 0.01 * h),
}


def torch_relu_net(qnet: Any, dtype: Any) -> Callable[[np.ndarray], np.ndarray]:
    """A ReLU network's weights in torch's ``nn.Linear`` (its GEMMs), in ``dtype``
    (``torch.float32`` or ``float64``): an oracle outside our arithmetic, outputs in
    float64."""
    import torch

    layers = [torch.nn.Linear(a, b).to(dtype) for a, b in itertools.pairwise(qnet.sizes)]
    with torch.no_grad():
        for lin, ours in zip(layers, qnet.linears(), strict=True):
            lin.weight.copy_(torch.from_numpy(ours.weight))
            lin.bias.copy_(torch.from_numpy(ours.bias))
    net = torch.nn.Sequential(*[m for lin in layers for m in (lin, torch.nn.ReLU())][:-1])

    def f(z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.as_tensor(z, dtype=dtype)).numpy().astype(np.float64)

    return f


def mlp64(layers: Sequence[Any], activation: str) -> Callable[[np.ndarray], np.ndarray]:
    """The MLP in float64 numpy, with ``activation`` between its layers: an oracle
    independent of the kernels (and of torch's arithmetic). ``layers`` are ours or torch's."""
    ws = [
        (lay.weight.astype(np.float64), lay.bias.astype(np.float64))
        for lay in map(as_linear, layers)
    ]
    act = ACTIVATIONS64[activation]

    def f(x: np.ndarray) -> np.ndarray:
        h = np.asarray(x, dtype=np.float64)
        for i, (w, b) in enumerate(ws):
            h = h @ w.T + b
            if i < len(ws) - 1:
                h = act(h)
        return h

    return f


def exact_values(
    f: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    background: np.ndarray,
    weights: np.ndarray | None = None,
    players: Sequence[Sequence[int]] | None = None,
) -> np.ndarray:
    """``(n, A, P)``: interventional Shapley values of ``f`` from the definition, by
    enumerating the 2^P coalitions of the players (default: each feature) over the
    whole background, in float64, at the float32 inputs a float32 network sees."""
    x = np.asarray(x, dtype=np.float32).astype(np.float64)
    bg = np.asarray(background, dtype=np.float32).astype(np.float64)
    w = np.full(len(bg), 1 / len(bg)) if weights is None else np.asarray(weights) / np.sum(weights)
    m = x.shape[1]
    groups = [[j] for j in range(m)] if players is None else [list(p) for p in players]
    p = len(groups)
    member = np.zeros((p, m), bool)
    for k, cols in enumerate(groups):
        member[k, cols] = True
    masks = coalitions(p) @ member.astype(np.int64) > 0  # (2^p, m): features present
    c = np.zeros((p, 2**p))  # phi_i = sum_s c[i, s] v(s), straight from Eq. 10
    for i in range(p):
        bit = 1 << i
        for s in range(2**p):
            if not s & bit:
                size = bin(s).count("1")
                wt = factorial(size) * factorial(p - size - 1) / factorial(p)
                c[i, s | bit] += wt
                c[i, s] -= wt
    out = []
    for xi in x:
        mixed = np.where(masks[:, None, :], xi[None, None, :], bg[None])  # (K, B, M)
        v = np.einsum("b,kba->ka", w, f(mixed.reshape(-1, m)).reshape(len(masks), len(bg), -1))
        out.append((c @ v).T)
    return np.asarray(out)


def _sigmoid64(h: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-h))


ACTIVATIONS64.update(
    {
        "sigmoid": _sigmoid64,
        "silu": lambda h: h * _sigmoid64(h),
        "softplus": lambda h: np.where(h > 20, h, np.log1p(np.exp(np.minimum(h, 20.0)))),
        "gelu": lambda h: 0.5 * h * (1.0 + np.vectorize(math.erf)(h / math.sqrt(2.0))),
        "selu": lambda h: (
            1.0507009873554805
            * np.where(h > 0, h, 1.6732632423543772 * np.expm1(np.minimum(h, 0.0)))
        ),
        "relu6": lambda h: np.clip(h, 0.0, 6.0),
    }
)
"""Written from the definitions (torch's defaults), apart from recorder.activations."""


def group_brute_force(
    f: Callable[[np.ndarray], np.ndarray],
    x: np.ndarray,
    background: np.ndarray,
    weights: np.ndarray,
    groups: Sequence[Sequence[int]],
) -> tuple[np.ndarray, np.ndarray]:
    """Shapley values with the groups of features as players, from the definition, in
    float64: ``(values (n, A, G), base (A,))``, ``v(S)`` the weighted mean over the
    background of ``f`` with the features of S's groups from ``x``."""
    x = np.asarray(x, dtype=np.float64)
    bg = np.asarray(background, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64) / np.sum(weights)
    g = len(groups)

    def v(xi: np.ndarray, members: int) -> np.ndarray:
        mask = np.zeros(x.shape[1], bool)
        for k in range(g):
            if members >> k & 1:
                mask[list(groups[k])] = True
        mixed = np.where(mask[None, :], xi[None, :], bg)
        return (np.asarray(f(mixed)) * w[:, None]).sum(axis=0)

    base = v(x[0], 0)
    out = np.zeros((len(x), len(base), g))
    for r in range(len(x)):
        vals = [v(x[r], s) for s in range(1 << g)]
        for k in range(g):
            for s in range(1 << g):
                if s >> k & 1:
                    continue
                size = bin(s).count("1")
                wt = factorial(size) * factorial(g - size - 1) / factorial(g)
                out[r, :, k] += wt * (vals[s | 1 << k] - vals[s])
    return out, base


CALIBRATION_NETS = (
    # sizes, activation, background rows, uneven (k-means-like) weights
    ((8, 64, 64, 5), "relu", 10, True),
    ((8, 32, 3), "tanh", 24, False),
    ((8, 96, 96, 4), "elu", 10, True),
    ((8, 48, 48, 5), "leaky_relu", 16, True),
)


def trained(sizes: tuple[int, ...], activation: str, seed: int = 0) -> list[Any]:
    """An MLP fitted for 300 Adam steps to a non-additive function of its inputs, so that
    its Shapley values depend on the order the features enter in."""
    import torch  # slow to import: only the calibration tests train
    from torch import nn

    torch.manual_seed(seed)
    layers = [nn.Linear(a, b) for a, b in itertools.pairwise(sizes)]
    act = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "leaky_relu": nn.LeakyReLU}
    mods: list[nn.Module] = []
    for i, layer in enumerate(layers):
        mods += [layer] if i == len(layers) - 1 else [layer, act[activation]()]
    net = nn.Sequential(*mods)
    x = torch.randn(1500, sizes[0], generator=torch.Generator().manual_seed(seed))
    targets = [
        torch.sin(2 * x[:, 0]) * x[:, 1],
        torch.relu(x[:, 2] - x[:, 3]) * x[:, 4],
        x[:, 5] * x[:, 6] + x[:, 7] ** 2,
        torch.tanh(x[:, 0] + x[:, 2] * x[:, 5]),
        (x[:, 1] > 0).float() * x[:, 3],
    ]
    y = torch.stack(targets[: sizes[-1]], 1)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(300):
        opt.zero_grad()
        ((net(x) - y) ** 2).mean().backward()
        opt.step()
    return layers
