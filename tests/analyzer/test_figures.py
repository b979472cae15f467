"""Fig. 3-6 on synthetic SHAP values and a small forest: files, sizes, panels, tree paths."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgba
from sklearn.ensemble import RandomForestClassifier

from analyzer import figures, tree_figure
from analyzer.figures import (
    DPI,
    fig3_training,
    fig4_importance,
    fig5_dependence,
    strongest_interaction,
)
from analyzer.tree_figure import PATH_COLOR, fig6_tree, highlighted_nodes

NAMES = ["d", "ego_vx", "ego_vy", "front_vx", "front_vy"]
ACTIONS = ["Slower", "Idle", "Faster"]
TREE_FEATURES = ["d", "ego_vx", "front_vx"]
PAPER_INSTANCE = {"d": 11.56, "ego_vx": 20.00, "front_vx": 21.17}
N = 300


def _states(rng: np.random.Generator) -> np.ndarray:
    """States with the dummy columns ego_vy (2) and front_vy (4) identically zero."""
    x = np.zeros((N, 5))
    x[:, 0] = rng.uniform(0.0, 60.0, N)
    x[:, 1] = rng.uniform(0.0, 30.0, N)
    x[:, 3] = rng.uniform(15.0, 25.0, N)
    return x


def _interactions(x: np.ndarray, sign: float) -> np.ndarray:
    """Interaction values whose rows sum to phi: main effects on d, ego_vx, front_vx; the
    strongest cross term is d x front_vx (planted), a weaker one ego_vx x front_vx."""
    z = (x - x.mean(axis=0)) / np.where(x.std(axis=0) > 0, x.std(axis=0), 1.0)
    inter = np.zeros((N, 5, 5))
    inter[:, 0, 0] = sign * 1.0 * z[:, 0]
    inter[:, 1, 1] = -sign * 0.8 * z[:, 1]
    inter[:, 3, 3] = sign * 0.5 * z[:, 3]
    inter[:, 0, 3] = inter[:, 3, 0] = 0.5 * z[:, 0] * z[:, 3] / 2
    inter[:, 1, 3] = inter[:, 3, 1] = 0.1 * z[:, 1] * z[:, 3] / 2
    return inter


@pytest.fixture(scope="module")
def data() -> dict[str, Any]:
    rng = np.random.default_rng(7)
    x = _states(rng)
    inter = {a: _interactions(x, s) for a, s in zip(ACTIONS, (-1.0, 0.3, 1.0), strict=True)}
    phi = {a: v.sum(axis=2) for a, v in inter.items()}
    base = {a: np.full(N, b) for a, b in zip(ACTIONS, (1.1, 1.3, 1.2), strict=True)}
    return {"X": x, "phi": phi, "inter": inter, "base": base}


@pytest.fixture(scope="module")
def forest() -> RandomForestClassifier:
    """Three features, three classes, noisy labels so the trees grow deeper than 4."""
    rng = np.random.default_rng(3)
    x = np.column_stack(
        [rng.uniform(0, 60, 600), rng.uniform(0, 30, 600), rng.uniform(15, 25, 600)]
    )
    y = np.where(x[:, 0] < 10, 0, np.where(x[:, 1] < x[:, 2], 2, 1))
    flip = rng.random(600) < 0.15
    y[flip] = rng.integers(0, 3, flip.sum())
    return RandomForestClassifier(n_estimators=3, min_samples_leaf=10, random_state=0).fit(x, y)


@pytest.fixture
def spy(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Figures handed to the atomic writer, to inspect what was drawn before it is closed."""
    seen: list[Any] = []
    real: Callable[..., Path] = figures.save_atomic

    def record(fig: Any, path: Path) -> Path:
        seen.append(
            {
                "titles": [ax.get_title(loc="left") for ax in fig.axes],
                "ylabels": [ax.get_ylabel() for ax in fig.axes],
                "yticks": [[t.get_text() for t in ax.get_yticklabels()] for ax in fig.axes],
                "texts": [(t.get_text(), t.get_bbox_patch()) for ax in fig.axes for t in ax.texts],
                "suptitle": fig._suptitle.get_text() if fig._suptitle else "",
                "axes_title": [ax.get_title() for ax in fig.axes],
                "fig_texts": [t.get_text() for t in fig.texts],
            }
        )
        return real(fig, path)

    for module in (figures, tree_figure):
        monkeypatch.setattr(module, "save_atomic", record)
    return seen


