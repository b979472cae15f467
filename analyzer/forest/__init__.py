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

The modules import one way (tested: no circle): ``arrays`` (names, kinds, ``LEAF``) and
``kernels`` at the bottom, then ``persist``, then ``flat`` (the forest), then
``counterfactuals``, functions over a forest: ``counterfactual(ff, x, target)`` and
``counterfactuals(ff, x)``. Import those from their module; re-exported here, the second
would hide the module of the same name.
"""

from analyzer.forest.arrays import LEAF
from analyzer.forest.counterfactuals import Counterfactual, warm_up
from analyzer.forest.flat import FlatForest, RuleStep, rule_text
from analyzer.forest.persist import (
    NPZ_FORMAT,
    SKOPS_ALLOWED_TYPES,
    load_skops,
    load_tree_skops,
    save_skops,
    save_tree_skops,
)

__all__ = [
    "LEAF",
    "NPZ_FORMAT",
    "SKOPS_ALLOWED_TYPES",
    "Counterfactual",
    "FlatForest",
    "RuleStep",
    "load_skops",
    "load_tree_skops",
    "rule_text",
    "save_skops",
    "save_tree_skops",
    "warm_up",
]
