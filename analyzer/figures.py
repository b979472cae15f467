"""The paper's figures (Cui et al.): Fig. 3 copied, Fig. 4-5 drawn from SHAP values.

Fig. 4 a-f: per action, the importance bars (mean |SHAP|) over the beeswarm of every
state's SHAP values, and beside it the groups' importance (which vehicle mattered); Fig. 5:
SHAP dependence plots for Q(Faster) (or the action an analysis explains), each coloured by
the feature it interacts with most; Fig. 7 (faithfulness curves) and Fig. 8 (global
outcome Shapley values) are this project's. Fig. 6, a tree of the distilled forest with an
instance's decision path, is drawn by :mod:`analyzer.tree_figure`.

The drawing is shap's (``shap.plots.bar``, ``beeswarm``, ``scatter``); this module only
lays the panels out, picks what to show and writes the files through
:mod:`analyzer.plotting`. Every figure is a PNG at :data:`DPI`,
written to a temporary name in the target folder and renamed into place, so a reader never
sees half a file and a crash leaves no file under the final name. matplotlib's headless Agg
backend is selected inside each function, never at import time, so importing this module
changes nobody's backend.
"""

from __future__ import annotations

import shutil
import string
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np

from analyzer.plotting import (
    DPI,
    as_matrix,
    check_names,
    check_png,
    panel_title,
    pyplot,
    save_atomic,
    seeded_global_rng,
)
from infra.files import atomic_path

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colorbar import Colorbar
    from shap import Explanation

_LETTERS: Final[str] = string.ascii_lowercase

MAX_DISPLAY: Final[int] = 14
"""Fig. 4 shows every feature up to this many (exact SHAP's limit)."""

TOP_K: Final[int] = 10
"""Beyond :data:`MAX_DISPLAY`, Fig. 4 shows the top k and sums the rest into one bar."""

FIG5_PANELS: Final[int] = 6
"""Fig. 5 shows the dependence of at most this many selected features (the strongest)."""


# ----------------------------------------------------------------------------------------
# Fig. 3


def fig3_training(src_png: Path | None, path: Path) -> Path | None:
    """Fig. 3 is drawn by ``shapdrive train`` next to the model (``<model>.png``); copy it
    into the figure set so all figures sit together. ``None`` when there is none to copy
    (a model trained elsewhere has no training curve)."""
    if src_png is None:
        return None
    src = Path(src_png)
    if not src.is_file():
        return None
    path = Path(path)
    with atomic_path(path) as tmp:
        shutil.copyfile(src, tmp)
    return path


# ----------------------------------------------------------------------------------------
# Fig. 4


def _mean_base_value(base_values: Mapping[str, np.ndarray] | None, action: str) -> float | None:
    """The mean expected Q-value of one action, shown in the beeswarm's axis label: SHAP
    values are offsets from it."""
    if base_values is None or action not in base_values:
        return None
    return float(np.mean(np.asarray(base_values[action], dtype=np.float64)))


