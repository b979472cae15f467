"""Exact interventional Shapley values of an MLP's outputs, by enumerating coalitions.

For a state ``x``, a background ``B`` with weights ``w`` and a coalition ``S``, the value is
(Eq. 8-9) ``v(S) = sum_b w_b f(x_S, b_rest)``, and feature ``i``'s Shapley value (Eq. 10-11)

    phi_i = sum_{S not containing i} |S|! (M - |S| - 1)! / M! [v(S + i) - v(S)],

so ``v(empty) + sum_i phi_i = f(x)`` (efficiency). All 2^M coalitions are evaluated: the
values are exact to float32 rounding of the network's own arithmetic. Interaction values
are the Shapley interaction index of shap's ``TreeExplainer`` (not ``Exact``'s
Shapley-Taylor values): for ``i != j``

    Phi_ij = sum_{S without i, j} |S|! (M - |S| - 2)! / (2 (M - 1)!) *
             [v(S + i + j) - v(S + i) - v(S + j) + v(S)],

and ``Phi_ii = phi_i - sum_{j != i} Phi_ij``, so each row sums to ``phi_i``.

The first and last layers are linear: the state's and the background's first-layer sums
are precomputed per coalition, and the background average is taken on the last hidden
layer. Dummy features (equal in the state and every background row) get exactly 0 and
leave the enumeration; background rows equal outside ``S`` are merged; ReLU units dead on
every row of a coalition are skipped; chunks of states run in one numba call without the
GIL (:func:`analyzer.coalitions.kernel`). Sums run in a fixed order, on one BLAS thread
(:func:`one_blas_thread`), averages in float64: a state's values are the same bits in any
batch on one machine. Measured figures: docs/scale.md, "Measured behind the code".
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import cache
from math import factorial
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from analyzer.coalitions import Plan, hidden_layers, kernel
from infra.threads import on_one_blas_thread, run_tasks
from recorder.activations import CODES, ZERO_BELOW, batch_invariant
from recorder.affine import affine
from recorder.qnet import as_linear

if TYPE_CHECKING:
    import torch

    from recorder.qnet import Linear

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
    """Exact interventional Shapley values of every output of an MLP.

    ``layers`` are the linear layers of ``f`` in order (:class:`recorder.qnet.Linear`, or
    torch's: anything with ``weight (out, in)`` and ``bias (out,)``), with
    ``activation`` (a key of :data:`recorder.activations.CODES`) between them. ``dtype``
    is the network's arithmetic: float32 as the policy computes, float64 for a reference.
    ``background`` is ``(B, M)``, ``weights`` ``(B,)`` (normalised to sum to 1).
    """

    @on_one_blas_thread
    def __init__(
        self,
        layers: Sequence[Linear | torch.nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None = None,
        *,
        dtype: npt.DTypeLike = np.float32,
        chunk: int = 8,
        activation: str = "relu",
    ) -> None:
        if not layers:
            raise ValueError("the network needs at least one linear layer")
        linears = [as_linear(layer) for layer in layers]
        if activation not in CODES:
            raise ValueError(f"activation {activation!r} is not one of {list(CODES)}")
        self.activation = activation
        self._act = batch_invariant(activation)
        self._act_code = CODES[activation]
        self._skip_dead = activation in ZERO_BELOW
        bg = np.array(background, dtype=np.float64)  # a private, writable copy
        if bg.ndim != 2 or bg.shape[1] != linears[0].in_features:
            raise ValueError(f"background must be (B, {linears[0].in_features}), got {bg.shape}")
        if len(bg) == 0:
            raise ValueError("the background needs at least one row")
        w = np.full(len(bg), 1.0 / len(bg)) if weights is None else np.asarray(weights, float)
        if w.shape != (len(bg),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError("background weights must be finite, >= 0, one per row, not all 0")
        self.dtype = dtype
        self.chunk = int(chunk)
        self.background = bg
        self.weights = w / w.sum()
        self.m: int = bg.shape[1]
        self._np_dtype = np.dtype(dtype)
        self._w = [layer.weight.astype(self._np_dtype) for layer in linears]
        self._b = [layer.bias.astype(self._np_dtype) for layer in linears]
        # v(empty) = sum_b w_b f(b), with the same batch-invariant forward as f(x)
        f_bg = self._forward(bg.astype(self._np_dtype)).astype(np.float64)
        self._base: np.ndarray = (f_bg * self.weights[:, None]).sum(0)
        self._w1t = np.ascontiguousarray(self._w[0].T)  # (M, H1)
        self._last = (self._w[-1].astype(np.float64), self._b[-1].astype(np.float64))
        self._lo, hi = bg.min(axis=0), bg.max(axis=0)
        self._constant = self._lo == hi
        self._mean_bg = self.weights @ bg
        self._mid = hidden_layers(self._w[1:-1], self._b[1:-1], self._np_dtype, self._w[0].shape[0])
        self._widest_layer = max((w.shape[0] for w in self._w[:-1]), default=0)  # hidden
        self._local = threading.local()
        self._plans: dict[tuple[int, ...] | tuple[str, tuple[tuple[int, ...], ...]], Plan] = {}

    @property
    def base(self) -> np.ndarray:
        """v(empty) for every output: the background's weighted mean output."""
        return self._base

    def _forward(self, x: np.ndarray) -> np.ndarray:
        """f(x), batch-invariant: the same bits as :meth:`MLP.outputs`."""
        h = affine(x, self._w[0], self._b[0])
        for w, b in zip(self._w[1:], self._b[1:], strict=True):
            h = affine(self._act(h), w, b)
        return h

    def _buffer(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A reused scratch array: fresh multi-MB allocations cost a page fault per page,
        which can cost as much as the GEMM itself."""
        buffers = getattr(self._local, "buffers", None)
        if buffers is None:
            buffers = self._local.buffers = {}  # one set per thread
        buf = buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = np.empty(shape, dtype=self._np_dtype)
            buffers[name] = buf
        return buf

    def _plan(self, active: tuple[int, ...]) -> Plan:
        """The middle coalitions over ``active`` features, with their background rows
        merged where they coincide (see :class:`Plan`)."""
        plan = self._plans.get(active)
        if plan is None:
            plan = self._plans[active] = self._make_plan(active, coalitions(len(active))[1:-1])
        return plan

    def _group_plan(self, groups: tuple[tuple[int, ...], ...]) -> Plan:
        """The middle coalitions of groups as players: each group's features enter
        together, so coalition ``s`` of the groups is the union of its groups' features."""
        key = ("groups", groups)
        plan = self._plans.get(key)
        if plan is None:
            member = np.zeros((len(groups), self.m), dtype=bool)
            for g, cols in enumerate(groups):
                member[g, list(cols)] = True
            masks = (coalitions(len(groups))[1:-1].astype(np.int64) @ member) > 0
            plan = self._plans[key] = self._make_plan(tuple(range(self.m)), masks)
        return plan

    def _make_plan(self, active: tuple[int, ...], masks: np.ndarray) -> Plan:
        w1 = self._w[0].astype(np.float64)  # (H1, M)
        b1 = self._b[0].astype(np.float64)
        ys, ws, offsets = [], [], [0]
        for mask in masks:
            rest = np.ones(self.m, dtype=bool)
            rest[np.asarray(active)[mask]] = False
            # rows equal on the features the background supplies are one evaluation
            rows, inverse = np.unique(self.background[:, rest], axis=0, return_inverse=True)
            ws.append(np.bincount(inverse.ravel(), weights=self.weights, minlength=len(rows)))
            ys.append(b1[None, :] + rows @ w1[:, rest].T)
            offsets.append(offsets[-1] + len(rows))
        y = [blk.astype(self._np_dtype) for blk in ys]
        plan = Plan(
            cols=np.asarray(active, dtype=np.int64),
            masks=np.ascontiguousarray(masks),
            offsets=np.asarray(offsets, dtype=np.int64),
            yt=np.concatenate([blk.T.ravel() for blk in y]),
            ymax=np.stack([blk.max(axis=0) for blk in y]),
            ymin=np.stack([blk.min(axis=0) for blk in y]),
            weights=np.concatenate(ws),
            rows=offsets[-1],
            widest=int(np.diff(offsets).max()),
        )
        return plan

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the kernel and plan the coalitions of a
        state with no dummy features, so that a service's first request does not wait."""
        self.explain(self._mean_bg[None, :] + 1.0)

    def dummies(self, x: np.ndarray) -> np.ndarray:
        """``(n, M)``: feature j is a dummy for state i if every background row equals x_j."""
        x = np.asarray(x, dtype=np.float64)
        dummy: np.ndarray = self._constant[None, :] & (x == self._lo[None, :])
        return dummy

    @on_one_blas_thread
    def explain(
        self,
        x: np.ndarray,
        *,
        interactions: bool = False,
        progress: Callable[[int], object] | None = None,
        workers: int = 1,
    ) -> Explanation:
        """Exact Shapley values (and optionally interactions) for states ``x (n, M)``.

        ``workers`` threads share the chunks (the kernel runs without the GIL); the values
        are the same bits with any number of them.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"states must be (n, {self.m}), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("states must be finite")
        if self.m > MAX_FEATURES:
            raise ValueError(
                f"exact enumeration takes 2^{self.m} coalitions per state; at most "
                f"{MAX_FEATURES} features are supported: sample them (--shap sampled), or "
                "enumerate groups of them (--shap groups)"
            )
        n, m = x.shape
        a = self._w[-1].shape[0]
        values = np.zeros((n, a, m))
        inter = np.zeros((n, a, m, m)) if interactions else None
        output = np.zeros((n, a))
        evaluations = 0
        dummy = self.dummies(x)
        if not dummy.any():  # the usual case: one group, no index juggling
            groups = {tuple(range(m)): np.arange(n)}
        else:
            lists: dict[tuple[int, ...], list[int]] = {}
            for i, row in enumerate(dummy):
                lists.setdefault(tuple(np.flatnonzero(~row).tolist()), []).append(i)
            groups = {k: np.asarray(v) for k, v in lists.items()}
        tasks = [(act, idx) for act, rows in groups.items() for idx in _chunks(rows, self.chunk)]
        for act in groups:
            if len(act) >= 2:
                self._plan(act)  # built once, before any thread needs it

        def run(task: tuple[tuple[int, ...], np.ndarray]) -> tuple[np.ndarray, int]:
            return self._coalition_values(x[task[1]], task[0])

        with run_tasks(run, tasks, workers) as results:
            for (active, idx), (v, evals) in zip(tasks, results, strict=True):
                k = len(active)
                whole = k == m
                evaluations += evals
                output[idx] = v[:, -1]
                if k:
                    phi = np.einsum("mk,cka->cam", shapley_matrix(k), v)
                    if whole:
                        values[idx] = phi
                    else:
                        values[np.ix_(idx, np.arange(a), np.asarray(active))] = phi
                    if inter is not None:
                        ph = np.einsum("ijk,cka->caij", interaction_matrix(k), v)
                        if whole:
                            inter[idx] = ph
                        else:
                            at = np.asarray(active)
                            inter[np.ix_(idx, np.arange(a), at, at)] = ph
                if progress:
                    progress(len(idx))
        return Explanation(values, self.base, output, inter, evaluations)

    @on_one_blas_thread
    def explain_groups(
        self,
        x: np.ndarray,
        groups: Sequence[Sequence[int]],
        *,
        interactions: bool = False,
        progress: Callable[[int], object] | None = None,
        workers: int = 1,
    ) -> Explanation:
        """Exact Shapley values with groups of features as the players (Owen's
        "Shapley values of a game between groups"): ``values (n, A, G)``, by enumerating
        the 2^G coalitions of groups, each feature of a group present or absent with it.

        ``groups`` must partition the features. ``base + sum over groups = f(x)``, and
        ``interactions`` are the groups' pairwise Shapley interaction index (G x G).
        """
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"states must be (n, {self.m}), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("states must be finite")
        key = tuple(tuple(int(j) for j in g) for g in groups)
        flat = sorted(j for g in key for j in g)
        if flat != list(range(self.m)) or any(not g for g in key):
            raise ValueError("groups must be non-empty and hold every feature exactly once")
        g = len(key)
        if g > MAX_FEATURES:
            raise ValueError(f"{g} groups: exact enumeration takes 2^{g} coalitions a state")
        plan = self._group_plan(key) if g >= 2 else None
        n, a = len(x), self._w[-1].shape[0]
        values = np.zeros((n, a, g))
        inter = np.zeros((n, a, g, g)) if interactions else None
        output = np.zeros((n, a))
        evaluations = 0
        tasks = list(_chunks(np.arange(n), self.chunk))

        def run(idx: np.ndarray) -> tuple[np.ndarray, int]:
            return self._values_of(x[idx], plan, 2**g)

        with run_tasks(run, tasks, workers) as results:
            for idx, (v, evals) in zip(tasks, results, strict=True):
                evaluations += evals
                output[idx] = v[:, -1]
                values[idx] = np.einsum("mk,cka->cam", shapley_matrix(g), v)
                if inter is not None:
                    inter[idx] = np.einsum("ijk,cka->caij", interaction_matrix(g), v)
                if progress:
                    progress(len(idx))
        return Explanation(values, self.base, output, inter, evaluations)

    @on_one_blas_thread
    def coalition_values(
        self, x: np.ndarray, groups: Sequence[Sequence[int]] | None = None
    ) -> np.ndarray:
        """``v (n, 2^P, A)`` in float64: the value (Eq. 9) of every coalition of the players,
        the features or ``groups`` (which partition them), coalition ``k`` being bitmask
        ``k``. What a state's Shapley values are made from, and what a coalition policy
        ``argmax_a v_a(C)`` reads (:mod:`analyzer.outcome_shapley`)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m or not np.isfinite(x).all():
            raise ValueError(f"states must be finite and (n, {self.m}), got {x.shape}")
        if groups is None:
            p = self.m
            plan = self._plan(tuple(range(p))) if p >= 2 else None
        else:
            key = tuple(tuple(int(j) for j in g) for g in groups)
            if sorted(j for g in key for j in g) != list(range(self.m)):
                raise ValueError("groups must hold every feature exactly once")
            p = len(key)
            plan = self._group_plan(key) if p >= 2 else None
        if p > MAX_FEATURES:
            raise ValueError(f"{p} players: 2^{p} coalitions a state is past exact enumeration")
        parts = [
            self._values_of(x[idx], plan, 2**p)[0] for idx in _chunks(np.arange(len(x)), self.chunk)
        ]
        return np.concatenate(parts) if parts else np.zeros((0, 2**p, self._w[-1].shape[0]))

    def _coalition_values(self, x: np.ndarray, active: tuple[int, ...]) -> tuple[np.ndarray, int]:
        """``v (c, 2^k, A)`` in float64 for states ``x (c, M)`` over ``active`` features."""
        k = len(active)
        plan = self._plan(active) if k >= 2 else None
        return self._values_of(x, plan, 2**k)

    def _values_of(
        self, x: np.ndarray, plan: Plan | None, n_coalitions: int
    ) -> tuple[np.ndarray, int]:
        """``v (c, K, A)``: v(empty), the plan's middle coalitions, then f(x)."""
        xt = np.ascontiguousarray(x, dtype=self._np_dtype)
        c = len(x)
        full = self._forward(xt)  # f(x): no background
        v = np.empty((c, n_coalitions, full.shape[1]))
        v[:, 0] = self.base
        v[:, -1] = full
        evals = c
        if plan is not None and len(self._w) == 1:  # f is linear: f(E[z]) = E[f(z)]
            masks = plan.masks
            mixed = np.repeat(self._mean_bg[None, None, :], c, axis=0).repeat(len(masks), 1)
            for s, mask in enumerate(masks):
                cols = plan.cols[mask]
                mixed[:, s, cols] = x[:, cols]
            w1, b1 = self._last
            v[:, 1:-1] = mixed @ w1.T + b1
            evals += c * len(masks)
        elif plan is not None:
            widest, first, width = plan.widest, self._w[0].shape[0], self._widest_layer
            kernel(
                xt,
                plan.cols,
                plan.masks,
                plan.offsets,
                plan.yt,
                plan.ymax,
                plan.ymin,
                self._w1t,
                *self._mid,
                plan.weights,
                *self._last,
                self._buffer("at", (first * widest,)),
                self._buffer("bm", (first * width,)),
                self._buffer("h", (widest * width,)),
                self._buffer("g", (widest * width,)),
                v,
                self._act_code,
                self._skip_dead,
            )
            evals += c * plan.rows
        return v, evals


def _chunks(idx: np.ndarray, size: int) -> Iterator[np.ndarray]:
    for start in range(0, len(idx), size):
        yield idx[start : start + size]
