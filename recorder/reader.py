"""Read drive files back: metadata, the model, and decoded messages, from ``.mcap`` or a
``.part`` left by a killed recorder.

Every reader here walks a file with :func:`recorder.walk.walk`, the one tolerant pass
over the data section, so that ``shapdrive drives``, ``analyze`` and ``recover`` agree on
what a damaged file holds. :func:`read_header` is the one check of what a file is, shared by
``drives`` and ``analyze``: a ``.mcap`` must have its summary, a ``.part`` need not, and
a ``.mcap`` without one is refused with the way out (rename, ``shapdrive recover``).
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, cast

from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from infra.files import PART_SUFFIX
from infra.jsontypes import JsonMapping, JsonObject, as_list, as_object
from infra.storage import is_uri, list_drive_files
from recorder.scenario import ScenarioSpec
from recorder.schema import (
    END_METADATA_NAME,
    EVENT_TOPIC,
    METADATA_NAME,
    MODEL_ATTACHMENT,
    READABLE_VERSIONS,
    STEP_TOPIC,
    MessageClass,
    classes_from_schema,
    policy_outputs,
    version1_feature_specs,
)
from recorder.walk import Bounded, DriveFileError, Walk, chunk_data, record_cap, records, walk

log = logging.getLogger(__name__)

RECOVERED = "recovered"
"""The session-end status ``shapdrive recover`` writes (:mod:`recorder.recover`)."""
CUT_SHORT = "cut short"
"""A drive's outcome when the file ends before its end event: the recorder was killed."""
DAMAGED = "damaged"
"""A drive's outcome when a damaged chunk took its start event or some of its steps."""


def damaged_mcap(path: Path, why: str) -> DriveFileError:
    """The refusal of a ``.mcap`` that is not whole, with the way to keep what it holds;
    ``drives``, ``analyze`` and ``recover`` all say this."""
    part = path.with_name(path.name + PART_SUFFIX)
    return DriveFileError(
        f"{path} is named .mcap but is damaged ({why}); rename it to {part.name} and run "
        f"`shapdrive recover {part}` to keep every complete chunk"
    )


def _file_size(path: Path) -> int:
    return path.stat().st_size


def _no_metadata(path: Path, tally: Walk) -> DriveFileError:
    if tally.header is None:
        return DriveFileError(
            f"{path} is not a readable MCAP file ({tally.error!r}); is it a shapdrive drive file?"
        )
    if tally.error is not None:
        return DriveFileError(f"{path} is damaged before its metadata ({tally.error!r})")
    return DriveFileError(
        f"{path} has no '{METADATA_NAME}' metadata record: it is an MCAP file, but not one "
        "written by `shapdrive record`"
    )


@dataclass
class RawSession:
    """Everything in one drive file, messages still encoded."""

    path: Path
    metadata: dict[str, str]
    end: JsonObject | None
    model: bytes | None
    messages: dict[str, list[tuple[int, bytes]]]
    truncated: bool
    recovered: bool
    extra: dict[str, object] = field(default_factory=dict)
    schemas: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    """``{topic: (schema name, FileDescriptorSet bytes)}``, as embedded in the file."""
    walk: Walk | None = None
    """What the walk over the file met: whole and damaged chunks, a cut-off tail."""


def is_part(path: Path) -> bool:
    return path.name.endswith(".mcap" + PART_SUFFIX)


def is_recovered(end: JsonMapping | None) -> bool:
    """Whether a session-end record is the one ``shapdrive recover`` wrote."""
    return end is not None and end.get("status") == RECOVERED


