"""Hostile files, built opcode by opcode and member by member (never checked in as blobs):
torch state-dict pickles, ``policy.pth`` zips, SB3 model zips made from a shipped one with
members replaced, and MCAP chunks."""

from __future__ import annotations

import io
import json
import pickle
import struct
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAPER_MODEL = ROOT / "data" / "models" / "dqn_paper.zip"


class Pickle:
    """A pickle written opcode by opcode (protocol 2, as torch.save writes)."""

    def __init__(self) -> None:
        self.out = bytearray(pickle.PROTO + b"\x02")

    def op(self, code: bytes, arg: bytes = b"") -> Pickle:
        self.out += code + arg
        return self

    def mark(self) -> Pickle:
        return self.op(pickle.MARK)

    def tuple(self) -> Pickle:
        return self.op(pickle.TUPLE)

    def global_(self, module: str, name: str) -> Pickle:
        return self.op(pickle.GLOBAL, f"{module}\n{name}\n".encode())

    def str(self, s: str) -> Pickle:
        b = s.encode()
        return self.op(pickle.BINUNICODE, struct.pack("<I", len(b)) + b)

    def int(self, i: int) -> Pickle:
        if 0 <= i < 256:
            return self.op(pickle.BININT1, bytes([i]))
        if -(2**31) <= i < 2**31:
            return self.op(pickle.BININT, struct.pack("<i", i))
        b = i.to_bytes((i.bit_length() + 8) // 8, "little", signed=True)
        return self.op(pickle.LONG1, bytes([len(b)]) + b)

    def ints(self, values: tuple[int, ...]) -> Pickle:
        self.mark()
        for v in values:
            self.int(v)
        return self.tuple()

    def put(self, i: int) -> Pickle:
        return self.op(pickle.LONG_BINPUT, struct.pack("<I", i))

    def get(self, i: int) -> Pickle:
        return self.op(pickle.LONG_BINGET, struct.pack("<I", i))

    def storage(self, key: str, numel: int, kind: str = "FloatStorage") -> Pickle:
        """A ``BINPERSID`` storage reference, as torch writes it."""
        self.mark().str("storage").global_("torch", kind).str(key).str("cpu").int(numel)
        return self.tuple().op(pickle.BINPERSID)

    def rebuild_args(self, offset: int, size: tuple[int, ...], stride: tuple[int, ...]) -> Pickle:
        """The rest of ``_rebuild_tensor_v2``'s arguments after the storage, and REDUCE."""
        self.int(offset).ints(size).ints(stride).op(pickle.NEWFALSE)
        self.global_("collections", "OrderedDict").op(pickle.EMPTY_TUPLE).op(pickle.REDUCE)
        return self.tuple().op(pickle.REDUCE)

    def tensor(
        self,
        key: str,
        numel: int,
        size: tuple[int, ...],
        stride: tuple[int, ...],
        offset: int = 0,
        kind: str = "FloatStorage",
    ) -> Pickle:
        """One tensor: ``_rebuild_tensor_v2(storage, offset, size, stride, False, {})``."""
        self.global_("torch._utils", "_rebuild_tensor_v2").mark().storage(key, numel, kind)
        return self.rebuild_args(offset, size, stride)

    def state_dict(self, entries: Mapping[str, Callable[[Pickle], object]]) -> bytes:
        """A dict of name -> what each callable writes, then STOP."""
        self.op(pickle.EMPTY_DICT).mark()
        for name, write in entries.items():
            self.str(name)
            write(self)
        return bytes(self.op(pickle.SETITEMS).op(pickle.STOP).out)

    def done(self) -> bytes:
        return bytes(self.op(pickle.STOP).out)


def pth(
    data_pkl: bytes,
    storages: Mapping[str, bytes] | None = None,
    compression: int = zipfile.ZIP_STORED,
) -> bytes:
    """A ``policy.pth`` (torch's zip format) holding this pickle and these storages."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as z:
        z.writestr("archive/data.pkl", data_pkl)
        z.writestr("archive/byteorder", "little")
        for key, raw in (storages or {}).items():
            z.writestr(f"archive/data/{key}", raw)
        z.writestr("archive/version", "3\n")
    return buf.getvalue()


def model_zip(
    out: Path,
    *,
    policy: bytes | None = None,
    data: bytes | None = None,
    meta: bytes | None = None,
    source: Path = PAPER_MODEL,
    compression: int = zipfile.ZIP_STORED,
) -> Path:
    """A copy of the shipped model zip ``source`` with some members replaced."""
    replaced = {"policy.pth": policy, "data": data, "shapdrive.json": meta}
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(out, "w", compression) as dst:
        for name in src.namelist():
            new = replaced.get(name)
            dst.writestr(name, new if new is not None else src.read(name))
    return out


def edit_data(edit: Callable[[dict], None], source: Path = PAPER_MODEL) -> bytes:
    """The shipped model's ``data`` JSON, changed by ``edit``."""
    with zipfile.ZipFile(source) as z:
        data = json.loads(z.read("data"))
    edit(data)
    return json.dumps(data).encode()


def rewrite_mcap(
    src: Path,
    dst: Path,
    *,
    metadata: Callable[[str, dict[str, str]], dict[str, str]] | None = None,
    attachment: Callable[[str, bytes], bytes] | None = None,
) -> Path:
    """A copy of the drive file ``src`` with its metadata records and attachments passed
    through the given edits (each gets the record's name and content), every message kept."""
    from mcap.reader import make_reader
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    with open(src, "rb") as f:
        profile = make_reader(f).get_header().profile
    with open(src, "rb") as f, open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile=profile, library="shapdrive tests")
        for rec in StreamReader(f).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channels[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
                )
            elif isinstance(rec, Message):
                w.add_message(
                    channels[rec.channel_id], rec.log_time, rec.data, rec.publish_time, rec.sequence
                )
            elif isinstance(rec, Metadata):
                content = dict(rec.metadata)
                w.add_metadata(rec.name, metadata(rec.name, content) if metadata else content)
            elif isinstance(rec, Attachment):
                data = attachment(rec.name, rec.data) if attachment else rec.data
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, data)
        w.finish()
    return dst