def fig4_importance(
    phi: Mapping[str, np.ndarray],
    X: np.ndarray,
    feature_names: Sequence[str],
    path: Path,
    base_values: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Fig. 4 a-f: for each action (one column, in mapping order), the global importance of
    each feature for Q(action) as mean |SHAP| bars (top row) and every state's SHAP value
    coloured by the feature's value (bottom row).

    Up to :data:`MAX_DISPLAY` features every feature is shown, so a dummy feature that is
    0 everywhere (``ego_vy`` on one lane) appears with a 0 bar and a single column of dots
    at 0 rather than being folded into "Sum of other features"; beyond, the top
    :data:`TOP_K` are shown and the rest summed into one bar. Panels are lettered row by
    row: a-c are the bars, d-f the beeswarms (for three actions).
    """
    import shap  # slow to import: only where a figure is drawn

    path = check_png(path)
    actions = list(phi)
    if not actions:
        raise ValueError("phi is empty: no action to plot")
    x = as_matrix(X, "X")
    names = check_names(feature_names, x.shape[1])
    if 2 * len(actions) > len(_LETTERS):
        raise ValueError(f"too many actions for panel letters: {len(actions)}")
    values = {a: as_matrix(phi[a], f"phi[{a!r}]", x.shape) for a in actions}

    plt = pyplot()
    k = len(actions)
    shown = len(names) if len(names) <= MAX_DISPLAY else TOP_K + 1
    width = 6.0 if k <= 3 else 5.6
    height = max(9.0, 2.0 * (1.6 + 0.36 * shown))
    fig, axes = plt.subplots(
        2, k, figsize=(width * k, height), dpi=DPI, squeeze=False, layout="constrained"
    )
    try:
        with seeded_global_rng():
            for col, action in enumerate(actions):
                base = _mean_base_value(base_values, action)
                exp = shap.Explanation(
                    values=values[action],
                    base_values=None if base is None else np.full(x.shape[0], base),
                    data=x,
                    feature_names=names,
                )
                top, bottom = axes[0, col], axes[1, col]
                shap.plots.bar(exp, max_display=shown, ax=top, show=False)
                top.set_xlabel(f"mean |SHAP value| of Q({action})", fontsize=12)
                panel_title(top, _LETTERS[col], f"Q({action}): mean |SHAP|")

                shap.plots.beeswarm(
                    exp, max_display=shown, ax=bottom, show=False, plot_size=None, s=10
                )
                label = f"SHAP value of Q({action})"
                if base is not None:
                    label += f"\n(offset from E[Q({action})] = {base:.3g})"
                bottom.set_xlabel(label, fontsize=12)
                panel_title(bottom, _LETTERS[k + col], f"Q({action}): SHAP per state")
        fig.suptitle(
            f"Fig. 4: SHAP feature importance per action ({x.shape[0]} states)", fontsize=15
        )
    except BaseException:
        plt.close(fig)
        raise
    return save_atomic(fig, path)


def fig4_groups(group_phi: Mapping[str, np.ndarray], groups: Sequence[str], path: Path) -> Path:
    """Which vehicle mattered: for each action (one panel), the mean |exact group SHAP|
    of each group of features (a Kinematics row: the ego, the 1st nearest vehicle, ...),
    as bars, with the spread over states (the 10th to 90th percentile of the signed
    value) as a line through each bar."""
    path = check_png(path)
    actions = list(group_phi)
    if not actions:
        raise ValueError("group_phi is empty: no action to plot")
    names = [str(g) for g in groups]
    plt = pyplot()
    k = len(actions)
    fig, axes = plt.subplots(
        1,
        k,
        figsize=(3.6 * k, 1.2 + 0.5 * len(names)),
        dpi=DPI,
        squeeze=False,
        layout="constrained",
        sharey=True,
    )
    try:
        y = np.arange(len(names))
        for col, action in enumerate(actions):
            v = as_matrix(group_phi[action], f"group_phi[{action!r}]")
            if v.shape[1] != len(names):
                raise ValueError(f"{v.shape[1]} group columns for {len(names)} groups")
            ax = axes[0, col]
            ax.barh(y, np.abs(v).mean(axis=0), color="#1E88E5", alpha=0.8)
            lo, hi = np.percentile(v, [10, 90], axis=0) if len(v) else (np.zeros(len(names)),) * 2
            ax.hlines(y, lo, hi, color="0.2", lw=1.5)
            ax.axvline(0, color="0.5", lw=0.8)
            ax.set_yticks(y, names)
            ax.invert_yaxis()
            ax.set_xlabel(f"group SHAP of Q({action})")
            panel_title(ax, _LETTERS[col], f"Q({action})")
        fig.suptitle(
            "Which vehicle mattered: mean |exact group SHAP| (bars) and the 10-90% range",
            fontsize=12,
        )
    except BaseException:
        plt.close(fig)
        raise
    return save_atomic(fig, path)


# ----------------------------------------------------------------------------------------
# Fig. 5


def strongest_interaction(interactions: np.ndarray, i: int) -> int | None:
    """The feature j != i with the largest mean |interaction(i, j)|: the one whose value
    best explains the vertical spread in feature i's dependence plot, so it colours the
    points. ``None`` when feature i interacts with nothing (all off-diagonal means are 0);
    ties go to the lowest index."""
    inter = np.asarray(interactions, dtype=np.float64)
    if inter.ndim != 3 or inter.shape[1] != inter.shape[2]:
        raise ValueError(f"interactions must have shape (n, M, M), got {inter.shape}")
    m = inter.shape[1]
    if not 0 <= i < m:
        raise IndexError(f"feature index {i} out of range for {m} features")
    strength = np.abs(inter[:, i, :]).mean(axis=0)
    strength[i] = -np.inf
    j = int(np.argmax(strength))
    if not strength[j] > 0:
        return None
    return j


def _colorbar_of(ax: Axes) -> Colorbar | None:
    """The colour bar shap attached to a scatter panel, found through its mappable (shap
    does not return it)."""
    for coll in ax.collections:
        cb = getattr(coll, "colorbar", None)
        if cb is not None:
            return cb
    return None


def _checked_interactions(interactions: np.ndarray | None, p: np.ndarray) -> np.ndarray | None:
    """``interactions`` as float64 ``(n, M, M)``, refused unless its rows sum to ``p``
    (to 1e-3 of the largest |phi|, at least 1e-3): the same action and states."""
    if interactions is None:
        return None
    n, m = p.shape
    inter = np.asarray(interactions, dtype=np.float64)
    if inter.shape != (n, m, m):
        raise ValueError(f"interactions has shape {inter.shape}, expected {(n, m, m)}")
    scale = max(1.0, float(np.abs(p).max(initial=0.0)))
    if not np.allclose(inter.sum(axis=2), p, rtol=0.0, atol=1e-3 * scale):
        raise ValueError(
            "interaction rows do not sum to phi: are they for the same action and states?"
        )
    return inter


def _fig5_features(
    p: np.ndarray, names: list[str], features: Sequence[str] | None, action: str
) -> list[str]:
    """Fig. 5's panels: ``features``, else those with mean |SHAP| > 0."""
    if features is None:
        importance = np.abs(p).mean(axis=0)
        chosen = [f for f, v in zip(names, importance, strict=True) if v > 0]
    else:
        unknown = [f for f in features if f not in names]
        if unknown:
            raise ValueError(f"unknown features {unknown}; the features are {names}")
        chosen = list(features)
    if not chosen:
        raise ValueError(f"no feature of Q({action}) has a non-zero SHAP value to plot")
    if len(chosen) > len(_LETTERS):
        raise ValueError(f"too many panels: {len(chosen)}")
    return chosen


def _fig5_panel(
    ax: Axes,
    letter: str,
    p: np.ndarray,
    x: np.ndarray,
    inter: np.ndarray | None,
    names: list[str],
    name: str,
    action: str,
) -> None:
    """One dependence panel: ``name``'s SHAP value against its value, coloured by the
    feature it interacts with most (named on the colour bar)."""
    import shap  # slow to import: only where a figure is drawn

    i = names.index(name)
    j = strongest_interaction(inter, i) if inter is not None else None
    exp_i = shap.Explanation(values=p[:, i], data=x[:, i], feature_names=name)
    color: str | Explanation = "#1E88E5"
    if j is not None:
        color = shap.Explanation(values=p[:, j], data=x[:, j], feature_names=names[j])
    shap.plots.scatter(exp_i, color=color, ax=ax, show=False)
    ax.set_ylabel(f"SHAP value of {name}\nfor Q({action})", fontsize=12)
    if j is None:
        why = "no interaction" if inter is not None else "sampled, no interactions"
        panel_title(ax, letter, f"{name} ({why})")
    else:
        panel_title(ax, letter, f"{name}, coloured by {names[j]}")
        cb = _colorbar_of(ax)
        if cb is not None:
            cb.set_label(f"{names[j]} (strongest interaction)", size=12)


def fig5_dependence(
    phi: np.ndarray,
    X: np.ndarray,
    interactions: np.ndarray | None,
    feature_names: Sequence[str],
    path: Path,
    action: str = "Faster",
    features: Sequence[str] | None = None,
) -> Path:
    """Fig. 5: how Q(action) depends on each feature: the feature's SHAP value against its
    value, one panel per feature, coloured by the feature it interacts with most
    (:func:`strongest_interaction` on the exact interaction values, not shap's heuristic
    guess), named on the colour bar.

    ``features`` defaults to those with mean |SHAP| > 0: a dummy feature's panel would be a
    flat line at 0. ``interactions`` must belong to the same action as ``phi`` (its rows sum
    to ``phi``); a mismatch is refused. Sampled values come without interactions (None):
    the panels are then not coloured.
    """
    path = check_png(path)
    p = as_matrix(phi, "phi")
    n, m = p.shape
    x = as_matrix(X, "X", (n, m))
    names = check_names(feature_names, m)
    inter = _checked_interactions(interactions, p)
    chosen = _fig5_features(p, names, features, action)
    plt = pyplot()
    ncols = min(3, len(chosen))
    nrows = -(-len(chosen) // ncols)
    fig, axes = plt.subplots(
        nrows,
        ncols,
        figsize=(5.6 * ncols, 4.6 * nrows + 0.6),
        dpi=DPI,
        squeeze=False,
        layout="constrained",
    )
    try:
        with seeded_global_rng():
            for k, name in enumerate(chosen):
                _fig5_panel(axes.flat[k], _LETTERS[k], p, x, inter, names, name, action)
            for ax in axes.flat[len(chosen) :]:
                ax.set_axis_off()
        fig.suptitle(f"Fig. 5: SHAP dependence for Q({action})", fontsize=15)
    except BaseException:
        plt.close(fig)
        raise
    return save_atomic(fig, path)


FAITH_STYLES = {
    "shap": ("SHAP order (|phi|)", "#1f77b4", "-"),
    "forest": ("forest importance order", "#2ca02c", "--"),
    "random": ("random order", "#7f7f7f", ":"),
}


def fig7_faithfulness(
    curves: Mapping[str, Mapping[str, Sequence[float]]], path: Path, action_note: str = ""
) -> Path:
    """Fig. 7 (not in the paper): deletion and insertion curves. Left: the mean drop of
    the chosen action's value, D_0 - D_k, as the first k features of an order are removed
    (a faithful order drops fastest); right: the mean gain I_k - I_0 as they are put back
    (a faithful order gains fastest). The area under each is its AOPC."""
    path = check_png(path)
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, kind, title in (
        (axes[0], "deletion", "Deletion: $D_0 - D_k$"),
        (axes[1], "insertion", "Insertion: $I_k - I_0$"),
    ):
        for name, c in curves.items():
            label, color, ls = FAITH_STYLES.get(name, (name, None, "-"))
            y = np.asarray(c[kind], dtype=np.float64)
            ax.plot(np.arange(len(y)), y, ls, color=color, marker="o", ms=3, label=label)
        ax.set_xlabel("k: features removed" if kind == "deletion" else "k: features kept")
        ax.set_ylabel("change in Q of the DQN's action")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[1].legend(loc="lower right", fontsize=8)
    if action_note:
        fig.suptitle(action_note, fontsize=9)
    return save_atomic(fig, path)


# ----------------------------------------------------------------------------------------
# Fig. 8


def fig8_outcome_importance(
    players: Sequence[str],
    games: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: Path,
    note: str = "",
) -> Path:
    """Fig. 8 (not in the paper): global outcome Shapley values, SVERL's performance game.
    Left: each player's share of the mean episode return; right: of the collision rate
    (positive: seeing it made the policy crash more). ``games`` maps ``return`` and
    ``collision`` to ``(values (P,), standard errors (P,))``; the bars are drawn in the
    players' order, with 1 SE as error bars (none where the SE is 0 or not a number)."""
    path = check_png(path)
    names = [str(p) for p in players]
    for kind in ("return", "collision"):
        if kind not in games:
            raise ValueError(f"games needs a {kind!r} game, got {sorted(games)}")
        for arr in games[kind]:
            if np.shape(arr) != (len(names),):
                raise ValueError(f"{kind}: {np.shape(arr)} values for {len(names)} players")
    plt = pyplot()
    fig, axes = plt.subplots(
        1, 2, figsize=(10, 1.6 + 0.45 * len(names)), dpi=DPI, layout="constrained", sharey=True
    )
    try:
        y = np.arange(len(names))
        for ax, letter, kind, label in (
            (axes[0], "a", "return", "mean return (higher: drives better)"),
            (axes[1], "b", "collision", "collision rate (higher: crashes more)"),
        ):
            values, se = (np.asarray(a, dtype=np.float64) for a in games[kind])
            err = np.where(np.isfinite(se), se, 0.0)
            colors = np.where(values >= 0, "#D81B60", "#1E88E5")
            ax.barh(y, values, xerr=err, color=colors, alpha=0.85, capsize=3)
            ax.axvline(0, color="0.4", lw=0.8)
            ax.set_yticks(y, names)
            ax.set_xlabel(f"Shapley value of seeing it: {label.split(' (')[0]}")
            ax.grid(axis="x", alpha=0.3)
            panel_title(ax, letter, label)
        axes[0].invert_yaxis()
        fig.suptitle(
            "Fig. 8: what seeing each player does to the outcome (SVERL performance game)"
            + (f"\n{note}" if note else ""),
            fontsize=11,
        )
    except BaseException:
        plt.close(fig)
        raise
    return save_atomic(fig, path)
