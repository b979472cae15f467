"""A fitted random forest as flat numpy arrays: fast exact inference, rules, counterfactuals.

The forest distilled from the DQN (features -> action) is served once per policy step and
explained as the paper's Fig. 6 rules. scikit-learn's ``predict_proba`` costs about 5 ms
for one row (input validation and joblib dispatch, not the trees), so the trees are
flattened here into one set of arrays and walked by a numba kernel.

Exactness, replicated from ``sklearn/tree/_tree.pyx`` (``Tree._apply_dense``) and
``sklearn/ensemble/_forest.py`` (``predict_proba``, ``_accumulate_prediction``):

- X is cast to float32 first; a node sends a row left iff ``float32(x[f]) <= threshold``,
  the threshold being float64 (C promotes the float32 to double for the comparison);
- NaN goes where the node's ``missing_go_to_left`` says; an infinite value is an error;
- the forest's probability is the sum over trees, in tree order, of each leaf's class
  distribution, divided by the number of trees (soft voting). The same operations in the
  same order give the same bits, so ``argmax`` ties resolve as in scikit-learn.

Nothing here unpickles: a ``FlatForest`` persists as a plain ``.npz`` and the estimator
itself through ``skops.io`` behind an allow-list of types.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import os
import tempfile
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

log = logging.getLogger(__name__)

try:
    import numba

    _HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba ships with shap, a dependency
    numba = None
    _HAVE_NUMBA = False
    log.warning("numba is not importable; FlatForest falls back to numpy traversal")

LEAF = -1
"""Child index of a leaf (scikit-learn's ``TREE_LEAF``)."""

NPZ_FORMAT = 1
"""Version of the ``save_npz`` layout; bumped when the keys change."""

SKOPS_ALLOWED_TYPES: frozenset[str] = frozenset({"sklearn.tree._tree.Tree"})
"""The only type a fitted RandomForestClassifier needs beyond skops' defaults.

Found by saving fitted forests (int and str labels, class weights, a RandomState seed,
oob scores): ``skops.io.get_untrusted_types`` lists just the Cython ``Tree``.
"""

_ROW_SUM_TOL = 1e-9
"""Rows of ``tree_.value`` whose sum is within this of 1 are taken as they are."""

_INDEX_KEYS = ("children_left", "children_right", "feature", "missing_go_to_left", "roots")
_FLOAT_KEYS = ("threshold", "value")
_NAME_KEYS = ("feature_names", "class_names")


@dataclass(frozen=True)
class RuleStep:
    """One test on a row's path: ``value op threshold`` with ``value`` as the tree saw it.

    ``value`` is the row's feature after the float32 cast, so ``value <= threshold`` holds
    exactly when ``op`` is ``"<="``; units are the feature's own (m, m/s).
    """

    feature: str
    op: str
    threshold: float
    value: float


@dataclass(frozen=True)
class Counterfactual:
    """The single-feature change that makes the forest choose another action."""

    feature: str
    from_value: float
    to_value: float
    delta: float


def rule_text(action: str, steps: Sequence[RuleStep]) -> str:
    """Fig. 6's reading of a path: "Slower because d = 3.00 <= 5.00 and ego_vx = ..."."""
    if not steps:
        return f"{action} (the tree is a single leaf)"
    parts = [f"{s.feature} = {s.value:.2f} {s.op} {s.threshold:.2f}" for s in steps]
    joined = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    return f"{action} because {joined}"


def _frozen(a: Any, dtype: type) -> np.ndarray:
    """A C-contiguous read-only copy: the forest cannot change under a running kernel."""
    out = np.array(a, dtype=dtype, order="C", copy=True)
    out.flags.writeable = False
    return out


def _check_kind(name: str, a: Any, kinds: str) -> None:
    """Refuse arrays of the wrong kind before a cast hides it (floats as indices, ...)."""
    if not isinstance(a, np.ndarray) or a.dtype.kind not in kinds:
        got = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"{name} must be a numpy array of kind {kinds!r}, got {got}")


