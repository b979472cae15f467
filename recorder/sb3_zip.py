"""Read a stable-baselines3 (or sb3-contrib) model zip without unpickling anything.

``DQN.load``, ``PPO.load`` and the like unpickle the zip's ``data`` entry (cloudpickle),
so loading a file a user hands us that way would run arbitrary code. SB3 writes every
value of ``data`` as JSON beside its pickle, so we read the JSON part for the algorithm,
the spaces and the architecture, and ``policy.pth`` with :mod:`recorder.pth`, which only
rebuilds tensors (as ``torch.load(weights_only=True)`` does, without importing torch).
Which algorithm wrote the zip is read from the policy class SB3 records (its module and
the class of its ``__init__``) and, for actor-critic policies, from the hyper-parameters
only PPO has.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from recorder.activations import key_of, supported
from recorder.pth import WeightsError, read_state_dict

ALGOS = ("dqn", "qrdqn", "ppo", "a2c")
"""The algorithms whose discrete-action ``MlpPolicy`` shapdrive loads."""

DEFAULT_ACTIVATION = {"dqn": "relu", "qrdqn": "relu", "ppo": "tanh", "a2c": "tanh"}
"""SB3's default ``activation_fn`` of each algorithm's ``MlpPolicy`` (used when the zip's
``policy_kwargs`` do not name one): ReLU for the Q-networks, Tanh for actor-critic."""

SUPPORTED = (
    "stable-baselines3 DQN, PPO and A2C, and sb3-contrib QR-DQN, each with MlpPolicy, "
    "a Discrete action space and a flat Box observation"
)


class ModelFileError(ValueError):
    """The file is not an SB3 model zip that shapdrive can load; the message says why and
    what is supported."""


@dataclass(frozen=True)
class Sb3Zip:
    """What a model zip holds, read safely."""

    path: Path
    algo: str  # one of ALGOS
    activation: str  # a key of recorder.activations.CODES
    data: dict[str, Any]  # the JSON of SB3's ``data`` entry
    state: dict[str, np.ndarray]  # policy.pth's tensors
    meta: dict[str, Any]  # shapdrive.json, written by ``shapdrive train`` (else empty)
    sha256: str

    @property
    def gamma(self) -> float | None:
        """The discount factor it was trained with, if recorded."""
        g = self.data.get("gamma")
        return float(g) if isinstance(g, int | float) else None

    @property
    def n_actions(self) -> int | None:
        n = self.data.get("action_space", {}).get("n")
        try:
            return int(n)
        except (TypeError, ValueError):
            return None


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _class_name(policy_class: dict[str, Any]) -> str:
    """The policy's class name, from the ``<function Cls.__init__ at ...>`` SB3 records."""
    init = str(policy_class.get("__init__", ""))
    return init.removeprefix("<function ").split(".", 1)[0] if "." in init else ""


def _space_type(space: Any) -> str:
    t = str(space.get(":type:", "")) if isinstance(space, dict) else ""
    return t.removeprefix("<class '").removesuffix("'>").rsplit(".", 1)[-1]


def identify(data: dict[str, Any], path: str | Path) -> str:
    """The algorithm (a member of :data:`ALGOS`) whose policy wrote ``data``; raises
    :class:`ModelFileError` for any other, naming what it is and what is supported."""
    policy = data.get("policy_class", {})
    module = str(policy.get("__module__", "")) if isinstance(policy, dict) else ""
    cls = _class_name(policy) if isinstance(policy, dict) else ""
    if "recurrent" in module or "Recurrent" in cls:
        raise ModelFileError(
            f"{path} holds a recurrent policy ({cls or module}, e.g. sb3-contrib's "
            f"RecurrentPPO): its action depends on a hidden state, not on the observation "
            f"alone, so per-feature Shapley values of one step do not describe it. "
            f"Supported: {SUPPORTED}"
        )
    if "Cnn" in cls or "MultiInput" in cls:
        kind = "a CNN" if "Cnn" in cls else "a multi-input (Dict observation)"
        raise ModelFileError(
            f"{path} holds {kind} policy ({cls}); shapdrive explains an MlpPolicy on a flat "
            f"vector of features. Supported: {SUPPORTED}"
        )
    if module.startswith("stable_baselines3.dqn"):
        algo = "dqn"
    elif module.startswith("sb3_contrib.qrdqn"):
        algo = "qrdqn"
    elif module.startswith("stable_baselines3.common.policies") and cls == "ActorCriticPolicy":
        algo = "ppo" if "clip_range" in data else "a2c"
    else:
        raise ModelFileError(
            f"{path} holds a policy shapdrive does not know ({cls or '?'} from "
            f"{module or 'an unnamed module'}). Supported: {SUPPORTED}"
        )
    action = _space_type(data.get("action_space"))
    if action != "Discrete":
        raise ModelFileError(
            f"{path} has a {action or 'unknown'} action space; shapdrive explains the choice "
            f"between discrete actions (highway-env's DiscreteMetaAction). Supported: {SUPPORTED}"
        )
    obs = _space_type(data.get("observation_space"))
    if obs not in ("Box", ""):
        raise ModelFileError(
            f"{path} has a {obs} observation space; shapdrive explains a flat Box of "
            f"features. Supported: {SUPPORTED}"
        )
    return algo


def read_zip(path: str | Path) -> Sb3Zip:
    """Read and identify a model zip. Raises :class:`ModelFileError` with what is wrong and
    what to do."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(
            f"model file {path} does not exist; pass the .zip written by "
            "`shapdrive train` or by SB3's model.save (shipped: data/models/dqn_paper.zip)"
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
            try:
                state = read_state_dict(z.read("policy.pth"))
            except WeightsError as e:
                raise ModelFileError(
                    f"{path}: policy.pth holds something other than plain tensors, so it "
                    f"was not loaded ({e})"
                ) from None
            meta = json.loads(z.read("shapdrive.json")) if "shapdrive.json" in names else {}
    except zipfile.BadZipFile as e:
        raise ModelFileError(f"{path} is not a zip file ({e}); pass an SB3 model .zip") from None
    except (json.JSONDecodeError, RuntimeError, KeyError) as e:
        raise ModelFileError(f"{path} is a damaged SB3 model zip: {e}") from None
    if not isinstance(data, dict) or not isinstance(state, dict):
        raise ModelFileError(f"{path} is a damaged SB3 model zip: unexpected data or policy.pth")
    algo = identify(data, path)
    kwargs = data.get("policy_kwargs", {})
    named = kwargs.get("activation_fn") if isinstance(kwargs, dict) else None
    if named is None:
        activation = DEFAULT_ACTIVATION[algo]
    else:
        found = key_of(str(named))
        if found is None:
            raise ModelFileError(
                f"{path} uses activation {named}, which shapdrive does not compute; "
                f"supported: {supported()}"
            )
        activation = found
    extractor = [k for k in state if "features_extractor." in k]
    if extractor:
        raise ModelFileError(
            f"{path} has a feature extractor with weights ({extractor[0]}, e.g. a CnnPolicy "
            "or a custom extractor); shapdrive explains an MlpPolicy, whose inputs are the "
            f"flattened observation. Supported: {SUPPORTED}"
        )
    return Sb3Zip(
        path=path,
        algo=algo,
        activation=activation,
        data=data,
        state=state,
        meta=meta if isinstance(meta, dict) else {},
        sha256=sha256_file(path),
    )
