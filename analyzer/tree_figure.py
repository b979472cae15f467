"""Fig. 6 of the paper (Cui et al.): one tree of the distilled forest, with an instance's
decision path outlined.

The drawing is scikit-learn's (``sklearn.tree.plot_tree``); this module finds which of
its boxes lie on the path, the way ``DecisionTreeClassifier.apply`` walks the tree, and
outlines them, then writes the PNG through :mod:`analyzer.plotting` (at :data:`DPI`,
written to a temporary name and renamed into place). The path also reads as its merged
rule under the tree, in the units the caller gives for each feature.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np

from analyzer.plotting import DPI, check_png, pyplot, save_atomic
from analyzer.rules import intervals_text, merge_path, tree_path

if TYPE_CHECKING:
    from matplotlib.text import Annotation
    from sklearn.tree import DecisionTreeClassifier

PATH_COLOR: Final[str] = "#d62728"
"""Edge colour of the nodes and arrows on the highlighted decision path (Fig. 6)."""


def _decision_path(tree: DecisionTreeClassifier, x: np.ndarray) -> list[int]:
    """Root-to-leaf node ids for one sample, walked on the fitted arrays the way sklearn's
    ``apply`` does: the sample is compared as float32 (sklearn's input dtype) against the
    float64 threshold, and a NaN goes where the split sends missing values."""
    t = tree.tree_
    xs = np.asarray(x, dtype=np.float32).reshape(-1)
    if xs.shape[0] != t.n_features:
        raise ValueError(f"the tree has {t.n_features} features, got a sample of {xs.shape[0]}")
    missing_left = getattr(t, "missing_go_to_left", None)
    node = 0
    path = [0]
    while t.children_left[node] != -1:
        value = xs[t.feature[node]]
        if np.isnan(value):
            go_left = bool(missing_left[node]) if missing_left is not None else True
        else:
            go_left = bool(value <= t.threshold[node])
        node = int(t.children_left[node] if go_left else t.children_right[node])
        path.append(node)
    return path


def highlighted_nodes(
    tree: DecisionTreeClassifier, x: np.ndarray, max_depth: int | None
) -> list[int]:
    """The node ids of ``x``'s decision path that ``plot_tree(max_depth=max_depth)`` draws
    with their own box: root (depth 0) to depth ``max_depth`` (the whole path if None).
    Deeper path nodes are hidden behind a grey "(...)" box in the figure."""
    if max_depth is not None and max_depth < 0:
        raise ValueError(f"max_depth must be >= 0 or None, got {max_depth}")
    path = _decision_path(tree, x)
    return path if max_depth is None else path[: max_depth + 1]


def _preorder_boxes(tree: DecisionTreeClassifier, max_depth: int | None) -> list[int]:
    """Node ids in the order ``plot_tree`` creates their boxes.

    sklearn builds its layout tree recursively (left child, then right) and annotates it
    in pre-order; a node's children are included when it is a split and its depth is
    ``<= max_depth``. So nodes down to depth ``max_depth + 1`` get a box: those at depth
    ``<= max_depth`` a labelled one, those at ``max_depth + 1`` the grey "(...)" stand-in for
    the hidden subtree. Nothing deeper is drawn.
    """
    t = tree.tree_
    order: list[int] = []
    stack = [(0, 0)]
    while stack:
        node, depth = stack.pop()
        order.append(node)
        if t.children_left[node] != -1 and (max_depth is None or depth <= max_depth):
            stack.append((int(t.children_right[node]), depth + 1))
            stack.append((int(t.children_left[node]), depth + 1))
    return order


def _node_boxes(
    anns: Sequence[Annotation], tree: DecisionTreeClassifier, max_depth: int | None
) -> dict[int, Annotation]:
    """Map node ids to plot_tree's annotations. Its list also holds the "True"/"False"
    labels on the root's two arrows, which have no box; dropping those leaves one boxed
    annotation per node in pre-order. A count mismatch means sklearn changed how it draws,
    and is an error rather than a silently wrong highlight."""
    boxes = [a for a in anns if a.get_bbox_patch() is not None]
    order = _preorder_boxes(tree, max_depth)
    if len(boxes) != len(order):
        raise RuntimeError(
            f"plot_tree drew {len(boxes)} node boxes, expected {len(order)}: "
            "its drawing order changed, cannot map nodes to boxes"
        )
    return dict(zip(order, boxes, strict=True))


def _tree_instance(
    tree: DecisionTreeClassifier, names: list[str], instance: Mapping[str, float]
) -> np.ndarray:
    """``instance``'s values of the tree's features, in its training order."""
    n_features = int(tree.tree_.n_features)
    if len(names) != n_features:
        raise ValueError(f"{len(names)} feature names for a tree of {n_features} features")
    missing = [f for f in names if f not in instance]
    if missing:
        raise ValueError(f"instance lacks {missing}; the tree's features are {names}")
    return np.array([float(instance[f]) for f in names], dtype=np.float64)


def _leaf_class(tree: DecisionTreeClassifier, leaf: int, classes: list[str]) -> str:
    """The class name of ``leaf``'s majority."""
    label = int(np.argmax(tree.tree_.value[leaf][0]))
    if label >= len(classes):
        raise ValueError(f"{len(classes)} class names for a tree of {tree.tree_.n_classes[0]}")
    return classes[label]


def _outline_path(boxes: Mapping[int, Annotation], on_path: set[int], shown: set[int]) -> None:
    """Outline the path's boxes and arrows in :data:`PATH_COLOR`; dashed where the path
    runs on below the drawn depth (a node not in ``shown``)."""
    for node, ann in boxes.items():
        if node not in on_path:
            continue
        box = ann.get_bbox_patch()
        assert box is not None  # _node_boxes keeps the boxed annotations only
        box.set_edgecolor(PATH_COLOR)
        box.set_linewidth(3.0)
        if node not in shown:
            box.set_linestyle("--")
        if ann.arrow_patch is not None:
            ann.arrow_patch.set_color(PATH_COLOR)
            ann.arrow_patch.set_linewidth(2.5)


def _format_instance(names: Sequence[str], x: np.ndarray) -> str:
    """``d = 11.56, ego_vx = 20.00, ...`` for the title."""
    return ", ".join(f"{n} = {v:.2f}" for n, v in zip(names, x, strict=True))


def fig6_tree(
    tree: DecisionTreeClassifier,
    feature_names: Sequence[str],
    class_names: Sequence[str],
    instance: Mapping[str, float],
    path: Path,
    max_depth: int | None = 4,
    tree_index: int = 0,
    title: str | None = None,
    units: Mapping[str, str] | None = None,
    normalised: Collection[str] = (),
) -> Path:
    """Fig. 6: one tree of the distilled forest (e.g. ``rf.estimators_[0]``) as readable
    rules, with ``instance``'s decision path outlined in :data:`PATH_COLOR` (thick box edges
    and arrows), the way the paper follows the example state d = 11.56, ego_vx = 20.00,
    front_vx = 21.17 to its action.

    ``feature_names`` are the tree's features in training order (the forest uses a subset
    of the state); ``instance`` gives a value for each of them by name (other keys are
    ignored). Trees are drawn down to ``max_depth``; when the path goes deeper, the grey
    "(...)" box it passes through is outlined dashed, and the title still names the action
    of the leaf the full path reaches. ``class_names`` follow the tree's class order (for a
    forest's tree, ``rf.classes_``), as in ``plot_tree``. ``tree_index`` only labels the
    title, which ``title`` replaces (the VIPER tree: "Fig. 6b: the VIPER tree, which
    decides alone"). Under it, the path reads as its merged rule, in ``units`` (the
    features' own; ``normalised`` names those in a normalised scale).
    """
    from sklearn.tree import plot_tree  # slow to import: only where a figure is drawn

    path = check_png(path)
    names = [str(f) for f in feature_names]
    x = _tree_instance(tree, names, instance)
    full_path = _decision_path(tree, x)
    shown = set(highlighted_nodes(tree, x, max_depth))
    classes = list(class_names)
    verdict = _leaf_class(tree, full_path[-1], classes)
    plt = pyplot()
    drawn_depth = tree.get_depth() if max_depth is None else min(max_depth + 1, tree.get_depth())
    width = float(np.clip(2.2 * 2 ** min(drawn_depth, 5), 12.0, 24.0))
    height = float(np.clip(1.6 * (drawn_depth + 1), 6.0, 12.0))
    fig, ax = plt.subplots(figsize=(width, height), dpi=DPI)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.08, top=0.92)  # the notes below
    try:
        anns = plot_tree(
            tree,
            max_depth=max_depth,
            feature_names=names,
            class_names=classes,
            filled=True,
            rounded=True,
            impurity=False,
            proportion=True,
            precision=2,
            ax=ax,
        )
        _outline_path(_node_boxes(anns, tree, max_depth), set(full_path), shown)
        note = "red outline: the instance's decision path"
        if len(shown) < len(full_path):
            note += f"; dashed: it continues below the drawn depth to a {verdict} leaf"
        fig.text(0.01, 0.01, note, color=PATH_COLOR, fontsize=12, ha="left", va="bottom")
        rule = intervals_text(verdict, merge_path(tree_path(tree, names, x), units, normalised))
        fig.text(0.01, 0.04, f"rule: {rule}", fontsize=12, ha="left", va="bottom")
        depth_note = "" if max_depth is None else f" (drawn to depth {max_depth})"
        head = title if title is not None else f"Fig. 6: tree {tree_index}"
        ax.set_title(
            f"{head}, path of {_format_instance(names, x)} -> {verdict}{depth_note}",
            fontsize=15,
        )
    except BaseException:
        plt.close(fig)
        raise
    return save_atomic(fig, path)