@dataclass(frozen=True, eq=False)
class FlatForest:
    """All trees of a fitted forest, concatenated: node ``i`` of tree ``k`` is ``roots[k] + i``.

    Children are global node indices (-1 for leaves); leaves have ``feature == -2`` as in
    scikit-learn. ``value[i]`` is node ``i``'s class distribution (sums to 1). Class
    *indices* (what ``predict`` returns, what ``counterfactual`` targets) index
    ``class_names`` and ``classes``, the latter being the estimator's ``classes_`` labels.
    """

    children_left: np.ndarray
    children_right: np.ndarray
    feature: np.ndarray
    threshold: np.ndarray
    missing_go_to_left: np.ndarray
    value: np.ndarray
    roots: np.ndarray
    feature_names: tuple[str, ...]
    class_names: tuple[str, ...]
    classes: tuple[int, ...]
    n_trees: int

    def __post_init__(self) -> None:
        # The kernels do no bounds checks: every index is validated here, once.
        for key in _INDEX_KEYS:
            _check_kind(key, getattr(self, key), "iub")
        for key in _FLOAT_KEYS:
            _check_kind(key, getattr(self, key), "f")
        for key in _INDEX_KEYS:
            dtype = np.uint8 if key == "missing_go_to_left" else np.int64
            object.__setattr__(self, key, _frozen(getattr(self, key), dtype))
        for key in _FLOAT_KEYS:
            object.__setattr__(self, key, _frozen(getattr(self, key), np.float64))
        object.__setattr__(self, "feature_names", tuple(str(s) for s in self.feature_names))
        object.__setattr__(self, "class_names", tuple(str(s) for s in self.class_names))
        object.__setattr__(self, "classes", tuple(int(c) for c in self.classes))
        object.__setattr__(self, "n_trees", int(self.n_trees))
        _validate(self)

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    @property
    def n_classes(self) -> int:
        return len(self.class_names)

    @property
    def n_nodes(self) -> int:
        return len(self.children_left)

    @classmethod
    def from_sklearn(
        cls, rf: Any, feature_names: Sequence[str], class_names: Sequence[str]
    ) -> FlatForest:
        """Flatten a fitted single-output forest classifier (RandomForestClassifier)."""
        if not hasattr(rf, "estimators_"):
            raise ValueError(f"{type(rf).__name__} is not a fitted forest (no estimators_)")
        if getattr(rf, "n_outputs_", 1) != 1:
            raise ValueError(f"only single-output forests are supported, got {rf.n_outputs_}")
        if rf.n_features_in_ != len(feature_names):
            raise ValueError(
                f"the forest was fitted on {rf.n_features_in_} features but "
                f"{len(feature_names)} feature names were given: {list(feature_names)}"
            )
        fitted_names = getattr(rf, "feature_names_in_", None)
        if fitted_names is not None and list(fitted_names) != list(feature_names):
            raise ValueError(
                f"feature names {list(feature_names)} differ from those the forest was "
                f"fitted on: {list(fitted_names)}"
            )
        n_classes = len(rf.classes_)
        if len(class_names) != n_classes:
            raise ValueError(
                f"the forest has {n_classes} classes {list(rf.classes_)} but "
                f"{len(class_names)} class names were given: {list(class_names)}"
            )
        try:
            classes = tuple(int(c) for c in rf.classes_)
        except (TypeError, ValueError):
            raise ValueError(f"class labels must be integers, got {list(rf.classes_)}") from None

        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("l", "r", "f", "t", "m", "v")}
        roots: list[int] = []
        offset = 0
        for k, est in enumerate(rf.estimators_):
            t = est.tree_
            if t.value.shape[1:] != (1, n_classes):
                raise ValueError(
                    f"tree {k} has value shape {t.value.shape}, not (n, 1, {n_classes})"
                )
            roots.append(offset)
            left, right = t.children_left.astype(np.int64), t.children_right.astype(np.int64)
            parts["l"].append(np.where(left == LEAF, LEAF, left + offset))
            parts["r"].append(np.where(right == LEAF, LEAF, right + offset))
            parts["f"].append(t.feature.astype(np.int64))
            parts["t"].append(t.threshold.astype(np.float64))
            parts["m"].append(np.asarray(t.missing_go_to_left, dtype=np.uint8))
            parts["v"].append(_normalised(t.value[:, 0, :]))
            offset += t.node_count
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        return cls(
            children_left=cat["l"],
            children_right=cat["r"],
            feature=cat["f"],
            threshold=cat["t"],
            missing_go_to_left=cat["m"],
            value=cat["v"],
            roots=np.asarray(roots, dtype=np.int64),
            feature_names=tuple(feature_names),
            class_names=tuple(class_names),
            classes=classes,
            n_trees=len(roots),
        )

    # -- inference -------------------------------------------------------------------------

    def _tree_arrays(self) -> tuple[np.ndarray, ...]:
        """The arrays a walk needs, in the kernels' argument order."""
        return (
            self.children_left,
            self.children_right,
            self.feature,
            self.threshold,
            self.missing_go_to_left,
        )

    def _arrays(self) -> tuple[np.ndarray, ...]:
        """The kernels' arguments for probabilities."""
        return (*self._tree_arrays(), self.value, self.roots)

    def _as_float32(self, X: Any) -> np.ndarray:
        """X as scikit-learn sees it: float32, 2-D, C order, no infinities."""
        x = np.asarray(X, dtype=np.float32)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(
                f"X must have shape (n, {self.n_features}) or ({self.n_features},), "
                f"got {np.shape(X)}"
            )
        if np.isinf(x).any():
            raise ValueError("X holds infinite values (or values beyond float32's range)")
        return np.ascontiguousarray(x)

    def proba(self, X: Any) -> np.ndarray:
        """Class probabilities ``(n, n_classes)``, equal to ``rf.predict_proba(X)``.

        A single row ``(n_features,)`` gives one row ``(1, n_classes)``.
        """
        x = self._as_float32(X)
        if not _HAVE_NUMBA:
            return _proba_numpy(self, x)
        if x.shape[0] == 1:
            return _proba_one(*self._arrays(), x[0])[None, :]
        return _proba_many(*self._arrays(), x)

    def predict(self, X: Any) -> np.ndarray:
        """Class indices ``(n,)``: the first maximum of ``proba``, as scikit-learn's argmax.

        ``np.asarray(self.classes)[predict(X)]`` equals ``rf.predict(X)``.
        """
        return np.argmax(self.proba(X), axis=1)

    def warm_up(self) -> None:
        """Run every kernel once so the first served request pays no JIT compile."""
        row = np.zeros(self.n_features, dtype=np.float32)
        self.proba(row)
        self.proba(np.stack([row, row]))
        _reachable_splits(*self._tree_arrays(), self.roots, row, 0)
        feats = np.arange(self.n_features, dtype=np.int64)
        ends = np.full(self.n_features, np.inf)
        targets = np.arange(self.n_classes, dtype=np.int64)
        _sweep_counterfactuals(
            *self._arrays(),
            *self._sweep_index,
            row.astype(np.float64),
            feats,
            -ends,
            ends,
            targets,
        )

    # -- rules -----------------------------------------------------------------------------

    def _check_tree(self, tree: int) -> None:
        if not 0 <= tree < self.n_trees:
            raise ValueError(f"tree must be in [0, {self.n_trees}), got {tree}")

    def _walk(self, x: Any, tree: int) -> tuple[np.ndarray, list[int]]:
        """The float32 row and the global node ids from the tree's root to its leaf."""
        self._check_tree(tree)
        x32 = self._as_float32(x)
        if x32.shape[0] != 1:
            raise ValueError(f"expected one row, got {x32.shape[0]}")
        row = x32[0]
        node = int(self.roots[tree])
        nodes = [node]
        while self.children_left[node] != LEAF:
            v = row[self.feature[node]]
            if np.isnan(v):
                go_left = bool(self.missing_go_to_left[node])
            else:
                go_left = float(v) <= self.threshold[node]
            node = int(self.children_left[node] if go_left else self.children_right[node])
            nodes.append(node)
        return row, nodes

    def node_path(self, x: Any, tree: int = 0) -> list[int]:
        """Node ids within ``tree``, root to leaf, as ``decision_path(x).indices`` gives them."""
        _, nodes = self._walk(x, tree)
        root = int(self.roots[tree])
        return [n - root for n in nodes]

    def leaf_class(self, x: Any, tree: int = 0) -> int:
        """The class index that ``tree`` alone votes for (its leaf's first maximum)."""
        _, nodes = self._walk(x, tree)
        return int(np.argmax(self.value[nodes[-1]]))

    def path(self, x: Any, tree: int = 0) -> list[RuleStep]:
        """The tests on ``x``'s way through ``tree``, root first (Fig. 6's rule).

        Repeated tests of one feature are kept: they are what the tree does.
        """
        row, nodes = self._walk(x, tree)
        steps = []
        for node, child in itertools.pairwise(nodes):
            f = int(self.feature[node])
            op = "<=" if child == self.children_left[node] else ">"
            steps.append(
                RuleStep(self.feature_names[f], op, float(self.threshold[node]), float(row[f]))
            )
        return steps

    # -- counterfactuals -------------------------------------------------------------------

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
        equals evaluating the forest at every threshold (``_counterfactual_reference``).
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
        sizes = np.diff(np.append(self.roots, self.n_nodes))
        return (
            _frozen(node_slot, np.int64),
            _frozen(last32, np.float64),
            _frozen(first, np.float64),
            _frozen(offset, np.int64),
            int(sizes.max()),
        )

    def _counterfactual_reference(
        self,
        x: Any,
        target: int,
        features: Sequence[str] | None = None,
        bounds: Mapping[str, tuple[float, float]] | None = None,
    ) -> Counterfactual | None:
        """The former ``counterfactual``, kept as the tests' reference: slow, plainly exact.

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
            reach = _reachable_splits(*self._tree_arrays(), self.roots, row32, j)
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

    # -- persistence -----------------------------------------------------------------------

    def save_npz(self, path: str | os.PathLike[str]) -> Path:
        """Write the arrays and names to ``path`` (no pickles: names are unicode arrays)."""
        arrays = {
            "format": np.asarray(NPZ_FORMAT, dtype=np.int64),
            **{k: getattr(self, k) for k in (*_INDEX_KEYS, *_FLOAT_KEYS)},
            "feature_names": np.asarray(self.feature_names, dtype=np.str_),
            "class_names": np.asarray(self.class_names, dtype=np.str_),
            "classes": np.asarray(self.classes, dtype=np.int64),
        }
        out = _atomic_write(Path(path), lambda fh: np.savez(fh, **arrays))
        log.info("saved a forest of %d trees (%d nodes) to %s", self.n_trees, self.n_nodes, out)
        return out

    @classmethod
    def load_npz(cls, path: str | os.PathLike[str]) -> FlatForest:
        """Read what ``save_npz`` wrote; a damaged or foreign file raises ValueError."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = {"format", *_INDEX_KEYS, *_FLOAT_KEYS, *_NAME_KEYS, "classes"} - set(
                    z.files
                )
                if missing:
                    raise ValueError(f"missing arrays {sorted(missing)}")
                if z["format"].shape != () or int(z["format"]) != NPZ_FORMAT:
                    raise ValueError(f"format {z['format']!r}, expected {NPZ_FORMAT}")
                data = {k: z[k] for k in (*_INDEX_KEYS, *_FLOAT_KEYS)}
                names = {}
                for k in _NAME_KEYS:
                    a = z[k]
                    if a.dtype.kind != "U" or a.ndim != 1:
                        raise ValueError(
                            f"{k} must be a 1-D unicode array, got {a.dtype} {a.shape}"
                        )
                    names[k] = tuple(a.tolist())
                classes = z["classes"]
                _check_kind("classes", classes, "iu")
                if classes.ndim != 1:
                    raise ValueError(f"classes must be 1-D, got shape {classes.shape}")
            roots = data["roots"]
            return cls(
                **data,
                **names,
                classes=tuple(classes.tolist()),
                n_trees=len(roots) if roots.ndim == 1 else -1,
            )
        except FileNotFoundError:
            raise
        except (ValueError, OSError, KeyError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path} is not a valid FlatForest file: {e}") from e