def read_raw(path: str | Path, topics: tuple[str, ...] = (STEP_TOPIC, EVENT_TOPIC)) -> RawSession:
    """Walk every record of ``path`` (:func:`walk`): a ``.part`` gives what its whole
    chunks hold; a ``.mcap`` with damage in its data section is refused."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    channels: dict[int, tuple[str, int]] = {}
    schemas: dict[int, tuple[str, bytes]] = {}
    meta: dict[str, str] | None = None
    end: JsonObject | None = None
    model: bytes | None = None
    messages: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    tally = Walk(_file_size(path))
    with open(path, "rb") as f:
        for rec in records(walk(f, tally)):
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
                    end = end_record(path, rec.metadata)
            elif isinstance(rec, Attachment) and rec.name == MODEL_ATTACHMENT:
                model = bytes(rec.data)
    if meta is None:
        raise _no_metadata(path, tally)
    check_metadata(path, meta)
    damage = tally.damage
    if damage and not is_part(path):
        raise damaged_mcap(path, damage)
    return RawSession(
        path,
        meta,
        end,
        model,
        messages,
        damage is not None or end is None,
        recovered=is_part(path) or damage is not None or is_recovered(end),
        schemas={t: schemas[s] for t, s in channels.values() if s in schemas},
        walk=tally,
    )


def read_header(path: str | Path) -> tuple[dict[str, str], bytes | None, JsonObject | None]:
    """The ``shapdrive`` metadata, the attached model and, for a ``.mcap``, the session-end
    record: what a drive file is, checked the same way for ``drives`` and ``analyze``.

    Raises :class:`DriveFileError` for a foreign file, an unknown version, or a ``.mcap``
    whose summary is missing or damaged (a file cut off, or one renamed from ``.part``):
    seeking readers such as rerun's need that summary, and a stream reader would quietly
    read only part of the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    meta: dict[str, str] | None = None
    model: bytes | None = None
    tally = Walk(_file_size(path))
    with open(path, "rb") as f:
        # the recorder writes metadata and model before the first chunk
        for rec in walk(f, tally):
            if isinstance(rec, list | Message):
                break
            if isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                meta = dict(rec.metadata)
            elif isinstance(rec, Attachment) and rec.name == MODEL_ATTACHMENT:
                model = bytes(rec.data)
    if meta is None:
        raise _no_metadata(path, tally)
    check_metadata(path, meta)
    end = None if is_part(path) else _summary_end(path)
    return meta, model, end


def _summary_end(path: Path) -> JsonObject | None:
    """The session-end record, found through the summary, after checking that the summary
    and chunk index are whole and that every chunk they point at passes its CRC (rerun's
    reader hangs on a damaged chunk). Raises :func:`damaged_mcap`."""
    size = _file_size(path)
    try:
        with open(path, "rb") as f:
            f.seek(max(size - len(MCAP0_MAGIC), 0))
            if f.read() != MCAP0_MAGIC:
                raise _Damaged("it does not end with the MCAP magic: cut off, or never finished")
            f.seek(0)
            cap = record_cap(size)
            bounded = cast(IO[bytes], Bounded(f, size, cap))  # mcap calls read, seek, tell
            reader = SeekingReader(bounded, record_size_limit=cap)
            summary = reader.get_summary()
            if summary is None:
                raise _Damaged("it has no summary section")
            stats = summary.statistics
            if stats is not None and stats.message_count and not summary.chunk_indexes:
                raise _Damaged("its summary has no chunk index")
            damaged = []
            for ci in summary.chunk_indexes:
                if ci.chunk_start_offset + ci.chunk_length > size:
                    raise _Damaged(f"its chunk index points past its end, at byte {size}")
                f.seek(ci.chunk_start_offset)
                records = StreamReader(
                    bounded, skip_magic=True, emit_chunks=True, record_size_limit=cap
                )
                chunk = next(records.records)
                if not isinstance(chunk, Chunk) or chunk_data(chunk, path) is None:
                    damaged.append(ci.chunk_start_offset)
            if damaged:
                raise _Damaged(
                    f"damaged data in {len(damaged)} of its {len(summary.chunk_indexes)} chunks, "
                    f"the first at byte {damaged[0]}"
                )
            end = None
            for m in reader.iter_metadata():
                if m.name == END_METADATA_NAME:
                    end = end_record(path, m.metadata)
    except _Damaged as e:
        raise damaged_mcap(path, str(e)) from None
    except DriveFileError:
        raise
    except Exception as e:
        raise damaged_mcap(path, f"its summary is unreadable: {e!r:.200}") from None
    return end


class _Damaged(Exception):
    """What :func:`_summary_end` found wrong, in words for :func:`damaged_mcap`."""


