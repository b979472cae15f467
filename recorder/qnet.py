"""A policy's networks as plain numpy arrays, loaded from an SB3 zip without unpickling
(:mod:`recorder.sb3_zip` reads the file) and evaluated without torch
(:mod:`recorder.affine`): what the recorder, the analyzer and the service compute.

Every supported policy is one or two MLPs over the flattened observation:

- DQN: ``q_net``, the Q-values ``Q(s, a)``.
- QR-DQN: ``quantile_net``, ``N`` quantiles of each action's return; its greedy criterion
  is their mean, ``Q(s, a) = (1/N) sum_k theta_k(s, a)``. The mean of a linear layer's
  outputs is a linear layer (the mean of its rows), so ``Q`` is itself an MLP whose Shapley
  values are the mean of the quantiles' values.
- PPO and A2C: the actor's ``policy_net`` then ``action_net`` (the action logits, whose
  argmax is ``predict(deterministic=True)``), and the critic's ``value_net`` then
  ``value_net`` (``V(s)``), two MLPs from the same input.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from infra.jsontypes import JsonObject
from recorder.activations import CODES, batch_invariant
from recorder.affine import affine
from recorder.sb3_zip import ModelFileError, Sb3Zip, count, read_zip, sha256_file

if TYPE_CHECKING:  # torch is never imported here: its layers are read through ``detach``
    import torch

__all__ = ["MLP", "Linear", "LoadedModel", "ModelFileError", "PolicyNet", "load_policy"]
__all__ += ["affine", "as_linear", "check_sizes", "load_qnet", "sha256_file"]


@dataclass
class Linear:
    """One layer ``h @ weight.T + bias``: ``weight (out, in)``, ``bias (out,)``, float32
    (the names and shapes of ``torch.nn.Linear``)."""

    weight: np.ndarray
    bias: np.ndarray

    @property
    def in_features(self) -> int:
        return int(self.weight.shape[1])

    @property
    def out_features(self) -> int:
        return int(self.weight.shape[0])


def as_linear(layer: Linear | torch.nn.Linear) -> Linear:
    """A float32 :class:`Linear` copy of any layer with ``weight (out, in)`` and
    ``bias (out,)``: ours, or a ``torch.nn.Linear`` (read through ``detach``, so that
    callers may hand torch layers without this module importing torch)."""

    def array(t: np.ndarray | torch.Tensor) -> np.ndarray:
        t = t.detach().cpu().numpy() if hasattr(t, "detach") else t
        return np.array(t, dtype=np.float32, order="C")

    return Linear(array(layer.weight), array(layer.bias))


class MLP:
    """Linear layers from M features to K outputs with ``activation`` (a key of
    :data:`recorder.activations.CODES`) between them; the paper's Q-network is 5x64x64x3
    with ReLU (Table I).

    Without ``layers``, the weights and biases are drawn as ``torch.nn.Linear`` draws them,
    uniform on ``+-1/sqrt(in)``, from ``seed`` (for tests and benches)."""

    def __init__(
        self,
        sizes: tuple[int, ...],
        activation: str = "relu",
        layers: list[Linear] | None = None,
        *,
        seed: int = 0,
    ) -> None:
        if activation not in CODES:
            raise ValueError(f"activation {activation!r} is not one of {list(CODES)}")
        if layers is None:
            rng = np.random.default_rng(seed)
            layers = []
            for a, b in itertools.pairwise(sizes):
                bound = 1.0 / np.sqrt(a)
                w = rng.uniform(-bound, bound, (b, a)).astype(np.float32)
                layers.append(Linear(w, rng.uniform(-bound, bound, b).astype(np.float32)))
        self._layers = [as_linear(lin) for lin in layers]
        self.sizes = tuple(int(s) for s in sizes)
        self.activation = activation
        self._act = batch_invariant(activation)

    def linears(self) -> list[Linear]:
        return self._layers

    def outputs(self, obs: np.ndarray) -> np.ndarray:
        """The outputs, float32, shape ``(..., K)``, for float32 states ``(..., M)``.

        Batch-invariant (see :mod:`recorder.affine`): a state gets the same bits alone or
        in a batch, in the recorder, the analyzer and the service. Equal to SB3's network
        within float32 rounding (1e-6).
        """
        x = np.asarray(obs, dtype=np.float32)
        h = x.reshape(-1, x.shape[-1])
        for i, layer in enumerate(self._layers):
            h = affine(h, layer.weight, layer.bias)
            if i < len(self._layers) - 1:
                h = self._act(h)
        return h.reshape(*x.shape[:-1], -1)


@dataclass(frozen=True)
class PolicyNet:
    """A loaded policy: the MLP whose argmax is its deterministic action (``scores``:
    Q-values, mean quantiles or logits), and what else it computes from the same state.

    ``value`` is the critic's ``V(s)`` (PPO, A2C); ``quantiles`` the QR-DQN's full
    quantile network, ``N * A`` outputs ordered as SB3's ``view(-1, N, A)``.
    """

    algo: str
    scores: MLP
    value: MLP | None = None
    quantiles: MLP | None = None
    n_quantiles: int = 0

    @property
    def heads(self) -> tuple[MLP, ...]:
        """The MLPs whose outputs are explained: the scores, then ``V(s)`` if any."""
        return (self.scores,) if self.value is None else (self.scores, self.value)

    def explained(self, obs: np.ndarray) -> np.ndarray:
        """Every explained output, ``(..., A)`` or ``(..., A + 1)`` with ``V(s)`` last."""
        return np.concatenate([h.outputs(obs) for h in self.heads], axis=-1)

    def greedy(self, obs: np.ndarray) -> np.ndarray:
        """The action SB3's ``predict(deterministic=True)`` takes (first on ties)."""
        action: np.ndarray = np.argmax(self.scores.outputs(obs), axis=-1)
        return action

    def probabilities(self, obs: np.ndarray) -> np.ndarray:
        """The actor's action probabilities, softmax of the logits (PPO, A2C only)."""
        if self.algo not in ("ppo", "a2c"):
            raise ValueError(f"a {self.algo} policy has no action probabilities")
        z = self.scores.outputs(obs).astype(np.float64)
        z -= z.max(axis=-1, keepdims=True)
        e = np.exp(z)
        p: np.ndarray = e / e.sum(axis=-1, keepdims=True)
        return p

    def recorded(self, obs: np.ndarray) -> np.ndarray:
        """Every recorded output of states ``(..., M)``, float32 ``(..., K)``, in the order of
        :func:`recorder.schema.policy_outputs`: the scores, then ``V(s)`` and the
        probabilities (PPO, A2C) or the quantiles' spread (QR-DQN)."""
        parts = [self.scores.outputs(obs)]
        if self.value is not None:
            parts += [self.value.outputs(obs), self.probabilities(obs).astype(np.float32)]
        if self.quantiles is not None:
            parts.append(self.quantile_spread(obs).astype(np.float32))
        return np.concatenate(parts, axis=-1)

    def quantile_spread(self, obs: np.ndarray) -> np.ndarray:
        """Each action's standard deviation over its quantiles (QR-DQN only), ``(..., A)``."""
        if self.quantiles is None:
            raise ValueError(f"a {self.algo} policy has no quantiles")
        q = self.quantiles.outputs(obs).astype(np.float64)
        q = q.reshape(*q.shape[:-1], self.n_quantiles, -1)
        spread: np.ndarray = q.std(axis=-2)
        return spread


