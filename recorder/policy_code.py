"""The user's own network code, named explicitly: a model zip whose policy has a feature
extractor (a custom attention network, SB3's NatureCNN), built as SB3 builds it, without
unpickling anything (issue #38).

SB3's ``data`` JSON names the extractor in clear, ``"features_extractor_class": "<class
'myext.Ext'>"`` (``__main__.Ext`` when it was defined in the training script), with its
kwargs as JSON. The zip's cloudpickle of them is never loaded. Instead:

- the class is looked up only in the code the user passed (``--policy-code MODULE_OR_FILE``,
  repeatable): by its qualified name, or by its bare name for ``__main__.X``. It must be
  defined there (not imported into it) and be a ``BaseFeaturesExtractor``. SB3's own
  extractors (NatureCNN, FlattenExtractor, CombinedExtractor) need no flag;
- the policy class is SB3's own for the algorithm (DQN's, QR-DQN's, the actor-critic one),
  its other kwargs the JSON's (``net_arch``, a supported ``activation_fn``, bools and
  numbers); any other class the JSON names is refused;
- the spaces come from the env the policy runs in, not from the zip's pickle;
- the weights are ``policy.pth``'s tensors (:mod:`recorder.pth`), checked name by name and
  shape by shape before ``load_state_dict(strict=True)``.

Greedy actions are the built policy's ``predict(obs, deterministic=True)``: SB3's own code.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from infra.jsontypes import JsonObject
from recorder.activations import key_of
from recorder.sb3_zip import ModelFileError, Sb3Zip

if TYPE_CHECKING:
    import gymnasium as gym
    import torch
    from stable_baselines3.common.policies import BasePolicy

CLASS_REPR = re.compile(r"^<class '([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)*)'>$")
"""How SB3's JSON writes a class: ``<class 'package.module.Name'>``."""

SB3_EXTRACTORS = {
    "stable_baselines3.common.torch_layers.NatureCNN": "NatureCNN",
    "stable_baselines3.common.torch_layers.FlattenExtractor": "FlattenExtractor",
    "stable_baselines3.common.torch_layers.CombinedExtractor": "CombinedExtractor",
}
"""SB3's own extractors: trusted without ``--policy-code`` (they are SB3's code)."""

PLAIN_KWARGS = frozenset(
    {"net_arch", "features_extractor_kwargs", "normalize_images", "share_features_extractor"}
)
"""Policy kwargs taken from the JSON as they are (lists, dicts, bools, numbers)."""

FLAG = "--policy-code"


class PolicyCodeError(ModelFileError):
    """The extractor cannot be built from the user's code; the message says what to pass."""


def extractor_class_path(z: Sb3Zip) -> str | None:
    """The qualified name of the zip's feature extractor class (None: SB3's default,
    a plain MlpPolicy)."""
    named = z.policy_kwargs.get("features_extractor_class")
    if named is None:
        return None
    m = CLASS_REPR.match(str(named))
    if not m:
        raise PolicyCodeError(
            f"{z.path}: its features_extractor_class {str(named)[:80]!r} is not a class name"
        )
    return m.group(1)


def load_modules(policy_code: Sequence[str | Path]) -> list[ModuleType]:
    """The modules ``--policy-code`` names: a ``.py`` file (loaded under its stem) or an
    importable module name. A module that fails to import shows its error."""
    modules = []
    for spec in policy_code:
        text = str(spec)
        path = Path(text)
        try:
            if text.endswith(".py") or path.is_file():
                if not path.is_file():
                    raise PolicyCodeError(f"{FLAG} {text}: there is no such file")
                name = path.stem
                loader = importlib.util.spec_from_file_location(name, path)
                if loader is None or loader.loader is None:
                    raise PolicyCodeError(f"{FLAG} {text}: not a Python file")
                module = importlib.util.module_from_spec(loader)
                sys.modules[name] = module  # dataclasses and pickling look it up by name
                loader.loader.exec_module(module)
            else:
                module = importlib.import_module(text)
        except PolicyCodeError:
            raise
        except Exception as e:  # the user's code: any error is theirs to see
            raise PolicyCodeError(
                f"{FLAG} {text} failed to import: {type(e).__name__}: {e}"
            ) from None
        modules.append(module)
    return modules


def find_class(path: str, modules: Sequence[ModuleType], model: Path) -> type:
    """The extractor class ``path`` names, from SB3 itself or the user's ``modules``."""
    from stable_baselines3.common import torch_layers  # lazy: torch

    if path in SB3_EXTRACTORS:
        found: type = getattr(torch_layers, SB3_EXTRACTORS[path])
        return found
    module_name, _, name = path.rpartition(".")
    searched = ", ".join(m.__name__ for m in modules) or "none"
    for m in modules:
        if module_name != "__main__" and m.__name__ != module_name:
            continue
        cls = getattr(m, name, None)
        if not isinstance(cls, type) or cls.__module__ != m.__name__:
            continue  # absent, or imported into the module rather than defined there
        if not issubclass(cls, torch_layers.BaseFeaturesExtractor):
            raise PolicyCodeError(
                f"{m.__name__}.{name} is not a stable-baselines3 BaseFeaturesExtractor"
            )
        return cls
    hint = (
        f"pass the file or module that defines {name} with {FLAG} (e.g. the training "
        "script's module holding the class)"
        if module_name == "__main__"
        else f"pass the module {module_name} (or its .py file) with {FLAG}"
    )
    raise PolicyCodeError(
        f"{model} uses the feature extractor {path}, which is not in the code passed "
        f"(searched: {searched}); {hint}. The zip's pickled code is never loaded."
    )


