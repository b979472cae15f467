"""Exact SHAP against shap's own explainers and a float64 brute force; its invariants."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from analyzer.shapley import (
    MLPShapley,
    coalitions,
    interaction_matrix,
    shapley_matrix,
)
from recorder.qnet import load_qnet
from tests.analyzer.oracles import brute_force, torch_relu_net

LO = np.array([0.0, 0.0, -1.0, 0.0, -1.0])
HI = np.array([60.0, 30.0, 1.0, 30.0, 1.0])


@pytest.fixture(scope="module")
def qnet(paper_model):
    return load_qnet(paper_model).qnet


@pytest.fixture(scope="module")
def general():
    """States and background in which all 5 features vary: no dummies."""
    rng = np.random.default_rng(0)
    return rng.uniform(LO, HI, (40, 5)), rng.uniform(LO, HI, (100, 5))


def f64(qnet):
    """The Q-network in float64 torch: an oracle outside our arithmetic."""
    return torch_relu_net(qnet, torch.float64)


def f32(qnet):
    def f(z: np.ndarray) -> np.ndarray:
        return qnet.outputs(np.asarray(z, dtype=np.float32)).astype(np.float64)

    return f


def test_weight_matrices() -> None:
    for m in range(1, 7):
        c = shapley_matrix(m)
        # efficiency: sum_i phi_i = v(all) - v(empty) for any v
        total = c.sum(axis=0)
        expected = np.zeros(2**m)
        expected[-1], expected[0] = 1.0, -1.0
        np.testing.assert_allclose(total, expected, atol=1e-12)
        inter = interaction_matrix(m)
        np.testing.assert_allclose(inter.sum(axis=1), c, atol=1e-12)  # rows sum to phi
        np.testing.assert_allclose(inter, inter.transpose(1, 0, 2), atol=1e-12)  # symmetric
    assert coalitions(3).tolist()[5] == [True, False, True]


def test_matches_kernel_explainer(qnet, general) -> None:
    import shap

    x, bg = general
    ours = MLPShapley(qnet.linears(), bg).explain(x[:10])
    kernel = shap.KernelExplainer(f32(qnet), bg)
    ref = np.asarray(kernel.shap_values(x[:10], silent=True))  # (n, M, A) in shap 0.51
    ref = ref.transpose(0, 2, 1) if ref.shape == (10, 5, 3) else np.moveaxis(ref, 0, 1)
    np.testing.assert_allclose(ours.values, ref, atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.base, np.asarray(kernel.expected_value), atol=1e-5)


@pytest.mark.slow  # shap's exact explainer
def test_matches_exact_explainer(qnet, general) -> None:
    import shap

    x, bg = general
    ours = MLPShapley(qnet.linears(), bg).explain(x)
    masker = shap.maskers.Independent(bg, max_samples=len(bg))
    exact = shap.explainers.Exact(f32(qnet), masker)(x)
    np.testing.assert_allclose(ours.values, exact.values.transpose(0, 2, 1), atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.base, exact.base_values[0], atol=1e-5)


def test_matches_float64_brute_force_with_interactions(qnet, general) -> None:
    x, bg = general
    ours = MLPShapley(qnet.linears(), bg).explain(x[:6], interactions=True)
    phi, inter, base = brute_force(f64(qnet), x[:6], bg)
    np.testing.assert_allclose(ours.values, phi, atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.interactions, inter, atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.base, base, atol=1e-5)
    # rows of the interaction matrix sum to phi; the matrix is symmetric
    np.testing.assert_allclose(ours.interactions.sum(-1), ours.values, atol=1e-12)
    np.testing.assert_allclose(ours.interactions, ours.interactions.swapaxes(2, 3), atol=1e-12)


def test_float64_mode_is_exact_to_1e_10(qnet, general) -> None:
    x, bg = general
    ours = MLPShapley(qnet.linears(), bg, dtype=np.float64).explain(x[:4], interactions=True)
    phi, inter, _ = brute_force(f64(qnet), x[:4], bg)
    np.testing.assert_allclose(ours.values, phi, atol=1e-10, rtol=0)
    np.testing.assert_allclose(ours.interactions, inter, atol=1e-10, rtol=0)


def test_weighted_background(qnet, general) -> None:
    x, bg = general
    w = np.random.default_rng(1).uniform(0.1, 2.0, len(bg))
    ours = MLPShapley(qnet.linears(), bg, w).explain(x[:4], interactions=True)
    phi, inter, base = brute_force(f64(qnet), x[:4], bg, w)
    np.testing.assert_allclose(ours.values, phi, atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.interactions, inter, atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.base, base, atol=1e-5)


def test_efficiency_on_every_row(qnet, general) -> None:
    x, bg = general
    exp = MLPShapley(qnet.linears(), bg).explain(x)
    q = qnet.outputs(x.astype(np.float32)).astype(np.float64)
    np.testing.assert_allclose(exp.base[None] + exp.values.sum(2), q, atol=1e-5)
    assert exp.residual() < 1e-10  # f(x) itself is the full coalition


def test_dummy_features_get_exactly_zero_and_cost_nothing(qnet, general) -> None:
    x, bg = general
    x, bg = x.copy(), bg.copy()
    x[:, 2] = bg[:, 2] = 0.0  # ego_vy on one lane
    x[:, 4] = bg[:, 4] = 0.0
    exp = MLPShapley(qnet.linears(), bg).explain(x, interactions=True)
    assert np.all(exp.values[:, :, [2, 4]] == 0.0)
    assert np.all(exp.interactions[:, :, [2, 4], :] == 0.0)
    assert np.all(exp.interactions[:, :, :, [2, 4]] == 0.0)
    # 3 live features: 2^3 - 2 coalitions need the background, instead of 2^5 - 2
    assert exp.evaluations == len(x) * (1 + (2**3 - 2) * len(bg))
    phi, inter, _ = brute_force(f64(qnet), x[:3], bg)
    np.testing.assert_allclose(exp.values[:3], phi, atol=1e-5)
    np.testing.assert_allclose(exp.interactions[:3], inter, atol=1e-5)


def test_per_state_dummies(qnet) -> None:
    """A feature can be a dummy for one state and not another (a one-row reference)."""
    ref = np.array([[20.0, 20.0, 0.0, 20.0, 0.0]])
    x = np.array([[15.0, 20.0, 0.0, 22.0, 0.0], [15.0, 25.0, 0.0, 20.0, 0.0]])
    exp = MLPShapley(qnet.linears(), ref).explain(x)
    assert exp.values[0, :, 1].tolist() == [0.0, 0.0, 0.0]  # ego_vx equals the reference
    assert exp.values[1, :, 3].tolist() == [0.0, 0.0, 0.0]  # front_vx equals the reference
    phi, _, _ = brute_force(f64(qnet), x, ref)
    np.testing.assert_allclose(exp.values, phi, atol=1e-5)


def test_thread_count_does_not_change_a_bit(qnet, general) -> None:
    from threadpoolctl import threadpool_limits

    x, bg = general
    with threadpool_limits(1, user_api="blas"):
        a = MLPShapley(qnet.linears(), bg).explain(x, interactions=True)
    with threadpool_limits(2, user_api="blas"):
        b = MLPShapley(qnet.linears(), bg).explain(x, interactions=True)
    assert np.array_equal(a.values, b.values) and np.array_equal(a.interactions, b.interactions)


@pytest.mark.parametrize("chunk", [1, 3, 5, 16])
def test_batch_invariant(qnet, general, chunk: int) -> None:
    """A state's values are the same bits alone, in any chunk, in any position."""
    x, bg = general
    ref = MLPShapley(qnet.linears(), bg, chunk=8).explain(x, interactions=True)
    perm = np.random.default_rng(chunk).permutation(len(x))
    got = MLPShapley(qnet.linears(), bg, chunk=chunk).explain(x[perm], interactions=True)
    inv = np.argsort(perm)
    assert np.array_equal(got.values[inv], ref.values)
    assert np.array_equal(got.interactions[inv], ref.interactions)
    alone = MLPShapley(qnet.linears(), bg).explain(x[3:4])
    assert np.array_equal(alone.values[0], ref.values[3])