def check_version(path: Path, meta: dict[str, str]) -> None:
    """Raise :class:`DriveFileError` for a schema version this release cannot read."""
    version = meta.get("schema_version")
    if version not in READABLE_VERSIONS:
        raise DriveFileError(
            f"{path} has drive schema version {version!r}; this shapdrive reads versions "
            f"{list(READABLE_VERSIONS)}. Re-record it, or use the shapdrive release that wrote it"
        )


REQUIRED_KEYS = ("schema_version", "env_id", "env_config", "features", "actions", "seed")
"""The metadata keys every version writes."""
_SEED = re.compile(r"[0-9]{1,20}")
_SHA256 = re.compile(r"[0-9a-f]{64}")


def check_metadata(path: Path, meta: dict[str, str]) -> None:
    """Raise :class:`DriveFileError` unless the metadata record is one this release reads
    and every value the readers parse from it parses (a damaged or crafted record must be
    refused here, not surface later as a KeyError or a TypeError)."""
    check_version(path, meta)
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise DriveFileError(
            f"{path}: its metadata record lacks {missing}; the file is damaged, or not a "
            "shapdrive drive file"
        )
    if not _SEED.fullmatch(meta["seed"]) or not _SHA256.fullmatch(meta.get("model_sha256", "")):
        raise DriveFileError(f"{path}: its metadata record's seed or model_sha256 is damaged")
    try:
        scenario_of(meta)
        outputs_of(meta)
        policy_of(meta)
    except DriveFileError as e:
        raise DriveFileError(f"{path}: {e}") from None
    except Exception as e:  # any parse of a damaged record: JSON, types, missing keys
        raise DriveFileError(
            f"{path}: its metadata record is damaged ({type(e).__name__}: {str(e)[:160]})"
        ) from None


def end_record(path: Path, metadata: Mapping[str, str]) -> JsonObject:
    """The session-end record's values (each JSON), or :class:`DriveFileError`."""
    try:
        return {k: json.loads(v) for k, v in metadata.items()}
    except (ValueError, RecursionError):
        raise DriveFileError(f"{path}: its session-end record is damaged") from None


def scenario_of(meta: dict[str, str]) -> ScenarioSpec:
    """The recording's scenario, from its metadata record.

    Version-1 files (car-following only) name their features and actions but carry no
    units or ranges: those are completed from car-following's own description, with the
    sensor range of the recorded config.
    """
    if meta.get("schema_version") == "1":
        config = json.loads(meta["env_config"])
        specs = version1_feature_specs(float(config.get("sensor_range", 100.0)))
        if [f["name"] for f in specs] != json.loads(meta["features"]):
            raise DriveFileError("a version-1 file with features other than car-following's")
        meta = {
            **meta,
            "feature_specs": json.dumps(specs),
            "observation": json.dumps({"type": "car-following", "shape": [len(specs)]}),
            "dt": repr(1.0 / float(config.get("policy_frequency", 1))),
            "scene": "true",
        }
    return ScenarioSpec.from_metadata(meta)


def outputs_of(meta: Mapping[str, str]) -> list[JsonObject]:
    """The policy's recorded outputs (:func:`recorder.schema.policy_outputs`), from the
    metadata record; files before version 3 are DQN recordings of ``q_<Action>``."""
    if "outputs" in meta:
        found = as_list(json.loads(meta["outputs"]), "outputs")
        return [as_object(o, f"outputs[{i}]") for i, o in enumerate(found)]
    return policy_outputs("dqn", json.loads(meta["actions"]))


def policy_of(meta: Mapping[str, str]) -> JsonObject:
    """The recorded policy's ``algo``, ``sizes`` and ``activation`` (files before version 3:
    a ReLU DQN, sizes not recorded)."""
    if "policy" in meta:
        return dict(as_object(json.loads(meta["policy"]), "policy"))
    return {"algo": "dqn", "sizes": [], "activation": "relu"}


@dataclass(frozen=True)
class DriveSummary:
    id: str
    index: int | None
    """None when the drive's events were lost with a damaged chunk."""
    seed: int | None
    steps: int
    outcome: str
    """The end event's outcome, :data:`CUT_SHORT` or :data:`DAMAGED`."""
    episode_return: float

    @property
    def complete(self) -> bool:
        return self.outcome not in (CUT_SHORT, DAMAGED)