def policy_kwargs(z: Sb3Zip, extractor: type | None) -> dict[str, object]:
    """The kwargs SB3's policy class is built with, from the JSON: classes only from the
    extractor found and the supported activations; anything else the JSON names by
    class is refused."""
    import torch  # lazy: only a model with an extractor needs it here

    out: dict[str, object] = {}
    for key, value in z.policy_kwargs.items():
        if key.startswith(":"):
            continue  # SB3's pickled copy: never read
        if key == "features_extractor_class":
            out[key] = extractor
        elif key == "activation_fn":
            name = key_of(str(value))
            if name is None:
                raise PolicyCodeError(f"{z.path}: activation {str(value)[:80]} is not supported")
            cls = str(value).removeprefix("<class '").removesuffix("'>").rsplit(".", 1)[-1]
            out[key] = getattr(torch.nn, cls)
        elif key in PLAIN_KWARGS:
            out[key] = value
        elif key in ("optimizer_class", "optimizer_kwargs"):
            continue  # training only
        else:
            known = sorted(PLAIN_KWARGS | {"features_extractor_class", "activation_fn"})
            raise PolicyCodeError(
                f"{z.path}: policy_kwargs {key!r} is not one shapdrive builds a policy with "
                f"(it builds {known})"
            )
    return out


def policy_class(algo: str) -> type[BasePolicy]:
    """SB3's policy class for ``algo``'s ``MlpPolicy``/``CnnPolicy`` (the same class; the
    extractor is a kwarg)."""
    if algo == "dqn":
        from stable_baselines3.dqn.policies import DQNPolicy  # lazy: torch

        return DQNPolicy
    if algo == "qrdqn":
        from sb3_contrib.qrdqn.policies import QRDQNPolicy  # lazy: torch

        return QRDQNPolicy
    from stable_baselines3.common.policies import ActorCriticPolicy  # lazy: torch

    return ActorCriticPolicy


def build_policy(
    z: Sb3Zip,
    observation_space: gym.Space[np.ndarray],
    action_space: gym.Space[int],
    policy_code: Sequence[str | Path] = (),
) -> BasePolicy:
    """The zip's policy as SB3 builds it, with its weights, in eval mode."""

    path = extractor_class_path(z)
    extractor = None
    if path is not None:
        extractor = find_class(path, load_modules(policy_code), z.path)
    kwargs = policy_kwargs(z, extractor)
    cls = policy_class(z.algo)
    try:
        # kwargs are the JSON's, each checked by policy_kwargs; SB3 types them one by one
        policy = cls(observation_space, action_space, lambda _: 0.0, **kwargs)  # type: ignore[arg-type]
    except Exception as e:  # the user's class, built from the zip's kwargs
        raise PolicyCodeError(
            f"{z.path}: its policy could not be built from its kwargs: {type(e).__name__}: {e}"
        ) from None
    load_weights(policy, z)
    policy.set_training_mode(False)
    return policy


def load_weights(policy: torch.nn.Module, z: Sb3Zip) -> None:
    """``policy.pth``'s tensors into ``policy``, checked first: the first name missing,
    unexpected or of another shape is named."""
    import torch  # lazy: with the policy

    want = policy.state_dict()
    for name, tensor in want.items():
        got = z.state.get(name)
        if got is None:
            raise PolicyCodeError(f"{z.path}: its weights lack {name} {tuple(tensor.shape)}")
        if tuple(got.shape) != tuple(tensor.shape):
            raise PolicyCodeError(
                f"{z.path}: its weight {name} is {tuple(got.shape)}, but the class built from "
                f"its kwargs has {tuple(tensor.shape)}"
            )
    extra = sorted(set(z.state) - set(want))
    if extra:
        raise PolicyCodeError(f"{z.path}: its weight {extra[0]} has no place in the class built")
    policy.load_state_dict({k: torch.from_numpy(np.array(z.state[k])) for k in want}, strict=True)


def describe(z: Sb3Zip) -> JsonObject:
    """What the manifest says of a built policy: its extractor's class and kwargs."""
    kwargs = z.policy_kwargs.get("features_extractor_kwargs")
    return {
        "features_extractor_class": extractor_class_path(z),
        "features_extractor_kwargs": kwargs if isinstance(kwargs, dict) else {},
    }