def _read_png(path: Path) -> np.ndarray:
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    rgb = np.round(img[..., :3] * 255).astype(np.uint32)
    # not blank: ink on a fair share of the canvas, in many colours
    assert (rgb < 240).any(axis=2).mean() > 0.01
    packed = (rgb[::3, ::3, 0] << 16) | (rgb[::3, ::3, 1] << 8) | rgb[::3, ::3, 2]
    assert len(np.unique(packed)) > 50
    return img


def _only(folder: Path, name: str) -> None:
    """The figure is the only file left: no temporary file from the atomic write."""
    assert sorted(p.name for p in folder.iterdir()) == [name]


def _approx(shape: tuple[int, ...], height_in: float, width_in: float) -> None:
    assert abs(shape[0] - height_in * DPI) <= 2, shape
    assert abs(shape[1] - width_in * DPI) <= 2, shape


# ---------------------------------------------------------------------------- Fig. 4


def test_fig4_writes_a_png_with_every_feature_in_every_panel(
    tmp_path: Path, data: dict[str, Any], spy: list[Any]
) -> None:
    out = tmp_path / "fig4.png"
    state = np.random.get_state()
    written = fig4_importance(data["phi"], data["X"], NAMES, out, base_values=data["base"])
    assert written == out
    _only(tmp_path, "fig4.png")
    _approx(_read_png(out).shape, 9.0, 18.0)

    # shap's jitter uses the global generator; the caller's state is restored
    after = np.random.get_state()
    assert np.array_equal(state[1], after[1]) and state[2] == after[2]

    drawn = spy[0]
    titles = [t for t in drawn["titles"] if t]
    for letter, action in zip("abc", ACTIONS, strict=True):
        assert any(f"({letter})" in t and f"Q({action}): mean |SHAP|" in t for t in titles)
    for letter in "def":
        assert any(f"({letter})" in t for t in titles)
    # the dummy features still appear in the bar and beeswarm panels
    panels = [ticks for ticks in drawn["yticks"] if any(n in ticks for n in NAMES)]
    assert len(panels) == 6
    for ticks in panels:
        assert set(NAMES) <= {t.strip() for t in ticks}


def test_fig4_is_reproducible(tmp_path: Path, data: dict[str, Any]) -> None:
    a = fig4_importance(data["phi"], data["X"], NAMES, tmp_path / "a.png")
    b = fig4_importance(data["phi"], data["X"], NAMES, tmp_path / "b.png")
    assert a.read_bytes() == b.read_bytes()


def test_fig4_rejects_mismatched_shapes(tmp_path: Path, data: dict[str, Any]) -> None:
    phi = dict(data["phi"])
    phi["Idle"] = phi["Idle"][:, :4]
    with pytest.raises(ValueError, match="Idle"):
        fig4_importance(phi, data["X"], NAMES, tmp_path / "f.png")
    with pytest.raises(ValueError, match="feature names"):
        fig4_importance(data["phi"], data["X"], NAMES[:4], tmp_path / "f.png")
    with pytest.raises(ValueError, match="PNG"):
        fig4_importance(data["phi"], data["X"], NAMES, tmp_path / "f.svg")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- Fig. 5


def test_strongest_interaction_finds_the_planted_partner(data: dict[str, Any]) -> None:
    inter = data["inter"]["Faster"]
    assert strongest_interaction(inter, 0) == 3  # d x front_vx
    assert strongest_interaction(inter, 1) == 3  # ego_vx's only partner
    assert strongest_interaction(inter, 3) == 0  # d beats ego_vx
    assert strongest_interaction(inter, 2) is None  # dummy feature
    assert strongest_interaction(np.zeros((10, 5, 5)), 0) is None
    # a large main effect (the diagonal) is not an interaction
    diag = np.zeros((4, 3, 3))
    diag[:, 0, 0] = 5.0
    diag[:, 0, 2] = 0.1
    assert strongest_interaction(diag, 0) == 2
    with pytest.raises(IndexError):
        strongest_interaction(inter, 5)


