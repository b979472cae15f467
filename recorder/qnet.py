"""The DQN's Q-network as plain torch, loaded from an SB3 zip without unpickling.

stable-baselines3's ``DQN.load`` unpickles the zip's ``data`` entry (cloudpickle), so
loading a file a user hands us that way would run arbitrary code. Instead we read the
JSON part of ``data`` for the architecture and ``policy.pth`` with
``torch.load(weights_only=True)``, which only rebuilds tensors.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import pickle
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

_PREFIX = "q_net.q_net."


def affine(h: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``h @ w.T + b`` whose every row is the same bits whatever the batch around it.

    A GEMM picks its kernel by matrix shape, so one state's Q-values differ in the last
    bit between a batch of 1 and a batch of 1000 (measured: up to 7e-7 here). A multiply
    and a sum over the contiguous last axis reduce every row in the same order, so a
    state's Q and SHAP values do not depend on what else is computed with it.
    """
    return (h.unsqueeze(-2) * w).sum(-1) + b


class QNetwork(nn.Module):
    """A ReLU MLP from M features to A Q-values; the paper's is 5x64x64x3 (Table I)."""

    def __init__(self, sizes: tuple[int, ...]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(sizes)):
            layers.append(nn.Linear(a, b))
            if i < len(sizes) - 2:
                layers.append(nn.ReLU())
        self.q_net = nn.Sequential(*layers)
        self.sizes = tuple(sizes)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.q_net(obs)

    def linears(self) -> list[nn.Linear]:
        return [m for m in self.q_net if isinstance(m, nn.Linear)]

    @torch.inference_mode()
    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Q-values, float32, shape ``(..., A)``, for float32 states ``(..., M)``.

        Batch-invariant (see :func:`affine`): a state gets the same bits alone or in a
        batch, in the recorder, the analyzer and the service. Equal to SB3's ``q_net``
        within float32 rounding (1e-6).
        """
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        flat = x.reshape(-1, x.shape[-1])
        layers = self.linears()
        out = []
        for start in range(0, max(len(flat), 1), 4096):  # bounds the (n, out, in) temporary
            h = flat[start : start + 4096]
            for i, layer in enumerate(layers):
                h = affine(h, layer.weight, layer.bias)
                if i < len(layers) - 1:
                    h = torch.relu(h)
            out.append(h)
        return torch.cat(out).reshape(*x.shape[:-1], -1).numpy()


@dataclass(frozen=True)
class LoadedModel:
    """A Q-network, the sha256 of the zip it came from and the metadata we stored in it."""

    qnet: QNetwork
    sha256: str
    path: Path
    meta: dict
    gamma: float | None = None
    """The discount factor it was trained with (SB3's ``data`` JSON), if recorded."""


class ModelFileError(ValueError):
    """The file is not an SB3 DQN zip with a ReLU MLP Q-network that shapdrive can load."""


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
            f"the network in {path} maps {sizes[0]} inputs to {sizes[-1]} Q-values, but "
            f"{against} has {inputs if inputs is not None else '?'} features and "
            f"{outputs if outputs is not None else '?'} actions: this model was not trained "
            "on it; pass the env (--env, --env-config) it was trained on"
        )


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_qnet(
    path: str | Path,
    *,
    inputs: int | None = None,
    outputs: int | None = None,
    against: str = "the caller",
) -> LoadedModel:
    """Load the online Q-network of an SB3 DQN zip, safely.

    ``inputs`` and ``outputs``, where given, are the sizes the caller expects (an env's
    flattened observation and its number of actions, or an analysis' features and
    actions); ``against`` names what they come from in the error. Raises
    :class:`ModelFileError` with what is wrong and what to do.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(
            f"model file {path} does not exist; pass the .zip written by "
            "`shapdrive train` (shipped: data/models/dqn_paper.zip)"
        )
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            missing = {"data", "policy.pth"} - names
            if missing:
                raise ModelFileError(
                    f"{path} is a zip but not a stable-baselines3 model: it lacks {sorted(missing)}"
                )
            data = json.loads(z.read("data"))
            with z.open("policy.pth") as f:
                try:
                    state = torch.load(f, map_location="cpu", weights_only=True)
                except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError) as e:
                    raise ModelFileError(
                        f"{path}: policy.pth holds something other than plain tensors, so it "
                        f"was not loaded ({str(e).splitlines()[0]})"
                    ) from None
            meta = json.loads(z.read("shapdrive.json")) if "shapdrive.json" in names else {}
    except zipfile.BadZipFile as e:
        raise ModelFileError(f"{path} is not a zip file ({e}); pass an SB3 DQN .zip") from None
    except (json.JSONDecodeError, RuntimeError, KeyError) as e:
        raise ModelFileError(f"{path} is a damaged SB3 model zip: {e}") from None

    module = str(data.get("policy_class", {}).get("__module__", ""))
    if not module.startswith("stable_baselines3.dqn"):
        raise ModelFileError(f"{path} is not an SB3 DQN model (its policy comes from {module!r})")
    activation = str(data.get("policy_kwargs", {}).get("activation_fn", "ReLU"))
    if "ReLU" not in activation:
        raise ModelFileError(f"{path} uses activation {activation}; shapdrive needs a ReLU MLP")

    extractor = [k for k in state if k.startswith("q_net.features_extractor.")]
    if extractor:
        raise ModelFileError(
            f"{path} has a feature extractor with weights ({extractor[0]}, e.g. a CnnPolicy); "
            "shapdrive explains an MlpPolicy, whose inputs are the flattened observation"
        )
    weights = sorted(k for k in state if k.startswith(_PREFIX) and k.endswith(".weight"))
    if not weights:
        raise ModelFileError(f"{path} has no q_net weights; is it a DQN with an MlpPolicy?")
    weights.sort(key=lambda k: int(k[len(_PREFIX) :].split(".")[0]))
    shapes = [tuple(state[k].shape) for k in weights]
    sizes = (shapes[0][1], *(s[0] for s in shapes))
    check_sizes(sizes, inputs, outputs, against, path)
    qnet = QNetwork(sizes)
    ours = {k[len("q_net.") :]: v for k, v in state.items() if k.startswith(_PREFIX)}
    try:
        qnet.load_state_dict(ours, strict=True)
    except RuntimeError as e:
        raise ModelFileError(f"{path}: the q_net weights do not form an MLP: {e}") from None
    qnet.eval()
    gamma = data.get("gamma")
    gamma = float(gamma) if isinstance(gamma, int | float) else None
    return LoadedModel(qnet=qnet, sha256=sha256_file(path), path=path, meta=meta, gamma=gamma)
