"""The elementwise activations an SB3 ``MlpPolicy`` may put between its layers, each
defined once for the places that compute a network: :func:`batch_invariant` (``f(x)`` in
the recorder, the analyzer and the service), numpy in place (the sampler's rounds) and a
numba scalar (the exact kernel's coalitions). torch's own (``TORCH``, imported on
first use) are the reference they are tested against.

SB3 takes ``activation_fn`` as a class and builds it without arguments, so every one has
torch's defaults: ELU and CELU alpha 1, LeakyReLU slope 0.01, Softplus beta 1 (threshold
20), GELU exact (erf), SELU's published constants.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numba
import numpy as np

if TYPE_CHECKING:  # lazy: a process that only computes networks never imports torch
    import torch

SELU_ALPHA = 1.6732632423543772848170429916717
SELU_SCALE = 1.0507009873554804934193349852946
LEAKY_SLOPE = 0.01

CODES: dict[str, int] = {
    "relu": 0,
    "tanh": 1,
    "elu": 2,
    "leaky_relu": 3,
    "sigmoid": 4,
    "silu": 5,
    "softplus": 6,
    "gelu": 7,
    "selu": 8,
    "relu6": 9,
}
"""Our key for each activation, and the code the numba kernel switches on."""

TORCH_CLASSES: dict[str, str] = {
    "ReLU": "relu",
    "Tanh": "tanh",
    "ELU": "elu",
    "LeakyReLU": "leaky_relu",
    "Sigmoid": "sigmoid",
    "SiLU": "silu",
    "Softplus": "softplus",
    "GELU": "gelu",
    "SELU": "selu",
    "ReLU6": "relu6",
}
"""``torch.nn`` class names, as SB3's ``data`` JSON records ``activation_fn``, to our keys."""


def _torch() -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    import torch  # lazy: a process that only computes networks never imports torch
    from torch.nn import functional

    return {
        "relu": torch.relu,
        "tanh": torch.tanh,
        "elu": functional.elu,
        "leaky_relu": functional.leaky_relu,
        "sigmoid": torch.sigmoid,
        "silu": functional.silu,
        "softplus": functional.softplus,
        "gelu": functional.gelu,
        "selu": functional.selu,
        "relu6": functional.relu6,
    }


def __getattr__(name: str) -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    """``TORCH``: torch's own activations by our key, built on first use, so that a process
    that only computes networks never imports torch."""
    if name == "TORCH":
        return _torch()
    raise AttributeError(name)


def _erf_inplace(h: np.ndarray) -> None:
    from scipy.special import erf  # lazy (start-up time); scipy comes with scikit-learn

    erf(h, out=h)


def _gelu(h: np.ndarray) -> None:
    x = h.copy()
    h *= np.float32(1 / math.sqrt(2)) if h.dtype == np.float32 else 1 / math.sqrt(2)
    _erf_inplace(h)
    h += 1
    h *= x
    h *= 0.5


def _silu(h: np.ndarray) -> None:
    x = h.copy()
    np.negative(h, out=h)
    np.exp(h, out=h)
    h += 1
    np.divide(x, h, out=h)


def _sigmoid(h: np.ndarray) -> None:
    np.negative(h, out=h)
    np.exp(h, out=h)
    h += 1
    np.reciprocal(h, out=h)


def _softplus(h: np.ndarray) -> None:
    big = h > 20  # torch returns x itself there
    x = h[big]
    np.logaddexp(0, h, out=h)
    h[big] = x


def _selu(h: np.ndarray) -> None:
    neg = h < 0
    np.expm1(h, out=h, where=neg)
    np.multiply(h, SELU_ALPHA, out=h, where=neg)
    h *= SELU_SCALE


NUMPY: dict[str, Callable[[np.ndarray], object]] = {
    "relu": lambda h: np.maximum(h, 0.0, out=h),
    "tanh": lambda h: np.tanh(h, out=h),
    "elu": lambda h: np.expm1(h, out=h, where=h < 0),
    "leaky_relu": lambda h: np.multiply(h, h.dtype.type(LEAKY_SLOPE), out=h, where=h < 0),
    "sigmoid": _sigmoid,
    "silu": _silu,
    "softplus": _softplus,
    "gelu": _gelu,
    "selu": _selu,
    "relu6": lambda h: np.clip(h, 0.0, 6.0, out=h),
}
"""In place on a float array ``h``; equal to ``TORCH`` to float rounding (tested)."""


