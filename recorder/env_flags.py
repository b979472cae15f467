"""The env flags of ``train``, ``evaluate`` and ``record``, each defined once: ``--env`` and
``--env-config`` for their configs' ``env_id`` and ``env_config``, ``--allow-class`` (also
``analyze``'s) for their ``allow_class``, and the parser of ``--set KEY=JSON``. The
parsers raise ValueError, which :mod:`infra.flags` turns into a usage error."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from infra.flags import flag

if TYPE_CHECKING:
    from infra.jsontypes import JsonObject, JsonValue


def env_id(text: str) -> str:
    """``--env``: an env id, not a config key (a common slip: ``--env lanes_count=2``)."""
    if "=" in text:
        raise ValueError(
            f"--env takes an env id (e.g. highway-fast-v0), got {text!r}; "
            "set a config key with --set KEY=JSON or --env-config JSON"
        )
    return text


def env_config(text: str) -> JsonObject:
    """``--env-config``: a JSON object, or ``@file.json``."""
    source = text
    if text.startswith("@"):
        path = Path(text[1:])
        try:
            text = path.read_text()
        except OSError as e:
            raise ValueError(f"cannot read {path}: {e.strerror or e}") from None
        source = str(path)
    try:
        value: JsonValue = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--env-config {source!r} is not JSON: {e}") from None
    if not isinstance(value, dict):
        raise ValueError(
            f"--env-config must be a JSON object of config keys, got {type(value).__name__}"
        )
    return value


def env_override(text: str) -> tuple[str, JsonValue]:
    """``--set KEY=JSON``: one env config key and its value."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"expected KEY=JSON, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        raise ValueError(f"the value of {key} is not JSON: {value!r}") from None


def class_path(text: str) -> str:
    """``--allow-class``: a class path ``module.Class`` (``mypkg.vehicles.MyVehicle``)."""
    from recorder.class_paths import is_class_path  # lazy: `shapdrive --help` loads this alone

    if not is_class_path(text):
        raise ValueError(
            f"--allow-class takes a class path module.Class (e.g. mypkg.MyVehicle), got {text!r}"
        )
    return text.strip()


ENV_ID_FLAG = flag("--env", parse=env_id, metavar="ENV_ID")
"""``--env``, the flag of each config's ``env_id``."""

ENV_CONFIG_FLAG = flag(parse=env_config, metavar="JSON|@FILE")
"""``--env-config``, the flag of each config's ``env_config``."""

ALLOW_CLASS_FLAG = flag(
    parse=class_path,
    repeat=True,
    metavar="CLASS_PATH",
    result=False,
    help="let the env config name this class (module.Class, repeatable): highway-env imports "
    "the class paths of a config, so shapdrive allows only its own and highway-env's vehicle "
    "and lane classes unless named here, on every command that makes the env",
)
"""``--allow-class``, the flag of each config's ``allow_class``: it changes what may run,
not what is computed, so no manifest or file records it (``result=False``)."""


POLICY_CODE_FLAG = flag(
    repeat=True,
    metavar="MODULE_OR_FILE",
    result=False,
    help="the Python module or .py file that defines the model's own feature extractor "
    "(repeatable; recorder.policy_code): its class is looked up there by the name the "
    "zip's JSON gives, and nothing the zip pickled is loaded",
)
"""``--policy-code``: like ``--allow-class``, it says what code may run, not what is
computed (``result=False``)."""
