"""The exact SHAP kernel's inner loop: every middle coalition's value for a chunk of states,
in one numba call without the GIL (:class:`analyzer.shapley.MLPShapley` plans the
coalitions and calls it). Its argument list is long because numba takes arrays, not
objects."""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from recorder.activations import TANH_SATURATES, scalar, tanh32

RELU, TANH = 0, 1
"""The codes of ReLU and tanh (:data:`recorder.activations.CODES`): their loops are written
out apart (ReLU's plain, tanh's with :func:`tanh32`), since a loop that switches on the
code does not vectorise (docs/scale.md, "Measured behind the code")."""


@dataclass(frozen=True)
class Plan:
    """The background side of the middle coalitions ``S`` over the ``active`` features.

    Row block ``offsets[s]:offsets[s+1]`` holds coalition ``s``'s distinct background rows
    ``u`` (on the features not in ``S``), merged where rows coincide, with their summed
    ``weights`` and ``y = b1 + sum_{j not in S} W1_j u_j``, so that the first layer of
    ``f(x_S, u)`` is ``relu(y + sum_{j in S} W1_j x_j)``. On recorded drives ``ego_vy`` and
    ``front_vy`` are constant, so coalitions holding the other three features need one row
    instead of B.
    """

    cols: np.ndarray  # (k,) the active features
    masks: np.ndarray  # (K-2, k) bool
    offsets: np.ndarray  # (K-1,) int64
    yt: np.ndarray  # coalition s's y as (H1, rows), flat, from H1 * offsets[s]
    ymax: np.ndarray  # (K-2, H1): the largest y of each unit over the coalition's rows
    ymin: np.ndarray  # (K-2, H1): the smallest
    weights: np.ndarray  # (R,) float64
    rows: int  # R
    widest: int  # the most rows of one coalition


@numba.njit(inline="always", cache=True, error_model="numpy")
def _activate(h: np.ndarray, bias: np.ndarray, act: int) -> None:
    """``h = act(h + bias)`` in place, row by row: each activation a loop of its own, so
    that it vectorises."""
    for r in range(h.shape[0]):
        if act == RELU:
            for q in range(h.shape[1]):
                t = h[r, q] + bias[q]
                h[r, q] = t if t > 0 else 0
        elif act == TANH:
            for q in range(h.shape[1]):
                h[r, q] = tanh32(h[r, q] + bias[q])
        else:
            for q in range(h.shape[1]):
                h[r, q] = scalar(h[r, q] + bias[q], act)


_inline = numba.njit(inline="always", cache=True, error_model="numpy")
"""The kernel's parts: inlined into it by numba, so that they compile as one loop nest."""


@_inline
def _first_layer(
    z: np.ndarray, xi: np.ndarray, cols: np.ndarray, mask: np.ndarray, w1t: np.ndarray
) -> None:
    """``z = sum_{j in S} x_j W1_j``, in feature order, for the coalition ``mask``."""
    z[:] = 0
    for t in range(cols.shape[0]):
        if mask[t]:
            j = cols[t]
            xv = xi[j]
            for q in range(z.shape[0]):
                z[q] += xv * w1t[j, q]


@_inline
def _select_units(
    z: np.ndarray,
    ymax: np.ndarray,
    ymin: np.ndarray,
    b2: np.ndarray,
    w2t: np.ndarray,
    b2s: np.ndarray,
    live: np.ndarray,
    act: int,
    skip_dead: bool,
    sat: float,
    c_hi: float,
) -> tuple[int, bool]:
    """The first-layer units that enter the second layer's GEMM, in ``live[:n_live]``: not
    dead (ReLU's ``z + ymax <= 0``, only if ``skip_dead``), not saturated (tanh's
    ``z + ymin >= sat`` or ``z + ymax <= -sat``: its constant times its ``W2`` row is
    added to ``b2s``, a copy of ``b2``, in unit order). ``(n_live, folded)``: ``folded``
    says whether ``b2s`` is the second layer's bias."""
    n_live = 0
    folded = False
    for q in range(z.shape[0]):
        if skip_dead and z[q] + ymax[q] <= 0:
            continue
        if act == TANH and (z[q] + ymin[q] >= sat or z[q] + ymax[q] <= -sat):
            if not folded:
                b2s[:] = b2
                folded = True
            c = c_hi if z[q] + ymin[q] >= sat else -c_hi
            for p in range(w2t.shape[1]):
                b2s[p] += c * w2t[q, p]
            continue
        live[n_live] = q
        n_live += 1
    return n_live, folded


