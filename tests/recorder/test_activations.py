"""Each activation is the same function in torch, in numpy (in place) and as the numba
scalar the exact kernel uses, and SB3's class names map to it exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recorder.activations import CODES, NUMPY, TORCH, TORCH_CLASSES, key_of, scalar


@pytest.mark.parametrize("key", list(CODES))
def test_three_definitions_agree(key: str) -> None:
    x = np.concatenate([np.linspace(-30, 30, 2001), [0.0, -0.0, 6.0, 20.0, 20.5]])
    want = TORCH[key](torch.as_tensor(x, dtype=torch.float64)).numpy()
    h = x.copy()
    NUMPY[key](h)
    np.testing.assert_allclose(h, want, rtol=1e-12, atol=1e-12)
    one = np.array([scalar(float(t), CODES[key]) for t in x])
    np.testing.assert_allclose(one, want, rtol=1e-12, atol=1e-12)
    h32 = x.astype(np.float32)
    NUMPY[key](h32)
    assert h32.dtype == np.float32
    np.testing.assert_allclose(h32, want, rtol=2e-6, atol=2e-6)


def test_class_names_are_matched_whole() -> None:
    assert key_of("<class 'torch.nn.modules.activation.ReLU'>") == "relu"
    assert key_of("<class 'torch.nn.modules.activation.LeakyReLU'>") == "leaky_relu"
    assert key_of("<class 'torch.nn.modules.activation.ReLU6'>") == "relu6"
    assert key_of("Tanh") == "tanh"
    assert key_of("<class 'torch.nn.modules.activation.Softsign'>") is None
    assert set(TORCH_CLASSES.values()) == set(CODES) == set(TORCH) == set(NUMPY)
    for cls, key in TORCH_CLASSES.items():
        x = torch.linspace(-5, 5, 101, dtype=torch.float64)
        assert torch.equal(getattr(torch.nn, cls)()(x), TORCH[key](x))


def test_the_kernels_float32_tanh_is_within_a_few_ulps() -> None:
    """The exact kernel's vectorisable tanh (a rational fit) against float64 tanh: at most
    8 ulps of float32 anywhere, and within 2 ulps of +-1 beyond its range."""
    from recorder.activations import tanh32

    x = np.concatenate(
        [np.linspace(-12, 12, 200_001), np.geomspace(1e-30, 1, 500), -np.geomspace(1e-30, 1, 500)]
    ).astype(np.float32)
    got = np.array([tanh32(v) for v in x], dtype=np.float32)
    want = np.tanh(x.astype(np.float64))
    ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
    assert np.max(np.abs(got - want) / ulp) <= 8
    assert abs(tanh32(np.float32(50.0)) - 1) < 2.5e-7 and tanh32(np.float32(-50.0)) < -0.9999997


@pytest.mark.parametrize("key", ["relu", "leaky_relu", "relu6"])
def test_the_exact_activations_are_torchs_bits(key: str) -> None:
    """A max, one multiply, a clamp: numpy's loops give torch's float32 bits, element for
    element, so networks computed without torch keep what torch computed."""
    from recorder.activations import EXACT, batch_invariant

    assert key in EXACT
    x = np.random.default_rng(0).normal(0, 8, 5003).astype(np.float32)
    x[:4] = [0.0, 6.0, -6.0, 1e-30]
    want = TORCH[key](torch.from_numpy(x.copy())).numpy()
    assert np.array_equal(batch_invariant(key)(x.copy()), want)
