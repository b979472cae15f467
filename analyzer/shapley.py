"""Exact interventional Shapley values of an MLP's outputs, by enumerating coalitions.

For a state ``x``, a background ``B`` with weights ``w`` and a coalition ``S`` of features,
the value is (Eq. 8-9) ``v(S) = sum_b w_b f(x_S, b_rest)``: the features in ``S`` come from
``x``, the others from background row ``b``. The Shapley value of feature ``i`` is
(Eq. 10-11)

    phi_i = sum_{S not containing i} |S|! (M - |S| - 1)! / M! [v(S + i) - v(S)],

so that ``v(empty) + sum_i phi_i = v(all) = f(x)`` (efficiency). With M features there are
2^M coalitions; this module evaluates all of them for every state, so the values are
exact (to float32 rounding of the network's own arithmetic), not sampled.

Why it is fast, for the ReLU MLP ``f = L_n o relu o ... o relu o L_1``:

- **First layer is linear**: ``W1 (x_S, b_rest) = sum_{j in S} W1_j x_j + sum_{j not in S}
  W1_j b_j``. The first sum depends only on the state, the second only on the background
  row, so both are precomputed once per coalition and the first layer costs one add.
- **Last layer is linear**: the background average is taken on the last hidden layer,
  and the output layer is applied once per coalition instead of once per background row.
- **Shared coalitions**: ``v(empty)`` is the same for every state and ``v(all) = f(x)``
  needs no background.
- **Dummy features**: a feature equal in the state and in every background row (``ego_vy``
  on one lane) changes no coalition's value; it gets exactly 0 and is left out of the
  enumeration, halving the work for each such feature.
- Chunks of states keep the activations in cache, under ``torch.inference_mode``.
- **Batch-invariant**: the big GEMM is row-invariant for its large shapes (tested), and
  the small products go through :func:`recorder.qnet.affine`, so a state's values are the
  same bits alone, in any batch, at any thread count: in the analyzer and the service.

This was measured against shap's own explainers (``bench/shap_speed.py``); a loop over
shap calls is 5-17x slower at the same exactness.

Interaction values are the Shapley interaction index in the convention of shap's
``TreeExplainer.shap_interaction_values``: for ``i != j``

    Phi_ij = sum_{S without i, j} |S|! (M - |S| - 2)! / (2 (M - 1)!) *
             [v(S + i + j) - v(S + i) - v(S + j) + v(S)],

and ``Phi_ii = phi_i - sum_{j != i} Phi_ij``, so each row sums to ``phi_i``. (shap's
``Exact(interactions=2)`` computes Shapley-Taylor values, a different quantity.)
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from math import factorial

import numpy as np
import torch
from torch import nn

from recorder.qnet import affine

MAX_FEATURES = 14
"""2^14 coalitions per state is the practical limit of exact enumeration."""


@cache
def coalitions(m: int) -> np.ndarray:
    """All ``2^m`` coalitions as a bool matrix ``(2^m, m)``; row ``k`` is bitmask ``k``."""
    k = np.arange(2**m)[:, None]
    return ((k >> np.arange(m)[None, :]) & 1).astype(bool)


@cache
def shapley_matrix(m: int) -> np.ndarray:
    """``C`` of shape ``(m, 2^m)`` with ``phi = C @ v`` for coalition values ``v`` (Eq. 10)."""
    c = np.zeros((m, 2**m))
    for i in range(m):
        bit = 1 << i
        for s in range(2**m):
            if s & bit:
                continue
            size = s.bit_count()
            w = factorial(size) * factorial(m - size - 1) / factorial(m)
            c[i, s | bit] += w
            c[i, s] -= w
    return c


@cache
def interaction_matrix(m: int) -> np.ndarray:
    """``C`` of shape ``(m, m, 2^m)`` with ``Phi = C @ v`` (the Shapley interaction index,
    halved off the diagonal as in TreeExplainer; rows sum to phi)."""
    c = np.zeros((m, m, 2**m))
    if m >= 2:
        for i, j in itertools.permutations(range(m), 2):
            bi, bj = 1 << i, 1 << j
            for s in range(2**m):
                if s & (bi | bj):
                    continue
                size = s.bit_count()
                w = factorial(size) * factorial(m - size - 2) / (2 * factorial(m - 1))
                c[i, j, s | bi | bj] += w
                c[i, j, s | bi] -= w
                c[i, j, s | bj] -= w
                c[i, j, s] += w
    phi = shapley_matrix(m)
    for i in range(m):
        c[i, i] = phi[i] - (c[i].sum(axis=0) - c[i, i])
    return c


@dataclass(frozen=True)
class Explanation:
    """Exact Shapley values for ``n`` states, ``A`` outputs and ``M`` features.

    ``values[n, A, M]``; ``base[A]`` = v(empty); ``output[n, A]`` = f(x);
    ``interactions[n, A, M, M]`` or None; ``evaluations`` = network evaluations made
    (coalition x background row), which dummy features reduce.
    """

    values: np.ndarray
    base: np.ndarray
    output: np.ndarray
    interactions: np.ndarray | None
    evaluations: int

    def residual(self) -> float:
        """Largest ``|base + sum(phi) - f(x)|`` over states and outputs (efficiency)."""
        if len(self.values) == 0:
            return 0.0
        total = self.base[None, :] + self.values.sum(axis=2)
        return float(np.max(np.abs(total - self.output)))


class MLPShapley:
    """Exact interventional Shapley values of every output of a ReLU MLP.

    ``layers`` are the ``nn.Linear`` layers of ``f`` in order, with ReLU between them.
    ``background`` is ``(B, M)``, ``weights`` ``(B,)`` (normalised to sum to 1).
    """

    def __init__(
        self,
        layers: list[nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None = None,
        *,
        dtype: torch.dtype = torch.float32,
        chunk: int = 8,
    ) -> None:
        if not layers:
            raise ValueError("the network needs at least one linear layer")
        bg = np.array(background, dtype=np.float64)  # a private, writable copy
        if bg.ndim != 2 or bg.shape[1] != layers[0].in_features:
            raise ValueError(f"background must be (B, {layers[0].in_features}), got {bg.shape}")
        if len(bg) == 0:
            raise ValueError("the background needs at least one row")
        if bg.shape[1] > MAX_FEATURES:
            raise ValueError(
                f"exact enumeration takes 2^{bg.shape[1]} coalitions per state; at most "
                f"{MAX_FEATURES} features are supported"
            )
        w = np.full(len(bg), 1.0 / len(bg)) if weights is None else np.asarray(weights, float)
        if w.shape != (len(bg),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError("background weights must be finite, >= 0, one per row, not all 0")
        self.dtype = dtype
        self.chunk = int(chunk)
        self.background = bg
        self.weights = w / w.sum()
        self._uniform = bool(np.all(self.weights == self.weights[0]))
        self.m = bg.shape[1]
        with torch.inference_mode():
            self._w = [layer.weight.detach().to(dtype).clone() for layer in layers]
            self._b = [layer.bias.detach().to(dtype).clone() for layer in layers]
            self._bg = torch.as_tensor(bg, dtype=dtype)
            self._bw = torch.as_tensor(self.weights, dtype=dtype)
            self._bg_pre = self._bg @ self._w[0].T  # (B, H1): sum_j W1_j b_j
            self._buffers: dict[str, torch.Tensor] = {}
            # v(empty) = sum_b w_b f(b), with the same batch-invariant forward as f(x)
            self._base = (self._forward(self._bg).double() * self._bw.double()[:, None]).sum(0)
        self._plans: dict[tuple[int, ...], tuple[torch.Tensor, torch.Tensor]] = {}
        self._packed: dict[int, torch.Tensor] = {}

    @property
    def base(self) -> np.ndarray:
        """v(empty) for every output: the background's weighted mean output."""
        return self._base.numpy()

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        """f(x), batch-invariant: the same bits as :meth:`QNetwork.q_values`."""
        h = affine(x, self._w[0], self._b[0])
        for w, b in zip(self._w[1:], self._b[1:], strict=True):
            h = affine(torch.relu(h), w, b)
        return h

    def _buffer(self, name: str, shape: tuple[int, ...]) -> torch.Tensor:
        """A reused scratch tensor: fresh multi-MB allocations cost a page fault per page,
        which measured here as much as the GEMM itself."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = torch.empty(shape, dtype=self.dtype)
            self._buffers[name] = buf
        return buf

    def _linear_relu(
        self, i: int, h: torch.Tensor, w: torch.Tensor, b: torch.Tensor
    ) -> torch.Tensor:
        """``relu(h @ w.T + b)``.

        oneDNN's fused GEMM + bias + ReLU (the kernel torch's own compiler emits) saves
        two passes over the chunk's activations; ``addmm`` where that op is missing.
        """
        if FUSED and self.dtype == torch.float32:
            packed = self._packed.get(i)
            if packed is None:
                packed = self._packed[i] = torch.ops.mkldnn._reorder_linear_weight(w, None)
            return torch.ops.mkldnn._linear_pointwise(h, packed, b, "relu", [], "")
        out = self._buffer(f"h{i}", (h.shape[0], w.shape[0]))
        return torch.addmm(b, h, w.T, out=out).relu_()

    def _mean_output(self, pre1: torch.Tensor) -> torch.Tensor:
        """``sum_b w_b f(.)`` for pre-activations ``(c, K, B, H1)`` -> ``(c, K, A)``.

        In place, on 2-D views: one GEMM per hidden layer over all rows of the chunk.
        (Measured here, a 4-D ``@`` or an einsum for the background average took 2-6x
        longer.)
        """
        c, k, nb, _ = pre1.shape
        if len(self._w) == 1:
            return torch.einsum("ckbh,b->ckh", pre1, self._bw)
        h = pre1.view(c * k * nb, -1).relu_()
        for i, (w, b) in enumerate(zip(self._w[1:-1], self._b[1:-1], strict=True)):
            h = self._linear_relu(i, h, w, b)
        h = h.view(c * k, nb, -1)
        if self._uniform:
            mean = h.sum(dim=1).mul_(1.0 / nb)
        else:
            mean = h.mul_(self._bw[None, :, None]).sum(dim=1)
        return affine(mean, self._w[-1], self._b[-1]).view(c, k, -1)

    def _plan(self, active: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
        """For the middle coalitions over ``active`` features: their masks ``(K-2, m)`` and
        the background part of the first layer, ``(K-2, B, H1)``."""
        plan = self._plans.get(active)
        if plan is None:
            masks = torch.as_tensor(coalitions(len(active))[1:-1], dtype=self.dtype)
            w1 = self._w[0][:, list(active)]  # (H1, m)
            bw = self._bg[:, list(active)][:, :, None] * w1.T[None]  # (B, m, H1)
            # not in S: from the background
            y = self._bg_pre[None] - torch.einsum("km,bmh->kbh", masks, bw) + self._b[0]
            plan = (masks, y)
            self._plans[active] = plan
        return plan

    def dummies(self, x: np.ndarray) -> np.ndarray:
        """``(n, M)``: feature j is a dummy for state i if every background row equals x_j."""
        x = np.asarray(x, dtype=np.float64)
        lo, hi = self.background.min(axis=0), self.background.max(axis=0)
        return (lo == hi)[None, :] & (x == lo[None, :])

    def explain(
        self, x: np.ndarray, *, interactions: bool = False, progress: callable | None = None
    ) -> Explanation:  # type: ignore[valid-type]
        """Exact Shapley values (and optionally interactions) for states ``x (n, M)``."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"states must be (n, {self.m}), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("states must be finite")
        n, m = x.shape
        a = self._w[-1].shape[0]
        values = np.zeros((n, a, m))
        inter = np.zeros((n, a, m, m)) if interactions else None
        output = np.zeros((n, a))
        base = self.base
        evaluations = 0
        dummy = self.dummies(x)
        groups: dict[tuple[int, ...], list[int]] = {}
        for i, row in enumerate(dummy):
            groups.setdefault(tuple(np.flatnonzero(~row).tolist()), []).append(i)
        with torch.inference_mode():
            for active, rows in groups.items():
                for idx in _chunks(np.asarray(rows), self.chunk):
                    v, evals = self._coalition_values(x[idx], active)
                    evaluations += evals
                    output[idx] = v[:, -1]
                    k = len(active)
                    if k:
                        cols = list(active)
                        phi = np.einsum("mk,cka->cam", shapley_matrix(k), v)
                        values[np.ix_(idx, range(a), cols)] = phi
                        if inter is not None:
                            ph = np.einsum("ijk,cka->caij", interaction_matrix(k), v)
                            inter[np.ix_(idx, range(a), cols, cols)] = ph
                    if progress:
                        progress(len(idx))
        return Explanation(values, base, output, inter, evaluations)

    def _coalition_values(self, x: np.ndarray, active: tuple[int, ...]) -> tuple[np.ndarray, int]:
        """``v (c, 2^k, A)`` in float64 for states ``x (c, M)`` over ``active`` features."""
        xt = torch.as_tensor(x, dtype=self.dtype)
        c, k = len(x), len(active)
        full = self._forward(xt)  # f(x): no background
        v = torch.empty((c, 2**k, full.shape[1]), dtype=torch.float64)
        v[:, 0] = self._base
        v[:, -1] = full.double()
        evals = c
        if k >= 2:
            masks, y = self._plan(active)
            xw = xt[:, list(active)][:, :, None] * self._w[0][:, list(active)].T[None]
            # in S: from the state; summed feature by feature, the same for any chunk
            z = (masks[None, :, :, None] * xw[:, None, :, :]).sum(dim=2)
            # explicit contiguous output: a broadcast add may pick a permuted layout, and
            # the 2-D view below would then copy (measured: half the run time)
            pre1 = self._buffer("pre1", (c, *y.shape))
            torch.add(z[:, :, None, :], y[None], out=pre1)  # (c, K-2, B, H1)
            v[:, 1:-1] = self._mean_output(pre1).double()
            evals += c * (2**k - 2) * len(self.background)
        return v.numpy(), evals


def _fused_available() -> bool:
    """Whether torch has oneDNN's fused linear + ReLU, and it computes what it should."""
    try:
        w = torch.ops.mkldnn._reorder_linear_weight(torch.eye(2), None)
        out = torch.ops.mkldnn._linear_pointwise(
            torch.tensor([[1.0, -2.0]]), w, torch.zeros(2), "relu", [], ""
        )
        return bool(torch.equal(out, torch.tensor([[1.0, 0.0]])))
    except (AttributeError, RuntimeError):
        return False


FUSED = _fused_available()


def _chunks(idx: np.ndarray, size: int) -> Iterator[np.ndarray]:
    for start in range(0, len(idx), size):
        yield idx[start : start + size]


def brute_force(
    f: callable,
    x: np.ndarray,
    background: np.ndarray,  # type: ignore[valid-type]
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
