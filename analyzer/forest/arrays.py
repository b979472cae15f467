"""The forest's arrays as data: their names, their kinds, and how they are frozen.

:mod:`analyzer.forest.flat` validates and walks them, :mod:`analyzer.forest.persist`
writes and reads them, :mod:`analyzer.forest.counterfactuals` indexes their thresholds
and :mod:`analyzer.forest.kernels` tests for leaves: each imports this module, so none
needs another's privates.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

LEAF = -1
"""Child index of a leaf (scikit-learn's ``TREE_LEAF``)."""

INDEX_KEYS = ("children_left", "children_right", "feature", "missing_go_to_left", "roots")
"""Integer arrays of a ``FlatForest`` (``missing_go_to_left`` as uint8, the rest int64)."""
FLOAT_KEYS = ("threshold", "value")
"""float64 arrays of a ``FlatForest``."""
NAME_KEYS = ("feature_names", "class_names")
"""Tuples of names of a ``FlatForest`` (unicode arrays in its ``.npz``)."""


def frozen(a: npt.ArrayLike, dtype: type) -> np.ndarray:
    """A C-contiguous read-only copy: the forest cannot change under a running kernel."""
    out: np.ndarray = np.array(a, dtype=dtype, order="C", copy=True)
    out.flags.writeable = False
    return out


def check_kind(name: str, a: object, kinds: str) -> None:
    """Refuse arrays of the wrong kind before a cast hides it (floats as indices, ...)."""
    if not isinstance(a, np.ndarray) or a.dtype.kind not in kinds:
        got = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
        raise ValueError(f"{name} must be a numpy array of kind {kinds!r}, got {got}")