@numba.njit(inline="always", cache=True)
def scalar(t: float, code: int) -> float:
    """The activation ``code`` (:data:`CODES`) of one pre-activation, for numba kernels."""
    if code == 0:
        return t if t > 0 else 0.0
    if code == 1:
        return math.tanh(t)
    if code == 2:
        return t if t > 0 else math.expm1(t)
    if code == 3:
        return t if t > 0 else LEAKY_SLOPE * t
    if code == 4:
        return 1.0 / (1.0 + math.exp(-t))
    if code == 5:
        return t / (1.0 + math.exp(-t))
    if code == 6:
        return t if t > 20 else math.log1p(math.exp(t))
    if code == 7:
        return 0.5 * t * (1.0 + math.erf(t / math.sqrt(2.0)))
    if code == 8:
        return SELU_SCALE * (t if t > 0 else SELU_ALPHA * math.expm1(t))
    return min(max(t, 0.0), 6.0)


# tanh(x) = x P(u) / Q(u), u = x^2 / 81, on |x| <= 9 (beyond, tanh rounds to +-1 in
# float32): our own fit (Sanathanan-Koerner iterations on the relative error), 3e-9
# relative in exact arithmetic, at most 6 ulps evaluated in float32 (torch's float32 tanh:
# 1.4 ulps). Written by hand because libm's tanh is one scalar call a unit, which LLVM does
# not vectorise: this, branch-free in float32, it does (bench/shap_speed.py's Tanh row).
_TANH_P = tuple(
    np.float32(c)
    for c in (
        0.9999999996987876,
        11.081073184607133,
        25.383928866227702,
        14.892480758014974,
        1.3188379064407705,
        -0.042737271506962604,
    )
)
_TANH_Q = tuple(
    np.float32(c)
    for c in (1.0, 38.0810720973549, 178.77302484247403, 209.3763490724412, 55.47182110981904)
)
_P0, _P1, _P2, _P3, _P4, _P5 = _TANH_P
_Q0, _Q1, _Q2, _Q3, _Q4 = _TANH_Q
TANH_SATURATES = 9.0
""":func:`tanh32` clamps its argument to +-9: at or beyond, its value is exactly
``tanh32(+-9)`` (the exact SHAP kernel folds such units into a bias)."""
_NINE, _NINTH2 = np.float32(TANH_SATURATES), np.float32(1.0 / 81.0)


@numba.njit(inline="always", cache=True, error_model="numpy")
def tanh32(t: float) -> float:
    """tanh of a float32, branch-free and in float32, so that a loop of it vectorises (in
    a function compiled with ``error_model="numpy"``: Python's, numba's default, checks each
    division for a zero divisor, a branch that stops the vectorisation)."""
    # numpy's stubs type min/max of a float and a float32 as a union without arithmetic
    x = min(max(t, -_NINE), _NINE)
    u = x * x * _NINTH2  # type: ignore[operator]
    p = ((((_P5 * u + _P4) * u + _P3) * u + _P2) * u + _P1) * u + _P0
    q = (((_Q4 * u + _Q3) * u + _Q2) * u + _Q1) * u + _Q0
    return x * (p / q)  # type: ignore[operator, return-value]


EXACT = frozenset({"relu", "leaky_relu", "relu6"})
"""Activations computed exactly (a max, one multiply, a clamp): numpy's vector loops give
torch's bits (tested)."""


@numba.njit(cache=True, nogil=True)
def _apply(flat, code):  # type: ignore[no-untyped-def, unused-ignore]
    for i in range(flat.size):
        flat[i] = scalar(flat[i], code)


def batch_invariant(key: str) -> Callable[[np.ndarray], np.ndarray]:
    """The activation ``key`` in place on a C-contiguous float array, every element the
    same bits whatever the batch around it. torch (and numpy) compute an array's elements
    in SIMD lanes and its last few in a scalar loop, with different approximations of exp
    and tanh, so one state's ELU can differ in its last bits between a batch of 6 and a
    batch of 1. Here each element is one libm call (:func:`scalar`, rounded once to the
    array's dtype); the exact ones are numpy's."""
    if key in EXACT:
        inplace = NUMPY[key]

        def exact(h: np.ndarray) -> np.ndarray:
            inplace(h)
            return h

        return exact
    code = CODES[key]

    def act(h: np.ndarray) -> np.ndarray:
        _apply(h.reshape(-1), code)
        return h

    return act


def key_of(activation_fn: str) -> str | None:
    """Our key for SB3's recorded ``activation_fn`` (``"<class 'torch.nn...ReLU'>"`` or a
    bare class name), None if it is not one shapdrive computes. The class name is matched
    whole: ``LeakyReLU`` and ``ReLU6`` are not ``ReLU``."""
    name = activation_fn.strip().removeprefix("<class '").removesuffix("'>").rsplit(".", 1)[-1]
    return TORCH_CLASSES.get(name)


ZERO_BELOW = frozenset({"relu", "relu6"})
"""Activations that are exactly 0 for every pre-activation <= 0, so that a unit dead on all
of a coalition's rows can be skipped (the exact kernel)."""


def supported() -> str:
    """The supported activation classes, for error messages."""
    return ", ".join(TORCH_CLASSES)