def test_fig5_one_panel_per_non_zero_feature_coloured_by_its_partner(
    tmp_path: Path, data: dict[str, Any], spy: list[Any]
) -> None:
    out = tmp_path / "fig5.png"
    phi, inter = data["phi"]["Faster"], data["inter"]["Faster"]
    assert fig5_dependence(phi, data["X"], inter, NAMES, out) == out
    _only(tmp_path, "fig5.png")
    _approx(_read_png(out).shape, 4.6 + 0.6, 3 * 5.6)

    drawn = spy[0]
    assert drawn["suptitle"] == "Fig. 5: SHAP dependence for Q(Faster)"
    titles = [t for t in drawn["titles"] if t]
    assert len(titles) == 3  # the dummies ego_vy and front_vy get no panel
    assert any("d, coloured by front_vx" in t for t in titles)
    assert any("ego_vx, coloured by front_vx" in t for t in titles)
    assert any("front_vx, coloured by d" in t for t in titles)
    assert "front_vx (strongest interaction)" in drawn["ylabels"]
    assert "d (strongest interaction)" in drawn["ylabels"]


def test_fig5_chosen_features_and_refusals(
    tmp_path: Path, data: dict[str, Any], spy: list[Any]
) -> None:
    phi, inter = data["phi"]["Faster"], data["inter"]["Faster"]
    out = fig5_dependence(phi, data["X"], inter, NAMES, tmp_path / "f.png", features=["d"])
    _approx(_read_png(out).shape, 4.6 + 0.6, 5.6)
    assert [t for t in spy[0]["titles"] if t] == ["$\\bf{(a)}$  d, coloured by front_vx"]

    with pytest.raises(ValueError, match="unknown features"):
        fig5_dependence(phi, data["X"], inter, NAMES, tmp_path / "g.png", features=["speed"])
    # interactions of another action do not sum to this phi
    with pytest.raises(ValueError, match="sum to phi"):
        fig5_dependence(phi, data["X"], data["inter"]["Slower"], NAMES, tmp_path / "g.png")
    with pytest.raises(ValueError, match="non-zero"):
        fig5_dependence(
            np.zeros_like(phi), data["X"], np.zeros_like(inter), NAMES, tmp_path / "g.png"
        )
    _only(tmp_path, "f.png")


# ---------------------------------------------------------------------------- Fig. 6


def test_highlighted_nodes_is_the_decision_path(forest: RandomForestClassifier) -> None:
    rng = np.random.default_rng(11)
    samples = np.column_stack(
        [rng.uniform(0, 60, 50), rng.uniform(0, 30, 50), rng.uniform(15, 25, 50)]
    )
    samples = np.vstack([samples, [[11.56, 20.0, 21.17]]])
    for tree in forest.estimators_:
        assert tree.get_depth() > 4
        for x in samples:
            full = tree.decision_path(x.reshape(1, -1)).indices.tolist()
            assert highlighted_nodes(tree, x, None) == full
            for depth in (0, 1, 2, 4):
                cut = highlighted_nodes(tree, x, depth)
                assert cut == full[: depth + 1]
                assert len(cut) == min(depth + 1, len(full))


def test_highlighted_nodes_at_a_threshold_follows_sklearn(forest: RandomForestClassifier) -> None:
    """A value exactly on a split threshold: sklearn compares it as float32, so do we."""
    tree = forest.estimators_[0]
    t = tree.tree_
    x = np.array([30.0, 15.0, 20.0])
    x[t.feature[0]] = t.threshold[0]
    full = tree.decision_path(x.reshape(1, -1)).indices.tolist()
    assert highlighted_nodes(tree, x, None) == full


def _outlined(texts: list[tuple[str, Any]]) -> list[tuple[str, Any]]:
    red = to_rgba(PATH_COLOR)
    return [(s, b) for s, b in texts if b is not None and b.get_edgecolor() == red]


@pytest.mark.parametrize("max_depth", [4, 2, None])
def test_fig6_outlines_the_path(
    tmp_path: Path, forest: RandomForestClassifier, spy: list[Any], max_depth: int | None
) -> None:
    tree = forest.estimators_[0]
    out = tmp_path / "fig6.png"
    written = fig6_tree(
        tree, TREE_FEATURES, ACTIONS, PAPER_INSTANCE, out, max_depth=max_depth, tree_index=0
    )
    assert written == out
    _only(tmp_path, "fig6.png")
    img = _read_png(out)
    assert 6 * DPI - 2 <= img.shape[0] <= 12 * DPI + 2
    assert 12 * DPI - 2 <= img.shape[1] <= 24 * DPI + 2

    x = np.array([PAPER_INSTANCE[f] for f in TREE_FEATURES])
    full = tree.decision_path(x.reshape(1, -1)).indices.tolist()
    shown = highlighted_nodes(tree, x, max_depth)
    boxes = _outlined(spy[0]["texts"])
    deeper = len(full) > len(shown)
    assert len(boxes) == len(shown) + (1 if deeper else 0)

    # the outlined boxes are the path's nodes, in order: each split box shows its own rule
    t = tree.tree_
    for node, (text, box) in zip(shown, boxes, strict=False):
        if t.children_left[node] != -1:
            rule = f"{TREE_FEATURES[t.feature[node]]} <= {round(t.threshold[node], 2)}"
            assert text.splitlines()[0] == rule
        assert box.get_linestyle() in ("-", "solid")
    if deeper:
        text, box = boxes[-1]
        assert "(...)" in text
        assert box.get_linestyle() in ("--", "dashed")

    leaf = full[-1]
    verdict = ACTIONS[int(np.argmax(t.value[leaf][0]))]
    title = spy[0]["axes_title"][0]
    assert title.startswith("Fig. 6: tree 0, path of d = 11.56, ego_vx = 20.00, front_vx = 21.17")
    assert f"-> {verdict}" in title
    # under the tree, the path as its merged rule (no units given: none shown)
    rule = next(t for t in spy[0]["fig_texts"] if t.startswith("rule: "))
    assert rule.startswith(f"rule: {verdict} because ") and " = " not in rule


