"""Merged rules: a path's tests of each feature are one interval, the same box as the raw
path (checked against scikit-learn's own ``apply`` and by evaluating the raw tests)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.tree import DecisionTreeClassifier

from analyzer.forest import RuleStep
from analyzer.rules import (
    Interval,
    PhysicalScale,
    intervals_text,
    merge_path,
    threshold_units,
    tree_path,
)
from recorder.features import FeatureSpec

UNITS = {"d": "m", "ego_vx": "m/s", "front_vx": "m/s"}


def test_the_issues_example() -> None:
    """Issue 25's rule: seven tests of three features, three intervals in first-test order."""
    steps = [
        RuleStep("ego_vx", "<=", 22.50, 20.0),
        RuleStep("d", "<=", 2.57, 0.87),
        RuleStep("front_vx", ">", 19.08, 19.74),
        RuleStep("ego_vx", ">", 19.93, 20.0),
        RuleStep("d", "<=", 2.03, 0.87),
        RuleStep("d", ">", 0.37, 0.87),
        RuleStep("front_vx", ">", 19.41, 19.74),
    ]
    merged = merge_path(steps, UNITS)
    assert merged == [
        Interval("ego_vx", 19.93, 22.50, 20.0, "m/s"),
        Interval("d", 0.37, 2.03, 0.87, "m"),
        Interval("front_vx", 19.41, None, 19.74, "m/s"),
    ]
    assert [i.text() for i in merged] == [
        "19.93 < ego_vx <= 22.50 m/s",
        "0.37 < d <= 2.03 m",
        "front_vx > 19.41 m/s",
    ]
    assert intervals_text("Slower", merged) == (
        "Slower because 19.93 < ego_vx <= 22.50 m/s, 0.37 < d <= 2.03 m and front_vx > 19.41 m/s"
    )


def test_texts_of_one_sided_unitless_normalised_and_close_bounds() -> None:
    assert Interval("d", None, 5.0, 3.0, "m").text() == "d <= 5.00 m"
    assert Interval("presence", 0.5, None, 1.0, "1").text() == "presence > 0.50"
    assert Interval("v1_x", -0.2, 0.1, 0.0, "1", normalised=True).text() == (
        "-0.20 < v1_x <= 0.10 (normalised)"
    )
    # two bounds that would print alike get the decimals that tell them apart
    assert Interval("d", 2.031, 2.034, 2.032, "m").text() == "2.031 < d <= 2.034 m"
    assert intervals_text("Idle", []) == "Idle (the tree is a single leaf)"
    assert intervals_text("Idle", [Interval("d", None, 5.0, 3.0, "m")]) == (
        "Idle because d <= 5.00 m"
    )
    with pytest.raises(ValueError, match="'<' on d"):
        merge_path([RuleStep("d", "<", 1.0, 0.0)])


def test_threshold_units_come_from_the_specs() -> None:
    specs = [
        FeatureSpec("d", unit="m"),
        FeatureSpec("v1_x", unit="1", physical={"unit": "m", "low": -100, "high": 100}),
    ]
    units, normalised = threshold_units(specs)
    assert units == {"d": "m", "v1_x": "1"} and set(normalised) == {"v1_x"}
    assert normalised["v1_x"] == PhysicalScale("m", -1.0, 1.0, -100.0, 100.0)


def test_normalised_thresholds_print_in_physical_units() -> None:
    """By hand: highway-env maps vx in [-40, 40] m/s onto [-1, 1], so the normalised
    threshold 0.5625 is -40 + (0.5625 + 1) / 2 * 80 = 22.5 m/s, and x in [-100, 100] m
    (clipped: the spec bounds it at -1..1) puts -0.2 at -20 m and 0.1 at 10 m."""
    specs = [
        FeatureSpec("ego_vx", unit="1", physical={"unit": "m/s", "low": -40, "high": 40}),
        FeatureSpec(
            "v1_x", unit="1", low=-1.0, high=1.0, physical={"unit": "m", "low": -100, "high": 100}
        ),
        FeatureSpec("v1_y", unit="1", physical={"unit": "m", "low": 5, "high": 5}),
        FeatureSpec("d", unit="m"),
    ]
    units, normalised = threshold_units(specs)
    steps = [
        RuleStep("ego_vx", "<=", 0.5625, 0.5),
        RuleStep("v1_x", ">", -0.2, 0.0),
        RuleStep("v1_x", "<=", 0.1, 0.0),
        RuleStep("v1_y", "<=", 0.25, 0.0),
        RuleStep("d", ">", 2.5, 3.0),
    ]
    merged = merge_path(steps, units, normalised)
    assert [i.text() for i in merged] == [
        "ego_vx <= 22.50 m/s",
        "-20.00 < v1_x <= 10.00 m",
        "v1_y <= 0.25 (normalised)",  # an empty physical range: no map back
        "d > 2.50 m",
    ]
    # the bounds stay the tree's (normalised), so a row's value is still tested by them
    assert merged[1].low == -0.2 and merged[1].normalised and merged[1].contains(0.0)
    assert merged[0].shown() == (None, 22.5, " m/s")
    # a bare collection of names knows no ranges: the texts say "normalised"
    assert merge_path(steps[:1], units, {"ego_vx"})[0].text() == "ego_vx <= 0.56 (normalised)"


