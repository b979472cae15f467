"""The fixed-order linear layer against an order written out in plain Python, and against
torch's batch-invariant form where torch sums in that order (AVX2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from recorder.affine import affine
from recorder.qnet import load_qnet


def _cascade(load, size: int, lanes: int, dtype) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    """ATen's multi_row_sum over 4 interleaved accumulators, as a list of lane vectors."""
    power = max(4, (0 if size <= 1 else math.ceil(math.log2(size))) // 4)
    step, zero = 1 << power, np.zeros(lanes, dtype)
    acc = [[zero.copy() for _ in range(4)] for _ in range(4)]
    i = 0
    while i + step <= size:
        for _ in range(step):
            for k in range(4):
                acc[0][k] = (acc[0][k] + load(i, k)).astype(dtype)
            i += 1
        for level in range(1, 4):
            for k in range(4):
                acc[level][k] = (acc[level][k] + acc[level - 1][k]).astype(dtype)
                acc[level - 1][k] = zero.copy()
            if i & ((step - 1) << (level * power)):
                break
    while i < size:
        for k in range(4):
            acc[0][k] = (acc[0][k] + load(i, k)).astype(dtype)
        i += 1
    for level in range(1, 4):
        for k in range(4):
            acc[0][k] = (acc[0][k] + acc[level][k]).astype(dtype)
    return acc[0]


def reference_sum(p: np.ndarray) -> np.generic:
    """One row's sum of products ``p``, in the order the module docstring states."""
    dtype, n = p.dtype.type, len(p)
    lanes = 8 if p.dtype == np.float32 else 4
    if n < lanes:
        part = _cascade(lambda i, k: p[i * 4 + k : i * 4 + k + 1], n // 4, 1, dtype)
        for t in range((n // 4) * 4, n):
            part[0] = (part[0] + p[t : t + 1]).astype(dtype)
        for k in range(1, 4):
            part[0] = (part[0] + part[k]).astype(dtype)
        return dtype(dtype(0) + part[0][0])
    vectors = n // lanes
    vec = lambda v: p[v * lanes : (v + 1) * lanes]  # noqa: E731
    part = _cascade(lambda i, k: vec(i * 4 + k), vectors // 4, lanes, dtype)
    for v in range((vectors // 4) * 4, vectors):
        part[0] = (part[0] + vec(v)).astype(dtype)
    for k in range(1, 4):
        part[0] = (part[0] + part[k]).astype(dtype)
    total = dtype(0)
    for t in range(vectors * lanes, n):
        total = dtype(total + p[t])
    for j in range(lanes):
        total = dtype(total + part[0][j])
    return total


SIZES = [*range(1, 70), 127, 128, 129, 255, 256, 257, 511, 512, 513, 1031, 2048, 4100]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_every_row_is_the_stated_order(dtype) -> None:
    """Every inner size up to 69, both sides of each power of two past it, and sizes
    long enough (512 and over) for the cascade's upper levels."""
    rng = np.random.default_rng(0)
    for n in SIZES:
        h = rng.standard_normal((2, n)).astype(dtype)
        w = rng.standard_normal((3, n)).astype(dtype)
        b = rng.standard_normal(3).astype(dtype)
        got = affine(h, w, b)
        want = [[reference_sum(h[i] * w[o]) + b[o] for o in range(3)] for i in range(2)]
        assert got.dtype == dtype
        assert np.array_equal(got, np.array(want, dtype=dtype)), f"inner size {n}"


def test_a_row_is_the_same_bits_in_any_batch() -> None:
    rng = np.random.default_rng(1)
    h = rng.standard_normal((300, 64)).astype(np.float32)
    w, b = rng.standard_normal((64, 64)).astype(np.float32), np.zeros(64, np.float32)
    batch = affine(h, w, b)
    assert np.array_equal(np.concatenate([affine(h[i : i + 1], w, b) for i in range(300)]), batch)
    assert np.array_equal(affine(h[::-1], w, b), batch[::-1])


def test_torch_sums_in_this_order_on_avx2(paper_model) -> None:
    """Where torch dispatches to AVX2 (this machine), its ``(h.unsqueeze(-2) * w).sum(-1)
    + b`` is our order, bit for bit: outputs recorded with it stay valid. On another
    instruction set torch sums otherwise and only float rounding is promised."""
    import torch

    rng = np.random.default_rng(2)
    avx2 = torch.backends.cpu.get_cpu_capability() == "AVX2"
    for dtype in (np.float32, np.float64):
        for n in [*range(1, 80), 300, 1000, 5000]:
            h = rng.standard_normal((7, n)).astype(dtype)
            w, b = rng.standard_normal((5, n)).astype(dtype), rng.standard_normal(5).astype(dtype)
            th, tw, tb = map(torch.from_numpy, (h, w, b))
            want = ((th.unsqueeze(-2) * tw).sum(-1) + tb).numpy()
            if avx2:
                assert np.array_equal(affine(h, w, b), want), f"{dtype.__name__} inner size {n}"
            else:
                np.testing.assert_allclose(affine(h, w, b), want, rtol=1e-5, atol=1e-5 * n)
    qnet = load_qnet(paper_model).qnet
    x = rng.uniform(0, 30, (500, 5)).astype(np.float32)
    h = torch.from_numpy(x)
    for i, lin in enumerate(qnet.linears()):
        h = (h.unsqueeze(-2) * torch.from_numpy(lin.weight)).sum(-1) + torch.from_numpy(lin.bias)
        h = torch.relu(h) if i < 2 else h
    if avx2:
        assert np.array_equal(qnet.outputs(x), h.numpy())


def test_bad_arguments_say_what_is_wrong() -> None:
    f32 = np.zeros((2, 3), np.float32)
    with pytest.raises(TypeError, match="one dtype"):
        affine(f32, f32.astype(np.float64), np.zeros(2))
    with pytest.raises(ValueError, match="do not chain"):
        affine(f32, np.zeros((4, 2), np.float32), np.zeros(4, np.float32))
