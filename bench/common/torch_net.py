"""A shapdrive network as a torch module: the plain-GEMM forward pass a baseline calls.

shapdrive evaluates its networks in a fixed order without torch (:mod:`recorder.affine`);
shap's explainers, as one would first use them, get torch's ``nn.Linear`` (one GEMM a
layer), their fastest way to call the net, so that a baseline is not a straw man."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import numpy as np


def torch_module(qnet: Any) -> Any:
    """``torch.nn.Sequential`` with ``qnet``'s layers and activation (float32)."""
    import torch

    from recorder.activations import TORCH_CLASSES

    cls = {key: name for name, key in TORCH_CLASSES.items()}[qnet.activation]
    layers = [torch.nn.Linear(a, b) for a, b in itertools.pairwise(qnet.sizes)]
    with torch.no_grad():
        for lin, ours in zip(layers, qnet.linears(), strict=True):
            lin.weight.copy_(torch.from_numpy(ours.weight))
            lin.bias.copy_(torch.from_numpy(ours.bias))
    mods = [m for lin in layers for m in (lin, getattr(torch.nn, cls)())][:-1]
    return torch.nn.Sequential(*mods).eval()


def torch_forward(qnet: Any) -> Callable[[np.ndarray], np.ndarray]:
    """``f(z)`` in float64 out, through :func:`torch_module` under inference mode."""
    import torch

    net = torch_module(qnet)

    def f(z: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.as_tensor(np.asarray(z, dtype=np.float32))).double().numpy()

    return f