@dataclass(frozen=True)
class LoadedModel:
    """A policy's networks, the sha256 of the zip it came from and the metadata we stored
    in it. ``qnet`` is the MLP whose argmax the policy acts by."""

    qnet: MLP
    sha256: str
    path: Path
    meta: JsonObject
    """The zip's ``shapdrive.json`` (:func:`recorder.train.train` writes it), or {}."""
    policy: PolicyNet
    gamma: float | None = None
    """The discount factor it was trained with (SB3's ``data`` JSON), if recorded."""


def check_sizes(
    sizes: tuple[int, ...],
    inputs: int | None,
    outputs: int | None,
    against: str,
    path: str | Path,
) -> None:
    """Raise :class:`ModelFileError` naming both sides if the network's input or output
    size differs from the expected one (None: not checked)."""
    if (inputs is not None and sizes[0] != inputs) or (
        outputs is not None and sizes[-1] != outputs
    ):
        raise ModelFileError(
            f"the network in {path} maps {sizes[0]} inputs to {sizes[-1]} action scores, but "
            f"{against} has {inputs if inputs is not None else '?'} features and "
            f"{outputs if outputs is not None else '?'} actions: this model was not trained "
            "on it; pass the env (--env, --env-config) it was trained on"
        )


_INDEX = re.compile(r"[0-9]{1,6}")

