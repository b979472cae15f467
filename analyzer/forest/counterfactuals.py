"""Counterfactuals of a flattened forest: the smallest change of one feature that
changes the forest's vote, found by sweeping the thresholds the row can reach
(:func:`analyzer.forest.kernels._sweep_counterfactuals`), exact to the float32 value.

Functions over a :class:`~analyzer.forest.flat.FlatForest`, which knows nothing of them:
what the sweep needs of a forest beyond its arrays (:class:`SweepIndex`, the checked
feature lists) is built on first use and kept beside the forest, for as long as it lives.
This module also compiles every forest kernel (:func:`warm_up`), being the one that
uses them all.
"""

from __future__ import annotations

import logging
import math
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, TypeAlias

import numpy as np
import numpy.typing as npt

from analyzer.forest.arrays import LEAF, frozen
from analyzer.forest.flat import FlatForest
from analyzer.forest.kernels import _reachable_splits, _sweep_counterfactuals

log = logging.getLogger(__name__)

Bounds = Mapping[str, tuple[float, float]]
"""A feature's closed range ``[lo, hi]`` that its new value must lie in, by name."""

Features = tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]
"""The features to move (names, each once), their columns, and their float32 bounds'
lower and upper ends (infinite where unbounded)."""

_AskedKey: TypeAlias = tuple[tuple[str, ...], tuple[tuple[str, float, float], ...]]
"""A feature list asked for: its names and its bounds ``(name, lo, hi)``."""

_ASKED_CAP = 256
"""Most feature lists remembered per forest (a service asks with the same one always)."""


@dataclass(frozen=True)
class Counterfactual:
    """The single-feature change that makes the forest choose another action."""

    feature: str
    from_value: float
    to_value: float
    delta: float


def counterfactual(
    ff: FlatForest,
    x: npt.ArrayLike,
    target: int,
    features: Sequence[str] | None = None,
    bounds: Bounds | None = None,
) -> Counterfactual | None:
    """The smallest change of one feature that makes ``ff.predict`` return ``target``.

    Exact: the smallest ``|delta|`` wins, ties going to the first feature in ``features``
    (default: all, in order) and then to the lower value. ``bounds`` maps a feature to the
    closed range ``[lo, hi]`` its new value must lie in. The new value is always a float32
    value (as a float), the one scikit-learn sees. None if ``x`` already predicts
    ``target`` or no single-feature change does it. :func:`counterfactuals` answers
    several targets at the price of one.
    """
    return counterfactuals(ff, x, [target], features, bounds)[target]


