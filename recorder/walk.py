"""The one tolerant pass over a drive file's data section, which every reader shares.

Each chunk is decompressed and its CRC checked, a damaged chunk is skipped and counted,
and the walk stops at the first record cut off, so ``shapdrive drives``, ``analyze``
(``.part`` files) and ``recover`` agree on what a damaged file holds. The file is hostile
until read: every length it declares is checked against the file and the caps
(:mod:`infra.limits`) before anything is allocated.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import IO, cast

import zstandard
from mcap.records import Chunk, DataEnd, Header, McapRecord
from mcap.stream_reader import StreamReader, breakup_chunk

from infra.limits import limits, over


class DriveFileError(ValueError):
    """Not a shapdrive drive file, or one this version cannot read; says what to do."""


@dataclass
class Walk:
    """What :func:`walk` met: how many chunks were whole, how many damaged, where and
    why it stopped. A sound file is walked to its ``DataEnd`` with nothing damaged."""

    size: int
    """Bytes in the file."""
    chunks: int = 0
    """Chunks whose data decompressed and matched its CRC."""
    damaged_chunks: int = 0
    damaged_bytes: int = 0
    """Bytes of the damaged chunk records, skipped."""
    end: int = 0
    """Offset just past the last whole record."""
    data_end: bool = False
    """The walk reached the ``DataEnd`` record: the data section is all there."""
    error: Exception | None = None
    """What stopped the walk before ``DataEnd`` (at the end of a ``.part``, usually the
    end of the file)."""
    header: Header | None = None

    @property
    def tail_bytes(self) -> int:
        """Bytes after the last whole record when the walk stopped early: a record cut off."""
        return 0 if self.data_end else self.size - self.end

    @property
    def damage(self) -> str | None:
        """What is wrong, for a message; None when the data section is whole."""
        problems = []
        if self.damaged_chunks:
            problems.append(f"damaged data in {self.damaged_chunks} of its chunks")
        if not self.data_end:
            problems.append(f"it ends at byte {self.end} of {self.size} ({self.error!r})")
        return "; ".join(problems) or None


class Bounded:
    """A file opened for reading whose reads never ask for more than is left in it, nor
    more than one record may hold (``record_bytes``, :mod:`infra.limits`).

    The ``mcap`` library reads each field of a record with the length the file declares
    for it, and a buffered file allocates the whole length before it reads: a hostile
    length would allocate gigabytes for a few bytes of file."""

    def __init__(self, f: IO[bytes], size: int, most: int) -> None:
        self._f, self._size, self._most = f, size, most

    def read(self, n: int | None = -1) -> bytes:
        left = max(self._size - self._f.tell(), 0)
        return self._f.read(min(left if n is None or n < 0 else n, left, self._most))

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def seekable(self) -> bool:
        return True


def record_cap(size: int) -> int:
    """The largest record a file of ``size`` bytes may hold: its size, and the cap."""
    return max(min(size, limits().record_bytes), 1)


def chunk_data(chunk: Chunk, where: object) -> bytes | None:
    """A chunk's records, uncompressed; None when its data does not decompress, has
    another size than its record says, fails its CRC, or is compressed other than as
    shapdrive writes (zstd, or none). A chunk declaring more than the cap is refused:
    zstd allocates what the chunk declares."""
    cap = limits().chunk_bytes
    if chunk.uncompressed_size > cap:
        size = chunk.uncompressed_size
        raise DriveFileError(f"{where}: " + over("a chunk, uncompressed", size, cap, "chunk_bytes"))
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size
            )
        elif chunk.compression == "":
            data = bytes(chunk.data)
        else:
            return None
    except zstandard.ZstdError:  # damaged data
        return None
    if len(data) != chunk.uncompressed_size:
        return None
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        return None
    return data


def _open_chunk(chunk: Chunk, where: object) -> list[McapRecord] | None:
    """The records of a chunk, or None when it is damaged (:func:`chunk_data`): damage
    a stream reader would pass on, or choke on."""
    data = chunk_data(chunk, where)
    if data is None:
        return None
    try:
        return breakup_chunk(replace(chunk, compression="", data=data))
    except Exception:  # a record cut off inside the chunk
        return None


def walk(f: IO[bytes], tally: Walk) -> Iterator[McapRecord | list[McapRecord]]:
    """The data-section records of an open file, in order, a whole chunk as the list of
    its records. Damaged chunks are skipped and counted in ``tally``; the walk ends at
    ``DataEnd`` (the summary after it only repeats what came before) or at the first
    record that cannot be read, which is where a killed recorder's file ends."""
    # a corrupt length larger than the file (or the cap) is damage, not a reason to allocate it
    cap = record_cap(tally.size)
    bounded = cast(IO[bytes], Bounded(f, tally.size, cap))  # mcap calls read, seek, tell
    stream = StreamReader(bounded, emit_chunks=True, record_size_limit=cap).records
    while True:
        try:
            rec = next(stream)
        except StopIteration:
            return
        except DriveFileError:
            raise
        except Exception as e:  # EndOfFile, a cut-off struct, a bad magic: stop here
            tally.error = e
            return
        end = f.tell()
        if isinstance(rec, Chunk):
            inner = _open_chunk(rec, getattr(f, "name", "the drive file"))
            start, tally.end = tally.end, end
            if inner is None:
                tally.damaged_chunks += 1
                tally.damaged_bytes += end - start
            else:
                tally.chunks += 1
                yield inner
            continue
        tally.end = end
        if isinstance(rec, DataEnd):
            tally.data_end = True
            return
        if isinstance(rec, Header):
            tally.header = rec
        yield rec


def records(items: Iterator[McapRecord | list[McapRecord]]) -> Iterator[McapRecord]:
    for item in items:
        if isinstance(item, list):
            yield from item
        else:
            yield item
