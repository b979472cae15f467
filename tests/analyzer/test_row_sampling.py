"""The default sampled estimator (row-wise walks and standard errors) against exact
enumeration (float64), against the baseline it replaces, and its errors against the
errors they claim to bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from analyzer.explainer import ESTIMATORS, Explainer, estimator_class, estimator_named
from analyzer.row_sampling import ROW_WALKS, RowPermutationSampler, row_se
from analyzer.sampling import MIN_ROUNDS, PermutationSampler
from analyzer.shapley import MLPShapley
from tests.analyzer.oracles import exact_values, mlp64, trained
from tests.analyzer.test_sampling import network, shares


@pytest.fixture(scope="module")
def case() -> tuple:
    rng = np.random.default_rng(0)
    net = network((8, 32, 32, 3))
    bg = rng.normal(size=(40, 8))
    x = rng.normal(size=(25, 8))
    bg[:15, 3] = x[:, 3] = 0.5  # feature 3 is a dummy in 15 of the 40 rows
    bg[:, 6] = x[:, 6] = -1.0  # and feature 6 in every row
    exact = MLPShapley(net.linears(), bg).explain(x)
    return net, bg, x, exact


def test_values_lie_within_their_errors_and_add_up(case: tuple) -> None:
    net, bg, x, exact = case
    s = RowPermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=8).explain(x)
    z = np.abs(s.values - exact.values)[s.se > 0] / s.se[s.se > 0]
    assert np.mean(z <= 3.0) >= 0.97, f"only {np.mean(z <= 3):.2%} within 3 standard errors"
    assert s.residual() < 1e-9  # efficiency, whatever was sampled
    assert (s.values[:, :, 6] == 0).all() and (s.se[:, :, 6] == 0).all()
    assert (s.rounds == 8).all() and not s.reached.any()  # tolerance 0: always the cap


def test_each_rows_dummies_cost_no_evaluation(case: tuple) -> None:
    """A row walks its live players only: 2 (m_b - 1) rows a round, not 2 (M - 1)."""
    net, bg, x, _ = case
    sampler = RowPermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=4)
    live = (x[:, None, :] != bg[None]).sum(axis=2)  # (n, B): m_b for each state and row
    expected = len(x) + 4 * 2 * int(np.maximum(live - 1, 0).sum())
    assert sampler.explain(x).evaluations == expected
    baseline = PermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=4, min_rounds=4)
    assert baseline.explain(x).evaluations == len(x) * (1 + 4 * 2 * 40 * (7 - 1)) > expected


def test_a_row_with_one_live_player_gives_it_its_whole_difference() -> None:
    net = network((4, 16, 2), seed=2)
    x = np.array([[0.3, -1.0, 2.0, 0.5]])
    bg = np.array([[0.3, -1.0, 2.0, 1.5]])  # one row, one live player: exact, SE 0
    s = RowPermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=2).explain(x)
    np.testing.assert_allclose(s.values[0, :, 3], s.output[0] - s.base, atol=1e-12)
    assert (s.values[0, :, :3] == 0).all() and (s.se == 0).all()


def test_seeded_and_the_same_bits_in_any_batch(case: tuple) -> None:
    from concurrent.futures import ThreadPoolExecutor

    net, bg, x, _ = case
    a = RowPermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=4, seed=1)
    whole = a.explain(x)
    alone = np.concatenate([a.explain(x[i : i + 1]).values for i in range(5)])
    assert np.array_equal(alone, whole.values[:5])
    assert np.array_equal(a.explain(x, workers=2).values, whole.values)
    with ThreadPoolExecutor(2) as pool:
        paired = a.explain(x[:3], round_pool=pool)
    assert np.array_equal(paired.values, whole.values[:3])
    assert np.array_equal(paired.se, whole.se[:3])
    other = RowPermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=4, seed=2)
    assert not np.array_equal(other.explain(x).values, whole.values)


def test_the_least_rounds_follow_the_backgrounds_effective_rows() -> None:
    net = network((3, 8, 2))
    rng = np.random.default_rng(0)

    def least(rows: int, weights: np.ndarray | None = None) -> int:
        bg = rng.normal(size=(rows, 3))
        return RowPermutationSampler(net.linears(), bg, weights).min_rounds

    assert least(100) == 2 and least(ROW_WALKS // 2) == 2
    assert least(10) == 8 and least(1) == MIN_ROUNDS  # one row: whole rounds, as the baseline
    heavy = np.r_[np.full(4, 0.24), np.full(96, 0.04 / 96)]  # 100 rows, about 4 effective
    assert least(100, heavy) == MIN_ROUNDS
    assert PermutationSampler(net.linears(), rng.normal(size=(100, 3))).min_rounds == MIN_ROUNDS


def test_a_target_se_stops_each_state_or_flags_it(case: tuple) -> None:
    net, bg, x, _ = case
    sampler = RowPermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=40)
    loose = sampler.explain(x, tolerance=10.0)
    assert (loose.rounds == sampler.min_rounds).all() and loose.reached.all()
    tight = sampler.explain(x, tolerance=0.01)
    assert tight.tolerance == 0.01 and (tight.rounds > loose.rounds).any()
    largest = tight.se.reshape(len(x), -1).max(axis=1)
    assert np.array_equal(tight.reached, largest <= 0.01) and tight.reached.all()
    assert (tight.rounds[tight.rounds > sampler.min_rounds] < 40).all()
    unreachable = sampler.explain(x[:3], tolerance=1e-9)
    assert (unreachable.rounds == 40).all() and not unreachable.reached.any()
    with pytest.raises(ValueError, match=">= 0"):
        sampler.explain(x[:1], tolerance=float("nan"))


def test_row_se_is_the_stratified_variance() -> None:
    """Two rows, hand-worked: V = sum w^2 s^2 / R, Satterthwaite nu, Student-t c(nu)."""
    from scipy.stats import norm, t

    mean = np.array([1.0, 3.0]).reshape(2, 1, 1)
    var = np.array([4.0, 1.0]).reshape(2, 1, 1)
    w, r = np.array([0.25, 0.75]), 4
    phi, se = row_se(mean, var, w, r, floor=0.0)
    terms = np.array([0.25**2 * 4 / 4, 0.75**2 * 1 / 4])
    nu = terms.sum() ** 2 / (terms**2).sum() * (r - 1)
    assert phi[0, 0] == pytest.approx(0.25 + 2.25)
    c = t.ppf(0.975, nu) / norm.ppf(0.975)
    assert se[0, 0] == pytest.approx(np.sqrt(terms.sum()) * c, rel=1e-12)


def test_estimators_by_name() -> None:
    assert estimator_class("row-permutation") is RowPermutationSampler
    assert estimator_class("permutation") is PermutationSampler
    with pytest.raises(ValueError, match="row-permutation, permutation"):
        estimator_class("kernel")
    assert estimator_named("rounds-t/1") == "permutation"
    assert estimator_named("row-permutation/1") == "row-permutation"
    assert estimator_named(None) is None and set(ESTIMATORS) == {"row-permutation", "permutation"}


def test_the_explainer_reports_the_sampled_cost(case: tuple) -> None:
    net, bg, x, _ = case
    ex = Explainer(net.linears(), bg, None, method="groups", groups=[[0, 1, 2, 3], [4, 5, 6, 7]])
    e = ex.explain(x[:4], target_se=0.5)
    s = ex.sampler
    assert isinstance(s, RowPermutationSampler)
    alone = s.explain(x[:4], tolerance=0.5)
    assert e.sampled_evaluations == alone.evaluations < e.evaluations  # groups excluded
    assert e.sampled_seconds > 0 and e.target_se == 0.5
    assert e.reached is not None and np.array_equal(e.reached, alone.reached)
    assert np.array_equal(e.values, alone.values)


def test_the_mean_squared_error_is_the_baselines_at_equal_rounds(case: tuple) -> None:
    """Same walks, so the same variance a round; the row-wise SE estimates it."""
    net, bg, x, exact = case
    errors = {}
    for cls in (PermutationSampler, RowPermutationSampler):
        s = cls(net.linears(), bg, tolerance=0.0, max_rounds=16, min_rounds=16).explain(x)
        errors[cls] = float(np.mean((s.values - exact.values) ** 2))
        ok = s.se > 0
        if cls is RowPermutationSampler:
            rmse = np.sqrt(np.mean((s.values - exact.values)[ok] ** 2))
            assert 0.7 < rmse / np.sqrt(np.mean(s.se[ok] ** 2)) < 1.4
    assert 0.6 < errors[RowPermutationSampler] / errors[PermutationSampler] < 1.6


# -- calibration ---------------------------------------------------------------------------


def highway_like(rows: int, rng: np.random.Generator) -> np.ndarray:
    """``rows`` states of 2 Kinematics rows x 7 features (presence, x, y, vx, vy, cos_h,
    sin_h), normalised as highway-env does, with absent cars' rows all 0: many features
    are equal in a state and a background row (each row's own dummies)."""
    out = np.zeros((rows, 14))
    out[:, 0], out[:, 5] = 1.0, 1.0  # the ego is present and heads along the road
    out[:, 1] = 1.0
    out[:, 2] = rng.choice([0.0, 0.25, 0.5, 0.75], rows)
    out[:, 3] = rng.normal(0.3, 0.05, rows)
    present = rng.random(rows) < 0.7
    out[present, 7] = 1.0
    out[present, 8] = rng.uniform(-0.2, 0.5, present.sum())
    out[present, 9] = rng.choice([-0.25, 0.0, 0.25], present.sum())
    out[present, 10] = rng.normal(0.0, 0.05, present.sum())
    out[present, 12] = 1.0
    return out


@pytest.mark.slow  # trains the calibration nets and enumerates their exact values
def test_standard_errors_cover_the_exact_values(calibration_cases: list[tuple]) -> None:
    """Issue #37's goal on the four trained networks (ReLU, Tanh, ELU, LeakyReLU; 10-24
    background rows, uneven weights): at least 94% within 2 SE and 99% within 3, with the
    analyzer's defaults, as the baseline reaches with its 16 rounds."""
    for layers, activation, x, bg, w, truth, tol in calibration_cases:
        s = RowPermutationSampler(layers, bg, w, tolerance=tol, activation=activation).explain(x)
        two, three = shares(s.values, s.se, truth)
        assert two >= 0.94 and three >= 0.99, (activation, two, three)
        assert s.residual() < 1e-9


@pytest.mark.slow  # enumerates exact values over 100 background rows
@pytest.mark.parametrize("activation", ["relu", "tanh", "elu", "leaky_relu"])
def test_two_rounds_are_calibrated_over_a_hundred_rows(activation: str) -> None:
    """With the default background (100 equal rows) a state may stop after 2 rounds: the
    SEs must hold there, on every activation."""
    layers = trained((8, 48, 48, 4), activation, seed=3)
    rng = np.random.default_rng(5)
    x, bg = rng.normal(size=(100, 8)), rng.normal(size=(100, 8))
    truth = exact_values(mlp64(layers, activation), x, bg)
    sampler = RowPermutationSampler(layers, bg, tolerance=0.0, max_rounds=2, activation=activation)
    s = sampler.explain(x)
    two, three = shares(s.values, s.se, truth)
    assert (s.rounds == 2).all() and two >= 0.94 and three >= 0.99, (two, three)


@pytest.mark.slow  # enumerates exact values of 14 features over 100 rows
def test_the_quickstart_shaped_case_is_calibrated() -> None:
    """14 features laid out as highway-env's Kinematics (2 cars x 7), 100 background rows
    of the same kind: per-row dummies everywhere, stopped by the default tolerance."""
    rng = np.random.default_rng(11)
    torch.manual_seed(4)
    layers = [torch.nn.Linear(14, 64), torch.nn.Linear(64, 64), torch.nn.Linear(64, 5)]
    for layer in layers:
        layer.weight.data *= 3.0  # clearly non-additive on these small inputs
    bg, x = highway_like(100, rng), highway_like(40, rng)
    f = mlp64(layers, "relu")
    q = f(x)
    tol = 0.01 * float(q.max() - q.min())
    exact = MLPShapley(layers, bg.astype(np.float32).astype(np.float64), dtype=np.float64).explain(
        x.astype(np.float32).astype(np.float64)
    )
    s = RowPermutationSampler(layers, bg, tolerance=tol).explain(x)
    two, three = shares(s.values, s.se, exact.values)
    assert two >= 0.94 and three >= 0.99, (two, three)
    base = PermutationSampler(layers, bg, tolerance=tol).explain(x)
    assert s.evaluations < base.evaluations  # fewer rows for the same tolerance
