"""Counterfactuals of a flattened forest: the smallest change of one feature that
changes the forest's vote, found by sweeping the thresholds the row can reach
(:func:`analyzer.forest.kernels._sweep_counterfactuals`), exact to the float32 value.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from analyzer.forest.kernels import _reachable_splits, _sweep_counterfactuals

LEAF = -1


@dataclass(frozen=True)
class Counterfactual:
    """The single-feature change that makes the forest choose another action."""

    feature: str
    from_value: float
    to_value: float
    delta: float


class CounterfactualSearch:
    """The counterfactual methods of :class:`analyzer.forest.flat.FlatForest`."""

    def counterfactual(
        self,
        x: Any,
        target: int,
        features: Sequence[str] | None = None,
        bounds: Mapping[str, tuple[float, float]] | None = None,
    ) -> Counterfactual | None:
        """The smallest change of one feature that makes ``predict`` return ``target``.

        Exact: the smallest ``|delta|`` wins, ties going to the first feature in
        ``features`` (default: all, in order) and then to the lower value. ``bounds`` maps
        a feature to the closed range ``[lo, hi]`` its new value must lie in. The new value
        is always a float32 value (as a float), the one scikit-learn sees. None if ``x``
        already predicts ``target`` or no single-feature change does it.
        ``counterfactuals`` answers several targets at the price of one.
        """
        return self.counterfactuals(x, [target], features, bounds)[target]

    def counterfactuals(
        self,
        x: Any,
        targets: Sequence[int] | None = None,
        features: Sequence[str] | None = None,
        bounds: Mapping[str, tuple[float, float]] | None = None,
    ) -> dict[int, Counterfactual | None]:
        """``counterfactual(x, t, features, bounds)`` for every ``t`` in ``targets``, at once.

        ``targets`` defaults to every class index but the one ``x`` predicts; the dict has
        one entry per target, in their order (None for the predicted class itself, or when
        no single-feature change reaches the target).

        How: along one feature ``j``, with the others fixed, the forest is piecewise
        constant. Every tree is walked once per feature, both ways at its splits on ``j``
        (``float32(v) <= threshold`` on the float32 values ``v``) and the row's way at the
        others; the leaves reached cover intervals of ``v``, which a sweep over the sorted
        float32 breakpoints merges into the summed class distribution on each elementary
        interval. The sweep sums in another order than scikit-learn, so it only *selects*
        the intervals whose argmax can be ``target`` (with a rounding margin, so exact ties
        are kept); their points nearest ``x[j]`` (cut by ``bounds``) are then checked with
        the exact kernel in order of ``|delta|`` until one predicts ``target``. The result
        equals evaluating the forest at every threshold (the reference in
        ``tests/analyzer/oracles.py``).
        """
        row = self._counterfactual_row(x)
        if targets is None:
            keys: list[Any] = list(range(self.n_classes))
            asked = self._sweep_defaults[0]
        else:
            keys = list(dict.fromkeys(targets))
            for t in keys:
                self._check_target(t)
            asked = np.array([int(t) for t in keys], dtype=np.int64)
        if features is None and not bounds:
            names, feats, lo, hi = self._sweep_defaults[1:]
        else:
            names, feats, lo, hi = self._sweep_features(features, bounds)

        now, pos, val, tie = _sweep_counterfactuals(
            *self._arrays(), *self._sweep_index, row, feats, lo, hi, asked
        )
        if now < 0:
            raise ValueError("X holds infinite values (or values beyond float32's range)")
        out: dict[int, Counterfactual | None] = {}
        for t, p, to, tied in zip(keys, pos.tolist(), val.tolist(), tie.tolist(), strict=True):
            if p < 0:
                if targets is not None or t != now:
                    out[t] = None
                continue
            j = int(feats[p])
            if tied:
                to = self._lowest_tied(row, j, int(t), to, (bounds or {}).get(names[p]))
            out[t] = Counterfactual(names[p], float(row[j]), to, to - float(row[j]))
        return out

    def _lowest_tied(
        self, row: np.ndarray, j: int, target: int, to: float, bound: tuple[float, float] | None
    ) -> float:
        """The lowest value the reference would pick at ``to``'s rounded ``|delta|``.

        The kernel asks when float64 cannot tell ``to``'s ``|delta|`` from that of the
        float32 just below it: ``|delta|`` beyond about 2**29 times ``|to|`` (a row far
        outside the data), or ``to`` zero. The reference then takes the lowest of its
        candidates at that ``|delta|`` that predicts ``target``, which may lie inside the
        sweep's interval or further down. ``to`` (below ``row[j]``) is one of them; the
        others come from the reference's own candidate set, checked exactly.
        """
        row32 = row.astype(np.float32)
        reach = _reachable_splits(*self._tree_arrays(), self.roots, row32, j)
        cands = _candidates(self.threshold[reach], bound)
        tied = cands[(np.abs(cands - row[j]) == abs(to - row[j])) & (cands <= to)]
        if tied.size == 0:  # pragma: no cover - ``to`` is always a candidate
            return to
        hits = tied[self.predict(_with_column(row, j, tied)) == target]
        return float(hits[0]) if hits.size else to

    def _sweep_features(
        self,
        features: Sequence[str] | None,
        bounds: Mapping[str, tuple[float, float]] | None,
    ) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
        """The features to move (each once, in order), their indices and float32 bounds.

        Remembered per forest (a service asks with the same ones every time); only
        arguments that passed the checks are.
        """
        names = tuple(self.feature_names if features is None else features)
        bounds = dict(bounds or {})
        try:
            key: Any = (names, tuple((k, float(b[0]), float(b[1])) for k, b in bounds.items()))
            hit = self._sweep_cache.get(key)
        except (TypeError, ValueError, IndexError):  # the checks below say what is wrong
            key = hit = None
        if hit is not None:
            return hit
        names = tuple(dict.fromkeys(names))
        for name in (*names, *bounds):
            if name not in self.feature_names:
                raise ValueError(f"unknown feature {name!r}; the features are {self.feature_names}")
        ends = {name: _bound_ends(b) for name, b in bounds.items()}
        feats = np.array([self.feature_names.index(n) for n in names], dtype=np.int64)
        lo = np.full(feats.size, -np.inf)
        hi = np.full(feats.size, np.inf)
        for i, name in enumerate(names):
            if name in ends:
                lo[i], hi[i] = ends[name]
        out = (names, feats, lo, hi)
        if key is not None:
            if len(self._sweep_cache) >= 256:
                self._sweep_cache.clear()
            self._sweep_cache[key] = out
        return out

    @functools.cached_property
    def _sweep_cache(self) -> dict[Any, tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]]:
        return {}

    @functools.cached_property
    def _sweep_defaults(self) -> tuple[Any, ...]:
        """``counterfactuals``' arguments without targets, features or bounds (never written)."""
        return (np.arange(self.n_classes, dtype=np.int64), *self._sweep_features(None, None))

    def _check_target(self, target: Any) -> None:
        if not 0 <= target < self.n_classes or target != int(target):
            raise ValueError(f"target must be a class index in [0, {self.n_classes}), got {target}")

    def _counterfactual_row(self, x: Any) -> np.ndarray:
        # A fresh writable C-ordered copy: the one array layout the kernel is compiled for.
        row = np.array(x, dtype=np.float64).reshape(-1)
        if row.shape != (self.n_features,):
            raise ValueError(f"x must have {self.n_features} values, got shape {np.shape(x)}")
        values = row.tolist()
        if not all(map(math.isfinite, values)):
            raise ValueError(f"x must be finite for a counterfactual, got {values}")
        return row

    @functools.cached_property
    def _sweep_index(self) -> tuple[np.ndarray | int, ...]:
        """The float32 breakpoints of every feature, sorted, and each split's rank among them.

        Feature ``j``'s breakpoints are ``last[offset[j]:offset[j + 1]]``: the distinct
        largest float32 values ``<= threshold`` of its splits (a float32 ``v`` goes left iff
        ``v <= last[rank]``); ``first`` holds the next float32 up of each (the smallest
        value going right). Slot ``i`` of feature ``j`` is the float32 values in
        ``(last[i - 1], last[i]]``: a split of rank ``r`` sends slots ``<= r`` left. Also the
        largest tree's node count, which bounds the sweep's stack.
        """
        node_slot = np.zeros(self.n_nodes, dtype=np.int64)
        inner = self.children_left != LEAF
        lasts, offset = [], [0]
        for j in range(self.n_features):
            (nodes,) = np.nonzero(inner & (self.feature == j))
            last, rank = np.unique(_float32_below(self.threshold[nodes]), return_inverse=True)
            node_slot[nodes] = rank
            lasts.append(last)
            offset.append(offset[-1] + last.size)
        last32 = np.concatenate(lasts).astype(np.float32)
        first = np.nextafter(last32, np.float32(np.inf)).astype(np.float64)
        from analyzer.forest.flat import _frozen

        sizes = np.diff(np.append(self.roots, self.n_nodes))
        return (
            _frozen(node_slot, np.int64),
            _frozen(last32, np.float64),
            _frozen(first, np.float64),
            _frozen(offset, np.int64),
            int(sizes.max()),
        )


