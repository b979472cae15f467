"""The default sampled estimator: antithetic permutations per background row, with the
standard error measured row by row, and each row's own dummies skipped.

The game is ``v(S) = sum_b w_b v_b(S)``, ``v_b(S) = f(x_S, z_b,rest)`` (Eq. 9-11), and
the Shapley value is linear in it, so ``phi = sum_b w_b phi(v_b)``: each background row is
a stratum. Round ``k`` walks one random order of row b's *live* players (those with some
``x_j != z_bj``; the others add nothing to ``v_b``) from ``z_b`` to ``x`` and back, which
gives each player its antithetic marginal contribution ``m_kbi``. Three things differ from
:class:`analyzer.sampling.PermutationSampler` (kept as ``--shap-estimator permutation``,
the baseline):

- **Rows' own dummies cost nothing.** A walk of ``m_b`` live players needs ``2 (m_b - 1)``
  network rows, not ``2 (M - 1)``; a row's dummies get exactly 0. On recorded highway
  states (absent vehicles, equal lanes) this saves 5-25% of the rows.
- **The SE is measured per row.** The rows are independent strata, so
  ``Var(phi_i) = sum_b w_b^2 sigma_bi^2 / R``, estimated by each row's variance over its
  R walks, ``s_bi^2`` (R - 1 degrees of freedom each), summed:

      V_i  = sum_b w_b^2 s_bi^2 / R,
      nu_i = V_i^2 / sum_b (w_b^2 s_bi^2 / R)^2 / (R - 1)        (Satterthwaite),
      SE_i = sqrt( (c(nu_i) sqrt(V_i))^2 + (eps F)^2 ),

  ``c`` the Student-t correction and ``eps F`` float32's floor, as in the baseline. With
  100 rows ``nu`` is in the hundreds after 2 rounds, where the baseline's rounds-t SE has
  one degree of freedom and needs 16 rounds to be trusted: so a state whose values are
  precise enough after 2 or 4 rounds stops there (the target SE, ``--shap-target-se``).
- **Same arithmetic otherwise**: the first layer a running sum along the order (numba,
  without the GIL), one GEMM a further layer, exact efficiency (each row's contributions
  telescope to ``f(x) - f(z_b)``), per-state seeds from the state's bits.

Measured (/work/research/estimators.md, issue #37): at equal rounds the MSE is the
baseline's; no estimator tried (Leverage SHAP, regression-adjusted Monte Carlo, Neyman
allocation) gave more than 2.3x at equal error, because the antithetic walk is already
exact for every interaction of order <= 2.
"""

from __future__ import annotations

from concurrent.futures import Executor

import numba
import numpy as np

from analyzer.sampling import MIN_ROUNDS as BASELINE_ROUNDS
from analyzer.sampling import RESOLUTION, PermutationSampler, state_key

ESTIMATOR = "row-permutation/1"
"""This estimator as the manifest names it (``shap.sampling.estimator``)."""

ROW_WALKS = 80
"""Walks the background must hold in all before a standard error is trusted: the least
rounds are ``R >= ROW_WALKS / B_eff`` (even, 2 to 16), ``B_eff = 1 / sum_b w_b^2`` the
background's effective rows. With 100 equal rows that is 2 rounds; with a few heavy
k-means rows each row's walks must show their own spread, and heavy-tailed marginal
contributions need more of them (``tests/analyzer/test_row_sampling.py`` finds 98-98.8%
within 3 SE at 5-10 effective rows and 2-4 rounds)."""


