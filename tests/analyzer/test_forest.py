"""The flat forest equals scikit-learn's, its rules are its paths, its counterfactuals are
minimal, and its files load without unpickling anything."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import skops.io as sio
from sklearn.ensemble import RandomForestClassifier

from analyzer import forest
from analyzer.forest import (
    Counterfactual,
    FlatForest,
    RuleStep,
    kernels,
    load_skops,
    rule_text,
    save_skops,
)
from analyzer.forest import counterfactuals as search
from analyzer.forest.counterfactuals import counterfactual, counterfactuals, sweep_index
from recorder.envs.car_following import ACTIONS, FEATURES
from tests.analyzer.oracles import counterfactual_reference

FEATURES_3 = ("d", "ego_vx", "front_vx")


def _states(names: tuple[str, ...], n: int, seed: int) -> np.ndarray:
    """Car-following states on the env's scales: gaps 0-100 m, speeds 0-30 m/s."""
    rng = np.random.default_rng(seed)
    cols = {
        "d": rng.uniform(0, 100, n),
        "ego_vx": rng.uniform(0, 30, n),
        "front_vx": rng.uniform(0, 30, n),
        "ego_vy": rng.uniform(-1, 1, n),
        "front_vy": rng.uniform(-1, 1, n),
    }
    return np.column_stack([cols[k] for k in names])


def _labels(X: np.ndarray, names: tuple[str, ...], seed: int) -> np.ndarray:
    """Slower when the gap is short for the closing speed, Faster when it is long."""
    rng = np.random.default_rng(seed)
    d, ego, front = (X[:, names.index(k)] for k in ("d", "ego_vx", "front_vx"))
    y = np.ones(len(X), dtype=int)
    y[d < 10 + 2 * (ego - front)] = 0
    y[(d > 30) & (ego < 25)] = 2
    noisy = rng.random(len(X)) < 0.1
    y[noisy] = rng.integers(0, 3, noisy.sum())
    return y


@dataclasses.dataclass(frozen=True)
class Case:
    rf: RandomForestClassifier
    ff: FlatForest
    X: np.ndarray
    names: tuple[str, ...]


@pytest.fixture(scope="module", params=[FEATURES_3, FEATURES], ids=["3-features", "5-features"])
def case(request: pytest.FixtureRequest) -> Case:
    names = request.param
    X = _states(names, 3000, seed=1)
    rf = RandomForestClassifier(n_estimators=50, max_depth=8, random_state=0)
    rf.fit(X, _labels(X, names, seed=2))
    return Case(rf, FlatForest.from_sklearn(rf, names, ACTIONS), _states(names, 4000, 3), names)


def _boundary_rows(c: Case, per_feature: int = 150) -> np.ndarray:
    """Rows whose one feature sits on, or one float64/float32 step around, a threshold."""
    rng = np.random.default_rng(4)
    rows = []
    for j in range(len(c.names)):
        t = np.unique(c.ff.threshold[c.ff.feature == j])
        t = rng.choice(t, size=min(per_feature, t.size), replace=False)
        t32 = t.astype(np.float32)
        values = [
            t,
            np.nextafter(t, np.inf),
            np.nextafter(t, -np.inf),
            t32.astype(np.float64),
            np.nextafter(t32, np.float32(np.inf)).astype(np.float64),
            np.nextafter(t32, np.float32(-np.inf)).astype(np.float64),
        ]
        for v in values:
            base = c.X[rng.integers(0, len(c.X), v.size)].copy()
            base[:, j] = v
            rows.append(base)
    return np.concatenate(rows)


# -- inference ------------------------------------------------------------------------------


def test_proba_matches_sklearn_on_many_rows(case: Case) -> None:
    got = case.ff.proba(case.X)
    assert got.shape == (len(case.X), 3)
    np.testing.assert_allclose(got, case.rf.predict_proba(case.X), rtol=0, atol=1e-12)


def test_proba_matches_sklearn_on_single_rows(case: Case) -> None:
    for x in case.X[:200]:
        got = case.ff.proba(x)
        assert got.shape == (1, 3)
        np.testing.assert_allclose(got, case.rf.predict_proba(x[None]), rtol=0, atol=1e-12)


