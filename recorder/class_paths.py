"""The class paths an env config may name, and where a config names one.

highway-env imports whatever module a config's class path names when it makes an env
(``utils.class_from_path(config["other_vehicles_type"])`` at reset, a lane's
``class_path`` in a road network's config), and a config comes from files: a model's
``shapdrive.json``, a recording's metadata. So :func:`recorder.scenario.make_env` lets a
config name only highway-env's own vehicle and lane classes, shapdrive's (the cut-in
scenario's vehicle), and the classes the user allowed by name (``--allow-class``).

The walk is general: every string of the config that looks like a dotted path
(``identifier(.identifier)+``), at any depth, is a class path, whatever its key; and any
string at a key highway-env resolves (:data:`CLASS_KEYS`), whatever its shape.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from collections.abc import Iterable, Iterator, Mapping
from functools import cache

CLASS_KEYS = frozenset({"other_vehicles_type", "class_path"})
"""Keys whose value highway-env 1.12 imports (``envs/*``, ``road/lane.py``)."""

OWN_PACKAGES = ("highway_env.vehicle", "recorder.envs")
"""Packages whose vehicle and lane classes a config may name."""


def is_class_path(text: str) -> bool:
    """Whether ``text`` looks like ``module.Class``: two or more identifiers joined by dots
    (surrounding spaces ignored: ``importlib`` would not, but a padded path is no safer)."""
    parts = text.strip().split(".")
    return len(parts) >= 2 and all(p.isidentifier() for p in parts)


def class_paths(config: object, where: str = "env_config") -> Iterator[tuple[str, str]]:
    """``(key path, string)`` for every string of ``config`` that names a class, at any
    depth of dicts and lists: ``("env_config.other_vehicles_type", "a.B")``."""
    if isinstance(config, Mapping):
        for key, value in config.items():
            path = f"{where}.{key}"
            if isinstance(value, str) and str(key) in CLASS_KEYS:
                yield path, value
            else:
                yield from class_paths(value, path)
    elif isinstance(config, list | tuple):
        for i, value in enumerate(config):
            yield from class_paths(value, f"{where}[{i}]")
    elif isinstance(config, str) and is_class_path(config):
        yield where, config


@cache
def known_classes() -> frozenset[str]:
    """``module.qualname`` of every RoadObject and AbstractLane subclass defined in
    highway-env's ``vehicle`` package, its ``road.lane`` module, and shapdrive's envs."""
    # lazy: importing highway-env registers its envs; the service checks configs without it
    from highway_env.road.lane import AbstractLane
    from highway_env.utils import get_class_path
    from highway_env.vehicle.objects import RoadObject

    names = ["highway_env.road.lane"]
    for package in OWN_PACKAGES:
        path = importlib.import_module(package).__path__
        names += [m.name for m in pkgutil.walk_packages(path, package + ".")]
    out = set()
    for name in names:
        for _, cls in inspect.getmembers(importlib.import_module(name), inspect.isclass):
            if cls.__module__ == name and issubclass(cls, RoadObject | AbstractLane):
                out.add(get_class_path(cls))
    return frozenset(out)


def refusal(config: Mapping[str, object], allow: Iterable[str] = ()) -> str | None:
    """Why ``config`` may not make an env (each class path it names that is neither known
    nor in ``allow``, by key, and how to allow it), or None."""
    allowed = known_classes() | {a.strip() for a in allow}
    bad = [(key, path) for key, path in class_paths(config) if path.strip() not in allowed]
    if not bad:
        return None
    named = "; ".join(f"{key} names the class {path!r}" for key, path in bad)
    flags = " ".join(f"--allow-class {path.strip()}" for path in dict.fromkeys(p for _, p in bad))
    return (
        f"{named}, which shapdrive does not allow: highway-env imports a config's class paths "
        "when it makes the env, and a config (a model's shapdrive.json, a recording's "
        "metadata, --env-config) may name only highway-env's vehicle and lane classes (e.g. "
        "highway_env.vehicle.behavior.IDMVehicle) and shapdrive's own. If you trust the code "
        f"it names, pass {flags} (on every command that makes this env: a recording made with "
        "it needs it again to be analyzed)"
    )
