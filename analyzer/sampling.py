"""Sampled interventional Shapley values with standard errors, for any number of features.

Exact enumeration costs 2^M coalitions a state (:mod:`analyzer.shapley`); beyond about
14 features the values are estimated instead, by **antithetic permutation sampling with
the background stratified**:

- A *round* draws, for every background row ``z_b`` (weight ``w_b``), one random
  permutation ``pi_b`` of the features. Walking ``pi_b`` from ``z_b`` to ``x``, one
  feature at a time, gives each feature's marginal contribution
  ``Delta_i(pi_b, z_b) = f(x_{S + i}, z_rest) - f(x_S, z_rest)``; the reversed
  permutation gives a second, negatively correlated one (antithetic). Their mean is
  ``m_bi``, and the round's estimate is ``phi_i = sum_b w_b m_bi``.
- **Efficiency is exact**: along a permutation the contributions telescope to
  ``f(x) - f(z_b)``, so every round's values sum to ``f(x) - sum_b w_b f(z_b) = f(x) -
  base``, whatever was sampled (to float64 rounding, about 1e-16).
- **Unbiased**: each ``m_bi`` is unbiased for row b's Shapley value with ``z_b`` as the
  baseline, and the interventional value is their weighted mean (Eq. 9).
- **Standard errors**: rounds are independent, so ``Var(phi_i) = sum_b w_b^2 s_bi^2 / R``
  after R rounds, with ``s_bi^2`` row b's sample variance over the rounds: a pooled
  estimate with B(R - 1) degrees of freedom, stable from R = 2.
- **Dummy features** (equal in the state and in every background row, like a presence
  flag that is always 1) take no part: they get exactly 0, as in the exact kernel, and
  the permutations run over the other features.
- **Stopping**: rounds come in pairs; after each pair, a state stops once its largest
  standard error (over features and actions) is at most ``tolerance``; at the latest at
  ``max_rounds`` (even). The two rounds of a pair are independent, so the service computes
  them at once on the two cores.

One background row per permutation (Strumbelj and Kononenko's sampling, stratified so
that efficiency holds) spends the network evaluations of one full-background permutation
on B different permutations; measured against shap's PermutationExplainer in
``bench/shap_speed.py``.

**Vectorised**: a round of one state is one batch of ``2 B (M - 1)`` coalitions. The first
layer is linear, so the chain of pre-activations is a cumulative sum of
``W1[:, j] (x_j - z_bj)`` along each permutation (and along its reverse);
the rest of the network is one GEMM per layer. **Seeded and batch-invariant**: the
permutations depend only on the seed and the round, a state is computed alone at fixed
shapes on one BLAS thread (a second measured no faster for one state's GEMMs, and the
bits are the same either way), so its values are the same bits in any batch, in the
analyzer and the service.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numba
import numpy as np
import torch
from torch import nn

from recorder.qnet import affine


@dataclass(frozen=True)
class SamplingConfig:
    """When to stop sampling. Not in the paper (which enumerates 5 features exactly)."""

    tolerance: float = 0.01
    """Stop once the largest standard error is at most this share of the range of Q."""
    max_rounds: int = 64
    """The cap: at most this many rounds a state (even; each ``2 B (M - 1)`` evaluations)."""
    min_rounds: int = 2
    """Rounds before the first check (the standard error needs two)."""
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.tolerance >= 0:
            raise ValueError(f"--shap-tolerance must be >= 0, got {self.tolerance}")
        if not 2 <= self.min_rounds <= self.max_rounds:
            raise ValueError(
                f"need 2 <= min_rounds <= max_rounds, got {self.min_rounds}, {self.max_rounds}"
            )


@dataclass(frozen=True)
class Sampled:
    """Sampled Shapley values for ``n`` states, ``A`` outputs, ``M`` features.

    ``values`` and ``se`` are ``(n, A, M)``; ``base (A,)``; ``output (n, A)`` = f(x);
    ``rounds (n,)`` the rounds each state took; ``evaluations`` the network evaluations.
    """

    values: np.ndarray
    se: np.ndarray
    base: np.ndarray
    output: np.ndarray
    rounds: np.ndarray
    evaluations: int

    def residual(self) -> float:
        if len(self.values) == 0:
            return 0.0
        return float(np.max(np.abs(self.base[None] + self.values.sum(2) - self.output)))


@numba.njit(nogil=True, cache=True)
def _chains(  # type: ignore[no-untyped-def]
    w1, perm, delta, y0, out
) -> None:
    """``out[0, k, b] = relu(y0_b + sum of the first k+1 contributions)`` and ``out[1, k,
    b]`` the same over the last k+1, of row b's permutation, where feature j contributes
    ``W1[:, j] (x_j - z_bj)``: running sums in float32, in the permutation's order, so
    that a feature equal in x and z_b adds exactly 0 and gets exactly 0. One pass, without
    the GIL (the numpy version of gathers and adds took a third of a round)."""
    b_rows, m = perm.shape
    h1 = w1.shape[1]
    acc_f = np.empty(h1, dtype=np.float32)
    acc_r = np.empty(h1, dtype=np.float32)
    for b in range(b_rows):
        acc_f[:] = y0[b]
        acc_r[:] = y0[b]
        for k in range(m - 1):
            jf = perm[b, k]
            jr = perm[b, m - 1 - k]
            df = delta[b, jf]
            dr = delta[b, jr]
            for h in range(h1):
                acc_f[h] += w1[jf, h] * df
                acc_r[h] += w1[jr, h] * dr
                out[0, k, b, h] = acc_f[h] if acc_f[h] > 0 else 0.0
                out[1, k, b, h] = acc_r[h] if acc_r[h] > 0 else 0.0


@lru_cache(maxsize=1)
def _blas_controller() -> Any:
    """threadpoolctl's controller, made once: finding the libraries costs about 2 ms, too
    much to pay on every request."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def _blas_threads(n: int = 1) -> Any:
    """A set number of BLAS threads while sampling, whatever the process' settings.
    OpenBLAS splits a GEMM's rows and columns between its threads, never a dot product,
    so a state's values are the same bits with 1 or 2 threads (tested)."""
    return _blas_controller().limit(limits=n, user_api="blas")


