"""Sampled Shapley values and exact group values, against independent oracles: exact
enumeration, a float64 brute force over the groups, and shap's PermutationExplainer."""

from __future__ import annotations

import itertools
from math import factorial

import numpy as np
import pytest
import torch

from analyzer.sampling import PermutationSampler
from analyzer.shapley import MLPShapley
from recorder.qnet import QNetwork


def network(sizes: tuple[int, ...], seed: int = 0) -> QNetwork:
    torch.manual_seed(seed)
    net = QNetwork(sizes)
    with torch.no_grad():
        for layer in net.linears():  # wider weights: a clearly non-linear function
            layer.weight.mul_(2.0)
    return net


def forward64(net: QNetwork, x: np.ndarray) -> np.ndarray:
    """The network in float64 numpy: an oracle independent of both kernels."""
    h = np.asarray(x, dtype=np.float64)
    layers = net.linears()
    for i, layer in enumerate(layers):
        h = h @ layer.weight.detach().double().numpy().T + layer.bias.detach().double().numpy()
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h


@pytest.fixture(scope="module")
def case() -> tuple:
    rng = np.random.default_rng(0)
    net = network((8, 32, 32, 3))
    bg = rng.normal(size=(40, 8))
    x = rng.normal(size=(25, 8))
    exact = MLPShapley(net.linears(), bg).explain(x)
    return net, bg, x, exact


def test_sampled_values_lie_within_their_errors(case: tuple) -> None:
    net, bg, x, exact = case
    s = PermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=6).explain(x)
    z = np.abs(s.values - exact.values) / s.se
    assert np.mean(z < 3.0) >= 0.9, f"only {np.mean(z < 3):.2%} within 3 standard errors"
    assert s.residual() < 1e-9  # efficiency holds whatever was sampled
    assert (s.rounds == 6).all()


def test_errors_shrink_like_one_over_sqrt_n(case: tuple) -> None:
    net, bg, x, exact = case
    rmse, se = [], []
    for rounds in (4, 16, 64):
        s = PermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=rounds).explain(x)
        rmse.append(float(np.sqrt(np.mean((s.values - exact.values) ** 2))))
        se.append(float(np.sqrt(np.mean(s.se**2))))
    for i in range(2):  # 4x the rounds: half the error, for the errors and their estimates
        assert 1.5 < rmse[i] / rmse[i + 1] < 2.7, rmse
        assert 1.6 < se[i] / se[i + 1] < 2.5, se
    assert 0.7 < rmse[-1] / se[-1] < 1.4  # the standard error estimates the real error


def test_stops_at_the_tolerance_or_the_cap(case: tuple) -> None:
    net, bg, x, _ = case
    loose = PermutationSampler(net.linears(), bg, tolerance=1.0, max_rounds=50).explain(x)
    assert (loose.rounds == 2).all()
    tol = 0.02
    s = PermutationSampler(net.linears(), bg, tolerance=tol, max_rounds=50).explain(x)
    done = s.rounds < 50
    assert done.any()
    assert (s.se[done].reshape(done.sum(), -1).max(axis=1) <= tol).all()
    capped = PermutationSampler(net.linears(), bg, tolerance=1e-9, max_rounds=4).explain(x)
    assert (capped.rounds == 4).all() and capped.residual() < 1e-9


def test_seeded_and_batch_invariant(case: tuple) -> None:
    net, bg, x, _ = case
    a = PermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=4, seed=1)
    whole = a.explain(x)
    assert np.array_equal(whole.values, a.explain(x).values)
    alone = np.concatenate([a.explain(x[i : i + 1]).values for i in range(5)])
    assert np.array_equal(alone, whole.values[:5])
    assert np.array_equal(a.explain(x, workers=2).values, whole.values)
    other = PermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=4, seed=2)
    assert not np.array_equal(other.explain(x).values, whole.values)


def test_dummy_features_get_exactly_zero() -> None:
    rng = np.random.default_rng(1)
    net = network((6, 16, 16, 2))
    bg = rng.normal(size=(30, 6))
    x = rng.normal(size=(10, 6))
    bg[:, 2] = x[:, 2] = 1.0  # a presence flag that is always 1
    s = PermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=4).explain(x)
    assert (s.values[:, :, 2] == 0.0).all() and (s.se[:, :, 2] == 0.0).all()
    assert s.residual() < 1e-9


def test_agrees_with_shap_permutation_explainer() -> None:
    import shap

    rng = np.random.default_rng(2)
    net = network((6, 24, 24, 2), seed=3)
    bg = rng.normal(size=(20, 6))
    x = rng.normal(size=(4, 6))
    ours = PermutationSampler(net.linears(), bg, tolerance=0.0, max_rounds=40).explain(x)

    def f(z: np.ndarray) -> np.ndarray:
        return net.q_values(np.asarray(z, dtype=np.float32)).astype(np.float64)

    masker = shap.maskers.Independent(bg, max_samples=len(bg))
    theirs = shap.explainers.Permutation(f, masker, seed=0)(x, max_evals=6000)
    values = np.transpose(theirs.values, (0, 2, 1))  # (n, M, A) -> (n, A, M)
    diff = np.abs(ours.values - values)
    scale = np.abs(values).max()
    assert np.mean(diff <= 3 * ours.se + 0.01 * scale) >= 0.9
    np.testing.assert_allclose(theirs.base_values[0], ours.base, atol=1e-6)