def with_model(src: Path, dst: Path, model: bytes) -> Path:
    """The drive file ``src`` carrying ``model`` as its attached model, its sha256 in the
    metadata to match (as an attacker who rewrites a file would make it)."""
    import hashlib

    from recorder.schema import METADATA_NAME, MODEL_ATTACHMENT

    sha = hashlib.sha256(model).hexdigest()

    def meta(name: str, content: dict[str, str]) -> dict[str, str]:
        return {**content, "model_sha256": sha} if name == METADATA_NAME else content

    def attach(name: str, data: bytes) -> bytes:
        return model if name == MODEL_ATTACHMENT else data

    return rewrite_mcap(src, dst, metadata=meta, attachment=attach)


def drive_records(src: Path) -> list:
    """The records of a drive file's data section, chunks whole, in order."""
    from mcap.records import DataEnd
    from mcap.stream_reader import StreamReader

    out = []
    with open(src, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, DataEnd):
                break
            out.append(rec)
    return out


def part_file(dst: Path, records: list) -> Path:
    """An unfinished drive file (``.mcap.part``: no summary) of these records."""
    from mcap.data_stream import RecordBuilder
    from mcap.writer import MCAP0_MAGIC

    b = RecordBuilder()
    for rec in records:
        rec.write(b)
    dst.write_bytes(MCAP0_MAGIC + b.end())
    return dst


def chunk_bomb(src: Path, dst: Path, declared: int) -> Path:
    """``src``'s records up to its first chunk, that chunk's records zstd-compressed
    without a content size (so zstd allocates what the chunk declares) and ``declared``
    as its uncompressed size: a chunk of a few KB that asks for ``declared`` bytes."""
    import dataclasses

    import zstandard
    from mcap.records import Chunk

    records = drive_records(src)
    first = next(i for i, r in enumerate(records) if isinstance(r, Chunk))
    chunk = records[first]
    inner = zstandard.ZstdDecompressor().decompress(chunk.data)
    data = zstandard.ZstdCompressor(write_content_size=False).compress(inner)
    bomb = dataclasses.replace(chunk, data=data, uncompressed_size=declared, uncompressed_crc=0)
    return part_file(dst, [*records[:first], bomb])
