"""Read drive files back: metadata, the model, and decoded messages, from ``.mcap`` or a
``.part`` left by a killed recorder.

A ``.part`` file holds the chunks that were flushed before the kill; the stream reader
yields them and stops at the truncated record. :func:`read_session` says how much came
back.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from recorder.scenario import ScenarioSpec
from recorder.schema import (
    END_METADATA_NAME,
    EVENT_TOPIC,
    METADATA_NAME,
    MODEL_ATTACHMENT,
    READABLE_VERSIONS,
    STEP_TOPIC,
    classes_from_schema,
)
from recorder.writer import PART_SUFFIX

log = logging.getLogger(__name__)


class DriveFileError(ValueError):
    """Not a shapdrive drive file, or one this version cannot read; says what to do."""


@dataclass
class RawSession:
    """Everything in one drive file, messages still encoded."""

    path: Path
    metadata: dict[str, str]
    end: dict[str, Any] | None
    model: bytes | None
    messages: dict[str, list[tuple[int, bytes]]]
    truncated: bool
    recovered: bool
    extra: dict[str, Any] = field(default_factory=dict)
    schemas: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    """``{topic: (schema name, FileDescriptorSet bytes)}``, as embedded in the file."""


def is_part(path: Path) -> bool:
    return path.name.endswith(".mcap" + PART_SUFFIX)


def read_raw(path: str | Path, topics: tuple[str, ...] = (STEP_TOPIC, EVENT_TOPIC)) -> RawSession:
    """Stream every record of ``path``; a truncated tail is tolerated and reported."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    channels: dict[int, tuple[str, int]] = {}
    schemas: dict[int, tuple[str, bytes]] = {}
    meta: dict[str, str] | None = None
    end: dict[str, Any] | None = None
    model: bytes | None = None
    messages: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    truncated = False
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, validate_crcs=False).records:
                if isinstance(rec, Message):
                    topic = channels.get(rec.channel_id, ("", 0))[0]
                    if topic in messages:
                        messages[topic].append((rec.log_time, rec.data))
                elif isinstance(rec, Channel):
                    channels[rec.id] = (rec.topic, rec.schema_id)
                elif isinstance(rec, Schema):
                    schemas[rec.id] = (rec.name, bytes(rec.data))
                elif isinstance(rec, Metadata):
                    if rec.name == METADATA_NAME:
                        meta = dict(rec.metadata)
                    elif rec.name == END_METADATA_NAME:
                        end = {k: json.loads(v) for k, v in rec.metadata.items()}
                elif isinstance(rec, Attachment) and rec.name == MODEL_ATTACHMENT:
                    model = bytes(rec.data)
        except McapError as e:
            if meta is None and not any(messages.values()):
                raise DriveFileError(
                    f"{path} is not a readable MCAP file ({e!r}); is it a shapdrive drive file?"
                ) from None
            truncated = True
        except Exception as e:  # a damaged record: keep what came before it
            if meta is None:
                raise DriveFileError(f"{path} is damaged before its metadata ({e!r})") from None
            truncated = True
    if meta is None:
        raise DriveFileError(
            f"{path} has no '{METADATA_NAME}' metadata record: it is an MCAP file, but not one "
            "written by `shapdrive record`"
        )
    check_version(path, meta)
    return RawSession(
        path,
        meta,
        end,
        model,
        messages,
        truncated or end is None,
        recovered=is_part(path) or truncated,
        schemas={t: schemas[s] for t, s in channels.values() if s in schemas},
    )


def check_version(path: Path, meta: dict[str, str]) -> None:
    """Raise :class:`DriveFileError` for a schema version this release cannot read."""
    version = meta.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise DriveFileError(
            f"{path} has drive schema version {version!r}; this shapdrive reads versions "
            f"{list(READABLE_VERSIONS)}. Re-record it, or use the shapdrive release that wrote it"
        )