Layer = tuple[np.ndarray, np.ndarray | None]
"""A layer's ``(weight (out, in), bias (out,))`` as a state dict holds them; bias None if
the file has none."""


def _layers(state: dict[str, np.ndarray], prefix: str) -> list[Layer]:
    """The ``(weight, bias)`` of each ``prefix<i>.weight`` in index order (bias None if
    missing: :func:`_mlp` refuses it)."""
    idx = sorted(
        int(i)
        for k in state
        if k.startswith(prefix)
        and k.endswith(".weight")
        and _INDEX.fullmatch(i := k[len(prefix) :].split(".")[0])
    )
    return [(state[f"{prefix}{i}.weight"], state.get(f"{prefix}{i}.bias")) for i in idx]


def _mlp(layers: Sequence[Layer], activation: str, z: Sb3Zip, what: str) -> MLP:
    """An :class:`MLP` holding these layers, or a :class:`ModelFileError` if they do not
    chain (a zip whose weights do not match its architecture)."""
    if not layers:
        raise ModelFileError(f"{z.path} has no {what} weights; is it an MlpPolicy?")
    linear = []
    for i, (w, b) in enumerate(layers):
        if w.ndim != 2 or b is None or b.shape != (w.shape[0],):
            raise ModelFileError(
                f"{z.path}: {what} layer {i} is not a linear layer with a bias "
                f"(weight {tuple(w.shape)}, bias {None if b is None else tuple(b.shape)})"
            )
        if 0 in w.shape:
            raise ModelFileError(f"{z.path}: {what} layer {i} has no units ({tuple(w.shape)})")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ModelFileError(f"{z.path}: {what} layer {i} holds NaN or infinite weights")
        if i and w.shape[1] != layers[i - 1][0].shape[0]:
            raise ModelFileError(
                f"{z.path}: the {what} weights do not chain: layer {i} takes {w.shape[1]} "
                f"inputs but layer {i - 1} gives {layers[i - 1][0].shape[0]}; the zip's "
                "weights do not match an MLP"
            )
        linear.append(Linear(w, b))
    sizes = (layers[0][0].shape[1], *(w.shape[0] for w, _ in layers))
    return MLP(sizes, activation, linear)


def _check_arch(z: Sb3Zip, what: str, hidden: list[int]) -> None:
    """The zip's stated ``net_arch`` (where it states one) against the weights' widths."""
    arch = z.policy_kwargs.get("net_arch")
    if arch is None:
        return
    key = {"actor": "pi", "critic": "vf"}.get(what)
    stated = (arch.get(key) if key else None) if isinstance(arch, dict) else arch
    if stated is None and isinstance(arch, dict):
        return
    if not (isinstance(stated, list) and all(type(s) is int and s > 0 for s in stated)):
        raise ModelFileError(
            f"{z.path}: its policy_kwargs' net_arch is not a list of layer widths (SB3 writes "
            'e.g. [64, 64] or {"pi": [64, 64], "vf": [64, 64]}); the zip is damaged'
        )
    if stated != hidden:
        raise ModelFileError(
            f"{z.path}: its policy_kwargs state net_arch {arch} but the {what} weights have "
            f"hidden layers {hidden}; the zip's weights do not match its architecture"
        )


