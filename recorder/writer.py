"""A crash-safe MCAP writer for one recording session.

The file is written as ``<name>.mcap.part`` and renamed to ``<name>.mcap`` only after a
clean ``finish``: a file named ``.mcap`` is always complete. A chunk is closed and
handed to the OS every ``flush_steps`` steps (default 200; ``bench/record_speed.py``
measures the rate, docs/recording.md the time), so a SIGKILL loses at most that open chunk,
and what was flushed reads back (see :mod:`recorder.reader`). Chunks of a few hundred
steps keep readers fast: rerun's MCAP reader pays a fixed cost per chunk, so tiny chunks
slow ingest many times over.

``log_time`` is integer nanoseconds of *simulated* time since the session's start: the
drives of a session follow one another on one clock, each starting 1 s after the
previous one ended. ``publish_time`` equals ``log_time``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from importlib.metadata import version
from pathlib import Path
from types import TracebackType

from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from infra.files import PART_SUFFIX
from recorder.schema import (
    END_METADATA_NAME,
    EVENT_TOPIC,
    METADATA_NAME,
    MODEL_ATTACHMENT,
    SCENE_TOPIC,
    STEP_TOPIC,
)


def _version() -> str:
    return version("shapdrive")


def close_chunk(writer: Writer) -> None:
    """``writer.flush()``: close the open chunk and write it out (untyped in mcap)."""
    flush: Callable[[], None] = writer.flush
    flush()


def finish_file(writer: Writer) -> None:
    """``writer.finish()``: the summary, the chunk index and the footer (untyped in mcap)."""
    finish: Callable[[], None] = writer.finish
    finish()


class DriveFileWriter:
    """Writes one session's drives; a context manager that never leaves a false ``.mcap``.

    On a clean exit the file is finished and renamed. On an exception the ``.part`` file
    is finished as far as possible and kept, for recovery, and the exception propagates.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: dict[str, str],
        model_bytes: bytes,
        *,
        chunk_size: int = 256 * 1024,
        flush_steps: int = 200,
    ) -> None:
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise ValueError(f"a drive file must end in .mcap, got {self.path}")
        self.part = self.path.with_name(self.path.name + PART_SUFFIX)
        self.flush_steps = max(1, int(flush_steps))
        # flush() below pushes each closed chunk through this buffer to the OS.
        self._file = open(self.part, "wb")  # noqa: SIM115
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"shapdrive {_version()}")
        self._channels: dict[str, int] = {}
        self._since_flush = 0
        self._closed = False
        self._writer.add_metadata(METADATA_NAME, metadata)
        self._writer.add_attachment(
            create_time=0,
            log_time=0,
            name=MODEL_ATTACHMENT,
            media_type="application/zip",
            data=model_bytes,
        )

    def _write(self, topic: str, message: Message, log_time: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            schema = register_schema(self._writer, type(message))
            channel = self._writer.register_channel(topic, MessageEncoding.Protobuf, schema)
            self._channels[topic] = channel
        self._writer.add_message(
            channel, log_time=log_time, data=message.SerializeToString(), publish_time=log_time
        )

    def step(self, message: Message, scene: SceneUpdate | None, log_time: int) -> None:
        self._write(STEP_TOPIC, message, log_time)
        if scene is not None:
            self._write(SCENE_TOPIC, scene, log_time)
        self._since_flush += 1
        if self._since_flush >= self.flush_steps:
            self.flush()

    def event(self, message: Message, log_time: int) -> None:
        self._write(EVENT_TOPIC, message, log_time)

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS."""
        close_chunk(self._writer)
        self._since_flush = 0

    def finish(self, summary: Mapping[str, object]) -> Path:
        """Write the end record, the index and the footer, then rename to ``.mcap``."""
        self._writer.add_metadata(END_METADATA_NAME, {k: json.dumps(v) for k, v in summary.items()})
        finish_file(self._writer)
        self._file.close()
        self._closed = True
        os.replace(self.part, self.path)
        return self.path

    def abort(self) -> None:
        """Keep what was flushed in the ``.part`` file and close it; never rename."""
        if self._closed:
            return
        self._closed = True
        try:
            close_chunk(self._writer)
        except Exception:  # the disk may be full: keep what is there
            pass
        finally:
            self._file.close()

    def __enter__(self) -> DriveFileWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is not None:
            self.abort()