def _normalised(v: np.ndarray) -> np.ndarray:
    """Each row divided by its sum, unless it already sums to 1.

    scikit-learn >= 1.4 stores fractions and uses them as they are; dividing those again
    could move a value by an ulp and break bit-equality. Counts (older versions, whose
    ``predict_proba`` divided by the row sum) are divided here instead.
    """
    v = np.asarray(v, dtype=np.float64)
    s = v.sum(axis=1, keepdims=True)
    if (s <= 0).any():
        raise ValueError("a tree node has no weight (its class distribution sums to 0)")
    return np.where(np.abs(s - 1.0) <= _ROW_SUM_TOL, v, v / s)


def _validate(ff: FlatForest) -> None:
    """Check the shapes and that every child lies after its parent inside the same tree.

    That makes every walk end at a leaf in at most ``n_nodes`` steps without leaving the
    arrays, which the numba kernels rely on.
    """
    n = ff.n_nodes
    if n == 0 or ff.children_left.ndim != 1:
        raise ValueError(
            f"children_left must be a non-empty 1-D array, got {ff.children_left.shape}"
        )
    for key in ("children_right", "feature", "threshold", "missing_go_to_left"):
        if getattr(ff, key).shape != (n,):
            raise ValueError(f"{key} has shape {getattr(ff, key).shape}, expected ({n},)")
    c = ff.n_classes
    if c == 0 or ff.value.shape != (n, c):
        raise ValueError(f"value has shape {ff.value.shape}, expected ({n}, {c})")
    if len(ff.classes) != c:
        raise ValueError(f"{len(ff.classes)} class labels for {c} class names")
    if ff.n_features == 0 or len(set(ff.feature_names)) != ff.n_features:
        raise ValueError(f"feature names must be non-empty and unique, got {ff.feature_names}")
    roots = ff.roots
    if roots.ndim != 1 or len(roots) != ff.n_trees or ff.n_trees == 0:
        raise ValueError(f"roots has shape {roots.shape} for n_trees={ff.n_trees}")
    if roots[0] != 0 or (np.diff(roots) <= 0).any() or roots[-1] >= n:
        raise ValueError("tree roots must start at 0 and increase strictly within the nodes")
    ends = np.append(roots[1:], n)[np.searchsorted(roots, np.arange(n), side="right") - 1]
    idx = np.arange(n)
    left, right = ff.children_left, ff.children_right
    leaf = left == LEAF
    if (right[leaf] != LEAF).any():
        raise ValueError("a node has a right child but no left child")
    inner = ~leaf
    for child in (left, right):
        ok = (child[inner] > idx[inner]) & (child[inner] < ends[inner])
        if not ok.all():
            raise ValueError("a child index points outside its tree or back up the tree")
    feat = ff.feature[inner]
    if ((feat < 0) | (feat >= ff.n_features)).any():
        raise ValueError(f"a split feature lies outside [0, {ff.n_features})")
    if np.isnan(ff.threshold[inner]).any():
        raise ValueError("a split threshold is NaN")
    if ((ff.missing_go_to_left != 0) & (ff.missing_go_to_left != 1)).any():
        raise ValueError("missing_go_to_left must be 0 or 1")
    v = ff.value
    if not np.isfinite(v).all() or (v < 0).any():
        raise ValueError("class distributions must be finite and non-negative")
    if (np.abs(v.sum(axis=1) - 1.0) > 1e-6).any():
        raise ValueError("every node's class distribution must sum to 1")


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


