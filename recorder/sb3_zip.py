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
import math
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from infra.jsontypes import JsonObject, JsonValue
from infra.limits import Limits, limits, over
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


class ExtractorRefused(ModelFileError):
    """The policy has a feature extractor with weights, and the caller did not ask for one
    (:mod:`recorder.policy_code` builds those)."""


@dataclass(frozen=True)
class Sb3Zip:
    """What a model zip holds, read safely."""

    path: Path
    algo: str  # one of ALGOS
    activation: str  # a key of recorder.activations.CODES
    data: JsonObject  # the JSON of SB3's ``data`` entry
    state: dict[str, np.ndarray]  # policy.pth's tensors
    meta: JsonObject  # shapdrive.json, written by ``shapdrive train`` (else empty)
    sha256: str

    @property
    def gamma(self) -> float | None:
        """The discount factor it was trained with, if recorded."""
        g = self.data.get("gamma")
        return float(g) if isinstance(g, int | float) else None

    @property
    def n_actions(self) -> int | None:
        """The action space's ``n``, checked by :func:`read_zip` (None if not recorded)."""
        space = self.data.get("action_space")
        return count(space.get("n")) if isinstance(space, dict) else None

    @property
    def policy_kwargs(self) -> JsonObject:
        """SB3's ``policy_kwargs`` (a dict, checked by :func:`read_zip`; {} if absent)."""
        kwargs = self.data.get("policy_kwargs")
        return kwargs if isinstance(kwargs, dict) else {}


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _class_name(policy_class: JsonObject) -> str:
    """The policy's class name, from the ``<function Cls.__init__ at ...>`` SB3 records."""
    init = str(policy_class.get("__init__", ""))
    return init.removeprefix("<function ").split(".", 1)[0] if "." in init else ""


def _space_type(space: JsonValue) -> str:
    t = str(space.get(":type:", "")) if isinstance(space, dict) else ""
    return t.removeprefix("<class '").removesuffix("'>").rsplit(".", 1)[-1]


def identify(data: JsonObject, path: str | Path) -> str:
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


def _member(z: zipfile.ZipFile, name: str, path: Path, cap: Limits) -> bytes:
    """A member's bytes, once its declared size passes the cap (zipfile never returns
    more than the size declared, so the cap holds for what is read as well)."""
    info = z.getinfo(name)
    field = "weights_bytes" if name == "policy.pth" else "metadata_bytes"
    most = getattr(cap, field)
    if info.file_size > most:
        raise ModelFileError(f"{path}: {over(f'its {name}', info.file_size, most, field)}")
    return z.read(info)


def _json(z: zipfile.ZipFile, name: str, path: Path, cap: Limits) -> JsonValue:
    try:
        return json.loads(_member(z, name, path, cap))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        raise ModelFileError(f"{path}: its {name} is not JSON; the zip is damaged") from None


MAX_ACTIONS = 4096
"""Discrete actions at most: highway-env has 3 to 5; a larger ``n`` is a damaged file."""


def count(value: object) -> int | None:
    """A whole number as SB3's JSON writes one (``3``, or ``"3"`` for a numpy int), else
    None; at most 9 digits, so that no string of a hostile file becomes a huge int."""
    if type(value) is int:
        return value
    if isinstance(value, str) and re.fullmatch(r"[0-9]{1,9}", value):
        return int(value)
    return None


def check_data(data: JsonObject, path: str | Path) -> None:
    """The JSON values shapdrive reads from ``data`` have the types SB3 writes; raises
    :class:`ModelFileError` naming the first that does not (a hostile file's
    ``"n": Infinity`` or a list of ``policy_kwargs`` must not surface as a traceback)."""

    def bad(what: str, value: JsonValue) -> ModelFileError:
        shown = type(value).__name__ if isinstance(value, dict | list) else repr(value)[:40]
        return ModelFileError(f"{path}: its {what} is {shown}, not {_EXPECTED[what]}")

    kwargs = data.get("policy_kwargs", {})
    if not isinstance(kwargs, dict):
        raise bad("policy_kwargs", kwargs)
    space = data.get("action_space")
    n = space.get("n") if isinstance(space, dict) else None
    if n is not None and not 1 <= (count(n) or 0) <= MAX_ACTIONS:
        raise bad("action_space.n", n)
    g = data.get("gamma")
    if g is not None and not (isinstance(g, int | float) and math.isfinite(g)):
        raise bad("gamma", g)