def policy_from_zip(z: Sb3Zip) -> PolicyNet:
    """The :class:`PolicyNet` of a read zip (see the module docstring for each algorithm)."""
    n_actions = z.n_actions
    if z.algo == "dqn":
        layers = _layers(z.state, "q_net.q_net.")
        net = _mlp(layers, z.activation, z, "q_net")
        _check_arch(z, "q_net", list(net.sizes[1:-1]))
        if n_actions is not None and net.sizes[-1] != n_actions:
            raise ModelFileError(
                f"{z.path}: q_net has {net.sizes[-1]} outputs but the action space "
                f"{n_actions} actions; the zip's weights do not match its architecture"
            )
        return PolicyNet("dqn", net)
    if z.algo == "qrdqn":
        layers = _layers(z.state, "quantile_net.quantile_net.")
        full = _mlp(layers, z.activation, z, "quantile_net")
        _check_arch(z, "quantile_net", list(full.sizes[1:-1]))
        n = count(z.data.get("n_quantiles") or z.policy_kwargs.get("n_quantiles")) or 0
        a = n_actions or 0
        if n <= 0 or a <= 0 or full.sizes[-1] != n * a:
            raise ModelFileError(
                f"{z.path}: quantile_net has {full.sizes[-1]} outputs, not n_quantiles "
                f"({n}) x actions ({a}); the zip's weights do not match its architecture"
            )
        w, b = layers[-1]
        assert b is not None  # _mlp checked every layer's bias
        # the quantiles' mean, in float64 then rounded once
        wm = w.reshape(n, a, -1).astype(np.float64).mean(0).astype(np.float32)
        mean = [*layers[:-1], (wm, b.reshape(n, a).astype(np.float64).mean(0).astype(np.float32))]
        return PolicyNet(
            "qrdqn", _mlp(mean, z.activation, z, "quantile_net"), quantiles=full, n_quantiles=n
        )
    actor = _layers(z.state, "mlp_extractor.policy_net.")
    critic = _layers(z.state, "mlp_extractor.value_net.")
    if any(k.startswith("mlp_extractor.shared_net.") for k in z.state):
        raise ModelFileError(
            f"{z.path} has shared actor-critic layers (mlp_extractor.shared_net, SB3 before "
            "1.8); re-save it with stable-baselines3 2.x, which keeps them separate"
        )
    action_w, value_w = z.state.get("action_net.weight"), z.state.get("value_net.weight")
    if action_w is None or value_w is None:
        raise ModelFileError(f"{z.path} lacks action_net or value_net weights")
    head = [(action_w, z.state.get("action_net.bias"))]
    vhead = [(value_w, z.state.get("value_net.bias"))]
    scores = _mlp([*actor, *head], z.activation, z, "actor")
    value = _mlp([*critic, *vhead], z.activation, z, "critic")
    _check_arch(z, "actor", list(scores.sizes[1:-1]))
    _check_arch(z, "critic", list(value.sizes[1:-1]))
    if value.sizes[0] != scores.sizes[0] or value.sizes[-1] != 1:
        raise ModelFileError(
            f"{z.path}: the critic maps {value.sizes[0]} inputs to {value.sizes[-1]} values, "
            f"the actor {scores.sizes[0]} inputs; the zip's weights do not match"
        )
    if n_actions is not None and scores.sizes[-1] != n_actions:
        raise ModelFileError(
            f"{z.path}: action_net has {scores.sizes[-1]} outputs but the action space "
            f"{n_actions} actions; the zip's weights do not match its architecture"
        )
    return PolicyNet(z.algo, scores, value=value)


def load_policy(path: str | Path) -> tuple[PolicyNet, Sb3Zip]:
    """Load any supported policy (:data:`recorder.sb3_zip.ALGOS`), safely."""
    z = read_zip(path)
    return policy_from_zip(z), z


def load_qnet(
    path: str | Path,
    *,
    inputs: int | None = None,
    outputs: int | None = None,
    against: str = "the caller",
) -> LoadedModel:
    """Load a policy's action-score network (``qnet``: the MLP it acts greedily on) and
    the rest of it (``policy``) from any supported zip, safely.

    ``inputs`` and ``outputs``, where given, are the sizes the caller expects (an env's
    flattened observation and its number of actions, or an analysis' features and
    actions); ``against`` names what they come from in the error. Raises
    :class:`ModelFileError` with what is wrong and what to do.
    """
    policy, z = load_policy(path)
    check_sizes(policy.scores.sizes, inputs, outputs, against, z.path)
    return LoadedModel(
        qnet=policy.scores,
        sha256=z.sha256,
        path=z.path,
        meta=z.meta,
        gamma=z.gamma,
        policy=policy,
    )
