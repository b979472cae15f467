"""Sampled interventional Shapley values with honest standard errors, for any number of
features, where exact enumeration's 2^M coalitions a state (:mod:`analyzer.shapley`) cost
too much: antithetic permutation sampling with the background stratified.

A round ``k`` draws one permutation ``pi_kb`` of the players (features or groups) for each
background row ``z_b`` (weight ``w_b``); walking it from ``z_b`` to ``x`` and back
(antithetic) gives each player's mean marginal contribution ``m_kbi``. The round's estimate
``phi_i^(k) = sum_b w_b m_kbi`` is unbiased for the interventional value (Eq. 9-11), and
``phi_i`` is its mean over R rounds. Efficiency is exact (the contributions telescope to
``f(x) - f(z_b)``); a dummy player gets exactly 0 with a standard error of 0. The rounds
are independent replicates of the whole estimator, so

    s_i^2 = sum_k (phi_i^(k) - phi_i)^2 / (R - 1),
    SE_i  = sqrt( (c(R - 1) s_i / sqrt(R))^2 + (eps F)^2 ),   c(nu) = t_{nu,0.975} / z_{0.975},

``c`` the Student-t correction for few rounds, ``eps F`` float32's resolution
(:data:`RESOLUTION`) times the state's largest |f(x)| or |base|. Rounds come in pairs; from
:data:`MIN_ROUNDS` on, a state stops once ``max_{i,a} SE_ia <= tolerance``, at the latest
at ``max_rounds``. A round of a state is one batch of ``2 B (P - 1)`` coalitions: the first
layer is a cumulative sum along each permutation, the rest one GEMM per layer (any
elementwise activation). The permutations depend only on the seed, the round and the
state's bits (:func:`state_key`), and a state runs alone on one BLAS thread, so its values
are the same bits in any batch on one machine, and agree to float32 rounding across CPUs
(OpenBLAS picks its kernel by CPU). Measured figures: docs/scale.md, "Measured behind the code".
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numba
import numpy as np

from analyzer.shapley import coalitions, interaction_matrix, shapley_matrix
from infra.threads import on_one_blas_thread, run_tasks
from recorder.activations import CODES, NUMPY, batch_invariant
from recorder.affine import affine
from recorder.qnet import as_linear

if TYPE_CHECKING:
    import torch

    from recorder.qnet import Linear

MIN_ROUNDS = 16
"""The fewest rounds before the stopping rule trusts a standard error: 15 degrees of
freedom: with fewer, the calibration tests (``tests/analyzer/test_sampling.py``) find a
network whose values fall outside 3 SE more often than 1% of the time."""

RESOLUTION = 2.0**-23
"""float32's resolution, relative to a state's largest |f(x)| or |base|: the network runs in
float32, so no value is known better than this."""

ESTIMATOR = "rounds-t/1"
"""The standard error's estimator, as the manifest names it: replicates are whole rounds,
with the Student-t correction. An analysis made by another estimator is not served (its
recorded steps and its what-ifs would disagree)."""

ACTIVATIONS: dict[str, tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], object]]]
ACTIVATIONS = {k: (batch_invariant(k), NUMPY[k]) for k in CODES}
"""The activations between layers the sampler computes, batch-invariant (``f(x)``) and in
place in numpy (the rounds): every one of :mod:`recorder.activations`."""


@lru_cache(maxsize=256)
def t_correction(dof: int) -> float:
    """``c(nu) = t_{nu, 0.975} / z_{0.975}``: the factor that makes ``phi +- 1.96 SE`` the
    Student-t 95% interval when the SE has ``nu`` degrees of freedom."""
    from scipy.stats import norm, t  # slow to import: once per number of rounds

    return float(t.ppf(0.975, dof) / norm.ppf(0.975))


@dataclass(frozen=True)
class Sampled:
    """Sampled Shapley values for ``n`` states, ``A`` outputs, ``P`` players.

    ``values`` and ``se`` are ``(n, A, P)``; ``base (A,)``; ``output (n, A)`` = f(x);
    ``rounds (n,)`` the rounds each state took; ``evaluations`` the network evaluations;
    ``reached (n,)`` whether a state's largest SE is at most the tolerance it was given
    (False: it stopped at the round limit); ``tolerance`` that target SE [output units].
    """

    values: np.ndarray
    se: np.ndarray
    base: np.ndarray
    output: np.ndarray
    rounds: np.ndarray
    evaluations: int
    reached: np.ndarray
    tolerance: float

    def residual(self) -> float:
        if len(self.values) == 0:
            return 0.0
        return float(np.max(np.abs(self.base[None] + self.values.sum(2) - self.output)))


@numba.njit(nogil=True, cache=True)
def _chains(
    contrib: np.ndarray, perm: np.ndarray, y0: np.ndarray, relu: bool, out: np.ndarray
) -> None:
    """``out[0, k, b] = act(y0_b + sum of the first k+1 contributions)`` and ``out[1, k,
    b]`` the same over the last k+1, of row b's permutation of the players, where player p
    contributes ``contrib[b, p] = sum_{j in p} W1[:, j] (x_j - z_bj)``: running sums in
    float32, in the permutation's order (``act`` is ReLU if ``relu``, else the identity
    and the caller applies its activation). One pass, without the GIL, instead of numpy's
    gathers and adds."""
    b_rows, m = perm.shape
    h1 = contrib.shape[2]
    acc_f = np.empty(h1, dtype=np.float32)
    acc_r = np.empty(h1, dtype=np.float32)
    for b in range(b_rows):
        acc_f[:] = y0[b]
        acc_r[:] = y0[b]
        for k in range(m - 1):
            jf = perm[b, k]
            jr = perm[b, m - 1 - k]
            for h in range(h1):
                acc_f[h] += contrib[b, jf, h]
                acc_r[h] += contrib[b, jr, h]
                if relu:
                    out[0, k, b, h] = acc_f[h] if acc_f[h] > 0 else 0.0
                    out[1, k, b, h] = acc_r[h] if acc_r[h] > 0 else 0.0
                else:
                    out[0, k, b, h] = acc_f[h]
                    out[1, k, b, h] = acc_r[h]


def state_key(x: np.ndarray) -> int:
    """A 64-bit key of a state's float64 bits: each state draws its own permutations, so
    the sampling errors of different states are independent (they average out in the mean
    |phi|, and a calibration over steps counts independent trials), and a state's
    permutations do not depend on the batch around it."""
    digest = hashlib.blake2b(np.ascontiguousarray(x, dtype=np.float64).tobytes(), digest_size=8)
    return int.from_bytes(digest.digest(), "little")


def permutations(seed: int, key: int, round_: int, rows: int, m: int) -> np.ndarray:
    """``(rows, m)``: round ``round_``'s permutation for each background row, of the state
    whose :func:`state_key` is ``key``."""
    rng = np.random.default_rng([seed, 17, key, round_])
    return rng.permuted(np.tile(np.arange(m), (rows, 1)), axis=1)


class PermutationSampler:
    """Sampled interventional Shapley values of every output of an MLP.

    ``layers`` are the linear layers in order (:class:`recorder.qnet.Linear`, or torch's)
    with ``activation`` (a key of :data:`ACTIVATIONS`) between them; the background
    ``(B, M)`` and its weights as in :class:`analyzer.shapley.MLPShapley`. ``tolerance``
    is absolute here (the caller scales it by the range of Q); ``min_rounds`` is at most
    ``max_rounds`` (default :meth:`least_rounds`).
    """

    estimator = ESTIMATOR
    """The manifest's name of this estimator (``shap.sampling.estimator``)."""

    def least_rounds(self) -> int:
        """The fewest rounds before a standard error is trusted: :data:`MIN_ROUNDS`."""
        return MIN_ROUNDS

    @on_one_blas_thread
    def __init__(
        self,
        layers: Sequence[Linear | torch.nn.Linear],
        background: np.ndarray,
        weights: np.ndarray | None = None,
        *,
        tolerance: float = 0.0,
        max_rounds: int = 64,
        min_rounds: int | None = None,
        seed: int = 0,
        activation: str = "relu",
    ) -> None:
        linears = [as_linear(layer) for layer in layers]
        bg = np.array(background, dtype=np.float64)
        if bg.ndim != 2 or bg.shape[1] != linears[0].in_features or len(bg) == 0:
            raise ValueError(f"background must be (B, {linears[0].in_features}), got {bg.shape}")
        w = np.full(len(bg), 1.0 / len(bg)) if weights is None else np.asarray(weights, float)
        if w.shape != (len(bg),) or np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
            raise ValueError("background weights must be finite, >= 0, one per row, not all 0")
        if activation not in ACTIVATIONS:
            raise ValueError(
                f"activation {activation!r} is not one the sampler computes: {list(ACTIVATIONS)}"
            )
        self.background = bg
        self.weights = w / w.sum()
        self.m: int = bg.shape[1]
        self.tolerance = float(tolerance)
        self.max_rounds, self.seed = int(max_rounds), int(seed)
        least = self.least_rounds() if min_rounds is None else min_rounds
        self.min_rounds = min(int(least), self.max_rounds)
        if self.max_rounds < 2 or self.max_rounds % 2 or self.min_rounds % 2 or self.min_rounds < 2:
            raise ValueError(
                f"rounds come in pairs: the cap ({self.max_rounds}) and the minimum "
                f"({self.min_rounds}) must be even and at least 2"
            )
        self.activation = activation
        self._act_f32, self._act_np = ACTIVATIONS[activation]
        self._local = threading.local()
        ws = [layer.weight for layer in linears]
        bs = [layer.bias for layer in linears]
        self._ws, self._bs = ws, bs
        f_bg = self._forward(bg.astype(np.float32)).astype(np.float64)
        self.f_bg = f_bg  # (B, A)
        self._constant = bg.min(axis=0) == bg.max(axis=0)
        self._base: np.ndarray = (f_bg * self.weights[:, None]).sum(0)
        w1 = ws[0].T.astype(np.float64)  # (M, H1)
        self._w1 = w1.astype(np.float32)
        self._y0 = (bg @ w1 + bs[0].astype(np.float64)).astype(np.float32)
        self._mid = [(w.T.copy(), b.copy()) for w, b in zip(ws[1:], bs[1:], strict=True)]

    @property
    def base(self) -> np.ndarray:
        return self._base

    @property
    def evaluations_per_round(self) -> int:
        """At most (dummy features take no part): ``2 B (M - 1)``."""
        return 2 * len(self.background) * max(self.m - 1, 0)

    def _forward(self, x: np.ndarray) -> np.ndarray:
        """f(x), batch-invariant: the same bits as :meth:`MLP.outputs`."""
        h = affine(x, self._ws[0], self._bs[0])
        for w, b in zip(self._ws[1:], self._bs[1:], strict=True):
            h = affine(self._act_f32(h), w, b)
        return h

    def _outputs(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise ValueError(f"states must be (n, {self.m}), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("states must be finite")
        return self._forward(x.astype(np.float32)).astype(np.float64)

    @on_one_blas_thread
    def explain(
        self,
        x: np.ndarray,
        *,
        players: Sequence[Sequence[int]] | None = None,
        progress: Callable[[int], object] | None = None,
        workers: int = 1,
        round_pool: Executor | None = None,
        tolerance: float | None = None,
    ) -> Sampled:
        """Sampled values and standard errors for states ``x (n, M)``, of the features, or
        of ``players`` (lists of feature indexes partitioning them: the groups' game).
        ``tolerance`` (absolute SE, default the sampler's) stops each state once its
        largest SE is at most it, from ``min_rounds`` on.

        ``workers`` threads share the states; ``round_pool`` (an executor of 2 threads),
        given for one state, computes its two rounds of each pair at once. The values are
        the same bits either way."""
        x = np.asarray(x, dtype=np.float64)
        out = self._outputs(x)
        idx = _players(players, self.m)
        n, a, p = len(x), out.shape[1], len(idx)
        values, se = np.zeros((n, a, p)), np.zeros((n, a, p))
        rounds = np.zeros(n, dtype=np.int64)
        tol = self.tolerance if tolerance is None else float(tolerance)
        if not np.isfinite(tol) or tol < 0:
            raise ValueError(f"the target standard error must be a number >= 0, got {tol}")

        def run(i: int) -> tuple[np.ndarray, np.ndarray, int, int]:
            return self._one(x[i], out[i], idx, round_pool if workers <= 1 else None, tol)

        with run_tasks(run, range(n), workers) as results:
            evals = n  # f(x) of each state
            for i, (phi, err, r, k) in enumerate(results):
                values[i], se[i], rounds[i] = phi, err, r
                evals += k
                if progress:
                    progress(1)
        reached = se.reshape(n, -1).max(axis=1, initial=0.0) <= tol
        return Sampled(values, se, self.base, out, rounds, evals, reached, tol)

    def _buffer(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A float32 scratch array of ``shape`` reused by this thread: a view of the
        largest one asked for under ``name`` (a fresh multi-MB array costs a page fault a
        page on first touch, and the rows a state needs change from state to state)."""
        buffers: dict[str, np.ndarray] = self._local.__dict__.setdefault("buffers", {})
        size = int(np.prod(shape))
        buf = buffers.get(name)
        if buf is None or buf.size < size:
            buf = buffers[name] = np.empty(size, dtype=np.float32)
        view: np.ndarray = buf[:size].reshape(shape)
        return view

    def _hidden(self, h: np.ndarray, prefix: str) -> np.ndarray:
        """The layers after the first, on first-layer activations ``h (rows, H1)``, in place
        in this thread's buffers: one GEMM a layer."""
        for j, (w, b) in enumerate(self._mid):
            if j:
                self._act_np(h)
            h = np.matmul(h, w, out=self._buffer(f"{prefix}{j}", (len(h), w.shape[1])))
            h += b
        return h

    @on_one_blas_thread
    def explain_groups(
        self,
        x: np.ndarray,
        groups: Sequence[Sequence[int]],
        *,
        interactions: bool = False,
        progress: Callable[[int], object] | None = None,
        workers: int = 1,
        pool: Executor | None = None,
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Exact Shapley values with groups of features as players, ``(n, A, G)``, and
        their interactions ``(n, A, G, G)`` if asked: the 2^G coalitions of groups over
        the whole background, each state's coalitions in one GEMM a layer (the exact
        kernel's small per-coalition GEMMs are slower on wide networks). The same
        arithmetic as the sampled values, so ``base`` is shared and efficiency exact.
        With ``pool`` (2 threads), a state's two halves of coalitions are computed at once;
        the bits are the same either way."""
        x = np.asarray(x, dtype=np.float64)
        out = self._outputs(x)
        n, g = len(x), len(groups)
        idx = _players(groups, self.m)
        masks = coalitions(g)[1:-1].astype(np.float32)  # (K-2, G)
        phi_m, inter_m = shapley_matrix(g), interaction_matrix(g) if interactions else None

        # always two halves, one GEMM each, with or without the pool: a GEMM's rows are
        # not the same bits when computed among other rows (OpenBLAS)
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
            self._act_np(h)
            h = self._hidden(h, "g")
            rows = h.astype(np.float64).reshape(len(part), rows_b, -1)
            mean: np.ndarray = np.einsum("b,kba->ka", self.weights, rows)
            return mean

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
        with run_tasks(run, range(n), workers) as results:
            for i, (val, itr) in enumerate(results):
                values[i] = val
                if inter is not None:
                    inter[i] = itr
                if progress:
                    progress(1)
        return values, inter

    def _one(
        self,
        x: np.ndarray,
        fx: np.ndarray,
        players: list[np.ndarray],
        pool: Executor | None,
        tolerance: float,
    ) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One state: pairs of rounds until the stopping rule holds; returns the values,
        their standard errors, the rounds and the network evaluations. Each round's
        estimate is kept, and the mean and SE are computed from all of them at the end in
        round order, so a state's numbers do not depend on how its rounds were computed
        (on ``pool``'s two threads or one after the other)."""
        bgr = self.background
        b_rows, a, p = len(bgr), len(fx), len(players)
        dummy = self._constant & (x == bgr[0])
        active = np.asarray([k for k, cols in enumerate(players) if not dummy[cols].all()])
        m = len(active)
        phi_all, se_all = np.zeros((a, p)), np.zeros((a, p))
        if m <= 1:  # one player takes all: phi = f(x) - base, exactly
            if m == 1:
                phi_all[:, active[0]] = fx - self.base
            return phi_all, se_all, 0, 0
        delta = (x[None, :] - bgr).astype(np.float32)  # (B, M)
        contrib = self._contributions(delta, players)  # (B, P, H1)
        estimates = np.empty((self.max_rounds, m, a))
        key = state_key(x)
        floor = RESOLUTION * max(float(np.abs(fx).max()), float(np.abs(self.base).max()))

        def one_round(k: int) -> np.ndarray:
            perm = active[permutations(self.seed, key, k, b_rows, m)]
            estimate: np.ndarray = self._round(contrib, fx, perm, p)[active]
            return estimate

        r = 0
        while True:
            done = pool.map(one_round, (r, r + 1)) if pool else map(one_round, (r, r + 1))
            for k, est in enumerate(done):
                estimates[r + k] = est
            r += 2
            if r < self.min_rounds:
                continue
            reps = estimates[:r]
            mean = reps.sum(axis=0) / r
            var = ((reps - mean) ** 2).sum(axis=0) / (r - 1)
            err = np.hypot(np.sqrt(var / r) * t_correction(r - 1), floor)
            if err.max() <= tolerance or r >= self.max_rounds:
                phi_all[:, active] = mean.T
                se_all[:, active] = err.T
                return phi_all, se_all, r, r * 2 * b_rows * (m - 1)

    def _contributions(self, delta: np.ndarray, players: list[np.ndarray]) -> np.ndarray:
        """``(B, P, H1)`` float32: each player's first-layer contribution per background
        row, ``sum_{j in player} W1[:, j] (x_j - z_bj)``, summed in feature order."""
        prod = delta[:, :, None] * self._w1[None]  # (B, M, H1), float32 products
        if all(len(cols) == 1 for cols in players) and len(players) == self.m:
            each: np.ndarray = prod[:, np.concatenate(players)]
            return each
        out = np.empty((len(delta), len(players), prod.shape[2]), dtype=np.float32)
        for k, cols in enumerate(players):
            out[:, k] = prod[:, cols[0]]
            for j in cols[1:]:
                out[:, k] += prod[:, j]
        return out

    def _round(self, contrib: np.ndarray, fx: np.ndarray, perm: np.ndarray, p: int) -> np.ndarray:
        """``(P, A)``: one round's estimate, ``sum_b w_b`` of each row's antithetic mean of
        the contributions of the players ``perm`` orders (the others' stay 0)."""
        b_rows, m = perm.shape
        rows = np.arange(b_rows)[:, None]
        h1 = self._w1.shape[1]
        # the first layer's activations after the first k players of the order (forward)
        # and after the last k (reversed), k = 1 .. m-1 (numba, without the GIL)
        pre = self._buffer("pre", (2, m - 1, b_rows, h1))
        relu = self.activation == "relu"
        _chains(contrib, perm, self._y0, relu, pre)
        h = pre.reshape(-1, h1)
        if not relu:
            self._act_np(h)
        h = self._hidden(h, "h")
        a = h.shape[-1]
        vals = h.reshape(2, m - 1, b_rows, a)
        chain = np.empty((2, m + 1, b_rows, a))
        chain[:, 0] = self.f_bg  # v(empty) = f(z_b)
        chain[:, 1:m] = vals
        chain[:, m] = fx  # v(all) = f(x)
        step = np.diff(chain, axis=1)  # (2, m, B, A): the k-th player added's contribution
        out = np.zeros((b_rows, p, a))
        out[rows, perm] = step[0].transpose(1, 0, 2)  # perm[b, k] entered k-th forward
        out[rows, perm[:, ::-1]] += step[1].transpose(1, 0, 2)  # and k-th backward
        values: np.ndarray = np.einsum("b,bpa->pa", self.weights, out) / 2.0
        return values


def _players(players: Sequence[Sequence[int]] | None, m: int) -> list[np.ndarray]:
    """The players as index arrays (default: each feature alone), checked to partition the
    ``m`` features."""
    if players is None:
        return [np.array([j]) for j in range(m)]
    idx = [np.asarray(list(cols), dtype=np.int64) for cols in players]
    flat = np.sort(np.concatenate(idx)) if idx else np.zeros(0, np.int64)
    if not np.array_equal(flat, np.arange(m)) or any(len(c) == 0 for c in idx):
        raise ValueError(f"the players must hold each of the {m} features exactly once")
    return idx
