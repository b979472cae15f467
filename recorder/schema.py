"""Protobuf schemas of the MCAP drive files, built from a recording's names.

The step message has one named field per feature and per action's Q-value, so the
schema is generated for each recording from its scenario's names
(:class:`recorder.scenario.ScenarioSpec`) rather than kept in a ``.proto`` file. The
compiled descriptors are embedded in each MCAP file as its schema (``FileDescriptorSet``),
so any MCAP reader decodes the file without this package, and :func:`classes_from_schema`
decodes it from that embedded schema alone, without knowing the names in advance.

The versions this release reads: 1 holds only car-following's names; 2 adds the
scenario's units, ranges, groups, observation and step time to the metadata record; 3
names the policy (``policy``: algorithm, layer sizes, activation) and each of its recorded
outputs (``outputs``, see :func:`policy_outputs`): a DQN's ``q_<Action>``, a QR-DQN's
``q_<Action>`` (the mean of its quantiles) and ``quantile_std_<Action>``, a PPO's or
A2C's ``logit_<Action>``, ``value`` and ``p_<Action>``; files of versions 1 and 2 are DQN
recordings and read as such. 4 gives every vehicle an id for the whole drive (the scene's
entity id; its role is the entity's first metadata entry, ``role``, in every version),
names in ``vehicle_rows`` the observation rows (feature groups) it maps to vehicles, and
records in each step's ``vehicle_<row>`` field the id of the vehicle filling that row
(empty: none); files of versions 1-3 read without ids. Bump :data:`SCHEMA_VERSION`
whenever a field or metadata key changes meaning.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from functools import cache

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import Message

from infra.jsontypes import JsonMapping, JsonObject, as_str

SCHEMA_VERSION = "4"
READABLE_VERSIONS = ("1", "2", "3", "4")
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

MessageClass = type[Message]
"""A generated protobuf message class (``DriveStep``, ``DriveEvent``); protobuf is untyped."""


def q_field(action: str) -> str:
    """The step message's field (and Parquet column) holding Q(s, action)."""
    return f"q_{action}"


OUTPUT_KINDS: dict[str, tuple[str, bool]] = {
    "q": ("Q(s, {a}): the discounted return the network expects of {a}, then the policy", True),
    "logit": (
        "the actor's logit of {a}: its log-probability up to one constant per state "
        "(additive, so its Shapley values add up; argmax is the deterministic action)",
        True,
    ),
    "value": ("V(s): the critic's expected discounted return of the state", True),
    "probability": (
        "the actor's probability of {a}, softmax of the logits (recorded, not explained: "
        "a softmax is not additive)",
        False,
    ),
    "quantile_std": (
        "the standard deviation of {a}'s return quantiles (QR-DQN's spread; not explained)",
        False,
    ),
}
"""Each output kind's description and whether the analysis explains it."""

_ALGO_OUTPUTS = {
    "dqn": (("q", True),),
    "qrdqn": (("q", True), ("quantile_std", True)),
    "ppo": (("logit", True), ("value", False), ("probability", True)),
    "a2c": (("logit", True), ("value", False), ("probability", True)),
}
"""Each algorithm's outputs in recorded order: (kind, one per action?)."""

_PREFIX = {"q": "q", "logit": "logit", "probability": "p", "quantile_std": "quantile_std"}


def policy_outputs(algo: str, actions: Sequence[str]) -> list[JsonObject]:
    """The outputs a policy of ``algo`` records, named here where they are made: one dict
    each with ``name`` (the step field and Parquet column), ``kind``, ``action`` (None for
    ``value``), ``explained`` and ``description``. The action scores (``q`` or ``logit``)
    come first, in action order; their argmax is the policy's deterministic action."""
    if algo not in _ALGO_OUTPUTS:
        raise ValueError(f"unknown algorithm {algo!r}; known: {list(_ALGO_OUTPUTS)}")
    out: list[JsonObject] = []
    for kind, per_action in _ALGO_OUTPUTS[algo]:
        text, explained = OUTPUT_KINDS[kind]
        for a in actions if per_action else (None,):
            out.append(
                {
                    "name": f"{_PREFIX[kind]}_{a}" if a is not None else kind,
                    "kind": kind,
                    "action": a,
                    "explained": explained,
                    "description": text.format(a=a),
                }
            )
    return out


def score_fields(outputs: Sequence[JsonMapping]) -> list[str]:
    """The action scores' names (``q_*`` or ``logit_*``), in action order."""
    return [as_str(o["name"], "an output's name") for o in outputs if o["kind"] in ("q", "logit")]


def score_label(outputs: Sequence[JsonMapping]) -> str:
    """How texts name an action's score: ``Q`` (Q-values) or ``logit``, as in ``Q(IDLE)``."""
    return "logit" if any(o["kind"] == "logit" for o in outputs) else "Q"


def output_fields(outputs: Sequence[JsonMapping]) -> list[str]:
    """Every recorded output's name, in recorded order."""
    return [as_str(o["name"], "an output's name") for o in outputs]


def _field(
    msg: descriptor_pb2.DescriptorProto, name: str, number: int, ftype: int, type_name: str = ""
) -> None:
    f = msg.field.add(name=name, number=number, type=ftype, label=_F.LABEL_OPTIONAL)
    if type_name:
        f.type_name = type_name


def _file_proto(
    features: Sequence[str],
    actions: Sequence[str],
    reward_terms: Sequence[str],
    outputs: Sequence[str] | None,
    rows: Sequence[str] = (),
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
    for name in outputs if outputs is not None else [q_field(a) for a in actions]:
        _field(step, name, next(n), _F.TYPE_FLOAT)
    _field(step, "action", next(n), _F.TYPE_ENUM, f".{PACKAGE}.Action")
    _field(step, "greedy", next(n), _F.TYPE_BOOL)  # False: an epsilon-random action
    _field(step, "reward", next(n), _F.TYPE_DOUBLE)
    for term in reward_terms:
        _field(step, term, next(n), _F.TYPE_DOUBLE)
    for flag in ("collision", "terminated", "truncated"):
        _field(step, flag, next(n), _F.TYPE_BOOL)
    for row in rows:  # the id of the vehicle in that observation row; "" for none
        _field(step, f"vehicle_{row}", next(n), _F.TYPE_STRING)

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
    features: tuple[str, ...],
    actions: tuple[str, ...],
    reward_terms: tuple[str, ...] = (),
    outputs: tuple[str, ...] | None = None,
    rows: tuple[str, ...] = (),
) -> tuple[MessageClass, MessageClass]:
    """``(DriveStep, DriveEvent)`` message classes for these names, from a private
    descriptor pool (one per set of names). ``outputs`` are the policy's recorded
    outputs' names (default: a DQN's ``q_<Action>``); ``rows`` the observation rows whose
    vehicle each step names."""
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_proto(features, actions, reward_terms, outputs, rows))
    step = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.DriveStep"))
    event = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.DriveEvent"))
    return step, event


_FROM_SCHEMA: dict[tuple[str, str], MessageClass] = {}


def classes_from_schema(name: str, data: bytes) -> MessageClass:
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


def version1_feature_specs(sensor_range: float) -> list[JsonObject]:
    """The feature specs of a version-1 file (car-following only), which names its features
    but carries no units or ranges: car-following-v0's as they were then, frozen here with
    the schema that needs them (``tests/recorder/test_env.py`` checks they still match)."""
    speed: JsonObject = {"unit": "m/s", "low": -V1_MAX_SPEED, "high": V1_MAX_SPEED}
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