def check_meta(meta: JsonValue, path: str | Path) -> JsonObject:
    """``shapdrive.json`` (what ``shapdrive train`` wrote) is an object whose ``env_id``
    is a string and ``env_config`` an object, where given; raises :class:`ModelFileError`."""
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path}: its shapdrive.json is not a JSON object")
    if "env_id" in meta and not isinstance(meta["env_id"], str):
        raise ModelFileError(f"{path}: its shapdrive.json's env_id is not a string")
    if "env_config" in meta and not isinstance(meta["env_config"], dict):
        raise ModelFileError(f"{path}: its shapdrive.json's env_config is not a JSON object")
    return meta


_EXPECTED = {
    "policy_kwargs": "a JSON object",
    "action_space.n": f"a number of actions from 1 to {MAX_ACTIONS}",
    "gamma": "a finite number",
}


def read_zip(path: str | Path, *, extractor: bool = False) -> Sb3Zip:
    """Read and identify a model zip. Raises :class:`ModelFileError` with what is wrong and
    what to do. A policy with a feature extractor is refused unless ``extractor``
    (:mod:`recorder.policy_code` builds those)."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(
            f"model file {path} does not exist; pass the .zip written by "
            "`shapdrive train` or by SB3's model.save (shipped: data/models/dqn_paper.zip)"
        )
    cap = limits()
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            missing = {"data", "policy.pth"} - names
            if missing:
                raise ModelFileError(
                    f"{path} is a zip but not a stable-baselines3 model: it lacks {sorted(missing)}"
                )
            data = _json(z, "data", path, cap)
            try:
                state = read_state_dict(_member(z, "policy.pth", path, cap), cap)
            except WeightsError as e:
                raise ModelFileError(f"{path}: its policy.pth was not loaded: {e}") from None
            meta = _json(z, "shapdrive.json", path, cap) if "shapdrive.json" in names else {}
            meta = check_meta(meta, path)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError) as e:
        raise ModelFileError(
            f"{path} is not a zip file we can read ({e}); pass an SB3 model .zip"
        ) from None
    except (RuntimeError, KeyError, OSError, EOFError, ValueError) as e:
        if isinstance(e, ModelFileError):
            raise
        raise ModelFileError(f"{path} is a damaged SB3 model zip ({type(e).__name__})") from None
    if not isinstance(data, dict):
        raise ModelFileError(f"{path} is a damaged SB3 model zip: its data is not a JSON object")
    check_data(data, path)
    algo = identify(data, path)
    kwargs = data.get("policy_kwargs", {})  # a dict: check_data
    named = kwargs.get("activation_fn") if isinstance(kwargs, dict) else None
    if named is None:
        activation = DEFAULT_ACTIVATION[algo]
    else:
        found = key_of(str(named))
        if found is None:
            raise ModelFileError(
                f"{path} uses activation {str(named)[:80]}, which shapdrive does not compute; "
                f"supported: {supported()}"
            )
        activation = found
    weights = [k for k in state if "features_extractor." in k]
    if weights and not extractor:
        named = kwargs.get("features_extractor_class") if isinstance(kwargs, dict) else None
        shown = str(named)[:120] if named is not None else "NatureCNN (a CnnPolicy)"
        raise ExtractorRefused(
            f"{path} has a feature extractor with weights ({weights[0]}): {shown}; "
            "shapdrive records and explains an MlpPolicy, whose inputs are the flattened "
            "observation (`shapdrive evaluate` drives this one with --policy-code "
            f"MODULE_OR_FILE naming the extractor's code). Supported: {SUPPORTED}"
        )
    return Sb3Zip(
        path=path,
        algo=algo,
        activation=activation,
        data=data,
        state=state,
        meta=meta,
        sha256=sha256_file(path),
    )
