"""A fitted forest as flat arrays: validation, traversal, rules (Fig. 6).

The arrays are those of ``sklearn.tree._tree.Tree``, concatenated over the trees (their
names and kinds in :mod:`analyzer.forest.arrays`); the kernels that walk them are in
:mod:`analyzer.forest.kernels`, the files in :mod:`analyzer.forest.persist`. The
counterfactual search (:mod:`analyzer.forest.counterfactuals`) is functions over a
``FlatForest``: it uses this module, and this module does not know it.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from analyzer.forest import persist
from analyzer.forest.arrays import FLOAT_KEYS, INDEX_KEYS, LEAF, check_kind, frozen
from analyzer.forest.kernels import _proba_many, _proba_one, goes_left

if TYPE_CHECKING:
    from sklearn.ensemble import RandomForestClassifier

_ROW_SUM_TOL = 1e-9
"""Rows of ``tree_.value`` whose sum is within this of 1 are taken as they are."""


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


def rule_text(action: str, steps: Sequence[RuleStep]) -> str:
    """A path read test by test: "Slower because d = 3.00 <= 5.00 and ego_vx = ...".

    The raw reading; :func:`analyzer.rules.intervals_text` reads the same path with each
    feature's tests merged into one interval, as the API's ``text`` and Fig. 6 do."""
    if not steps:
        return f"{action} (the tree is a single leaf)"
    parts = [f"{s.feature} = {s.value:.2f} {s.op} {s.threshold:.2f}" for s in steps]
    joined = parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]
    return f"{action} because {joined}"


@dataclass(frozen=True, eq=False)
class FlatForest:
    """All trees of a fitted forest, concatenated: node ``i`` of tree ``k`` is ``roots[k] + i``.

    Children are global node indices (-1 for leaves); leaves have ``feature == -2`` as in
    scikit-learn. ``value[i]`` is node ``i``'s class distribution (sums to 1). Class
    *indices* (what ``predict`` returns, what a counterfactual targets) index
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
        for key in INDEX_KEYS:
            check_kind(key, getattr(self, key), "iub")
        for key in FLOAT_KEYS:
            check_kind(key, getattr(self, key), "f")
        for key in INDEX_KEYS:
            dtype = np.uint8 if key == "missing_go_to_left" else np.int64
            object.__setattr__(self, key, frozen(getattr(self, key), dtype))
        for key in FLOAT_KEYS:
            object.__setattr__(self, key, frozen(getattr(self, key), np.float64))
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
        cls,
        rf: RandomForestClassifier,
        feature_names: Sequence[str],
        class_names: Sequence[str],
    ) -> FlatForest:
        """Flatten a fitted single-output forest classifier (RandomForestClassifier, or
        one shaped like it: :class:`analyzer.viper.OneTree`)."""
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

    def tree_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The arrays a walk needs, in the kernels' argument order (left, right, feature,
        threshold, missing_go_to_left)."""
        return (
            self.children_left,
            self.children_right,
            self.feature,
            self.threshold,
            self.missing_go_to_left,
        )

    def proba_arrays(
        self,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The kernels' arguments for probabilities: the tree arrays, value and roots."""
        return (*self.tree_arrays(), self.value, self.roots)

    def _as_float32(self, X: npt.ArrayLike) -> np.ndarray:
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

    def proba(self, X: npt.ArrayLike) -> np.ndarray:
        """Class probabilities ``(n, n_classes)``, equal to ``rf.predict_proba(X)``.

        A single row ``(n_features,)`` gives one row ``(1, n_classes)``.
        """
        x = self._as_float32(X)
        if x.shape[0] == 1:
            return _proba_one(*self.proba_arrays(), x[0])[None, :]
        return _proba_many(*self.proba_arrays(), x)

    def predict(self, X: npt.ArrayLike) -> np.ndarray:
        """Class indices ``(n,)``: the first maximum of ``proba``, as scikit-learn's argmax.

        ``np.asarray(self.classes)[predict(X)]`` equals ``rf.predict(X)``.
        """
        classes: np.ndarray = np.argmax(self.proba(X), axis=1)
        return classes

    # -- rules -----------------------------------------------------------------------------

    def _check_tree(self, tree: int) -> None:
        if not 0 <= tree < self.n_trees:
            raise ValueError(f"tree must be in [0, {self.n_trees}), got {tree}")

    def _walk(self, x: npt.ArrayLike, tree: int) -> tuple[np.ndarray, list[int]]:
        """The float32 row and the global node ids from the tree's root to its leaf."""
        self._check_tree(tree)
        x32 = self._as_float32(x)
        if x32.shape[0] != 1:
            raise ValueError(f"expected one row, got {x32.shape[0]}")
        row = x32[0]
        node = int(self.roots[tree])
        nodes = [node]
        while self.children_left[node] != LEAF:
            v = float(row[self.feature[node]])
            left = goes_left(v, float(self.threshold[node]), int(self.missing_go_to_left[node]))
            node = int(self.children_left[node] if left else self.children_right[node])
            nodes.append(node)
        return row, nodes

    def node_path(self, x: npt.ArrayLike, tree: int = 0) -> list[int]:
        """Node ids within ``tree``, root to leaf, as ``decision_path(x).indices`` gives them."""
        _, nodes = self._walk(x, tree)
        root = int(self.roots[tree])
        return [n - root for n in nodes]

    def leaf_class(self, x: npt.ArrayLike, tree: int = 0) -> int:
        """The class index that ``tree`` alone votes for (its leaf's first maximum)."""
        _, nodes = self._walk(x, tree)
        return int(np.argmax(self.value[nodes[-1]]))

    def path(self, x: npt.ArrayLike, tree: int = 0) -> list[RuleStep]:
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

    # -- files ------------------------------------------------------------------------------

    def save_npz(self, path: str | os.PathLike[str]) -> Path:
        """Write the arrays and names to ``path`` (:func:`analyzer.forest.persist.save_npz`)."""
        return persist.save_npz(self, path)

    @classmethod
    def load_npz(cls, path: str | os.PathLike[str]) -> FlatForest:
        """Read what ``save_npz`` wrote; a damaged or foreign file raises ValueError."""
        return persist.load_npz(path, cls)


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