@numba.njit(nogil=True, cache=True)
def _row_chains(
    contrib: np.ndarray,
    perm: np.ndarray,
    live: np.ndarray,
    offsets: np.ndarray,
    y0: np.ndarray,
    relu: bool,
    out: np.ndarray,
) -> None:
    """First-layer rows of every row's walk, packed: row b's forward coalitions after its
    first 1 .. m_b - 1 live players go to ``out[offsets[b] + k]``, the backward ones (its
    last k + 1) to ``out[n + offsets[b] + k]``, ``n = len(out) // 2``; running sums in
    float32 in the order's order, ReLU applied if ``relu``."""
    n = out.shape[0] // 2
    h1 = contrib.shape[2]
    acc_f = np.empty(h1, dtype=np.float32)
    acc_r = np.empty(h1, dtype=np.float32)
    for b in range(perm.shape[0]):
        m = live[b]
        if m < 2:
            continue
        acc_f[:] = y0[b]
        acc_r[:] = y0[b]
        o = offsets[b]
        for k in range(m - 1):
            jf = perm[b, k]
            jr = perm[b, m - 1 - k]
            for h in range(h1):
                acc_f[h] += contrib[b, jf, h]
                acc_r[h] += contrib[b, jr, h]
                if relu:
                    out[o + k, h] = acc_f[h] if acc_f[h] > 0 else 0.0
                    out[n + o + k, h] = acc_r[h] if acc_r[h] > 0 else 0.0
                else:
                    out[o + k, h] = acc_f[h]
                    out[n + o + k, h] = acc_r[h]


@numba.njit(nogil=True, cache=True)
def _row_walks(
    vals: np.ndarray,
    perm: np.ndarray,
    live: np.ndarray,
    offsets: np.ndarray,
    f_bg: np.ndarray,
    fx: np.ndarray,
    out: np.ndarray,
) -> None:
    """``out[b, i]`` (zeroed here) = player i's antithetic marginal contribution in row b's
    walk: the mean of what it added going forward and going backward, with ``v(empty) =
    f(z_b)``, ``v(all live) = f(x)`` and the packed coalition outputs ``vals`` between."""
    n = vals.shape[0] // 2
    out[:] = 0.0
    for b in range(perm.shape[0]):
        m = live[b]
        o = offsets[b]
        for a in range(fx.shape[0]):
            prev_f = f_bg[b, a]
            prev_r = f_bg[b, a]
            for k in range(m):
                if k < m - 1:
                    cur_f = np.float64(vals[o + k, a])
                    cur_r = np.float64(vals[n + o + k, a])
                else:
                    cur_f = fx[a]
                    cur_r = fx[a]
                out[b, perm[b, k], a] += 0.5 * (cur_f - prev_f)
                out[b, perm[b, m - 1 - k], a] += 0.5 * (cur_r - prev_r)
                prev_f = cur_f
                prev_r = cur_r


def t_corrections(dof: np.ndarray) -> np.ndarray:
    """``c(nu) = t_{nu, 0.975} / z_{0.975}`` elementwise, for real degrees of freedom."""
    from scipy.stats import norm, t  # slow to import: on the first state only

    result: np.ndarray = t.ppf(0.975, dof) / norm.ppf(0.975)
    return result


def row_permutations(seed: int, key: int, round_: int, live: np.ndarray) -> np.ndarray:
    """``(B, P)``: each row's live players first, in a random order (uniform over their
    orders), then its dummies; round ``round_`` of the state whose key is ``key``."""
    rng = np.random.default_rng([seed, 19, key, round_])
    u = rng.random(live.shape)
    u[~live] = 2.0
    perm: np.ndarray = np.argsort(u, axis=1, kind="stable")
    return perm


def row_se(
    mean_rows: np.ndarray, var_rows: np.ndarray, weights: np.ndarray, rounds: int, floor: float
) -> tuple[np.ndarray, np.ndarray]:
    """The values ``sum_b w_b mean_b`` and their standard errors (module docstring), from
    each row's mean and variance over ``rounds`` walks, ``(B, P, A)`` each."""
    w = weights[:, None, None]
    phi: np.ndarray = (w * mean_rows).sum(axis=0)
    terms = w**2 * var_rows / rounds
    v = terms.sum(axis=0)
    spread = (terms**2).sum(axis=0) / (rounds - 1)
    nu = np.where(spread > 0, v**2 / np.where(spread > 0, spread, 1.0), np.inf)
    c = np.where(np.isfinite(nu), t_corrections(np.maximum(nu, 1.0)), 1.0)
    se: np.ndarray = np.hypot(np.sqrt(v) * c, floor)
    return phi, se


