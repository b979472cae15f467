"""A forest's files. Nothing here unpickles: a ``FlatForest`` is a plain ``.npz``
(``allow_pickle=False``), and the scikit-learn estimators go through ``skops.io`` behind
an allow-list of types.
"""

from __future__ import annotations

import logging
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from analyzer.forest.arrays import FLOAT_KEYS, INDEX_KEYS, NAME_KEYS, check_kind
from infra.files import atomic_write

log = logging.getLogger(__name__)

T = TypeVar("T")

NPZ_FORMAT = 1
"""Version of the ``save_npz`` layout; bumped when the keys change."""

SKOPS_ALLOWED_TYPES: frozenset[str] = frozenset({"sklearn.tree._tree.Tree"})
"""The only type a fitted RandomForestClassifier needs beyond skops' defaults.

Found by saving fitted forests (int and str labels, class weights, a RandomState seed,
oob scores): ``skops.io.get_untrusted_types`` lists just the Cython ``Tree``.
"""


def save_npz(ff: Any, path: str | os.PathLike[str]) -> Path:
    """Write a ``FlatForest``'s arrays and names to ``path`` (no pickles: names are
    unicode arrays)."""
    arrays = {
        "format": np.asarray(NPZ_FORMAT, dtype=np.int64),
        **{k: getattr(ff, k) for k in (*INDEX_KEYS, *FLOAT_KEYS)},
        **{k: np.asarray(getattr(ff, k), dtype=np.str_) for k in NAME_KEYS},
        "classes": np.asarray(ff.classes, dtype=np.int64),
    }
    out = atomic_write(Path(path), lambda fh: np.savez(fh, **arrays))
    log.info("saved a forest of %d trees (%d nodes) to %s", ff.n_trees, ff.n_nodes, out)
    return out


def load_npz(path: str | os.PathLike[str], cls: Callable[..., T]) -> T:
    """Read what ``save_npz`` wrote and build ``cls`` (``FlatForest``) from it.

    A damaged or foreign file raises ValueError, including one whose arrays ``cls``
    refuses: its validation runs inside the same guard.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = {"format", *INDEX_KEYS, *FLOAT_KEYS, *NAME_KEYS, "classes"} - set(z.files)
            if missing:
                raise ValueError(f"missing arrays {sorted(missing)}")
            if z["format"].shape != () or int(z["format"]) != NPZ_FORMAT:
                raise ValueError(f"format {z['format']!r}, expected {NPZ_FORMAT}")
            data = {k: z[k] for k in (*INDEX_KEYS, *FLOAT_KEYS)}
            names = {}
            for k in NAME_KEYS:
                a = z[k]
                if a.dtype.kind != "U" or a.ndim != 1:
                    raise ValueError(f"{k} must be a 1-D unicode array, got {a.dtype} {a.shape}")
                names[k] = tuple(a.tolist())
            classes = z["classes"]
            check_kind("classes", classes, "iu")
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


# -- the estimator itself, through skops --------------------------------------------------


def save_skops(rf: Any, path: str | os.PathLike[str]) -> Path:
    """Write a fitted RandomForestClassifier with ``skops.io`` (no pickle), atomically."""
    import skops.io as sio
    from sklearn.ensemble import RandomForestClassifier

    if not isinstance(rf, RandomForestClassifier):
        raise TypeError(f"expected a RandomForestClassifier, got {type(rf).__name__}")
    out = atomic_write(Path(path), lambda fh: sio.dump(rf, fh))
    log.info("saved %s with %d trees to %s", type(rf).__name__, len(rf.estimators_), out)
    return out


def save_tree_skops(tree: Any, path: str | os.PathLike[str]) -> Path:
    """Write one fitted DecisionTreeClassifier (the VIPER tree) with ``skops.io``."""
    import skops.io as sio
    from sklearn.tree import DecisionTreeClassifier

    if not isinstance(tree, DecisionTreeClassifier):
        raise TypeError(f"expected a DecisionTreeClassifier, got {type(tree).__name__}")
    return atomic_write(Path(path), lambda fh: sio.dump(tree, fh))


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