def counterfactuals(
    ff: FlatForest,
    x: npt.ArrayLike,
    targets: Sequence[int] | None = None,
    features: Sequence[str] | None = None,
    bounds: Bounds | None = None,
) -> dict[int, Counterfactual | None]:
    """``counterfactual(ff, x, t, features, bounds)`` for every ``t`` in ``targets``, at once.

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
    row = _row(ff, x)
    prep = _prepared(ff)
    if targets is None:
        keys: list[int] = list(range(ff.n_classes))
        asked = prep.every_target
    else:
        keys = list(dict.fromkeys(targets))
        for t in keys:
            _check_target(ff, t)
        asked = np.array([int(t) for t in keys], dtype=np.int64)
    if features is None and not bounds:
        names, feats, lo, hi = prep.every_feature
    else:
        names, feats, lo, hi = _features(ff, prep, features, bounds)

    now, pos, val, tie = _sweep_counterfactuals(
        *ff.proba_arrays(), *prep.index, row, feats, lo, hi, asked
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
            to = _lowest_tied(ff, row, j, int(t), to, (bounds or {}).get(names[p]))
        out[t] = Counterfactual(names[p], float(row[j]), to, to - float(row[j]))
    return out


def _lowest_tied(
    ff: FlatForest,
    row: np.ndarray,
    j: int,
    target: int,
    to: float,
    bound: tuple[float, float] | None,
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
    reach = _reachable_splits(*ff.tree_arrays(), ff.roots, row32, j)
    cands = _candidates(ff.threshold[reach], bound)
    tied = cands[(np.abs(cands - row[j]) == abs(to - row[j])) & (cands <= to)]
    if tied.size == 0:  # pragma: no cover - ``to`` is always a candidate
        return to
    hits = tied[ff.predict(_with_column(row, j, tied)) == target]
    return float(hits[0]) if hits.size else to


# -- what the sweep needs of a forest, built once ------------------------------------------


class SweepIndex(NamedTuple):
    """The float32 breakpoints of every feature, sorted, and each split's rank among them:
    the sweep kernels' arguments after the forest's arrays, in their order.

    Feature ``j``'s breakpoints are ``slot_last[slot_offset[j]:slot_offset[j + 1]]``: the
    distinct largest float32 values ``<= threshold`` of its splits (a float32 ``v`` goes
    left iff ``v <= slot_last[rank]``); ``slot_first`` holds the next float32 up of each
    (the smallest value going right). Slot ``i`` of feature ``j`` is the float32 values in
    ``(last[i - 1], last[i]]``: a split of rank ``r`` (``node_slot``) sends slots ``<= r``
    left. ``stack_size`` is the largest tree's node count, which bounds the sweep's stack.
    """

    node_slot: np.ndarray
    slot_last: np.ndarray
    slot_first: np.ndarray
    slot_offset: np.ndarray
    stack_size: int


def sweep_index(ff: FlatForest) -> SweepIndex:
    """``ff``'s :class:`SweepIndex`, built on first use and kept while ``ff`` lives."""
    return _prepared(ff).index


def _build_index(ff: FlatForest) -> SweepIndex:
    node_slot = np.zeros(ff.n_nodes, dtype=np.int64)
    inner = ff.children_left != LEAF
    lasts, offset = [], [0]
    for j in range(ff.n_features):
        (nodes,) = np.nonzero(inner & (ff.feature == j))
        last, rank = np.unique(_float32_below(ff.threshold[nodes]), return_inverse=True)
        node_slot[nodes] = rank
        lasts.append(last)
        offset.append(offset[-1] + last.size)
    last32 = np.concatenate(lasts).astype(np.float32)
    first = np.nextafter(last32, np.float32(np.inf)).astype(np.float64)
    sizes = np.diff(np.append(ff.roots, ff.n_nodes))
    return SweepIndex(
        frozen(node_slot, np.int64),
        frozen(last32, np.float64),
        frozen(first, np.float64),
        frozen(offset, np.int64),
        int(sizes.max()),
    )


@dataclass(frozen=True, eq=False)
class _Prepared:
    """One forest's sweep index, its defaults, and the feature lists asked so far."""

    index: SweepIndex
    every_target: np.ndarray
    """Every class index: the targets when none are given. Writable like the arrays made
    per call, so the kernel sees one signature (never written)."""
    every_feature: Features
    """Every feature, unbounded: the features when none are given (never written)."""
    asked: dict[_AskedKey, Features] = field(default_factory=dict)
    """By ``(names, bounds)``; only lists that passed the checks are remembered."""


_PREPARED: weakref.WeakKeyDictionary[FlatForest, _Prepared] = weakref.WeakKeyDictionary()
"""Keyed by the forest itself (``FlatForest`` compares by identity), dropped with it."""


def _prepared(ff: FlatForest) -> _Prepared:
    prep = _PREPARED.get(ff)
    if prep is None:  # two threads may both build it: the same values, one kept
        built = _Prepared(
            _build_index(ff),
            np.arange(ff.n_classes, dtype=np.int64),
            _checked_features(ff, ff.feature_names, {}),
        )
        prep = _PREPARED.setdefault(ff, built)
    return prep