@dataclass(frozen=True)
class SessionSummary:
    path: Path
    status: str
    model_sha256: str
    reward: str
    seed: int
    drives: tuple[DriveSummary, ...]
    env_id: str = ""
    end: JsonObject | None = None
    """The session-end record (a recovered file's says what recovery kept and lost)."""
    damaged_chunks: int = 0
    """Chunks skipped as damaged while reading a ``.part``."""

    @property
    def steps(self) -> int:
        return sum(d.steps for d in self.drives)


def message_class(raw: RawSession, topic: str) -> MessageClass:
    """The topic's message class, from the schema the file embeds."""
    if topic not in raw.schemas:
        raise DriveFileError(f"{raw.path} has no schema for {topic}")
    try:
        return classes_from_schema(*raw.schemas[topic])
    except Exception as e:  # a damaged descriptor: protobuf raises TypeError, DecodeError...
        raise DriveFileError(
            f"{raw.path}: its schema for {topic} is damaged ({e!s:.120})"
        ) from None


def decode(raw: RawSession, topic: str) -> Iterator[ProtoMessage]:
    if not raw.messages.get(topic):
        return
    cls = message_class(raw, topic)
    for _, data in raw.messages[topic]:
        try:
            yield cls.FromString(data)
        except DecodeError:
            raise DriveFileError(f"{raw.path}: a {topic} message is damaged") from None


def summarise_drives(
    starts: dict[str, ProtoMessage], ends: dict[str, ProtoMessage], steps: dict[str, int]
) -> tuple[DriveSummary, ...]:
    """One summary a drive seen in the start events, end events or steps, in that order:
    complete (both events, and as many steps as the end event counts), :data:`CUT_SHORT`
    (no end event: the file ends inside the drive) or :data:`DAMAGED` (a damaged chunk
    took some of it). ``drives`` and ``recover`` count drives with this."""
    out = []
    for drive in dict.fromkeys([*starts, *ends, *steps]):
        start, end, n = starts.get(drive), ends.get(drive), steps.get(drive, 0)
        first = start if start is not None else end
        if end is None:
            outcome, ret = CUT_SHORT, float("nan")
        else:
            ret = end.episode_return
            outcome = end.outcome if start is not None and n == end.length else DAMAGED
        out.append(
            DriveSummary(
                drive,
                first.index if first is not None else None,
                first.seed if first is not None else None,
                n,
                outcome,
                ret,
            )
        )
    return tuple(out)


def read_session(path: str | Path) -> SessionSummary:
    """Per-drive step counts, outcomes and returns of one session file, after the same
    check ``analyze`` makes (:func:`read_header`), so both agree on a damaged file."""
    read_header(path)
    raw = read_raw(path)
    steps: dict[str, int] = {}
    for msg in decode(raw, STEP_TOPIC):
        steps[msg.drive] = steps.get(msg.drive, 0) + 1
    starts: dict[str, ProtoMessage] = {}
    ends: dict[str, ProtoMessage] = {}
    for ev in decode(raw, EVENT_TOPIC):
        (starts if ev.kind == 0 else ends)[ev.drive] = ev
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
        summarise_drives(starts, ends, steps),
        raw.metadata.get("env_id", ""),
        raw.end,
        raw.walk.damaged_chunks if raw.walk else 0,
    )


def find_drive_files(inputs: list[str | Path]) -> list[Path]:
    """MCAP files (and ``.part`` files) named directly or inside the given folders, sorted;
    a URI (``s3://...``, :mod:`infra.storage`) stays a URI string.

    In a folder, a ``.part`` beside its ``.mcap`` (kept after ``shapdrive recover``) is
    left out: both hold the same drives."""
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
            names = {f.name for f in found}
            for f in found:
                if is_part(f) and f.name.removesuffix(PART_SUFFIX) in names:
                    log.info("leaving out %s: %s is beside it", f, f.name.removesuffix(PART_SUFFIX))
                    continue
                out.append(f)
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p} does not exist")
    return out