def _atomic_write(path: Path, write: Callable[[BinaryIO], None]) -> Path:
    """Write through a temporary file in the same folder, then rename it over ``path``.

    A crash leaves either the old file or the new one, never half of one.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# -- the estimator itself, through skops --------------------------------------------------


def save_skops(rf: Any, path: str | os.PathLike[str]) -> Path:
    """Write a fitted RandomForestClassifier with ``skops.io`` (no pickle), atomically."""
    import skops.io as sio
    from sklearn.ensemble import RandomForestClassifier

    if not isinstance(rf, RandomForestClassifier):
        raise TypeError(f"expected a RandomForestClassifier, got {type(rf).__name__}")
    out = _atomic_write(Path(path), lambda fh: sio.dump(rf, fh))
    log.info("saved %s with %d trees to %s", type(rf).__name__, len(rf.estimators_), out)
    return out


def save_tree_skops(tree: Any, path: str | os.PathLike[str]) -> Path:
    """Write one fitted DecisionTreeClassifier (the VIPER tree) with ``skops.io``."""
    import skops.io as sio
    from sklearn.tree import DecisionTreeClassifier

    if not isinstance(tree, DecisionTreeClassifier):
        raise TypeError(f"expected a DecisionTreeClassifier, got {type(tree).__name__}")
    return _atomic_write(Path(path), lambda fh: sio.dump(tree, fh))


def load_tree_skops(path: str | os.PathLike[str]) -> Any:
    """Load a DecisionTreeClassifier saved by :func:`save_tree_skops`, trusting only the
    allow-list (as :func:`load_skops`)."""
    import skops.io as sio
    from sklearn.tree import DecisionTreeClassifier

    path = Path(path)
    untrusted = sio.get_untrusted_types(file=path)
    unexpected = sorted(set(untrusted) - SKOPS_ALLOWED_TYPES)
    if unexpected:
        raise ValueError(f"{path} contains types outside the allow-list: {unexpected}")
    obj = sio.load(path, trusted=list(untrusted))
    if not isinstance(obj, DecisionTreeClassifier):
        raise ValueError(f"{path} holds a {type(obj).__name__}, not a DecisionTreeClassifier")
    return obj


def load_skops(path: str | os.PathLike[str]) -> Any:
    """Load a RandomForestClassifier saved by ``save_skops``, trusting only what it needs.

    Any type outside skops' defaults and ``SKOPS_ALLOWED_TYPES`` is refused before a
    single object is built; so is a file that turns out not to hold a forest of
    DecisionTreeClassifiers.
    """
    import skops.io as sio
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        untrusted = sio.get_untrusted_types(file=path)
    except (zipfile.BadZipFile, KeyError, ValueError) as e:
        raise ValueError(f"{path} is not a readable skops file: {e}") from e
    unexpected = sorted(set(untrusted) - SKOPS_ALLOWED_TYPES)
    if unexpected:
        raise ValueError(
            f"{path} contains types outside the allow-list {sorted(SKOPS_ALLOWED_TYPES)}: "
            f"{unexpected}; the file will not be loaded"
        )
    obj = sio.load(path, trusted=list(untrusted))
    if not isinstance(obj, RandomForestClassifier) or not all(
        isinstance(e, DecisionTreeClassifier) for e in getattr(obj, "estimators_", [None])
    ):
        raise ValueError(
            f"{path} holds a {type(obj).__name__}, not a fitted RandomForestClassifier"
        )
    log.info("loaded %s with %d trees from %s", type(obj).__name__, len(obj.estimators_), path)
    return obj


# -- kernels ------------------------------------------------------------------------------


def _proba_numpy(ff: FlatForest, x: np.ndarray) -> np.ndarray:
    """All rows through one tree at a time, vectorised; the fallback without numba."""
    n = x.shape[0]
    out = np.zeros((n, ff.n_classes))
    for root in ff.roots:
        node = np.full(n, root, dtype=np.int64)
        while True:
            (live,) = np.nonzero(ff.children_left[node] != LEAF)
            if live.size == 0:
                break
            nd = node[live]
            v = x[live, ff.feature[nd]].astype(np.float64)
            go_left = np.where(np.isnan(v), ff.missing_go_to_left[nd] == 1, v <= ff.threshold[nd])
            node[live] = np.where(go_left, ff.children_left[nd], ff.children_right[nd])
        out += ff.value[node]
    out /= ff.n_trees
    return out


def _leaf_py(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    root: int,
    row: np.ndarray,
) -> int:
    """The leaf ``row`` (float32) reaches from ``root``: sklearn's ``_apply_dense`` loop.

    NaN fails both comparisons and so falls through to ``missing_go_to_left``, which
    saves an ``isnan`` per node.
    """
    node = root
    while left[node] != -1:
        v = np.float64(row[feature[node]])
        t = threshold[node]
        if v <= t:
            node = left[node]
        elif v > t:
            node = right[node]
        else:
            node = left[node] if missing_left[node] else right[node]
    return node


def _proba_one_py(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    row: np.ndarray,
) -> np.ndarray:
    """One row: the leaves' distributions summed in tree order, then divided by n_trees."""
    n_classes = value.shape[1]
    out = np.zeros(n_classes)
    for k in range(roots.shape[0]):
        leaf = _leaf(left, right, feature, threshold, missing_left, roots[k], row)
        for c in range(n_classes):
            out[c] += value[leaf, c]
    for c in range(n_classes):
        out[c] /= roots.shape[0]
    return out