def test_fig6_prints_the_merged_rule_with_units(
    tmp_path: Path, forest: RandomForestClassifier, spy: list[Any]
) -> None:
    """The rule under Fig. 6 is the path's merged intervals, with the features' units: the
    same as merging the flattened tree's path (analyzer.forest)."""
    from analyzer.forest import FlatForest
    from analyzer.rules import intervals_text, merge_path, tree_path
    from analyzer.viper import OneTree

    tree = forest.estimators_[0]
    units = {"d": "m", "ego_vx": "m/s", "front_vx": "m/s"}
    fig6_tree(tree, TREE_FEATURES, ACTIONS, PAPER_INSTANCE, tmp_path / "f.png", units=units)
    x = np.array([PAPER_INSTANCE[f] for f in TREE_FEATURES])
    flat = FlatForest.from_sklearn(OneTree(tree), TREE_FEATURES, ACTIONS)
    steps = flat.path(x)
    merged = merge_path(steps, units)
    verdict = ACTIONS[flat.leaf_class(x)]
    assert tree_path(tree, TREE_FEATURES, x) == steps  # sklearn's walk is the flat one
    assert f"rule: {intervals_text(verdict, merged)}" in spy[0]["fig_texts"]
    assert len(merged) == len({s.feature for s in steps}) and " m" in intervals_text("", merged)


def test_fig6_prints_a_normalised_features_rule_in_physical_units(
    tmp_path: Path, forest: RandomForestClassifier, spy: list[Any]
) -> None:
    """With the map of ``d`` back to metres (as :func:`analyzer.rules.threshold_units`
    gives it for a normalised feature), the rule under Fig. 6 prints d's bounds in m."""
    from analyzer.rules import PhysicalScale, intervals_text, merge_path, tree_path

    tree = forest.estimators_[0]
    scale = PhysicalScale("m", 0.0, 50.0, 0.0, 100.0)  # the tree's d of 11.56 is 23.12 m
    units = {"d": "1", "ego_vx": "m/s", "front_vx": "m/s"}
    fig6_tree(
        tree,
        TREE_FEATURES,
        ACTIONS,
        PAPER_INSTANCE,
        tmp_path / "f.png",
        units=units,
        normalised={"d": scale},
    )
    x = np.array([PAPER_INSTANCE[f] for f in TREE_FEATURES])
    merged = merge_path(tree_path(tree, TREE_FEATURES, x), units, {"d": scale})
    (rule,) = [t for t in spy[0]["fig_texts"] if t.startswith("rule: ")]
    assert rule.endswith(intervals_text(rule.split(" because ")[0][6:], merged))
    d = next(i for i in merged if i.feature == "d")
    bound = d.high if d.high is not None else d.low
    assert bound is not None and f"{2 * bound:.2f}" in d.text() and d.text().endswith(" m")


def test_fig6_needs_every_tree_feature(tmp_path: Path, forest: RandomForestClassifier) -> None:
    tree = forest.estimators_[0]
    with pytest.raises(ValueError, match="front_vx"):
        fig6_tree(tree, TREE_FEATURES, ACTIONS, {"d": 1.0, "ego_vx": 2.0}, tmp_path / "f.png")
    with pytest.raises(ValueError, match="feature names"):
        fig6_tree(tree, TREE_FEATURES[:2], ACTIONS, PAPER_INSTANCE, tmp_path / "f.png")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- Fig. 3