def _leaf_paths(tree: DecisionTreeClassifier, names: list[str]) -> dict[int, list[RuleStep]]:
    """Every leaf's raw path, root first, from the fitted arrays (values left at 0)."""
    t = tree.tree_
    out: dict[int, list[RuleStep]] = {}
    stack: list[tuple[int, list[RuleStep]]] = [(0, [])]
    while stack:
        node, path = stack.pop()
        if t.children_left[node] == -1:
            out[node] = path
            continue
        f, th = names[t.feature[node]], float(t.threshold[node])
        stack.append((int(t.children_left[node]), [*path, RuleStep(f, "<=", th, 0.0)]))
        stack.append((int(t.children_right[node]), [*path, RuleStep(f, ">", th, 0.0)]))
    return out


def _raw(path: list[RuleStep], row: dict[str, float]) -> bool:
    return all((row[s.feature] <= s.threshold) == (s.op == "<=") for s in path)


def _merged(box: list[Interval], row: dict[str, float]) -> bool:
    return all(i.contains(row[i.feature]) for i in box)


@pytest.mark.parametrize("seed", range(6))
def test_merged_intervals_are_the_leafs_box(seed: int) -> None:
    """For random deep trees: a sample lies in a leaf's merged box exactly when sklearn's
    ``apply`` sends it to that leaf, and points drawn around the thresholds (inside and
    outside the box) agree between the merged box and the raw list of tests."""
    rng = np.random.default_rng(seed)
    names = ["a", "b", "c", "d"][: 2 + seed % 3]
    X = rng.normal(size=(600, len(names))).astype(np.float32)
    y = rng.integers(0, 3, len(X))
    tree = DecisionTreeClassifier(max_depth=10, random_state=seed).fit(X, y)
    paths = _leaf_paths(tree, names)
    leaves = tree.apply(X)
    rows = [dict(zip(names, map(float, r), strict=True)) for r in X]
    repeated = 0
    for leaf, path in paths.items():
        box = merge_path(path)
        assert [i.feature for i in box] == list(dict.fromkeys(s.feature for s in path))
        repeated += len(path) - len(box)
        inside = [_merged(box, r) for r in rows]
        assert inside == (leaves == leaf).tolist()
        # brute: the thresholds and their float32 neighbours, on every feature
        th = tree.tree_.threshold[tree.tree_.feature >= 0].astype(np.float32)
        grid = np.concatenate([th, np.nextafter(th, np.inf), np.nextafter(th, -np.inf)])
        probes = rng.choice(grid, size=(300, len(names)))
        for p in probes:
            row = dict(zip(names, map(float, p), strict=True))
            assert _merged(box, row) == _raw(path, row)
    assert repeated > 0  # the trees do test features more than once on a path


def test_a_flat_trees_path_merges_around_its_row() -> None:
    """``FlatForest.path`` of a row is ``tree_path``'s (scikit-learn's walk); the merged
    intervals hold the row's value (float32, as the tree saw it), and each interval's
    ``value`` is it."""
    from analyzer.viper import flatten

    rng = np.random.default_rng(7)
    names = ["d", "ego_vx", "front_vx"]
    X = rng.uniform(0, 30, size=(400, 3))
    tree = DecisionTreeClassifier(max_depth=8, random_state=0).fit(X, rng.integers(0, 3, 400))
    flat = flatten(tree, names, ["Slower", "Idle", "Faster"])
    for x in X[:50]:
        assert tree_path(tree, names, x) == flat.path(x)
        box = merge_path(flat.path(x), UNITS)
        x32 = dict(zip(names, map(float, x.astype(np.float32)), strict=True))
        assert box and all(i.contains(x32[i.feature]) and i.value == x32[i.feature] for i in box)