def test_boundary_rows_follow_the_float32_cast(case: Case) -> None:
    rows = _boundary_rows(case)
    # The set must hold values whose float32 cast crosses a threshold, or it proves nothing.
    crossings = 0
    for j in range(len(case.names)):
        t = case.ff.threshold[case.ff.feature == j]
        v = rows[:, j]
        k = np.clip(np.searchsorted(np.sort(t), v), 0, t.size - 1)
        near = np.sort(t)[k]
        crossings += int(((v <= near) != (v.astype(np.float32).astype(np.float64) <= near)).sum())
    assert crossings > 0
    np.testing.assert_allclose(case.ff.proba(rows), case.rf.predict_proba(rows), rtol=0, atol=1e-12)
    for x in rows[::37]:
        np.testing.assert_allclose(
            case.ff.proba(x), case.rf.predict_proba(x[None]), rtol=0, atol=1e-12
        )


def test_predict_matches_sklearn(case: Case) -> None:
    rows = np.concatenate([case.X, _boundary_rows(case)])
    labels = np.asarray(case.ff.classes)[case.ff.predict(rows)]
    np.testing.assert_array_equal(labels, case.rf.predict(rows))


def test_nan_goes_where_sklearn_sends_it(case: Case) -> None:
    rows = case.X[:500].copy()
    rows[::3, 0] = np.nan
    rows[1::3, -1] = np.nan
    np.testing.assert_allclose(case.ff.proba(rows), case.rf.predict_proba(rows), rtol=0, atol=1e-12)


def test_one_split_rule() -> None:
    """float32(x) <= t goes left, > t right, NaN where missing_go_to_left says."""
    t = float(np.float32(2.5))
    assert kernels.goes_left(t, t, 0) and not kernels.goes_left(np.nextafter(t, 9), t, 1)
    assert kernels.goes_left(float("nan"), t, 1) and not kernels.goes_left(float("nan"), t, 0)


def test_bad_input_is_refused(case: Case) -> None:
    with pytest.raises(ValueError, match="shape"):
        case.ff.proba(np.zeros((2, len(case.names) + 1)))
    with pytest.raises(ValueError, match="infinite"):
        case.ff.proba(np.full(len(case.names), np.inf))


def test_labels_that_are_not_0_to_n(case: Case) -> None:
    y = np.where(_labels(case.X, case.names, 5) == 1, 0, 2)
    rf = RandomForestClassifier(n_estimators=10, max_depth=4, random_state=0).fit(case.X, y)
    ff = FlatForest.from_sklearn(rf, case.names, ("Slower", "Faster"))
    assert ff.classes == (0, 2)
    np.testing.assert_array_equal(np.asarray(ff.classes)[ff.predict(case.X)], rf.predict(case.X))


def test_from_sklearn_checks_names(case: Case) -> None:
    with pytest.raises(ValueError, match="features"):
        FlatForest.from_sklearn(case.rf, case.names[:-1], ACTIONS)
    with pytest.raises(ValueError, match="class names"):
        FlatForest.from_sklearn(case.rf, case.names, ACTIONS[:2])