def test_fig3_copies_the_training_figure(tmp_path: Path) -> None:
    src = tmp_path / "model" / "dqn.png"
    src.parent.mkdir()
    payload = bytes(range(256)) * 40
    src.write_bytes(payload)
    out = tmp_path / "figs" / "fig3.png"
    assert fig3_training(src, out) == out
    assert out.read_bytes() == payload
    _only(out.parent, "fig3.png")


def test_fig3_without_a_source_is_none(tmp_path: Path) -> None:
    out = tmp_path / "fig3.png"
    assert fig3_training(None, out) is None
    assert fig3_training(tmp_path / "missing.png", out) is None
    assert not out.exists()


def test_fig4_with_many_features_shows_the_top_and_sums_the_rest(tmp_path: Path) -> None:
    """25 features: the bars show the top 10 and one "Sum of 15 other features"."""
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(0)
    x = rng.normal(size=(80, 25))
    scale = np.linspace(2.0, 0.1, 25)
    phi = {a: x * scale * s for a, s in zip(ACTIONS, (1.0, -0.5, 0.7), strict=True)}
    names = [f"v{i}_{c}" for i in range(5) for c in ("presence", "x", "y", "vx", "vy")]
    seen: list[str] = []
    real_close = plt.close

    def capture(fig: Any = None) -> None:  # read the labels before the figure is closed
        if fig is not None and hasattr(fig, "axes"):
            for ax in fig.axes:
                seen.extend(t.get_text() for t in ax.get_yticklabels())
        real_close(fig)

    plt.close = capture
    try:
        out = fig4_importance(phi, x, names, tmp_path / "f4.png")
    finally:
        plt.close = real_close
    assert out.is_file()
    assert "Sum of 15 other features" in seen
    assert names[0] in seen and names[-1] not in seen


def test_fig4_groups(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    g = {a: rng.normal(size=(50, 5)) * np.arange(5, 0, -1) for a in ACTIONS}
    out = figures.fig4_groups(g, ["ego", "v1", "v2", "v3", "v4"], tmp_path / "g.png")
    img = mpimg.imread(out)
    assert img.shape[1] > 2 * img.shape[0]  # one panel per action, side by side
    with pytest.raises(ValueError, match="5 group columns for 4 groups"):
        figures.fig4_groups(g, ["a", "b", "c", "d"], tmp_path / "h.png")


def test_fig5_without_interactions(data: dict[str, Any], tmp_path: Path) -> None:
    """Sampled values come without interaction values: the panels are not coloured."""
    out = fig5_dependence(
        data["phi"]["Faster"], data["X"], None, NAMES, tmp_path / "f5.png", features=["d"]
    )
    assert out.is_file() and out.stat().st_size > 5000


# ---------------------------------------------------------------------------- Fig. 8


def test_fig8_one_bar_a_player_in_each_panel(tmp_path: Path, spy: list[Any]) -> None:
    values = np.array([-0.33, 1.85, 0.0, 0.86, 0.0])
    games = {
        "return": (values, np.array([0.05, 0.0, 0.0, 0.06, 0.0])),
        "collision": (np.array([0.67, -0.33, 0.0, -0.33, 0.0]), np.full(5, np.nan)),
    }
    out = figures.fig8_outcome_importance(NAMES, games, tmp_path / "fig8.png", "2 episodes")
    _only(tmp_path, "fig8.png")
    img = _read_png(out)
    assert img.shape[1] > img.shape[0]  # two panels side by side
    (seen,) = spy
    assert seen["yticks"][0] == NAMES  # the players in their order, top to bottom
    assert [t.split("  ")[-1] for t in seen["titles"]] == [
        "mean return (higher: drives better)",
        "collision rate (higher: crashes more)",
    ]
    assert "2 episodes" in seen["suptitle"]
    with pytest.raises(ValueError, match="needs a 'collision' game"):
        figures.fig8_outcome_importance(NAMES, {"return": games["return"]}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"return: \(4,\) values for 5 players"):
        bad = {**games, "return": (values[:4], values[:4])}
        figures.fig8_outcome_importance(NAMES, bad, tmp_path / "y.png")


def test_fig8_error_bars_add_the_episodes_and_the_sampling() -> None:
    from analyzer.pipeline.figures import total_se

    got = total_se(np.array([0.3, 0.0, 0.1]), np.array([0.4, np.nan, 0.0]))
    np.testing.assert_allclose(got, [0.5, 0.0, 0.1])