def test_full_coalition_is_the_q_network(qnet, general) -> None:
    x, bg = general
    exp = MLPShapley(qnet.linears(), bg).explain(x)
    assert np.array_equal(exp.output, qnet.outputs(x.astype(np.float32)).astype(np.float64))


def test_same_inputs_same_bits(qnet, general) -> None:
    x, bg = general
    a = MLPShapley(qnet.linears(), bg).explain(x, interactions=True)
    b = MLPShapley(qnet.linears(), bg).explain(x, interactions=True)
    assert np.array_equal(a.values, b.values) and np.array_equal(a.interactions, b.interactions)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"background": np.zeros((0, 5))}, "at least one row"),
        ({"background": np.zeros((3, 4))}, r"\(B, 5\)"),
        ({"background": np.zeros((3, 5)), "weights": np.array([1.0, -1.0, 1.0])}, ">= 0"),
    ],
)
def test_bad_background(qnet, kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        MLPShapley(qnet.linears(), **kwargs)


def test_bad_states(qnet, general) -> None:
    _, bg = general
    ex = MLPShapley(qnet.linears(), bg)
    with pytest.raises(ValueError, match="finite"):
        ex.explain(np.full((1, 5), np.nan))
    with pytest.raises(ValueError, match=r"\(n, 5\)"):
        ex.explain(np.zeros((2, 3)))


def test_blas_thread_count_does_not_change_a_bit(qnet, general) -> None:
    from threadpoolctl import threadpool_limits

    x, bg = general
    with threadpool_limits(1, user_api="blas"):
        a = MLPShapley(qnet.linears(), bg).explain(x, interactions=True)
    with threadpool_limits(2, user_api="blas"):
        b = MLPShapley(qnet.linears(), bg).explain(x, interactions=True)
    assert np.array_equal(a.values, b.values) and np.array_equal(a.interactions, b.interactions)


def test_workers_do_not_change_a_bit(qnet, general) -> None:
    x, bg = general
    one = MLPShapley(qnet.linears(), bg, chunk=4).explain(x, interactions=True)
    two = MLPShapley(qnet.linears(), bg, chunk=4).explain(x, interactions=True, workers=2)
    assert np.array_equal(one.values, two.values)
    assert np.array_equal(one.interactions, two.interactions)
    assert np.array_equal(one.output, two.output)


@pytest.mark.parametrize("hidden", [(), (16,), (32, 16, 8), (16, 12, 8, 6)])
def test_other_depths_match_brute_force(hidden) -> None:
    """A linear net, one hidden layer (no second GEMM), three and four (further full GEMMs,
    packed flat one after another for the kernel) are exact too."""
    torch.manual_seed(0)
    sizes = (5, *hidden, 3)
    layers = [torch.nn.Linear(a, b) for a, b in itertools.pairwise(sizes)]
    net = torch.nn.Sequential(*[m for lin in layers for m in (lin, torch.nn.ReLU())][:-1])
    rng = np.random.default_rng(3)
    x, bg = rng.uniform(LO, HI, (5, 5)), rng.uniform(LO, HI, (30, 5))

    def f(z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net.double()(torch.as_tensor(z, dtype=torch.float64)).numpy()

    ours = MLPShapley(layers, bg).explain(x, interactions=True)
    net.float()
    phi, inter, base = brute_force(f, x, bg)
    np.testing.assert_allclose(ours.values, phi, atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.interactions, inter, atol=1e-5, rtol=0)
    np.testing.assert_allclose(ours.base, base, atol=1e-5)


def test_duplicate_background_rows_merge_without_changing_values(qnet, general) -> None:
    """A background with constant columns (ego_vy, front_vy on one lane) merges the rows
    of coalitions that take every varying feature from the state: fewer evaluations, the
    same values as the float64 definition."""
    x, bg = general
    bg = bg.copy()
    bg[:, [2, 4]] = 0.0  # constant in the background, not in the states
    exp = MLPShapley(qnet.linears(), bg).explain(x[:4])
    # coalitions holding d, ego_vx and front_vx (3 of them besides the full one) need 1 row
    assert exp.evaluations == 4 * (1 + (2**5 - 2 - 3) * len(bg) + 3)
    phi, _, _ = brute_force(f64(qnet), x[:4], bg)
    np.testing.assert_allclose(exp.values, phi, atol=1e-5, rtol=0)


def test_warm_up_plans_the_general_case(qnet, general) -> None:
    _, bg = general
    ex = MLPShapley(qnet.linears(), bg)
    ex.warm_up()
    assert tuple(range(5)) in ex._plans


@pytest.mark.parametrize("hidden", [(64, 64), (16,), (16, 8, 8)])
@pytest.mark.parametrize(
    "activation",
    ["relu", "tanh", "elu", "leaky_relu", "sigmoid", "silu", "softplus", "gelu", "selu", "relu6"],
)
def test_every_activation_matches_brute_force(activation: str, hidden: tuple[int, ...]) -> None:
    """Exact for any activation SB3 may use, at any depth (one hidden layer, two, three):
    against the definition in float64 (an independent numpy network), efficiency to 1e-9,
    batch-invariant."""
    from recorder.qnet import MLP
    from tests.analyzer.oracles import exact_values, mlp64

    net = MLP((5, *hidden, 4), activation, seed=1)
    rng = np.random.default_rng(4)
    scale = np.array([3.0, 1.0, 0.5, 2.0, 1.0])
    x, bg = rng.normal(0, scale, (6, 5)), rng.normal(0, scale, (25, 5))
    ours = MLPShapley(net.linears(), bg, activation=activation).explain(x)
    bg32 = bg.astype(np.float32).astype(np.float64)
    want = exact_values(mlp64(net.linears(), activation), x, bg32)
    np.testing.assert_allclose(ours.values, want, atol=2e-5, rtol=1e-4)
    fx = net.outputs(x.astype(np.float32)).astype(np.float64)
    assert np.abs(ours.base + ours.values.sum(-1) - fx).max() < 1e-9
    alone = MLPShapley(net.linears(), bg, activation=activation).explain(x[2:3])
    assert np.array_equal(alone.values[0], ours.values[2])


def test_relu_and_tanh_of_one_shape_are_both_exact() -> None:
    """The same weights under ReLU and Tanh: two different functions, both exact."""
    from recorder.qnet import MLP
    from tests.analyzer.oracles import exact_values, mlp64

    relu = MLP((5, 64, 64, 3), "relu", seed=2)
    tanh = MLP(relu.sizes, "tanh", relu.linears())
    rng = np.random.default_rng(5)
    x, bg = rng.uniform(LO, HI, (4, 5)) / 10, rng.uniform(LO, HI, (30, 5)) / 10
    bg32 = bg.astype(np.float32).astype(np.float64)
    got = {}
    for net in (relu, tanh):
        ex = MLPShapley(net.linears(), bg, activation=net.activation).explain(x)
        want = exact_values(mlp64(net.linears(), net.activation), x, bg32)
        np.testing.assert_allclose(ex.values, want, atol=2e-5, rtol=1e-4)
        got[net.activation] = ex.values
    assert np.abs(got["relu"] - got["tanh"]).max() > 1e-3  # the activation was applied


def test_saturated_tanh_units_fold_into_the_bias_exactly() -> None:
    """Raw metres and m/s drive many first-layer tanh units past +-9, where the kernel
    folds them into the second layer's bias: still exact against the float64 definition,
    in float32 and float64, and a state's bits do not depend on its batch."""
    from recorder.qnet import MLP
    from tests.analyzer.oracles import exact_values, mlp64

    net = MLP((5, 64, 64, 3), "tanh", seed=3)
    net.linears()[0].weight *= 3.0
    rng = np.random.default_rng(6)
    x, bg = rng.uniform(LO, HI, (5, 5)), rng.uniform(LO, HI, (30, 5))
    w1, b1 = (t.astype(np.float64) for t in (net.linears()[0].weight, net.linears()[0].bias))
    pre = x @ w1.T + b1
    assert (np.abs(pre) >= 9).mean() > 0.3  # the case under test: many saturated units
    want = exact_values(mlp64(net.linears(), "tanh"), x, bg.astype(np.float32).astype(np.float64))
    for dtype, atol in ((np.float32, 5e-5), (np.float64, 1e-6)):
        ex = MLPShapley(net.linears(), bg, activation="tanh", dtype=dtype)
        got = ex.explain(x)
        np.testing.assert_allclose(got.values, want, atol=atol, rtol=1e-4)
        assert np.array_equal(ex.explain(x[3:4]).values[0], got.values[3])
