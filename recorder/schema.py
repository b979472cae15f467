"""Protobuf schemas of the MCAP drive files, built from a recording's names.

The step message has one named field per feature and per action's Q-value, so the
schema is generated for each recording from its scenario's names
(:class:`recorder.scenario.ScenarioSpec`) rather than kept in a ``.proto`` file. The
compiled descriptors are embedded in each MCAP file as its schema (``FileDescriptorSet``),
so any MCAP reader decodes the file without this package, and :func:`classes_from_schema`
decodes it from that embedded schema alone, without knowing the names in advance.

Version 1 (before 2026-12-15) held only car-following's names; version 2 adds the
scenario's units, ranges, groups, observation and step time to the metadata record.
Bump :data:`SCHEMA_VERSION` whenever a field or metadata key changes meaning.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from functools import cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

SCHEMA_VERSION = "2"
READABLE_VERSIONS = ("1", "2")
"""Versions this release reads; version-1 metadata is completed on reading (see
:func:`recorder.reader.scenario_of`)."""
PACKAGE = "shapdrive"
STEP_TOPIC = "/drive/step"
EVENT_TOPIC = "/drive/event"
SCENE_TOPIC = "/scene"
METADATA_NAME = "shapdrive"
END_METADATA_NAME = "shapdrive.session_end"
MODEL_ATTACHMENT = "model.zip"

_F = descriptor_pb2.FieldDescriptorProto


def q_field(action: str) -> str:
    """The step message's field (and Parquet column) holding Q(s, action)."""
    return f"q_{action}"


def _field(msg: Any, name: str, number: int, ftype: int, type_name: str = "") -> None:
    f = msg.field.add(name=name, number=number, type=ftype, label=_F.LABEL_OPTIONAL)
    if type_name:
        f.type_name = type_name


def _file_proto(
    features: Sequence[str], actions: Sequence[str], reward_terms: Sequence[str]
) -> descriptor_pb2.FileDescriptorProto:
    fp = descriptor_pb2.FileDescriptorProto(
        name="shapdrive/drive.proto", package=PACKAGE, syntax="proto3"
    )
    action = fp.enum_type.add(name="Action")
    for i, a in enumerate(actions):
        action.value.add(name=a, number=i)

    step = fp.message_type.add(name="DriveStep")
    n = iter(range(1, 1000))
    _field(step, "drive", next(n), _F.TYPE_STRING)
    _field(step, "step", next(n), _F.TYPE_UINT32)
    _field(step, "t", next(n), _F.TYPE_DOUBLE)  # simulation time of the state [s]
    for name in features:  # float: the observation is float32, stored exactly
        _field(step, name, next(n), _F.TYPE_FLOAT)
    for a in actions:
        _field(step, q_field(a), next(n), _F.TYPE_FLOAT)
    _field(step, "action", next(n), _F.TYPE_ENUM, f".{PACKAGE}.Action")
    _field(step, "greedy", next(n), _F.TYPE_BOOL)  # False: an epsilon-random action
    _field(step, "reward", next(n), _F.TYPE_DOUBLE)
    for term in reward_terms:
        _field(step, term, next(n), _F.TYPE_DOUBLE)
    for flag in ("collision", "terminated", "truncated"):
        _field(step, flag, next(n), _F.TYPE_BOOL)

    event = fp.message_type.add(name="DriveEvent")
    kind = event.enum_type.add(name="Kind")
    for i, k in enumerate(("START", "END")):
        kind.value.add(name=k, number=i)
    n = iter(range(1, 1000))
    _field(event, "drive", next(n), _F.TYPE_STRING)
    _field(event, "kind", next(n), _F.TYPE_ENUM, f".{PACKAGE}.DriveEvent.Kind")
    _field(event, "index", next(n), _F.TYPE_UINT32)  # drive index i within the recording
    _field(event, "seed", next(n), _F.TYPE_UINT32)  # env seed of the drive
    _field(event, "t", next(n), _F.TYPE_DOUBLE)
    _field(event, "outcome", next(n), _F.TYPE_STRING)  # collision | truncated | interrupted
    _field(event, "collision", next(n), _F.TYPE_BOOL)
    _field(event, "truncated", next(n), _F.TYPE_BOOL)
    _field(event, "length", next(n), _F.TYPE_UINT32)  # policy steps
    _field(event, "episode_return", next(n), _F.TYPE_DOUBLE)
    for name in features:  # the state after the last action (END only)
        _field(event, f"final_{name}", next(n), _F.TYPE_FLOAT)
    return fp


@cache
def message_classes(
    features: tuple[str, ...], actions: tuple[str, ...], reward_terms: tuple[str, ...] = ()
) -> tuple[type, type]:
    """``(DriveStep, DriveEvent)`` message classes for these names, from a private
    descriptor pool (one per set of names)."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_proto(features, actions, reward_terms))
    step = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.DriveStep"))
    event = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.DriveEvent"))
    return step, event


_FROM_SCHEMA: dict[tuple[str, str], type] = {}


def classes_from_schema(name: str, data: bytes) -> type:
    """The message class of an MCAP schema record (a ``FileDescriptorSet``), so that a
    file decodes from what it embeds, whatever names it was recorded with."""
    key = (name, hashlib.sha256(data).hexdigest())
    cls = _FROM_SCHEMA.get(key)
    if cls is None:
        fds = descriptor_pb2.FileDescriptorSet.FromString(data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
        _FROM_SCHEMA[key] = cls
    return cls


V1_MAX_SPEED = 40.0
"""highway-env's ``Vehicle.MAX_SPEED`` [m/s] when version-1 files were written."""


def version1_feature_specs(sensor_range: float) -> list[dict[str, Any]]:
    """The feature specs of a version-1 file (car-following only), which names its features
    but carries no units or ranges: car-following-v0's as they were then, frozen here with
    the schema that needs them (``tests/recorder/test_env.py`` checks they still match)."""
    speed = {"unit": "m/s", "low": -V1_MAX_SPEED, "high": V1_MAX_SPEED}
    along, across = "velocity along the lane", "velocity across the lane"
    return [
        {
            "name": "d",
            "unit": "m",
            "low": 0.0,
            "high": float(sensor_range),
            "description": "bumper-to-bumper gap to the leader in the ego's lane "
            "(the sensor range when none is seen; negative only in a collision)",
        },
        {"name": "ego_vx", **speed, "description": f"the ego's {along}"},
        {"name": "ego_vy", **speed, "description": f"the ego's {across}"},
        {"name": "front_vx", **speed, "description": f"the leader's {along}"},
        {"name": "front_vy", **speed, "description": f"the leader's {across}"},
    ]
