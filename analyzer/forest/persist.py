"""A forest's files. Nothing here unpickles: a ``FlatForest`` is a plain ``.npz``
(``allow_pickle=False``), and the scikit-learn estimators go through ``skops.io`` behind
an allow-list of types.
"""

from __future__ import annotations

import logging
import math
import os
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, TypeVar

import numpy as np

from analyzer.forest.arrays import FLOAT_KEYS, INDEX_KEYS, NAME_KEYS, check_kind
from infra.files import atomic_write

if TYPE_CHECKING:
    from sklearn.ensemble import RandomForestClassifier
    from sklearn.tree import DecisionTreeClassifier

log = logging.getLogger(__name__)

T = TypeVar("T")

NPZ_FORMAT = 1
"""Version of the ``save_npz`` layout; bumped when the keys change."""

SKOPS_ALLOWED_TYPES: frozenset[str] = frozenset({"sklearn.tree._tree.Tree"})
"""The only type a fitted RandomForestClassifier needs beyond skops' defaults.

Found by saving fitted forests (int and str labels, class weights, a RandomState seed,
oob scores): ``skops.io.get_untrusted_types`` lists just the Cython ``Tree``.
"""


class Flattened(Protocol):
    """What :func:`save_npz` reads of a ``FlatForest`` (which imports this module), besides
    its arrays and names (read by key)."""

    @property
    def classes(self) -> tuple[int, ...]: ...
    @property
    def n_trees(self) -> int: ...
    @property
    def n_nodes(self) -> int: ...


def save_npz(ff: Flattened, path: str | os.PathLike[str]) -> Path:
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


def check_npz_sizes(path: Path) -> None:
    """Raise ValueError unless each array of the ``.npz`` at ``path`` holds the bytes its
    header declares. numpy allocates an array from its header's shape before reading it,
    so a member of a few bytes declaring a huge shape would allocate that much."""
    with zipfile.ZipFile(path) as z:
        for info in z.infolist():
            with z.open(info) as f:
                version = np.lib.format.read_magic(f)
                read = {
                    (1, 0): np.lib.format.read_array_header_1_0,
                    (2, 0): np.lib.format.read_array_header_2_0,
                }.get(version)
                if read is None:
                    raise ValueError(f"{info.filename} is in .npy format {version}")
                shape, _, dtype = read(f)
                header = f.tell()
            if dtype.hasobject:
                raise ValueError(f"{info.filename} holds Python objects")
            need = math.prod(shape) * dtype.itemsize
            if header + need > info.file_size:
                raise ValueError(
                    f"{info.filename} declares {need:,} bytes of data but holds "
                    f"{info.file_size - header:,}"
                )


def load_npz(path: str | os.PathLike[str], cls: Callable[..., T]) -> T:
    """Read what ``save_npz`` wrote and build ``cls`` (``FlatForest``) from it.

    A damaged or foreign file raises ValueError, including one whose arrays ``cls``
    refuses: its validation runs inside the same guard.
    """
    path = Path(path)
    try:
        check_npz_sizes(path)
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


def save_skops(rf: object, path: str | os.PathLike[str]) -> Path:
    """Write a fitted RandomForestClassifier with ``skops.io`` (no pickle), atomically."""
    import skops.io as sio  # skops and sklearn are slow to import: only to save or load
    from sklearn.ensemble import RandomForestClassifier

    if not isinstance(rf, RandomForestClassifier):
        raise TypeError(f"expected a RandomForestClassifier, got {type(rf).__name__}")
    out = atomic_write(Path(path), lambda fh: sio.dump(rf, fh))
    log.info("saved %s with %d trees to %s", type(rf).__name__, len(rf.estimators_), out)
    return out


def save_tree_skops(tree: object, path: str | os.PathLike[str]) -> Path:
    """Write one fitted DecisionTreeClassifier (the VIPER tree) with ``skops.io``."""
    import skops.io as sio  # skops and sklearn are slow to import: only to save or load
    from sklearn.tree import DecisionTreeClassifier

    if not isinstance(tree, DecisionTreeClassifier):
        raise TypeError(f"expected a DecisionTreeClassifier, got {type(tree).__name__}")
    return atomic_write(Path(path), lambda fh: sio.dump(tree, fh))


def load_tree_skops(path: str | os.PathLike[str]) -> DecisionTreeClassifier:
    """Load a DecisionTreeClassifier saved by :func:`save_tree_skops`, trusting only the
    allow-list (as :func:`load_skops`)."""
    import skops.io as sio  # skops and sklearn are slow to import: only to save or load
    from sklearn.tree import DecisionTreeClassifier

    path = Path(path)
    try:
        untrusted = sio.get_untrusted_types(file=path)
    except (zipfile.BadZipFile, KeyError, ValueError) as e:
        raise ValueError(f"{path} is not a readable skops file: {e}") from e
    unexpected = sorted(set(untrusted) - SKOPS_ALLOWED_TYPES)
    if unexpected:
        raise ValueError(f"{path} contains types outside the allow-list: {unexpected}")
    obj = sio.load(path, trusted=list(untrusted))
    if not isinstance(obj, DecisionTreeClassifier):
        raise ValueError(f"{path} holds a {type(obj).__name__}, not a DecisionTreeClassifier")
    check_tree(obj, path)
    return obj


def check_tree(tree: object, path: str | os.PathLike[str]) -> None:
    """Raise ValueError unless a loaded tree's arrays describe a tree that ``predict`` can
    walk: a node is a leaf (both children -1) or splits on a feature the estimator has,
    into children numbered after it (as scikit-learn numbers them, so no walk can loop)
    and inside the tree, with a value row for each node. scikit-learn trusts these arrays
    and reads out of bounds (or crashes) on a file whose children point elsewhere."""
    t = getattr(tree, "tree_", None)
    n_features = getattr(tree, "n_features_in_", None)
    if t is None or type(n_features) is not int:
        raise ValueError(f"{path} holds a tree that was never fitted")
    n = int(t.node_count)
    left, right, feature = (np.asarray(a) for a in (t.children_left, t.children_right, t.feature))
    if not (left.shape == right.shape == feature.shape == (n,)) or n < 1:
        raise ValueError(f"{path} holds a tree whose node arrays do not match its {n} nodes")
    if t.value.shape[0] != n or t.n_features != n_features:
        raise ValueError(f"{path} holds a tree whose values or features do not match its nodes")
    leaf = (left == -1) & (right == -1)
    index = np.arange(n)
    inside = (left > index) & (left < n) & (right > index) & (right < n)
    if not np.all(leaf | inside):
        bad = int(np.flatnonzero(~(leaf | inside))[0])
        raise ValueError(f"{path} holds a tree whose node {bad} points outside the tree")
    if not np.all(leaf | ((feature >= 0) & (feature < n_features))):
        raise ValueError(f"{path} holds a tree that splits on a feature it does not have")


def load_skops(path: str | os.PathLike[str]) -> RandomForestClassifier:
    """Load a RandomForestClassifier saved by ``save_skops``, trusting only what it needs.

    Any type outside skops' defaults and ``SKOPS_ALLOWED_TYPES`` is refused before a
    single object is built; so is a file that turns out not to hold a forest of
    DecisionTreeClassifiers.
    """
    import skops.io as sio  # skops and sklearn are slow to import: only to save or load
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
    for tree in obj.estimators_:
        check_tree(tree, path)
    log.info("loaded %s with %d trees from %s", type(obj).__name__, len(obj.estimators_), path)
    return obj