def brute_force_groups(
    net: QNetwork, x: np.ndarray, bg: np.ndarray, groups: list[list[int]]
) -> np.ndarray:
    """Shapley values of a game whose players are the groups, from the definition."""
    g = len(groups)
    out = np.zeros((len(x), forward64(net, bg[:1]).shape[1], g))
    for r, xr in enumerate(x):

        def v(coalition: tuple[int, ...], xr: np.ndarray = xr) -> np.ndarray:
            mixed = bg.copy()
            for k in coalition:
                mixed[:, groups[k]] = xr[groups[k]]
            return forward64(net, mixed).mean(axis=0)

        for i in range(g):
            others = [k for k in range(g) if k != i]
            for size in range(g):
                for s in itertools.combinations(others, size):
                    w = factorial(size) * factorial(g - size - 1) / factorial(g)
                    out[r, :, i] += w * (v((*s, i)) - v(s))
    return out


def test_group_values_equal_a_brute_force(case: tuple) -> None:
    net, bg, x, _ = case
    groups = [[0, 1], [2], [3, 4, 5], [6, 7]]
    e = MLPShapley(net.linears(), bg).explain_groups(x[:8], groups, interactions=True)
    np.testing.assert_allclose(e.values, brute_force_groups(net, x[:8], bg, groups), atol=1e-5)
    assert e.residual() < 1e-12
    np.testing.assert_allclose(e.interactions.sum(axis=3), e.values, atol=1e-12)
    singletons = MLPShapley(net.linears(), bg).explain_groups(x[:8], [[j] for j in range(8)])
    np.testing.assert_allclose(
        singletons.values, MLPShapley(net.linears(), bg).explain(x[:8]).values, atol=1e-12
    )


def test_groups_must_partition_the_features(case: tuple) -> None:
    net, bg, x, _ = case
    ex = MLPShapley(net.linears(), bg)
    with pytest.raises(ValueError, match="exactly once"):
        ex.explain_groups(x, [[0, 1], [1, 2, 3, 4, 5, 6, 7]])
    with pytest.raises(ValueError, match="exactly once"):
        ex.explain_groups(x, [[0, 1, 2, 3, 4, 5, 6]])


def test_beyond_14_features_exact_enumeration_points_to_sampling() -> None:
    net = network((20, 8, 3))
    ex = MLPShapley(net.linears(), np.zeros((2, 20)))
    with pytest.raises(ValueError, match="--shap sampled"):
        ex.explain(np.ones((1, 20)))
    g = ex.explain_groups(np.ones((3, 20)), [list(range(i, i + 4)) for i in range(0, 20, 4)])
    assert g.values.shape == (3, 3, 5) and g.residual() < 1e-12


def test_same_bits_on_one_or_two_blas_threads(case: tuple) -> None:
    net, bg, x, _ = case
    one = PermutationSampler(net.linears(), bg, max_rounds=4, blas_threads=1).explain(x)
    two = PermutationSampler(net.linears(), bg, max_rounds=4, blas_threads=2).explain(x)
    assert np.array_equal(one.values, two.values) and np.array_equal(one.se, two.se)


def test_dense_group_values_equal_a_brute_force(case: tuple) -> None:
    """The sampler's own enumeration of the groups (one GEMM a layer, for wide networks)
    against the definition, and its values sum with the shared base to f(x)."""
    net, bg, x, _ = case
    groups = [[0, 1], [2], [3, 4, 5], [6, 7]]
    sampler = PermutationSampler(net.linears(), bg)
    values, inter = sampler.explain_groups(x[:8], groups, interactions=True)
    np.testing.assert_allclose(values, brute_force_groups(net, x[:8], bg, groups), atol=1e-5)
    f = net.q_values(x[:8].astype(np.float32)).astype(np.float64)
    assert np.abs(sampler.base[None] + values.sum(axis=2) - f).max() < 1e-12
    np.testing.assert_allclose(inter.sum(axis=3), values, atol=1e-12)
    alone = np.concatenate([sampler.explain_groups(x[i : i + 1], groups)[0] for i in range(3)])
    assert np.array_equal(alone, values[:3])


def test_rounds_on_two_threads_give_the_same_bits(case: tuple) -> None:
    """The service computes a lone state's pairs of rounds at once; the analyzer one
    after the other."""
    from concurrent.futures import ThreadPoolExecutor

    net, bg, x, _ = case
    sampler = PermutationSampler(net.linears(), bg, tolerance=0.01, max_rounds=20)
    with ThreadPoolExecutor(2) as pool:
        for i in range(4):
            a = sampler.explain(x[i : i + 1])
            b = sampler.explain(x[i : i + 1], round_pool=pool)
            assert np.array_equal(a.values, b.values) and np.array_equal(a.se, b.se)
            assert a.rounds[0] == b.rounds[0] and a.rounds[0] % 2 == 0
    with pytest.raises(ValueError, match="even"):
        PermutationSampler(net.linears(), bg, max_rounds=5)


def test_group_halves_on_two_threads_give_the_same_bits(case: tuple) -> None:
    from concurrent.futures import ThreadPoolExecutor

    net, bg, x, _ = case
    groups = [[0, 1], [2], [3, 4, 5], [6, 7]]
    sampler = PermutationSampler(net.linears(), bg)
    with ThreadPoolExecutor(2) as pool:
        for i in range(3):
            a, _ = sampler.explain_groups(x[i : i + 1], groups)
            b, _ = sampler.explain_groups(x[i : i + 1], groups, pool=pool)
            assert np.array_equal(a, b)
