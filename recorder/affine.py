"""A linear layer ``h @ w.T + b`` in a fixed reduction order, without torch.

Every network shapdrive evaluates (the recorder's rollouts, the analyzer's ``f(x)`` and
``v(empty)``, the service's what-ifs) goes through :func:`affine`, so a state's outputs are
the same bits alone or in a batch, in every process, whatever the thread settings.

Written by hand: a GEMM picks its kernel by matrix shape, so a state's last bits depend on
the batch around it; torch's batch-invariant ``(h.unsqueeze(-2) * w).sum(-1) + b`` sums in
an order set by the SIMD width it dispatches to; and importing torch costs every process
hundreds of MB resident (the figures: docs/scenarios.md, "Networks without torch").

The order is ATen's float32 and float64 ``sum`` on AVX2 (its ``cascade_sum``), bit for
bit, on every CPU: scalar IEEE arithmetic in a fixed order, which LLVM may vectorise across
lanes (independent sums) but neither reassociates nor fuses into FMAs (no fast-math). For
a row of ``n`` products ``p_t = h_t w_t`` (each rounded once):

- ``n >= L`` (``L`` lanes: 8 float32, 4 float64): the first ``L * (n // L)`` products are
  ``n // L`` vectors, summed lane-wise in 4 interleaved accumulators by
  :func:`_multi_row_sum`'s levels, the leftover vectors added to the first accumulator,
  then the other three to it; the row's sum starts at 0, adds the last ``n % L`` products
  one by one, then the ``L`` lanes in order.
- ``n < L``: the products in 4 interleaved scalar accumulators, the same way, and the sum
  is ``0 + acc_0``. The bias is added last, rounded once.
"""

from __future__ import annotations

import numba
import numpy as np

ILP = 4
"""Interleaved accumulators (ATen's ``ilp_factor``)."""

LEVELS = 4
"""Levels of the cascade (ATen's ``num_levels``)."""

LANES = {np.dtype(np.float32): 8, np.dtype(np.float64): 4}
"""SIMD lanes of a 256-bit AVX2 register, per dtype."""


@numba.njit(inline="always")
def _ceil_log2(x: int) -> int:
    if x <= 1:
        return 0
    c, v = 0, x - 1
    while v > 0:
        v >>= 1
        c += 1
    return c


@numba.njit(inline="always")
def _add_vector(acc, level, k, h, w, start, lanes):  # type: ignore[no-untyped-def, unused-ignore]
    for j in range(lanes):
        acc[level, k, j] += h[start + j] * w[start + j]


@numba.njit(inline="always")
def _multi_row_sum(acc, h, w, size, lanes):  # type: ignore[no-untyped-def, unused-ignore]
    """``acc[0, k]`` = the cascade sum of vectors ``i * ILP + k`` for ``i < size`` (each
    vector ``lanes`` wide; a lane is one scalar when ``lanes`` is 1). ``acc[0]`` is zero.
    The upper levels are only used from ``16 * ILP`` vectors on; below, adding their zeros
    is skipped (a lane that starts at +0 never sums to -0, so ``x + 0`` is ``x``)."""
    power = max(4, _ceil_log2(size) // LEVELS)
    step = 1 << power
    mask = step - 1
    i = 0
    cascades = size >= step
    if cascades:  # else the upper levels stay 0 and adding them changes no bit
        acc[1:] = 0
    while i + step <= size:
        for _ in range(step):
            for k in range(ILP):
                _add_vector(acc, 0, k, h, w, (i * ILP + k) * lanes, lanes)
            i += 1
        for level in range(1, LEVELS):
            for k in range(ILP):
                for j in range(lanes):
                    acc[level, k, j] += acc[level - 1, k, j]
                    acc[level - 1, k, j] = 0
            if (i & (mask << (level * power))) != 0:
                break
    while i < size:
        for k in range(ILP):
            _add_vector(acc, 0, k, h, w, (i * ILP + k) * lanes, lanes)
        i += 1
    if cascades:
        for level in range(1, LEVELS):
            for k in range(ILP):
                for j in range(lanes):
                    acc[0, k, j] += acc[level, k, j]


@numba.njit(inline="always")
def _dot(acc, h, w, lanes):  # type: ignore[no-untyped-def, unused-ignore]
    """``sum_t h_t w_t`` in ATen's AVX2 order (see the module docstring)."""
    n = h.shape[0]
    acc[0] = 0
    total = acc[0, 0, 0]  # a zero of the dtype
    if n >= lanes:
        vectors = n // lanes
        groups = vectors // ILP
        _multi_row_sum(acc, h, w, groups, lanes)
        for v in range(groups * ILP, vectors):
            _add_vector(acc, 0, 0, h, w, v * lanes, lanes)
        for k in range(1, ILP):
            for j in range(lanes):
                acc[0, 0, j] += acc[0, k, j]
        for t in range(vectors * lanes, n):
            total += h[t] * w[t]
        for j in range(lanes):
            total += acc[0, 0, j]
        return total
    _multi_row_sum(acc, h, w, n // ILP, 1)
    for t in range((n // ILP) * ILP, n):
        acc[0, 0, 0] += h[t] * w[t]
    for k in range(1, ILP):
        acc[0, 0, 0] += acc[0, k, 0]
    return total + acc[0, 0, 0]


@numba.njit(cache=True, nogil=True)
def _affine(h, w, b, out, lanes):  # type: ignore[no-untyped-def, unused-ignore]
    acc = np.zeros((LEVELS, ILP, lanes), dtype=out.dtype)
    for i in range(h.shape[0]):
        for o in range(w.shape[0]):
            out[i, o] = _dot(acc, h[i], w[o], lanes) + b[o]


def affine(h: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``h @ w.T + b`` for ``h (n, in)``, ``w (out, in)``, ``b (out,)`` of one float dtype
    (float32 or float64), every row in the fixed order of the module docstring: the same
    bits whatever the batch around it, on any CPU."""
    dtype = np.result_type(h, w, b)
    if dtype not in LANES or h.dtype != dtype or w.dtype != dtype or b.dtype != dtype:
        raise TypeError(
            f"affine takes float32 or float64 arrays of one dtype, got {h.dtype}, {w.dtype}, "
            f"{b.dtype}"
        )
    if h.ndim != 2 or w.ndim != 2 or b.shape != (w.shape[0],) or h.shape[1] != w.shape[1]:
        raise ValueError(f"shapes do not chain: h {h.shape}, w {w.shape}, b {b.shape}")
    out = np.empty((h.shape[0], w.shape[0]), dtype=dtype)
    _affine(np.ascontiguousarray(h), np.ascontiguousarray(w), b, out, LANES[dtype])
    return out