def _proba_many_py(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    x: np.ndarray,
) -> np.ndarray:
    """Many rows, trees outermost so each tree stays in cache; every row still sums its
    leaves in tree order, so the result equals ``_proba_one`` bit for bit."""
    n, n_classes = x.shape[0], value.shape[1]
    out = np.zeros((n, n_classes))
    for k in range(roots.shape[0]):
        for i in range(n):
            leaf = _leaf(left, right, feature, threshold, missing_left, roots[k], x[i])
            for c in range(n_classes):
                out[i, c] += value[leaf, c]
    for i in range(n):
        for c in range(n_classes):
            out[i, c] /= roots.shape[0]
    return out


def _reachable_splits_py(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    roots: np.ndarray,
    row: np.ndarray,
    j: int,
) -> np.ndarray:
    """Mask of the nodes splitting on feature ``j`` that ``row`` reaches for some value of it.

    Splits on ``j`` are followed both ways, every other split the way ``row`` goes.
    """
    mask = np.zeros(left.shape[0], dtype=np.bool_)
    stack = np.empty(left.shape[0], dtype=np.int64)  # each node is pushed at most once
    for k in range(roots.shape[0]):
        stack[0] = roots[k]
        top = 1
        while top > 0:
            top -= 1
            node = stack[top]
            if left[node] == -1:
                continue
            if feature[node] == j:
                mask[node] = True
                stack[top] = left[node]
                stack[top + 1] = right[node]
                top += 2
                continue
            v = np.float64(row[feature[node]])
            if v <= threshold[node]:
                stack[top] = left[node]
            elif v > threshold[node]:
                stack[top] = right[node]
            else:
                stack[top] = left[node] if missing_left[node] else right[node]
            top += 1
    return mask