def _float32_below(t: np.ndarray) -> np.ndarray:
    """The largest float32 ``<= t``: it takes the ``<=`` branch after scikit-learn's cast."""
    f = t.astype(np.float32)
    return np.where(f.astype(np.float64) <= t, f, np.nextafter(f, np.float32(-np.inf)))


def _float32_above(t: np.ndarray) -> np.ndarray:
    """The smallest float32 ``> t``: it takes the ``>`` branch after scikit-learn's cast."""
    f = t.astype(np.float32)
    return np.where(f.astype(np.float64) > t, f, np.nextafter(f, np.float32(np.inf)))


def _candidates(thresholds: np.ndarray, bound: tuple[float, float] | None) -> np.ndarray:
    """Sorted float32-exact values (as float64) at which one feature can change the forest.

    With a bound ``[lo, hi]``, candidates outside it are dropped and the float32 values
    just inside ``lo`` and ``hi`` are added: where an interval is cut by a bound, the bound
    is its nearest admissible point.
    """
    if thresholds.size == 0:
        return np.empty(0)
    t = np.unique(thresholds)
    c = np.concatenate([_float32_below(t), _float32_above(t)]).astype(np.float64)
    if bound is not None:
        lo, hi = float(bound[0]), float(bound[1])
        if not lo <= hi:
            raise ValueError(f"a bound must satisfy lo <= hi, got {bound}")
        ends = np.concatenate(
            [-_float32_below(np.array([-lo])), _float32_below(np.array([hi]))]
        ).astype(np.float64)
        c = np.concatenate([c, ends])
        c = c[(c >= lo) & (c <= hi)]
    return np.unique(c[np.isfinite(c)])


def _bound_ends(bound: tuple[float, float]) -> tuple[float, float]:
    """The smallest and the largest float32 values (as floats) inside ``[lo, hi]``.

    Infinite when the bound is (then it cuts nothing); ``lo > hi`` once no float32 lies
    inside.
    """
    lo, hi = float(bound[0]), float(bound[1])
    if not lo <= hi:
        raise ValueError(f"a bound must satisfy lo <= hi, got {bound}")
    return (
        float(-_float32_below(np.array([-lo]))[0]),
        float(_float32_below(np.array([hi]))[0]),
    )


def _with_column(row: np.ndarray, j: int, values: np.ndarray) -> np.ndarray:
    """Copies of ``row``, one per value, with column ``j`` replaced."""
    out = np.repeat(row[None, :], len(values), axis=0)
    out[:, j] = values
    return out