def scenario_of(meta: dict[str, str]) -> ScenarioSpec:
    """The recording's scenario, from its metadata record.

    Version-1 files (car-following only) name their features and actions but carry no
    units or ranges: those are completed from car-following's own description, with the
    sensor range of the recorded config.
    """
    if meta.get("schema_version") == "1":
        from recorder.envs.car_following import feature_specs

        config = json.loads(meta["env_config"])
        specs = feature_specs(float(config.get("sensor_range", 100.0)))
        if [f.name for f in specs] != json.loads(meta["features"]):
            raise DriveFileError("a version-1 file with features other than car-following's")
        meta = {
            **meta,
            "feature_specs": json.dumps([f.to_dict() for f in specs]),
            "observation": json.dumps({"type": "car-following", "shape": [len(specs)]}),
            "dt": repr(1.0 / float(config.get("policy_frequency", 1))),
            "scene": "true",
        }
    return ScenarioSpec.from_metadata(meta)


@dataclass(frozen=True)
class DriveSummary:
    id: str
    index: int
    seed: int
    steps: int
    outcome: str
    episode_return: float


@dataclass(frozen=True)
class SessionSummary:
    path: Path
    status: str
    model_sha256: str
    reward: str
    seed: int
    drives: tuple[DriveSummary, ...]
    env_id: str = ""

    @property
    def steps(self) -> int:
        return sum(d.steps for d in self.drives)


def message_class(raw: RawSession, topic: str) -> type:
    """The topic's message class, from the schema the file embeds."""
    if topic not in raw.schemas:
        raise DriveFileError(f"{raw.path} has no schema for {topic}")
    return classes_from_schema(*raw.schemas[topic])


def decode(raw: RawSession, topic: str) -> Iterator[Any]:
    if not raw.messages.get(topic):
        return
    cls = message_class(raw, topic)
    for _, data in raw.messages[topic]:
        yield cls.FromString(data)


def read_session(path: str | Path) -> SessionSummary:
    """Per-drive step counts, outcomes and returns of one session file."""
    raw = read_raw(path)
    steps: dict[str, int] = {}
    for msg in decode(raw, STEP_TOPIC):
        steps[msg.drive] = steps.get(msg.drive, 0) + 1
    starts: dict[str, Any] = {}
    ends: dict[str, Any] = {}
    for ev in decode(raw, EVENT_TOPIC):
        (starts if ev.kind == 0 else ends)[ev.drive] = ev
    drives = []
    for drive, start in starts.items():
        end = ends.get(drive)
        outcome = end.outcome if end is not None else "lost (file truncated)"
        ret = end.episode_return if end is not None else float("nan")
        drives.append(
            DriveSummary(drive, start.index, start.seed, steps.get(drive, 0), outcome, ret)
        )
    if raw.end is not None:
        status = str(raw.end.get("status", "complete"))
    else:
        status = "partial (recovered)"
    return SessionSummary(
        Path(path),
        status,
        raw.metadata["model_sha256"],
        raw.metadata.get("reward", "?"),
        int(raw.metadata["seed"]),
        tuple(drives),
        raw.metadata.get("env_id", ""),
    )


def find_drive_files(inputs: list[str | Path]) -> list[Path]:
    """MCAP files (and ``.part`` files) named directly or inside the given folders, sorted;
    a URI (``s3://...``, :mod:`recorder.storage`) stays a URI string."""
    from recorder.storage import is_uri, list_drive_files

    out: list[Path] = []
    for item in inputs:
        if is_uri(item):
            out.extend(list_drive_files(str(item)))  # type: ignore[arg-type]
            continue
        p = Path(item)
        if p.is_dir():
            found = sorted([*p.glob("*.mcap"), *p.glob("*.mcap" + PART_SUFFIX)])
            if not found:
                raise FileNotFoundError(
                    f"{p} holds no .mcap files; record some with `shapdrive record --out {p}`"
                )
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p} does not exist")
    return out