def test_forest_is_immutable(case: Case) -> None:
    assert not case.ff.threshold.flags.writeable
    with pytest.raises(ValueError):
        case.ff.threshold[0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        case.ff.n_trees = 1  # type: ignore[misc]


def test_warm_up_compiles_the_kernels() -> None:
    forest.warm_up()
    assert kernels._proba_one.signatures and kernels._proba_many.signatures
    assert kernels._sweep_counterfactuals.signatures


# -- rules ----------------------------------------------------------------------------------


def test_node_path_is_decision_path(case: Case) -> None:
    rows = np.concatenate([case.X[:150], _boundary_rows(case, 10)])
    for tree in (0, 3):
        est = case.rf.estimators_[tree]
        for x in rows:
            want = est.decision_path(x[None]).indices.tolist()
            assert case.ff.node_path(x, tree) == want


def test_path_reproduces_the_leaf(case: Case) -> None:
    for tree in (0, 3, case.ff.n_trees - 1):
        t = case.rf.estimators_[tree].tree_
        for x in np.concatenate([case.X[:100], _boundary_rows(case, 5)]):
            steps = case.ff.path(x, tree)
            # Follow the steps through sklearn's own tree arrays.
            node = 0
            for s in steps:
                f = case.names.index(s.feature)
                assert t.feature[node] == f and s.threshold == t.threshold[node]
                assert s.value == float(np.float32(x[f]))
                assert (s.value <= s.threshold) == (s.op == "<=")
                node = t.children_left[node] if s.op == "<=" else t.children_right[node]
            assert t.children_left[node] == -1  # the steps end at a leaf
            assert node == case.rf.estimators_[tree].apply(x[None])[0]
            assert case.ff.leaf_class(x, tree) == int(np.argmax(t.value[node, 0]))
            assert len(steps) == len(case.ff.node_path(x, tree)) - 1


def test_path_checks_the_tree_index(case: Case) -> None:
    with pytest.raises(ValueError, match="tree"):
        case.ff.path(case.X[0], case.ff.n_trees)


def test_rule_text() -> None:
    steps = [
        RuleStep("front_vx", "<=", 22.666, 21.1712),
        RuleStep("d", ">", 10.7349, 11.5561),
        RuleStep("ego_vx", "<=", 22.5399, 20.0),
    ]
    assert rule_text("Slower", steps) == (
        "Slower because front_vx = 21.17 <= 22.67, d = 11.56 > 10.73 and ego_vx = 20.00 <= 22.54"
    )
    assert rule_text("Idle", steps[:2]) == (
        "Idle because front_vx = 21.17 <= 22.67 and d = 11.56 > 10.73"
    )
    assert rule_text("Slower", [RuleStep("d", "<=", 5.0, 3.0)]) == "Slower because d = 3.00 <= 5.00"
    assert rule_text("Slower", []) == "Slower (the tree is a single leaf)"


def test_repeated_feature_tests_are_kept(case: Case) -> None:
    """Deep paths test one feature several times; every test is reported."""
    found = False
    for x in case.X[:300]:
        steps = case.ff.path(x, 0)
        names = [s.feature for s in steps]
        if len(set(names)) < len(names):
            found = True
            assert len(steps) == len(case.ff.node_path(x, 0)) - 1
            break
    assert found


# -- counterfactuals ------------------------------------------------------------------------


def _with(x: np.ndarray, j: int, v: float) -> np.ndarray:
    y = x.copy()
    y[j] = v
    return y


def _predict_label(c: Case, rows: np.ndarray) -> np.ndarray:
    return c.rf.predict(np.atleast_2d(rows))


def _check_minimal(
    c: Case,
    x: np.ndarray,
    target: int,
    cf: Counterfactual,
    bounds: dict[str, tuple[float, float]] | None = None,
) -> None:
    """The change works, and no smaller single-feature change on a fine grid does."""
    bounds = bounds or {}
    label = c.ff.classes[target]
    j = c.names.index(cf.feature)
    assert cf.from_value == x[j] and cf.delta == cf.to_value - cf.from_value
    assert float(np.float32(cf.to_value)) == cf.to_value  # the value the trees see
    lo, hi = bounds.get(cf.feature, (-np.inf, np.inf))
    assert lo <= cf.to_value <= hi
    assert _predict_label(c, _with(x, j, cf.to_value))[0] == label
    # One float32 step back towards x crosses the threshold (or a bound): the target is lost.
    back = np.nextafter(np.float32(cf.to_value), np.float32(x[j]))
    if abs(float(back) - x[j]) < abs(cf.delta) and lo <= back <= hi:
        assert _predict_label(c, _with(x, j, float(back)))[0] != label
    # The values are compared as the trees see them: as float32 (a float64 half a float32
    # step short of the answer would be seen as the answer).
    radius = abs(cf.delta)
    for k in range(len(c.names)):
        grid = (x[k] + np.linspace(-radius, radius, 4001)).astype(np.float32).astype(np.float64)
        lo, hi = bounds.get(c.names[k], (-np.inf, np.inf))
        grid = grid[(np.abs(grid - x[k]) < radius) & (grid >= lo) & (grid <= hi)]
        if grid.size:
            rows = np.repeat(x[None], grid.size, axis=0)
            rows[:, k] = grid
            assert not (_predict_label(c, rows) == label).any(), c.names[k]


def test_counterfactual_flips_and_is_minimal(case: Case) -> None:
    found = 0
    rows = np.concatenate([case.X[:12], _boundary_rows(case, 2)[::3]])
    for x in rows:
        now = int(case.ff.predict(x)[0])
        for target, cf in counterfactuals(case.ff, x).items():
            assert target != now
            if cf is None:
                # No single feature does it: a coarse scan of every feature agrees.
                for k in range(len(case.names)):
                    rows = np.repeat(x[None], 2001, axis=0)
                    rows[:, k] = np.linspace(-20, 120, 2001)
                    assert not (_predict_label(case, rows) == case.ff.classes[target]).any()
                continue
            found += 1
            _check_minimal(case, x, target, cf)
    assert found >= 20


def test_counterfactual_with_bounds_flips_and_is_minimal(case: Case) -> None:
    rng = np.random.default_rng(5)
    found = 0
    for x in case.X[20:50]:
        bounds = {
            n: (x[k] - rng.uniform(0, 25), x[k] + rng.uniform(0, 25))
            for k, n in enumerate(case.names)
        }
        for target, cf in counterfactuals(case.ff, x, bounds=bounds).items():
            if cf is not None:
                found += 1
                _check_minimal(case, x, target, cf, bounds)
    assert found >= 10


def test_counterfactual_none_when_already_target(case: Case) -> None:
    x = case.X[0]
    assert counterfactual(case.ff, x, int(case.ff.predict(x)[0])) is None


def test_counterfactual_features_are_respected(case: Case) -> None:
    x = case.X[1]
    target = (int(case.ff.predict(x)[0]) + 1) % 3
    for name in case.names:
        cf = counterfactual(case.ff, x, target, features=[name])
        assert cf is None or cf.feature == name


def test_counterfactual_bounds_are_respected(case: Case) -> None:
    checked = 0
    for x in case.X[:10]:
        target = (int(case.ff.predict(x)[0]) + 1) % 3
        free = counterfactual(case.ff, x, target)
        if free is None:
            continue
        j = case.names.index(free.feature)
        # Forbid the free answer's value: whatever comes back lies inside the bounds.
        half = x[j] + free.delta / 2
        lo, hi = (x[j] - 1000.0, half) if free.delta > 0 else (half, x[j] + 1000.0)
        bounds = {name: (x[k] - 5.0, x[k] + 5.0) for k, name in enumerate(case.names)}
        bounds[free.feature] = (lo, hi)
        cf = counterfactual(case.ff, x, target, bounds=bounds)
        if cf is not None:
            blo, bhi = bounds[cf.feature]
            assert blo <= cf.to_value <= bhi
            assert abs(cf.delta) >= abs(free.delta)
            moved = _with(x, case.names.index(cf.feature), cf.to_value)
            assert _predict_label(case, moved)[0] == case.ff.classes[target]
        # A bound that cuts into the target's interval: its end is the answer.
        lo = free.to_value + 1e-3 * np.sign(free.delta)
        lo32 = float(np.float32(lo))
        if np.sign(free.delta) * (lo32 - lo) < 0:
            lo32 = float(np.nextafter(np.float32(lo), np.float32(np.sign(free.delta) * np.inf)))
        if _predict_label(case, _with(x, j, lo32))[0] == case.ff.classes[target]:
            band = (lo, lo + 1e6) if free.delta > 0 else (lo - 1e6, lo)
            cut = counterfactual(
                case.ff, x, target, features=[free.feature], bounds={free.feature: band}
            )
            assert cut is not None and cut.to_value == lo32
            checked += 1
    assert checked >= 1


def test_counterfactual_checks_arguments(case: Case) -> None:
    x = case.X[0]
    with pytest.raises(ValueError, match="unknown feature"):
        counterfactual(case.ff, x, 0, features=["speed"])
    with pytest.raises(ValueError, match="target"):
        counterfactual(case.ff, x, 3)
    with pytest.raises(ValueError, match="lo <= hi"):
        counterfactual(case.ff, x, (int(case.ff.predict(x)[0]) + 1) % 3, bounds={"d": (5.0, 1.0)})


# -- counterfactuals: the sweep equals the exhaustive reference -----------------------------


def _same_as_reference(ff: FlatForest, x: np.ndarray, **kw: object) -> int:
    """Assert every target's answer equals ``counterfactual_reference``; count the found."""
    many = counterfactuals(ff, x, range(ff.n_classes), **kw)
    assert list(many) == list(range(ff.n_classes))
    found = 0
    for target in range(ff.n_classes):
        want = counterfactual_reference(ff, x, target, **kw)
        got = counterfactual(ff, x, target, **kw)
        assert got == want, (x.tolist(), target, kw)
        assert many[target] == want
        found += want is not None
    return found


def _reference_rows(c: Case, n: int, seed: int) -> np.ndarray:
    """Random rows, rows on (and one float64/float32 step around) thresholds, and rows of
    float32-exact round values, where a change up and one down can tie on ``|delta|``."""
    rng = np.random.default_rng(seed)
    random = c.X[rng.choice(len(c.X), n // 2, replace=False)]
    boundary = _boundary_rows(c, 30)
    boundary = boundary[rng.choice(len(boundary), n // 3, replace=False)]
    rounded = np.round(c.X[rng.choice(len(c.X), n - len(random) - len(boundary))] * 2) / 2
    return np.concatenate([random, boundary, rounded])


def test_counterfactuals_equal_the_reference(case: Case) -> None:
    rows = _reference_rows(case, 300, seed=10)
    found = sum(_same_as_reference(case.ff, x) for x in rows)
    assert found >= 300  # about two targets of three per row are reachable


def _random_bounds(
    c: Case, x: np.ndarray, rng: np.random.Generator
) -> dict[str, tuple[float, float]]:
    """Bounds of every kind: loose, tight, ending on a threshold (or a float32 step off
    it), cutting into the free answer's interval, excluding x, a single point."""
    bounds: dict[str, tuple[float, float]] = {}
    free = counterfactual(c.ff, x, (int(c.ff.predict(x)[0]) + 1) % 3)
    for j, name in enumerate(c.names):
        kind = rng.integers(0, 7)
        t = np.unique(c.ff.threshold[c.ff.feature == j])
        near = t[np.argsort(np.abs(t - x[j]))[:6]]
        if kind == 0:
            continue
        if kind == 1:
            bounds[name] = (x[j] - rng.uniform(0, 30), x[j] + rng.uniform(0, 30))
        elif kind == 2:
            a, b = rng.choice(near, 2, replace=False)
            a32 = float(np.float32(a))
            step = rng.choice([-np.inf, 0.0, np.inf])
            if step:
                a32 = float(np.nextafter(np.float32(a), np.float32(step)))
            bounds[name] = (min(a32, b), max(a32, b))
        elif kind == 3 and free is not None and free.feature == name:
            # A bound just past the free answer: the answer moves to the bound, or beyond.
            cut = free.to_value + np.sign(free.delta) * rng.uniform(0, 1e-3)
            bounds[name] = (cut, cut + 50) if free.delta > 0 else (cut - 50, cut)
        elif kind == 4:
            side = rng.choice([-1, 1])
            a, b = sorted(x[j] + side * rng.uniform(0.01, 20, 2))
            bounds[name] = (a, b)  # x lies outside
        elif kind == 5:
            v = float(np.float32(rng.choice(near)))
            bounds[name] = (v, v)
        else:
            bounds[name] = (-np.inf, x[j] + rng.uniform(-5, 5))
    return bounds


def test_counterfactuals_with_bounds_equal_the_reference(case: Case) -> None:
    rng = np.random.default_rng(11)
    rows = _reference_rows(case, 300, seed=12)
    found = changed = 0
    for x in rows:
        bounds = _random_bounds(case, x, rng)
        found += _same_as_reference(case.ff, x, bounds=bounds)
        changed += counterfactuals(case.ff, x) != counterfactuals(case.ff, x, bounds=bounds)
    assert found >= 150 and changed >= 100  # the bounds do cut


def test_counterfactuals_with_features_equal_the_reference(case: Case) -> None:
    rng = np.random.default_rng(13)
    found = 0
    for x in _reference_rows(case, 60, seed=14):
        k = int(rng.integers(1, len(case.names) + 1))
        names = [str(s) for s in rng.choice(case.names, k, replace=False)]
        once = _same_as_reference(case.ff, x, features=names)
        # Repeats change nothing: the same answers (each checked), so the same count.
        assert _same_as_reference(case.ff, x, features=[*names, names[0]]) == once
        found += once
    assert found >= 60  # of at most 120 (two other targets a row), fewer features moving


@pytest.mark.slow  # far-out rows against the reference search
def test_counterfactuals_far_out_rows_equal_the_reference(case: Case) -> None:
    """Rows far outside the data, where ``|delta|`` rounds to one float64 for many values
    (the lowest value wins, as in the reference), and at float32's ends."""
    found = 0
    tied = []
    lowest = search._lowest_tied

    def spy(ff: FlatForest, row: np.ndarray, j: int, target: int, to: float, bound: object):
        got = lowest(ff, row, j, target, to, bound)  # type: ignore[arg-type]
        tied.append(got != to)
        return got

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(search, "_lowest_tied", spy)
        for i, x in enumerate(case.X[:30]):
            for j in range(len(case.names)):
                for far in (1e17, -1e17, 1e30, -3.3e38, 3.3e38):
                    y = _with(x, j, far * (1 + i / 1000))
                    found += _same_as_reference(case.ff, y)
                    bounds = {case.names[j]: (-1e35, 1e35)}
                    found += _same_as_reference(case.ff, y, bounds=bounds)
    # Ties were looked into, and some moved the answer to a lower value.
    assert found >= 100 and len(tied) >= 50 and sum(tied) >= 10


def _tie_forest(seed: int, n_trees: int) -> FlatForest:
    """Depth-2 trees on 2 features, thresholds on a coarse grid (some a float64 step
    apart: one float32 breakpoint), leaves from decimal distributions whose sums tie in
    exact arithmetic and round differently in different orders."""
    rng = np.random.default_rng(seed)
    grid = np.array([1.0, 1.5, 2.0, 2.5, 3.0, np.nextafter(2.0, 3.0), np.nextafter(1.5, 0.0)])
    palette = np.array(
        [
            [0.1, 0.2, 0.7],
            [0.2, 0.1, 0.7],
            [0.3, 0.3, 0.4],
            [0.7, 0.2, 0.1],
            [0.2, 0.7, 0.1],
            [0.6, 0.3, 0.1],
            [0.3, 0.6, 0.1],
            [0.5, 0.5, 0.0],
            [0.0, 0.5, 0.5],
            [0.4, 0.3, 0.3],
        ]
    )
    left, right, feature, threshold, value, roots = [], [], [], [], [], []
    for _ in range(n_trees):
        o = len(left)
        roots.append(o)
        # 0: root, 1 and 2: inner, 3-6: leaves.
        left += [o + 1, o + 3, o + 5, -1, -1, -1, -1]
        right += [o + 2, o + 4, o + 6, -1, -1, -1, -1]
        feature += [*rng.integers(0, 2, 3).tolist(), -2, -2, -2, -2]
        threshold += [*rng.choice(grid, 3).tolist(), -2.0, -2.0, -2.0, -2.0]
        inner = palette[rng.integers(0, len(palette), 3)]
        value += [*inner, *palette[rng.integers(0, len(palette), 4)]]
    n = len(left)
    return FlatForest(
        children_left=np.array(left),
        children_right=np.array(right),
        feature=np.array(feature),
        threshold=np.array(threshold),
        missing_go_to_left=np.zeros(n, dtype=np.uint8),
        value=np.array(value),
        roots=np.array(roots),
        feature_names=("a", "b"),
        class_names=ACTIONS,
        classes=(0, 1, 2),
        n_trees=n_trees,
    )


@pytest.mark.slow  # 24 forests, each grid row against the reference search
def test_counterfactuals_are_exact_where_sums_tie() -> None:
    """The sweep sums in another order than the exact kernel: where that flips a tie, the
    exact check decides, and the answer still equals the reference's."""
    grid = np.array([0.5, 1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 3.0, 3.5])
    rows = np.array([[a, b] for a in grid for b in grid])
    found = flipped = 0
    for seed in range(24):
        ff = _tie_forest(seed, n_trees=3 + seed % 5)
        for x in rows:
            found += _same_as_reference(ff, x)
            found += _same_as_reference(ff, x, bounds={"a": (1.1, 2.6), "b": (2.0, 9.0)})
            # Where the swept sums' argmax differs from the exact one, verification mattered.
            first, _, total, start, _, _ = kernels._sweep_runs(
                *ff.proba_arrays(), *sweep_index(ff), x.astype(np.float32), np.arange(2)
            )
            for f in range(2):
                j_runs = range(start[f], start[f + 1])
                for r in j_runs:
                    y = x.copy()
                    y[f] = first[r]
                    flipped += int(np.argmax(total[r])) != int(ff.predict(y)[0])
    assert found >= 1000 and flipped >= 10


def test_counterfactuals_default_targets(case: Case) -> None:
    for x in case.X[:20]:
        now = int(case.ff.predict(x)[0])
        many = counterfactuals(case.ff, x)
        assert list(many) == [t for t in range(3) if t != now]
        for t, cf in many.items():
            assert cf == counterfactual(case.ff, x, t)
        assert counterfactuals(case.ff, x, [now]) == {now: None}
        assert counterfactuals(case.ff, x, [2, 0, 2]) == {
            2: counterfactual(case.ff, x, 2),
            0: counterfactual(case.ff, x, 0),
        }
        assert counterfactuals(case.ff, x, []) == {}
        assert counterfactuals(case.ff, x, features=[]) == dict.fromkeys(many)


def test_counterfactuals_take_any_row_layout(case: Case) -> None:
    """Lists, float32 and read-only rows give the same answers, with no new compilation."""
    x = case.X[5].copy()
    want = counterfactuals(case.ff, x)
    n = len(kernels._sweep_counterfactuals.signatures)
    frozen = x.copy()
    frozen.flags.writeable = False
    assert counterfactuals(case.ff, frozen) == want
    assert counterfactuals(case.ff, x.tolist()) == want
    assert counterfactuals(case.ff, x[None, :]) == want
    x32 = x.astype(np.float32)
    assert counterfactuals(case.ff, x32) == counterfactuals(case.ff, x32.astype(np.float64))
    assert len(kernels._sweep_counterfactuals.signatures) == n


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_counterfactuals_check_arguments(case: Case) -> None:
    x = case.X[0]
    with pytest.raises(ValueError, match="target"):
        counterfactuals(case.ff, x, [0, 3])
    with pytest.raises(ValueError, match="target"):
        counterfactuals(case.ff, x, [0.5])
    with pytest.raises(ValueError, match="unknown feature"):
        counterfactuals(case.ff, x, bounds={"speed": (0.0, 1.0)})
    for _ in range(2):  # a refusal is not remembered as an answer
        with pytest.raises(ValueError, match="lo <= hi"):  # even where it cuts nothing
            counterfactuals(case.ff, x, features=["d"], bounds={"ego_vx": (5.0, 1.0)})
    with pytest.raises(ValueError, match="finite"):
        counterfactuals(case.ff, _with(x, 0, np.nan))
    with pytest.raises(ValueError, match="values"):
        counterfactuals(case.ff, x[:-1])
    with pytest.raises(ValueError, match="infinite") as err:
        counterfactuals(case.ff, _with(x, 0, 1e39))  # finite, but not as a float32
    with pytest.raises(ValueError, match="infinite") as ref:
        counterfactual_reference(case.ff, _with(x, 0, 1e39), 0)
    assert str(err.value) == str(ref.value)


# -- persistence ----------------------------------------------------------------------------


def _npz_arrays(ff: FlatForest) -> dict[str, np.ndarray]:
    return {
        "format": np.asarray(forest.NPZ_FORMAT),
        "children_left": ff.children_left,
        "children_right": ff.children_right,
        "feature": ff.feature,
        "threshold": ff.threshold,
        "missing_go_to_left": ff.missing_go_to_left,
        "value": ff.value,
        "roots": ff.roots,
        "feature_names": np.asarray(ff.feature_names),
        "class_names": np.asarray(ff.class_names),
        "classes": np.asarray(ff.classes),
    }


def test_npz_round_trip(case: Case, tmp_path: Path) -> None:
    path = case.ff.save_npz(tmp_path / "forest.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["forest.npz"]  # no temporary left
    back = FlatForest.load_npz(path)
    assert back.feature_names == case.ff.feature_names and back.class_names == ACTIONS
    assert back.classes == case.ff.classes and back.n_trees == case.ff.n_trees
    np.testing.assert_array_equal(back.proba(case.X), case.ff.proba(case.X))
    with np.load(path, allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)


class _Boom:
    """Unpickling this would create a marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (Path.touch, (self.marker,))


def test_npz_with_object_array_is_refused(case: Case, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    arrays = _npz_arrays(case.ff)
    arrays["feature_names"] = np.array([_Boom(marker), "x"], dtype=object)
    np.savez(tmp_path / "evil.npz", **arrays)  # np.savez pickles object arrays
    with pytest.raises(ValueError, match="not a valid FlatForest file"):
        FlatForest.load_npz(tmp_path / "evil.npz")
    assert not marker.exists()


def test_damaged_npz_is_refused(case: Case, tmp_path: Path) -> None:
    good = case.ff.save_npz(tmp_path / "good.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a valid FlatForest file"):
        FlatForest.load_npz(cut)

    arrays = _npz_arrays(case.ff)
    left = arrays["children_left"].copy()
    left[0] = len(left) + 5  # a child outside the arrays would crash the kernel
    np.savez(tmp_path / "oob.npz", **{**arrays, "children_left": left})
    with pytest.raises(ValueError, match="child index"):
        FlatForest.load_npz(tmp_path / "oob.npz")

    loop = arrays["children_left"].copy()
    inner = int(np.nonzero(loop != -1)[0][1])
    loop[inner] = 0  # back to the root: an endless walk
    np.savez(tmp_path / "loop.npz", **{**arrays, "children_left": loop})
    with pytest.raises(ValueError, match="child index"):
        FlatForest.load_npz(tmp_path / "loop.npz")

    np.savez(tmp_path / "short.npz", **{**arrays, "threshold": arrays["threshold"][:-1]})
    with pytest.raises(ValueError, match="threshold"):
        FlatForest.load_npz(tmp_path / "short.npz")

    del arrays["value"]
    np.savez(tmp_path / "missing.npz", **arrays)
    with pytest.raises(ValueError, match="missing arrays"):
        FlatForest.load_npz(tmp_path / "missing.npz")


def test_skops_round_trip(case: Case, tmp_path: Path) -> None:
    path = save_skops(case.rf, tmp_path / "rf.skops")
    assert [p.name for p in tmp_path.iterdir()] == ["rf.skops"]
    back = load_skops(path)
    np.testing.assert_array_equal(back.predict_proba(case.X), case.rf.predict_proba(case.X))
    again = FlatForest.from_sklearn(back, case.names, ACTIONS)
    np.testing.assert_array_equal(again.proba(case.X), case.ff.proba(case.X))


class Gadget:
    """A type no allow-list knows; building it would leave a marker file."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __setstate__(self, state: dict[str, str]) -> None:
        Path(state["marker"]).touch()
        self.__dict__.update(state)


def test_skops_with_unexpected_type_is_refused(case: Case, tmp_path: Path) -> None:
    marker = tmp_path / "built"
    path = tmp_path / "mixed.skops"
    sio.dump({"rf": case.rf, "extra": Gadget(str(marker))}, path)
    with pytest.raises(ValueError, match=r"Gadget.*will not be loaded"):
        load_skops(path)
    assert not marker.exists()


def test_skops_that_is_not_a_forest_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "dict.skops"
    sio.dump({"a": 1}, path)
    with pytest.raises(ValueError, match="not a fitted RandomForestClassifier"):
        load_skops(path)
    junk = tmp_path / "junk.skops"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable skops file"):
        load_skops(junk)