def _features(
    ff: FlatForest, prep: _Prepared, features: Sequence[str] | None, bounds: Bounds | None
) -> Features:
    """The features to move and their bounds, remembered per forest (a service asks with
    the same ones every time); only arguments that passed the checks are."""
    names = tuple(ff.feature_names if features is None else features)
    bounds = dict(bounds or {})
    key: _AskedKey | None
    try:
        key = (names, tuple((k, float(b[0]), float(b[1])) for k, b in bounds.items()))
        hit = prep.asked.get(key)
    except (TypeError, ValueError, IndexError):  # the checks below say what is wrong
        key = hit = None
    if hit is not None:
        return hit
    out = _checked_features(ff, names, bounds)
    if key is not None:
        if len(prep.asked) >= _ASKED_CAP:
            prep.asked.clear()
        prep.asked[key] = out
    return out


def _checked_features(
    ff: FlatForest, names: Sequence[str], bounds: Mapping[str, tuple[float, float]]
) -> Features:
    """``names`` once each, in order, with their columns and float32 bounds; an unknown
    name or a bound with ``lo > hi`` raises ValueError."""
    names = tuple(dict.fromkeys(names))
    for name in (*names, *bounds):
        if name not in ff.feature_names:
            raise ValueError(f"unknown feature {name!r}; the features are {ff.feature_names}")
    ends = {name: _bound_ends(b) for name, b in bounds.items()}
    feats = np.array([ff.feature_names.index(n) for n in names], dtype=np.int64)
    lo = np.full(feats.size, -np.inf)
    hi = np.full(feats.size, np.inf)
    for i, name in enumerate(names):
        if name in ends:
            lo[i], hi[i] = ends[name]
    return names, feats, lo, hi


# -- arguments ------------------------------------------------------------------------------


def _check_target(ff: FlatForest, target: float) -> None:
    if not 0 <= target < ff.n_classes or target != int(target):
        raise ValueError(f"target must be a class index in [0, {ff.n_classes}), got {target}")


def _row(ff: FlatForest, x: npt.ArrayLike) -> np.ndarray:
    # A fresh writable C-ordered copy: the one array layout the kernel is compiled for.
    row = np.array(x, dtype=np.float64).reshape(-1)
    if row.shape != (ff.n_features,):
        raise ValueError(f"x must have {ff.n_features} values, got shape {np.shape(x)}")
    values = row.tolist()
    if not all(map(math.isfinite, values)):
        raise ValueError(f"x must be finite for a counterfactual, got {values}")
    return row


# -- float32 candidates ---------------------------------------------------------------------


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


# -- compiling ------------------------------------------------------------------------------


def warm_up(ff: FlatForest | None = None) -> None:
    """Compile (or load from numba's cache) every forest kernel, so that the first served
    request pays no JIT compile; given a forest, build its :class:`SweepIndex` too.

    Without one, on a one-split forest whose arrays have the dtypes, layout and read-only
    flag every ``FlatForest`` has, so the specialisation compiled here is the one real
    calls use.
    """
    if ff is None:
        ff = FlatForest(
            children_left=np.array([1, LEAF, LEAF]),
            children_right=np.array([2, LEAF, LEAF]),
            feature=np.array([0, -2, -2]),
            threshold=np.array([0.5, -2.0, -2.0]),
            missing_go_to_left=np.array([1, 0, 0]),
            value=np.array([[0.5, 0.5], [1.0, 0.0], [0.0, 1.0]]),
            roots=np.array([0]),
            feature_names=("x",),
            class_names=("a", "b"),
            classes=(0, 1),
            n_trees=1,
        )
    row = np.zeros(ff.n_features, dtype=np.float32)
    ff.proba(row)
    ff.proba(np.stack([row, row]))
    _reachable_splits(*ff.tree_arrays(), ff.roots, row, 0)
    prep = _prepared(ff)
    _sweep_counterfactuals(
        *ff.proba_arrays(),
        *prep.index,
        row.astype(np.float64),
        *prep.every_feature[1:],
        prep.every_target,
    )
    log.debug("forest kernels ready")