class RowPermutationSampler(PermutationSampler):
    """:class:`analyzer.sampling.PermutationSampler` with row-wise walks and standard
    errors (module docstring); the same constructor, with ``min_rounds`` 2 by default."""

    estimator = ESTIMATOR

    def least_rounds(self) -> int:
        """``ROW_WALKS / B_eff`` rounded up to even, from 2 to the baseline's 16."""
        effective = 1.0 / float(np.sum(self.weights**2))
        half = np.ceil(ROW_WALKS / effective / 2 - 1e-9)  # 1e-9: 40 equal rows are 40
        return int(min(BASELINE_ROUNDS, max(2, 2 * half)))

    def _one(
        self,
        x: np.ndarray,
        fx: np.ndarray,
        players: list[np.ndarray],
        pool: Executor | None,
        tolerance: float,
    ) -> tuple[np.ndarray, np.ndarray, int, int]:
        """One state: pairs of rounds until the stopping rule holds. Each row keeps the
        sums of its walks' deviations from its first walk (shifted sums: no cancellation),
        accumulated in round order, so the numbers do not depend on ``pool``."""
        bgr = self.background
        b_rows, a, p = len(bgr), len(fx), len(players)
        differs = x[None, :] != bgr  # (B, M), in float64 as the dummies are defined
        live = np.stack([differs[:, cols].any(axis=1) for cols in players], axis=1)
        m_b = live.sum(axis=1).astype(np.int64)
        phi, se = np.zeros((a, p)), np.zeros((a, p))
        used = live.any(axis=0)  # players live in some row; the others are dummies
        if used.sum() <= 1:  # one player takes all: phi = f(x) - base, exactly
            if used.any():
                phi[:, np.flatnonzero(used)[0]] = fx - self.base
            return phi, se, 0, 0
        steps = np.maximum(m_b - 1, 0)
        offsets = np.concatenate([[0], np.cumsum(steps)[:-1]]).astype(np.int64)
        rows_per_round = 2 * int(steps.sum())
        delta = (x[None, :] - bgr).astype(np.float32)
        contrib = self._contributions(delta, players)  # (B, P, H1)
        key = state_key(x)
        floor = RESOLUTION * max(float(np.abs(fx).max()), float(np.abs(self.base).max()))
        relu = self.activation == "relu"

        def one_round(k: int) -> np.ndarray:
            perm = row_permutations(self.seed, key, k, live)
            walks = np.empty((b_rows, p, a))
            if rows_per_round:
                pre = self._buffer("rpre", (rows_per_round, contrib.shape[2]))
                _row_chains(contrib, perm, m_b, offsets, self._y0, relu, pre)
                if not relu:
                    self._act_np(pre)
                vals = self._hidden(pre, "rh")
            else:
                vals = np.zeros((0, a), dtype=np.float32)
            _row_walks(vals, perm, m_b, offsets, self.f_bg, fx, walks)
            return walks

        first = s1 = s2 = np.zeros((b_rows, p, a))
        r = 0
        while True:
            done = pool.map(one_round, (r, r + 1)) if pool else map(one_round, (r, r + 1))
            for walks in done:
                if r == 0:
                    first = walks
                else:
                    d = walks - first
                    s1, s2 = s1 + d, s2 + d * d
                r += 1
            if r < self.min_rounds:
                continue
            mean = first + s1 / r
            var = np.maximum(s2 - s1 * s1 / r, 0.0) / (r - 1)
            values, err = row_se(mean, var, self.weights, r, floor)
            err[~used] = 0.0
            values[~used] = 0.0
            if err.max() <= tolerance or r >= self.max_rounds:
                return values.T, err.T, r, r * rows_per_round
