"""``shapdrive recover``: turn the ``.part`` file of a killed recording into a ``.mcap``
that every MCAP reader accepts, as the mcap CLI's ``recover`` does.

A ``.part`` holds the chunks flushed before the kill but no summary, so indexed readers
(rerun's, the mcap library's seeking reader) refuse it, and stream readers differ on
what they keep. Recovery copies every complete chunk whose CRC checks, one output chunk
for each, with the metadata and attachments between them; skips and counts damaged
chunks; stops at the first record cut off (:func:`recorder.walk.walk`, the same walk
``drives`` and ``analyze`` make); and writes a fresh summary with a chunk index. Its
``shapdrive.session_end`` record has the recorder's fields (``status``, ``drives``,
``steps``) with status ``recovered``, and the counts of what was kept and lost, so
``analyze`` warns about the file as it does about a ``.part``.

The output is written beside the input under a temporary name, synced, and renamed to
``<name>.mcap`` only once complete: a crash leaves no ``.mcap`` that looks whole. The
same ``.part`` always gives the same bytes: nothing depends on the clock or the host.
"""

from __future__ import annotations

import contextlib
import inspect
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO

from google.protobuf.message import DecodeError
from google.protobuf.message import Message as ProtoMessage
from mcap.records import Attachment, Channel, Header, McapRecord, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from infra.files import PART_SUFFIX, atomic_path
from infra.jsontypes import JsonObject
from recorder.reader import (
    CUT_SHORT,
    DAMAGED,
    RECOVERED,
    end_record,
    is_part,
    read_header,
    read_raw,
    summarise_drives,
)
from recorder.schema import (
    END_METADATA_NAME,
    EVENT_TOPIC,
    STEP_TOPIC,
    MessageClass,
    classes_from_schema,
)
from recorder.walk import DriveFileError, Walk, walk
from recorder.writer import DriveFileWriter, close_chunk, finish_file

CHUNK_SIZE: int = inspect.signature(DriveFileWriter).parameters["chunk_size"].default
"""The recorder's chunk size, so a chunk too big for it is split where it would have been."""


@dataclass(frozen=True)
class RecoverReport:
    """What one recovery kept and lost."""

    part: Path
    path: Path
    """The ``.mcap`` written."""
    chunks_kept: int
    chunks_damaged: int
    """Chunks skipped: their data did not decompress or failed its CRC."""
    messages: dict[str, int]
    """Messages kept, by topic."""
    messages_orphaned: int
    """Messages of whole chunks dropped because their channel or schema was in a
    damaged chunk, so no reader could decode them."""
    steps: int
    drives: int
    """Drives kept whole: start and end events, and every step."""
    drives_cut_short: int
    """Drives without an end event: the recording stopped inside them."""
    drives_damaged: int
    """Drives a damaged chunk took a start event or some steps from."""
    bytes_discarded: int
    """Bytes of damaged chunks and of the record cut off at the end."""
    part_removed: bool = False
    recorded_status: str | None = field(default=None)
    """The status of a session-end record in the ``.part``, if the recorder wrote one
    before it was killed (between finishing and renaming)."""

    def session_end(self) -> JsonObject:
        """The ``shapdrive.session_end`` fields: the recorder's, then the counts."""
        out: JsonObject = {
            "status": RECOVERED,
            "drives": self.drives,
            "steps": self.steps,
            "drives_cut_short": self.drives_cut_short,
            "drives_damaged": self.drives_damaged,
            "chunks_kept": self.chunks_kept,
            "chunks_damaged": self.chunks_damaged,
            "messages": dict(self.messages),
            "messages_orphaned": self.messages_orphaned,
            "bytes_discarded": self.bytes_discarded,
            "recovered_from": self.part.name,
        }
        if self.recorded_status is not None:
            out["recorded_status"] = self.recorded_status
        return out

    def line(self) -> str:
        """One line for the terminal: what was kept, then what was lost."""
        lost = [
            plural(self.chunks_damaged, "damaged chunk"),
            f"{plural(self.messages_orphaned, 'message')} without a channel",
            plural(self.bytes_discarded, "byte"),
        ]
        shape = f"{plural(self.drives, 'whole drive')}, {self.drives_cut_short} cut short"
        if self.drives_damaged:
            shape += f", {self.drives_damaged} damaged"
        part = "removed" if self.part_removed else "kept"
        chunks = plural(self.chunks_kept, "chunk")
        return (
            f"{self.path}: kept {self.steps} steps ({shape}) in {chunks}; "
            f"lost {', '.join(lost)}; {self.part.name} {part}"
        )


