"""JSON values as Python types, and checks that narrow a parsed value to one of them.

``json.loads`` returns ``Any``; code that reads a file a user handed us must not trust its
shape. A reader annotates what it parsed as :data:`JsonValue` and narrows it with the
``as_*`` functions below, which raise a :class:`ValueError` naming the place and what was
expected. Code that builds a payload annotates it as :data:`JsonObject`. Parameters that
only read a mapping take ``Mapping[str, JsonValue]``, which (unlike ``dict``) accepts a
``dict[str, float]``: ``Mapping`` is covariant in its values.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TypeAlias

JsonScalar: TypeAlias = bool | int | float | str | None
JsonValue: TypeAlias = JsonScalar | list["JsonValue"] | dict[str, "JsonValue"]
JsonObject: TypeAlias = dict[str, JsonValue]
JsonMapping: TypeAlias = Mapping[str, JsonValue]


def _kind(value: object) -> str:
    return "null" if value is None else type(value).__name__


def as_object(value: object, where: str) -> JsonObject:
    """``value`` if it is a JSON object (a ``dict`` with string keys)."""
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"{where}: expected a JSON object, found {_kind(value)}")
    return value


def as_list(value: object, where: str) -> list[JsonValue]:
    if not isinstance(value, list):
        raise ValueError(f"{where}: expected a JSON array, found {_kind(value)}")
    return value


def as_str(value: object, where: str) -> str:
    if not isinstance(value, str):
        raise ValueError(f"{where}: expected a string, found {_kind(value)}")
    return value


def as_int(value: object, where: str) -> int:
    """An integer; ``true`` is not one, though Python's ``bool`` is an ``int``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{where}: expected an integer, found {_kind(value)}")
    return value


def as_float(value: object, where: str) -> float:
    """A number (an integer too) as a ``float``; not ``true`` or ``false``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where}: expected a number, found {_kind(value)}")
    return float(value)


def as_str_list(value: object, where: str) -> list[str]:
    return [as_str(v, f"{where}[{i}]") for i, v in enumerate(as_list(value, where))]


def at(value: object, key: str, *more: str) -> JsonValue:
    """``value[key][more[0]]...``, each step through a JSON object (a :class:`ValueError`
    naming the path where one is not; a missing key is a :class:`KeyError`)."""
    out = as_object(value, "the document")[key]
    for i, k in enumerate(more):
        out = as_object(out, ".".join((key, *more[:i])))[k]
    return out