@_inline
def _activate_live(
    z: np.ndarray,
    yt: np.ndarray,
    r0: int,
    n: int,
    live: np.ndarray,
    n_live: int,
    w2t: np.ndarray,
    at_buf: np.ndarray,
    bm: np.ndarray,
    act: int,
) -> None:
    """The live units' activations over the coalition's ``n`` rows, unit by unit, into
    ``at_buf`` (``(n_live, n)``), and their ``W2`` rows into ``bm`` unless all are live."""
    n_h1 = z.shape[0]
    for k in range(n_live):
        u = live[k]
        zu = z[u]
        # flat indices: 2-d ones are slower in tanh's loop
        src, dst = n_h1 * r0 + u * n, k * n
        if act == RELU:  # each activation a loop of its own, so that it vectorises
            for r in range(n):
                t = zu + yt[src + r]
                at_buf[dst + r] = t if t > 0 else 0
        elif act == TANH:
            for r in range(n):
                at_buf[dst + r] = tanh32(zu + yt[src + r])
        else:
            for r in range(n):
                at_buf[dst + r] = scalar(zu + yt[src + r], act)
        if n_live < n_h1:
            for q in range(w2t.shape[1]):
                bm[k, q] = w2t[u, q]


@_inline
def _deeper(
    h: np.ndarray,
    bias: np.ndarray,
    extra_wt: np.ndarray,
    extra_b: np.ndarray,
    extra_dims: np.ndarray,
    h_buf: np.ndarray,
    g_buf: np.ndarray,
    act: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The hidden layers after the second, full GEMMs: each activates ``h + bias`` and
    multiplies it into the other buffer. ``(h, bias)`` of the last hidden layer, its bias
    and activation not yet applied."""
    n = h.shape[0]
    w_at = b_at = 0
    for e in range(extra_dims.shape[0]):
        d_in, d_out = extra_dims[e, 0], extra_dims[e, 1]
        wt = extra_wt[w_at : w_at + d_in * d_out].reshape(d_in, d_out)
        _activate(h, bias, act)
        g = g_buf[: n * d_out].reshape(n, d_out)
        np.dot(h, wt, g)
        h_buf, g_buf = g_buf, h_buf
        h = g
        bias = extra_b[b_at : b_at + d_out]
        w_at += d_in * d_out
        b_at += d_out
    return h, bias


@_inline
def _average_out(
    h: np.ndarray,
    bias: np.ndarray,
    weights: np.ndarray,
    w_last: np.ndarray,
    b_last: np.ndarray,
    acc: np.ndarray,
    out: np.ndarray,
    act: int,
) -> None:
    """``out = W_last (sum_r w_r act(h_r + bias)) + b_last``: the last hidden layer averaged
    over the coalition's rows with their ``weights``, in float64, then the output layer
    (linear) once on the average."""
    acc[:] = 0.0
    if act == RELU:
        for r in range(h.shape[0]):
            wr = weights[r]
            for q in range(acc.shape[0]):
                t = h[r, q] + bias[q]
                acc[q] += wr * max(t, 0)
    else:  # activated in place first: fused with the float64 sum, tanh runs slower
        _activate(h, bias, act)
        for r in range(h.shape[0]):
            wr = weights[r]
            for q in range(acc.shape[0]):
                acc[q] += wr * h[r, q]
    for a in range(w_last.shape[0]):
        t = b_last[a]
        for q in range(acc.shape[0]):
            t += acc[q] * w_last[a, q]
        out[a] = t


def kernel_py(
    x: np.ndarray,
    cols: np.ndarray,
    masks: np.ndarray,
    offsets: np.ndarray,
    yt: np.ndarray,
    ymax: np.ndarray,
    ymin: np.ndarray,
    w1t: np.ndarray,
    w2t: np.ndarray,
    b2: np.ndarray,
    extra_wt: np.ndarray,
    extra_b: np.ndarray,
    extra_dims: np.ndarray,
    weights: np.ndarray,
    w_last: np.ndarray,
    b_last: np.ndarray,
    at_buf: np.ndarray,
    bm_buf: np.ndarray,
    h_buf: np.ndarray,
    g_buf: np.ndarray,
    v: np.ndarray,
    act: int,
    skip_dead: bool,
) -> None:
    """``v[i, 1 + s]`` for every state ``i`` and middle coalition ``s``, in one call
    without the GIL.

    Per coalition: ``z = sum_{j in S} x_j W1_j`` (in feature order); a first-layer unit is
    *live* if ``z + y > 0`` for some row, i.e. if ``z + ymax > 0``; only live units enter
    the second layer's GEMM (BLAS), since a dead unit's ReLU is exactly 0 on every row
    (how many: docs/scale.md, "Measured behind the code"). Under tanh a unit with ``z + ymin >=
    9`` (or ``z + ymax <= -9``) on every row is saturated: :func:`tanh32` is exactly
    ``tanh32(+-9)`` there, so its constant output times its ``W2`` row joins the second
    layer's bias (in unit order) instead of the GEMM. When every unit is live, the GEMM
    reads ``W2`` in place. Further hidden layers are full GEMMs. The last hidden layer's bias and
    ReLU are applied as its rows are averaged, in float64, and the output layer (linear)
    once on the average. ``act`` is the activation's code
    (:data:`recorder.activations.CODES`); dead units are skipped only if ``skip_dead``
    (ReLU, ReLU6: exactly 0 at or below 0), otherwise every unit is live. Every sum runs
    in a fixed order over one coalition's rows, so a state's bits do not depend on the
    chunk around it.
    """
    n_h1 = w1t.shape[1]
    n_h2 = w2t.shape[1]
    z = np.empty(n_h1, dtype=w1t.dtype)
    b2s = np.empty(n_h2, dtype=w1t.dtype)
    sat = np.full(1, TANH_SATURATES, dtype=w1t.dtype)[0]  # in the kernel's dtype
    c_hi = tanh32(sat)  # every saturated unit's value, bit for bit
    live = np.empty(n_h1, dtype=np.int64)
    acc = np.empty(w_last.shape[1], dtype=np.float64)
    for i in range(x.shape[0]):
        for s in range(masks.shape[0]):
            _first_layer(z, x[i], cols, masks[s], w1t)
            r0 = offsets[s]
            n = offsets[s + 1] - r0
            folded = False
            if n_h2 == 0:  # one hidden layer: its pre-activations (bias in), activated below
                yts = yt[n_h1 * r0 : n_h1 * (r0 + n)].reshape(n_h1, n)
                h = h_buf[: n * n_h1].reshape(n, n_h1)
                for r in range(n):
                    for q in range(n_h1):
                        h[r, q] = z[q] + yts[q, r]
            else:
                n_live, folded = _select_units(
                    z, ymax[s], ymin[s], b2, w2t, b2s, live, act, skip_dead, sat, c_hi
                )
                at = at_buf[: n_live * n].reshape(n_live, n)
                bm = w2t if n_live == n_h1 else bm_buf[: n_live * n_h2].reshape(n_live, n_h2)
                _activate_live(z, yt, r0, n, live, n_live, w2t, at_buf, bm, act)
                h = h_buf[: n * n_h2].reshape(n, n_h2)
                if n_live:
                    np.dot(at.T, bm, h)
                else:
                    h[:] = 0
            bias = b2s if folded else b2
            h, bias = _deeper(h, bias, extra_wt, extra_b, extra_dims, h_buf, g_buf, act)
            _average_out(h, bias, weights[r0 : r0 + n], w_last, b_last, acc, v[i, 1 + s], act)


# error_model="numpy": no zero-divisor check in tanh32's division, so its loops vectorise
# (the check is a branch in every iteration)
kernel = numba.njit(nogil=True, cache=True, error_model="numpy")(kernel_py)


def hidden_layers(
    ws: list[np.ndarray], bs: list[np.ndarray], dtype: np.dtype, first: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(W2^T, b2, W^T..., b..., dims)`` of the hidden layers after the first, as the kernel
    takes them: the second layer apart (its inputs are compacted), the rest packed flat,
    each ``W^T`` row-major and ``dims (E, 2)`` its (inputs, outputs).

    Flat arrays, not numba typed lists: a typed list compiles its methods in every new
    process (docs/scale.md, "Measured behind the code"), and the kernel's cache
    on disk does not cover them."""
    rest = list(zip(ws[1:], bs[1:], strict=True))
    none = [np.zeros(0, dtype)]
    extra_wt = np.concatenate([w.T.ravel() for w, _ in rest] or none)
    extra_b = np.concatenate([b.ravel() for _, b in rest] or none)
    dims = np.array([w.shape[::-1] for w, _ in rest], dtype=np.int64).reshape(len(rest), 2)
    if not ws:  # one hidden layer: its pre-activations get a zero bias, then the activation
        return (np.zeros((0, 0), dtype), np.zeros(first, dtype), extra_wt, extra_b, dims)
    w2t = np.ascontiguousarray(ws[0].T)
    return (w2t, bs[0].copy(), extra_wt, extra_b, dims)