def plural(n: object, noun: str) -> str:
    """``3 chunks``, ``1 chunk``; ``n`` may be any value a session-end record holds."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def target_of(part: Path) -> Path:
    """The ``.mcap`` a ``.part`` recovers to; refuses anything else, with what to do."""
    if is_part(part):
        return part.with_name(part.name.removesuffix(PART_SUFFIX))
    if part.name.endswith(".mcap") and part.is_file():
        read_header(part)  # a damaged .mcap is refused with the way to recover it:
        read_raw(part, topics=())  # a damaged summary, or a damaged chunk
        raise DriveFileError(f"{part} is a whole drive file; there is nothing to recover")
    raise DriveFileError(
        f"{part}: `shapdrive recover` takes the .mcap.part file a killed `shapdrive record` "
        f"leaves, not {part.name!r}"
    )


def _exists(target: Path, part: Path) -> FileExistsError:
    return FileExistsError(
        f"{target} already exists; move it away or delete it, then run "
        f"`shapdrive recover {part}` again"
    )


def recover(part: str | Path, *, remove_part: bool = False) -> RecoverReport:
    """Write ``<name>.mcap`` from ``<name>.mcap.part`` (see the module docstring); the
    ``.part`` is removed only if ``remove_part`` and only once the ``.mcap`` is in place.

    Raises :class:`FileExistsError` if the ``.mcap`` exists, :class:`DriveFileError` for
    an input that is not a shapdrive ``.part``."""
    part = Path(part)
    if not part.is_file():
        raise FileNotFoundError(f"{part} does not exist")
    target = target_of(part)
    if target.exists():
        raise _exists(target, part)
    read_header(part)  # a shapdrive file, of a version this release reads
    with atomic_path(target, suffix=".tmp") as tmp:
        with open(tmp, "wb") as out, open(part, "rb") as src:
            report = _copy(src, out, part, target)
        if target.exists():  # appeared while we copied
            raise _exists(target, part)
    if remove_part:
        part.unlink()
        report = replace(report, part_removed=True)
    return report


class _Copy:
    """Replays the records of whole chunks into a fresh writer, renumbering nothing it
    need not: schemas and channels are registered as they come, in the order they came."""

    def __init__(self, writer: Writer) -> None:
        self.writer = writer
        self.schemas: dict[int, tuple[int, Schema]] = {}  # old id -> (new id, record)
        # old id -> (new id, topic, message class)
        self.channels: dict[int, tuple[int, str, MessageClass | None]] = {}
        self.messages: dict[str, int] = {}
        self.orphaned = 0
        self.steps: dict[str, int] = {}
        self.starts: dict[str, ProtoMessage] = {}
        self.ends: dict[str, ProtoMessage] = {}

    def record(self, rec: McapRecord) -> None:
        if isinstance(rec, Schema):
            if rec.id not in self.schemas:
                new = self.writer.register_schema(rec.name, rec.encoding, rec.data)
                self.schemas[rec.id] = (new, rec)
        elif isinstance(rec, Channel):
            if rec.id in self.channels:
                return
            if rec.schema_id != 0 and rec.schema_id not in self.schemas:
                return  # its schema went with a damaged chunk; its messages are orphaned
            new_schema, schema = self.schemas.get(rec.schema_id, (0, None))
            cls = None
            if schema is not None and rec.topic in (STEP_TOPIC, EVENT_TOPIC):
                try:
                    cls = classes_from_schema(schema.name, bytes(schema.data))
                except Exception:  # a damaged descriptor: its messages kept, counted in no drive
                    cls = None
            new = self.writer.register_channel(
                rec.topic, rec.message_encoding, new_schema, dict(rec.metadata)
            )
            self.channels[rec.id] = (new, rec.topic, cls)
        elif isinstance(rec, Message):
            channel = self.channels.get(rec.channel_id)
            if channel is None:
                self.orphaned += 1
                return
            new, topic, cls = channel
            self.writer.add_message(
                new,
                log_time=rec.log_time,
                data=rec.data,
                publish_time=rec.publish_time,
                sequence=rec.sequence,
            )
            self.messages[topic] = self.messages.get(topic, 0) + 1
            if cls is not None:
                with contextlib.suppress(DecodeError):  # kept, but counted in no drive
                    self._count(topic, cls.FromString(rec.data))

    def _count(self, topic: str, msg: ProtoMessage) -> None:
        if topic == STEP_TOPIC:
            self.steps[msg.drive] = self.steps.get(msg.drive, 0) + 1
        else:
            (self.starts if msg.kind == 0 else self.ends)[msg.drive] = msg


def _copy(src: IO[bytes], out: IO[bytes], part: Path, target: Path) -> RecoverReport:
    tally = Walk(part.stat().st_size)
    writer = Writer(out, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
    copy = _Copy(writer)
    started = False
    recorded_end: JsonObject | None = None
    for item in walk(src, tally):
        if not started:  # the header comes first in any file that got this far
            header = item if isinstance(item, Header) else Header("", "")
            writer.start(profile=header.profile, library=header.library)
            started = True
            if isinstance(item, Header):
                continue
        if isinstance(item, list):  # one whole chunk: one chunk out
            for rec in item:
                copy.record(rec)
            close_chunk(writer)
        elif isinstance(item, Metadata):
            if item.name == END_METADATA_NAME:
                recorded_end = end_record(part, item.metadata)
            else:
                writer.add_metadata(item.name, dict(item.metadata))
        elif isinstance(item, Attachment):
            writer.add_attachment(
                create_time=item.create_time,
                log_time=item.log_time,
                name=item.name,
                media_type=item.media_type,
                data=item.data,
            )
        else:  # a schema, channel or message outside any chunk; indexes are rebuilt
            copy.record(item)
    if not started:
        writer.start()
    drives = summarise_drives(copy.starts, copy.ends, copy.steps)
    report = RecoverReport(
        part=part,
        path=target,
        chunks_kept=tally.chunks,
        chunks_damaged=tally.damaged_chunks,
        messages=dict(sorted(copy.messages.items())),
        messages_orphaned=copy.orphaned,
        steps=sum(copy.steps.values()),
        drives=sum(d.complete for d in drives),
        drives_cut_short=sum(d.outcome == CUT_SHORT for d in drives),
        drives_damaged=sum(d.outcome == DAMAGED for d in drives),
        bytes_discarded=tally.damaged_bytes + tally.tail_bytes,
        recorded_status=None if recorded_end is None else str(recorded_end.get("status")),
    )
    writer.add_metadata(
        END_METADATA_NAME, {k: json.dumps(v) for k, v in report.session_end().items()}
    )
    finish_file(writer)
    return report


__all__ = ["RecoverReport", "recover", "target_of"]