@lru_cache(maxsize=256)
def permutations(seed: int, round_: int, rows: int, m: int) -> np.ndarray:
    """``(rows, m)``: round ``round_``'s permutation for each background row."""
    rng = np.random.default_rng([seed, 17, round_])
    return rng.permuted(np.tile(np.arange(m), (rows, 1)), axis=1)


class PermutationSampler:
    """Sampled interventional Shapley values of every output of a ReLU MLP.

    ``layers`` are the ``nn.Linear`` layers in order with ReLU between them; the
    background ``(B, M)`` and its weights as in :class:`analyzer.shapley.MLPShapley`.
    ``tolerance`` is absolute here (the caller scales it by the range of Q).
    """

    def __init__(
        self,
        layers: Sequence[nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None = None,
        *,
        tolerance: float = 0.0,
        max_rounds: int = 64,
        min_rounds: int = 2,
        seed: int = 0,
        blas_threads: int = 1,
    ) -> None:
        bg = np.array(background, dtype=np.float64)
        if bg.ndim != 2 or bg.shape[1] != layers[0].in_features or len(bg) == 0:
            raise ValueError(f"background must be (B, {layers[0].in_features}), got {bg.shape}")
        w = np.full(len(bg), 1.0 / len(bg)) if weights is None else np.asarray(weights, float)
        if w.shape != (len(bg),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError("background weights must be finite, >= 0, one per row, not all 0")
        self.background = bg
        self.weights = w / w.sum()
        self.m = bg.shape[1]
        self.tolerance = float(tolerance)
        self.max_rounds, self.min_rounds, self.seed = int(max_rounds), int(min_rounds), int(seed)
        if self.max_rounds < 2 or self.max_rounds % 2 or self.min_rounds % 2:
            raise ValueError(
                f"rounds come in pairs: the cap ({self.max_rounds}) and the minimum "
                f"({self.min_rounds}) must be even and at least 2"
            )
        self.blas_threads = max(1, int(blas_threads))
        self._local = threading.local()
        with torch.inference_mode():
            ws = [layer.weight.detach().float().clone() for layer in layers]
            bs = [layer.bias.detach().float().clone() for layer in layers]
            self._ws, self._bs = ws, bs
            f_bg = self._forward(torch.as_tensor(bg, dtype=torch.float32)).double().numpy()
        self.f_bg = f_bg  # (B, A)
        self._constant = bg.min(axis=0) == bg.max(axis=0)
        self._base = (f_bg * self.weights[:, None]).sum(0)
        w1 = ws[0].numpy().T.astype(np.float64)  # (M, H1)
        self._w1 = w1.astype(np.float32)
        self._y0 = (bg @ w1 + bs[0].numpy().astype(np.float64)).astype(np.float32)
        self._mid = [
            (w.numpy().T.copy(), b.numpy().copy()) for w, b in zip(ws[1:], bs[1:], strict=True)
        ]

    @property
    def base(self) -> np.ndarray:
        return self._base

    @property
    def evaluations_per_round(self) -> int:
        """At most (dummy features take no part): ``2 B (M - 1)``."""
        return 2 * len(self.background) * max(self.m - 1, 0)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        """f(x), batch-invariant: the same bits as :meth:`QNetwork.q_values`."""
        h = affine(x, self._ws[0], self._bs[0])
        for w, b in zip(self._ws[1:], self._bs[1:], strict=True):
            h = affine(torch.relu(h), w, b)
        return h

    def explain(
        self, x: np.ndarray, *, progress: Any = None, workers: int = 1, round_pool: Any = None
    ) -> Sampled:
        """Sampled values and standard errors for states ``x (n, M)``.

        ``workers`` threads share the states; ``round_pool`` (an executor of 2 threads),
        given for one state, computes its two rounds of each pair at once. The values are
        the same bits either way."""
        from analyzer.shapley import run_tasks

        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"states must be (n, {self.m}), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("states must be finite")
        n = len(x)
        with torch.inference_mode():
            out = self._forward(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
        a = out.shape[1]
        values, se = np.zeros((n, a, self.m)), np.zeros((n, a, self.m))
        rounds = np.zeros(n, dtype=np.int64)

        def run(i: int) -> tuple[np.ndarray, np.ndarray, int, int]:
            return self._one(x[i], out[i], round_pool if workers <= 1 else None)

        threads = self.blas_threads if workers <= 1 else 1
        with _blas_threads(threads), run_tasks(run, range(n), workers) as results:
            evals = n  # f(x) of each state
            for i, (phi, err, r, k) in enumerate(results):
                values[i], se[i], rounds[i] = phi, err, r
                evals += k
                if progress:
                    progress(1)
        return Sampled(values, se, self.base, out, rounds, evals)

    def _buffer(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A float32 scratch array reused by this thread: a fresh multi-MB array costs a
        page fault a page on first touch, measured here at a third of a round."""
        buffers = self._local.__dict__.setdefault("buffers", {})
        buf = buffers.get(name)
        if buf is None or buf.shape != shape:
            buf = buffers[name] = np.empty(shape, dtype=np.float32)
        return buf

    def explain_groups(
        self,
        x: np.ndarray,
        groups: Sequence[Sequence[int]],
        *,
        interactions: bool = False,
        progress: Any = None,
        workers: int = 1,
        pool: Any = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Exact Shapley values with groups of features as players, ``(n, A, G)``, and
        their interactions ``(n, A, G, G)`` if asked: the 2^G coalitions of groups over
        the whole background, each state's coalitions in one GEMM a layer (the exact
        kernel's small per-coalition GEMMs are slower on wide networks). The same
        arithmetic as the sampled values, so ``base`` is shared and efficiency exact.
        With ``pool`` (2 threads), a state's two halves of coalitions are computed at once;
        the bits are the same either way."""
        from analyzer.shapley import coalitions, interaction_matrix, run_tasks, shapley_matrix

        x = np.asarray(x, dtype=np.float64)
        n, g = len(x), len(groups)
        idx = [np.asarray(list(cols), dtype=np.int64) for cols in groups]
        masks = coalitions(g)[1:-1].astype(np.float32)  # (K-2, G)
        with torch.inference_mode():
            out = self._forward(torch.as_tensor(x, dtype=torch.float32)).double().numpy()
        phi_m, inter_m = shapley_matrix(g), interaction_matrix(g) if interactions else None

        # always two halves, one GEMM each, with or without the pool: a GEMM's rows are
        # not the same bits when computed among other rows (OpenBLAS, measured)
        halves = np.array_split(np.arange(len(masks)), 2)

        def middle(delta: np.ndarray, part: np.ndarray) -> np.ndarray:
            """v of the coalitions ``part`` of the middle ones: their rows in one GEMM."""
            # per group and row: the sum over its features of W1_j (x_j - z_bj)
            parts = np.stack([delta[:, cols] @ self._w1[cols] for cols in idx])
            rows_b, h1 = parts.shape[1], parts.shape[2]
            flat = self._buffer("gpre", (len(part), rows_b * h1))
            np.matmul(masks[part], parts.reshape(g, -1), out=flat)
            flat.reshape(len(part), rows_b, h1)[:] += self._y0
            h = flat.reshape(-1, h1)
            for j, (w, b) in enumerate(self._mid):
                np.maximum(h, 0.0, out=h)
                h = np.matmul(h, w, out=self._buffer(f"g{j}", (len(h), w.shape[1])))
                h += b
            rows = h.astype(np.float64).reshape(len(part), rows_b, -1)
            return np.einsum("b,kba->ka", self.weights, rows)

        def run(i: int) -> tuple[np.ndarray, np.ndarray | None]:
            v = np.empty((2**g, out.shape[1]))
            v[0], v[-1] = self.base, out[i]
            if g >= 2:
                delta = (x[i][None, :] - self.background).astype(np.float32)  # (B, M)
                jobs = [(delta, part) for part in halves if len(part)]
                done = (
                    pool.map(lambda j: middle(*j), jobs)
                    if pool
                    else map(lambda j: middle(*j), jobs)
                )
                v[1:-1] = np.concatenate(list(done))
            values = np.einsum("mk,ka->am", phi_m, v)
            inter = None if inter_m is None else np.einsum("ijk,ka->aij", inter_m, v)
            return values, inter

        values = np.zeros((n, out.shape[1], g))
        inter = np.zeros((n, out.shape[1], g, g)) if interactions else None
        threads = self.blas_threads if workers <= 1 else 1
        with _blas_threads(threads), run_tasks(run, range(n), workers) as results:
            for i, (val, itr) in enumerate(results):
                values[i] = val
                if inter is not None:
                    inter[i] = itr
                if progress:
                    progress(1)
        return values, inter

    def _one(
        self, x: np.ndarray, fx: np.ndarray, pool: Any = None
    ) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One state: pairs of rounds until its largest standard error is within tolerance;
        returns the values, their standard errors, the rounds and the network evaluations.
        Rounds come two at a time (on ``pool``'s two threads, if given), so a state's
        rounds do not depend on how they were computed."""
        bgr = self.background
        b_rows, a = len(bgr), len(fx)
        active = np.flatnonzero(~(self._constant & (x == bgr[0])))
        m = len(active)
        phi_all, se_all = np.zeros((a, self.m)), np.zeros((a, self.m))
        if m <= 1:  # one feature takes all: phi = f(x) - base, exactly
            if m == 1:
                phi_all[:, active[0]] = fx - self.base
            return phi_all, se_all, 0, 0
        delta = (x[None, :] - bgr).astype(np.float64)  # (B, M)
        s1 = np.zeros((b_rows, m, a))
        s2 = np.zeros((b_rows, m, a))
        w2 = self.weights**2

        def one_round(k: int) -> np.ndarray:
            perm = active[permutations(self.seed, k, b_rows, m)]
            return self._round(delta, fx, perm)[:, active]

        r = 0
        while True:
            rounds = pool.map(one_round, (r, r + 1)) if pool else map(one_round, (r, r + 1))
            for pair in rounds:  # in round order
                s1 += pair
                s2 += pair * pair
            r += 2
            if r < self.min_rounds:
                continue
            var_b = np.maximum(s2 - s1 * s1 / r, 0.0) / (r - 1)  # per row, over rounds
            err = np.sqrt(np.einsum("b,bma->am", w2, var_b) / r)
            if err.max() <= self.tolerance or r >= self.max_rounds:
                phi_all[:, active] = np.einsum("b,bma->am", self.weights, s1) / r
                se_all[:, active] = err
                return phi_all, se_all, r, r * 2 * b_rows * (m - 1)

    def _round(self, delta: np.ndarray, fx: np.ndarray, perm: np.ndarray) -> np.ndarray:
        """``(B, M, A)``: each row's antithetic mean of the contributions of the features
        ``perm`` orders (the others' stay 0), one round."""
        b_rows, m = perm.shape
        rows = np.arange(b_rows)[:, None]
        h1 = self._w1.shape[1]
        # the first layer's activations after the first k features of the order (forward)
        # and after the last k (reversed), k = 1 .. M-1 (numba, without the GIL)
        pre = self._buffer("pre", (2, m - 1, b_rows, h1))
        _chains(self._w1, perm, delta.astype(np.float32), self._y0, pre)
        h = pre.reshape(-1, h1)
        for i, (w, b) in enumerate(self._mid):
            if i:
                np.maximum(h, 0.0, out=h)
            h = np.matmul(h, w, out=self._buffer(f"h{i}", (len(h), w.shape[1])))
            h += b
        a = h.shape[-1]
        vals = h.reshape(2, m - 1, b_rows, a)
        chain = np.empty((2, m + 1, b_rows, a))
        chain[:, 0] = self.f_bg  # v(empty) = f(z_b)
        chain[:, 1:m] = vals
        chain[:, m] = fx  # v(all) = f(x)
        step = np.diff(chain, axis=1)  # (2, M, B, A): the k-th feature added's contribution
        out = np.zeros((b_rows, self.m, a))
        out[rows, perm] = step[0].transpose(1, 0, 2)  # perm[b, k] entered k-th forward
        out[rows, perm[:, ::-1]] += step[1].transpose(1, 0, 2)  # and k-th backward
        return out / 2.0