_F32_MAX = float(np.finfo(np.float32).max)
"""The ends of every feature's range: the finite float32 values are all a row can hold."""

_SWEEP_ULP = 2.0**-48
"""``2**5`` units of float64 roundoff: the sweep's margin per operation and tree."""


def _sweep_runs_py(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    node_slot: np.ndarray,
    slot_last: np.ndarray,
    slot_first: np.ndarray,
    slot_offset: np.ndarray,
    stack_size: int,
    row32: np.ndarray,
    feats: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """The forest along each feature in ``feats``: its runs and their summed distributions.

    A run is a maximal range of feature ``j``'s slots (see ``FlatForest._sweep_index``)
    on which every tree reaches the same leaf, the others at ``row32``; runs are
    numbered across the features, ``start[f]`` being feature ``feats[f]``'s first. Returns
    per run its smallest and largest float32 value (``first``, ``last``) and the sum of its
    leaves' distributions (``total``, in no particular order: not bit-exact), per feature
    the run holding ``row32`` (``own``) and a bound on ``total``'s rounding error together
    with the exact sum's and the division's (``tol``).

    Each tree is walked once per feature: at splits on ``j`` both ways, the slot range
    narrowing, at the others the row's way. The walk meets a tree's leaves in slot order
    and their ranges tile the slots, so each leaf enters a difference array at its first
    slot as its distribution minus the previous leaf's.
    """
    n_trees, n_classes, n_feats = roots.shape[0], value.shape[1], feats.shape[0]
    cap = 0
    for f in range(n_feats):
        cap += slot_offset[feats[f] + 1] - slot_offset[feats[f]] + 1
    first = np.empty(cap)
    last = np.empty(cap)
    total = np.empty((cap, n_classes))
    start = np.empty(n_feats + 1, dtype=np.int64)
    own = np.empty(n_feats, dtype=np.int64)
    tol = np.empty(n_feats)
    st_node = np.empty(stack_size, dtype=np.int64)  # a node is pushed at most once per tree
    st_lo = np.empty(stack_size, dtype=np.int64)
    st_hi = np.empty(stack_size, dtype=np.int64)
    acc = np.empty(n_classes)
    n_runs = 0
    for f in range(n_feats):
        j = feats[f]
        base = slot_offset[j]
        top_slot = slot_offset[j + 1] - base  # slots 0 .. top_slot
        diff = np.zeros((top_slot + 1, n_classes))
        edge = np.zeros(top_slot + 1, dtype=np.bool_)
        n_leaves = 0
        for k in range(n_trees):
            prev = -1
            st_node[0] = roots[k]
            st_lo[0] = 0
            st_hi[0] = top_slot
            top = 1
            while top > 0:
                top -= 1
                node, a, b = st_node[top], st_lo[top], st_hi[top]
                while left[node] != -1:
                    fj = feature[node]
                    lc, rc = left[node], right[node]
                    if fj == j:
                        r = node_slot[node]  # slots <= r go left
                        if r < a:
                            node = rc
                        elif r >= b:
                            node = lc
                        else:  # both ways: the right part waits, the left goes first
                            st_node[top], st_lo[top], st_hi[top] = rc, r + 1, b
                            top += 1
                            node, b = lc, r
                    else:  # the row's way, as in _leaf_py
                        v = np.float64(row32[fj])
                        t = threshold[node]
                        if v <= t:
                            node = lc
                        elif v > t:
                            node = rc
                        else:
                            node = lc if missing_left[node] else rc
                if prev < 0:
                    for c in range(n_classes):
                        diff[a, c] += value[node, c]
                else:
                    for c in range(n_classes):
                        diff[a, c] += value[node, c] - value[prev, c]
                edge[a] = True
                prev = node
                n_leaves += 1

        # The row's slot: the first whose last value is >= its own.
        x = np.float64(row32[j])
        lo, hi = 0, top_slot
        while lo < hi:
            mid = (lo + hi) // 2
            if slot_last[base + mid] < x:
                lo = mid + 1
            else:
                hi = mid
        own_slot = lo

        start[f] = n_runs
        run = n_runs - 1
        acc[:] = 0.0
        for i in range(top_slot + 1):
            if edge[i]:  # slot 0 always is: every tree has a leaf there
                if i > 0:
                    last[run] = slot_last[base + i - 1]
                run += 1
                first[run] = -_F32_MAX if i == 0 else slot_first[base + i - 1]
                for c in range(n_classes):
                    acc[c] += diff[i, c]
                    total[run, c] = acc[c]
            if i == own_slot:
                own[f] = run
        last[run] = _F32_MAX
        n_runs = run + 1
        # Each operation above (two per leaf, one per run) errs by at most an ulp of
        # n_trees, and so does each of the exact kernel's n_trees additions and its
        # division: 2**5 ulps per operation bound both sums' distance with room to spare.
        tol[f] = _SWEEP_ULP * n_trees * (2 * n_leaves + top_slot + n_trees + 4)
    start[n_feats] = n_runs
    return first[:n_runs], last[:n_runs], total[:n_runs], start, own, tol


def _may_win_py(total: np.ndarray, run: int, target: int, tol: float) -> bool:
    """Whether ``target`` can be the exact argmax where the swept sums are ``total[run]``."""
    best_other = -np.inf
    for c in range(total.shape[1]):
        if c != target and total[run, c] > best_other:
            best_other = total[run, c]
    return total[run, target] >= best_other - tol


def _stream_head_py(
    below: bool,
    run: int,
    r0: int,
    r1: int,
    target: int,
    x: float,
    lo: float,
    hi: float,
    tol: float,
    first: np.ndarray,
    last: np.ndarray,
    total: np.ndarray,
    known: np.ndarray,
) -> tuple[int, float]:
    """The next candidate of one feature on one side of the row: the nearest run left.

    Scans runs from ``run`` away from the row (down if ``below``) within ``[r0, r1)``,
    skipping those empty inside ``[lo, hi]`` (float32 ends), those the sweep rules out and
    those already found (``known``) to predict another class. A run's point nearest ``x``
    is its last value cut by ``hi`` below the row, its first cut by ``lo`` above it; that
    point's ``|delta|`` never decreases along the scan. Returns the run (-1 when none is
    left) and the ``|delta|``.
    """
    step = -1 if below else 1
    while r0 <= run < r1:
        if below:
            point = min(last[run], hi)
            if point < lo:
                break  # every run further down is below lo too
            inside = point >= first[run]
        else:
            point = max(first[run], lo)
            if point > hi:
                break
            inside = point <= last[run]
        if (
            inside
            and (known[run] < 0 or known[run] == target)
            and _may_win(total, run, target, tol)
        ):
            return run, abs(point - x)
        run += step
    return -1, 0.0


def _sweep_counterfactuals_py(
    left: np.ndarray,
    right: np.ndarray,
    feature: np.ndarray,
    threshold: np.ndarray,
    missing_left: np.ndarray,
    value: np.ndarray,
    roots: np.ndarray,
    node_slot: np.ndarray,
    slot_last: np.ndarray,
    slot_first: np.ndarray,
    slot_offset: np.ndarray,
    stack_size: int,
    row: np.ndarray,
    feats: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    targets: np.ndarray,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """The class ``row`` predicts and, per target, where the nearest change to it lies.

    ``row`` is the float64 row (``|delta|`` is measured from it; the trees see its
    float32 cast); ``lo``/``hi`` are the float32 ends of each feature's bound (infinite if
    none). Returns the predicted class (-1 if the cast overflows), and per target the
    position in ``feats`` of the feature to move (-1 when no single-feature change works,
    or the target is the predicted class), its new value, and whether a lower value might
    have the same rounded ``|delta|`` (see ``FlatForest._lowest_tied``).

    Candidates come, per feature and side of the row, in order of ``|delta|``; the
    streams are merged by ``(|delta|, feature, side)`` and each head is checked with the
    exact kernel (once per run, shared by the targets) until one predicts the target.
    """
    n_classes, n_feats, n_targets = value.shape[1], feats.shape[0], targets.shape[0]
    out_pos = np.full(n_targets, -1, dtype=np.int64)
    out_val = np.zeros(n_targets)
    out_tie = np.zeros(n_targets, dtype=np.bool_)
    row32 = np.empty(row.shape[0], dtype=np.float32)
    for i in range(row.shape[0]):
        row32[i] = np.float32(row[i])
        if np.isinf(row32[i]):
            return -1, out_pos, out_val, out_tie
    p = _proba_one(left, right, feature, threshold, missing_left, value, roots, row32)
    now = 0
    for c in range(1, n_classes):
        if p[c] > p[now]:
            now = c
    first, last, total, start, own, tol = _sweep_runs(
        left,
        right,
        feature,
        threshold,
        missing_left,
        value,
        roots,
        node_slot,
        slot_last,
        slot_first,
        slot_offset,
        stack_size,
        row32,
        feats,
    )
    known = np.full(first.shape[0], -1, dtype=np.int64)  # exact class per run, once checked
    work = row32.copy()
    n_streams = 2 * n_feats  # stream 2f looks below the row along feats[f], 2f + 1 above
    head = np.empty(n_streams, dtype=np.int64)
    dist = np.empty(n_streams)
    for ti in range(n_targets):
        target = targets[ti]
        if target == now:
            continue
        for s in range(n_streams):
            f = s // 2
            below = s % 2 == 0
            from_run = own[f] - 1 if below else own[f] + 1
            head[s], dist[s] = _stream_head(
                below,
                from_run,
                start[f],
                start[f + 1],
                target,
                row[feats[f]],
                lo[f],
                hi[f],
                tol[f],
                first,
                last,
                total,
                known,
            )
        while True:
            best = -1
            for s in range(n_streams):  # ties: the first feature, then below before above
                if head[s] >= 0 and (best < 0 or dist[s] < dist[best]):
                    best = s
            if best < 0:
                break
            f = best // 2
            below = best % 2 == 0
            run = head[best]
            point = min(last[run], hi[f]) if below else max(first[run], lo[f])
            if known[run] < 0:
                j = feats[f]
                work[j] = np.float32(point)
                p = _proba_one(left, right, feature, threshold, missing_left, value, roots, work)
                work[j] = row32[j]
                cls = 0
                for c in range(1, n_classes):
                    if p[c] > p[cls]:
                        cls = c
                known[run] = cls
            if known[run] == target:
                out_pos[ti] = f
                out_val[ti] = point
                # Far from x, |delta| rounds alike for neighbouring values. Above the row
                # the lowest of those is the nearest, found here; below it the reference
                # would take the lowest candidate of all at that |delta|: the caller looks.
                if below:
                    down = np.float64(np.nextafter(np.float32(point), np.float32(-np.inf)))
                    out_tie[ti] = abs(down - row[feats[f]]) == dist[best]
                break
            head[best], dist[best] = _stream_head(
                below,
                run,
                start[f],
                start[f + 1],
                target,
                row[feats[f]],
                lo[f],
                hi[f],
                tol[f],
                first,
                last,
                total,
                known,
            )
    return now, out_pos, out_val, out_tie


if _HAVE_NUMBA:
    # No fastmath: the sums must round exactly as numpy's do in scikit-learn.
    _leaf = numba.njit(cache=True)(_leaf_py)
    _proba_one = numba.njit(cache=True)(_proba_one_py)
    _proba_many = numba.njit(cache=True)(_proba_many_py)
    _reachable_splits = numba.njit(cache=True)(_reachable_splits_py)
    _sweep_runs = numba.njit(cache=True)(_sweep_runs_py)
    _may_win = numba.njit(cache=True)(_may_win_py)
    _stream_head = numba.njit(cache=True)(_stream_head_py)
    _sweep_counterfactuals = numba.njit(cache=True)(_sweep_counterfactuals_py)
else:  # pragma: no cover
    _leaf, _proba_one, _proba_many = _leaf_py, _proba_one_py, _proba_many_py
    _reachable_splits = _reachable_splits_py
    _sweep_runs, _may_win, _stream_head = _sweep_runs_py, _may_win_py, _stream_head_py
    _sweep_counterfactuals = _sweep_counterfactuals_py


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels on a one-split forest.

    The arrays have the dtypes, layout and read-only flag every ``FlatForest`` has, so the
    specialisation compiled here is the one real calls use.
    """
    stump = FlatForest(
        children_left=np.array([1, -1, -1]),
        children_right=np.array([2, -1, -1]),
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
    stump.warm_up()
    log.debug("forest kernels ready (numba=%s)", _HAVE_NUMBA)
