"""Property-based fuzzing of the two readers of hostile bytes (issue 35): ``policy.pth``
(:mod:`recorder.pth`) and drive files' chunks (:mod:`recorder.walk`). Every outcome is
either what an independent rebuild of the same bytes gives, or the reader's own error.

About a minute in ``make test``; ``make fuzz`` runs many more examples with fresh
randomness (``SHAPDRIVE_FUZZ_EXAMPLES``, ``SHAPDRIVE_FUZZ_RANDOM``).
"""

from __future__ import annotations

import itertools
import os
import pickle
import struct
import zlib
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.records import Chunk

from recorder.pth import OPCODES, STORAGES, WeightsError, read_state_dict
from recorder.reader import DriveFileError, read_header, read_session
from recorder.walk import chunk_data
from tests.security.craft import ROOT, Pickle, pth

pytestmark = pytest.mark.slow  # EXAMPLES hostile inputs (2000 by default) for each reader

EXAMPLES = int(os.environ.get("SHAPDRIVE_FUZZ_EXAMPLES", "2000"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    database=None,
    derandomize=not os.environ.get("SHAPDRIVE_FUZZ_RANDOM"),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
"""The same examples on every run (CI is reproducible) unless SHAPDRIVE_FUZZ_RANDOM."""

SMALL = st.integers(min_value=-2, max_value=12)
WILD = st.one_of(SMALL, st.integers(min_value=-(2**70), max_value=2**70))


@st.composite
def views(draw: st.DrawFn) -> dict:
    """A storage and one strided view of it: sizes, strides and an offset that are mostly
    small (some in bounds, some not) and sometimes wild."""
    kind = draw(st.sampled_from(sorted(STORAGES)))
    itemsize = np.dtype(STORAGES[kind]).itemsize
    numel = draw(st.integers(0, 48))
    short = draw(st.sampled_from([0, 0, 0, 1, itemsize]))
    raw = draw(st.binary(min_size=max(numel * itemsize - short, 0), max_size=numel * itemsize))
    if kind == "BoolStorage":
        raw = bytes(b & 1 for b in raw)
    ndim = draw(st.integers(0, 4))
    size = tuple(draw(st.lists(st.integers(0, 6) | WILD, min_size=ndim, max_size=ndim)))
    contiguous = tuple(int(np.prod(size[i + 1 :])) for i in range(ndim))
    stride = draw(st.sampled_from([contiguous, None]))
    if stride is None:
        stride = tuple(draw(st.lists(SMALL | WILD, min_size=ndim, max_size=ndim)))
    offset = draw(st.integers(0, 4) | WILD)
    return dict(kind=kind, numel=numel, raw=raw, size=size, stride=stride, offset=offset)


def _gather(v: dict) -> np.ndarray | None:
    """The tensor by brute force, element by element; None if any element lies outside
    the storage (or the storage's bytes are short, or a size or stride is negative)."""
    dtype = np.dtype(STORAGES[v["kind"]]).newbyteorder("<")
    size, stride, offset, numel = v["size"], v["stride"], v["offset"], v["numel"]
    if len(v["raw"]) < numel * dtype.itemsize or min((*size, *stride, offset), default=0) < 0:
        return None
    if offset > numel:
        return None
    count = int(np.prod(size, dtype=object))
    if count == 0:  # reads nothing: any shape numpy can hold
        try:
            return np.zeros(size, dtype=dtype.newbyteorder("=")) if max(size) < 2**31 else None
        except ValueError:  # numpy's "array is too big": the other dimensions overflow
            return None
    if count > numel:  # more elements than the storage: out of bounds, or repeating some
        return None
    storage = np.frombuffer(v["raw"], dtype=dtype, count=numel)
    out = np.zeros(size, dtype=dtype.newbyteorder("="))
    for idx in itertools.product(*(range(s) for s in size)):
        flat = offset + sum(i * s for i, s in zip(idx, stride, strict=True))
        if flat >= numel:
            return None
        out[idx] = storage[flat]
    return out


@FUZZ
@given(views())
def test_a_view_is_the_brute_force_rebuild_or_refused(v: dict) -> None:
    data = Pickle().state_dict(
        {"w": lambda p: p.tensor("0", v["numel"], v["size"], v["stride"], v["offset"], v["kind"])}
    )
    expected = _gather(v)
    try:
        got = read_state_dict(pth(data, {"0": v["raw"]}))["w"]
    except WeightsError:
        standard = v["stride"] == tuple(
            int(np.prod(v["size"][i + 1 :])) for i in range(len(v["size"]))
        )
        inside = v["offset"] + int(np.prod(v["size"])) <= v["numel"]
        # a plain contiguous tensor inside its storage always loads
        assert expected is None or not (standard and inside and v["offset"] >= 0), v
        return
    assert expected is not None, f"read a view the brute force finds out of bounds: {v}"
    assert got.shape == expected.shape and got.dtype == expected.dtype
    assert got.tobytes() == expected.tobytes()
    assert got.flags.c_contiguous


PROTOCOL_4 = {"BINUNICODE8": b"\x8d", "MEMOIZE": b"\x94", "FRAME": b"\x95"}


def _atom(draw: st.DrawFn) -> bytes:
    """One opcode of :data:`recorder.pth.OPCODES` with an argument of the right form
    (lengths and memo indices sometimes wild), or a whole tensor record."""
    name = draw(st.sampled_from(sorted(OPCODES) + ["TENSOR", "GLOBAL"] * 3))
    if name == "TENSOR":
        size = tuple(draw(st.lists(st.integers(0, 5), max_size=3)))
        p = Pickle()
        p.out.clear()
        return bytes(p.tensor("0", draw(st.integers(0, 32)), size, tuple(1 for _ in size)).out)
    code = getattr(pickle, name, None) or PROTOCOL_4[name]
    text = st.text(max_size=8).map(str.encode)
    if name == "GLOBAL":
        mod, attr = draw(
            st.sampled_from(
                [
                    ("collections", "OrderedDict"),
                    ("torch._utils", "_rebuild_tensor_v2"),
                    ("torch", "FloatStorage"),
                    ("torch", "LongStorage"),
                    ("os", "system"),
                ]
            )
        )
        return code + f"{mod}\n{attr}\n".encode()
    if name in ("BININT1", "BINPUT", "BINGET", "PROTO"):
        return code + bytes([draw(st.integers(0, 255))])
    if name == "BININT2":
        return code + struct.pack("<H", draw(st.integers(0, 2**16 - 1)))
    if name in ("BININT", "LONG_BINPUT", "LONG_BINGET"):
        return code + struct.pack("<I", draw(st.integers(0, 40) | st.integers(0, 2**32 - 1)))
    if name == "BINFLOAT":
        return code + struct.pack(">d", draw(st.floats()))
    if name == "LONG1":
        b = draw(st.binary(max_size=9))
        return code + bytes([len(b)]) + b
    if name in ("SHORT_BINUNICODE", "SHORT_BINBYTES"):
        b = draw(text)
        return code + bytes([len(b)]) + b
    if name in ("BINUNICODE", "BINBYTES"):
        b = draw(text)
        return code + struct.pack("<I", draw(st.sampled_from([len(b), 2**32 - 1]))) + b
    if name in ("BINUNICODE8", "BINBYTES8", "FRAME"):
        b = draw(text)
        return code + struct.pack("<Q", draw(st.sampled_from([len(b), 2**40])) % 2**64) + b
    return code


@st.composite
def streams(draw: st.DrawFn) -> bytes:
    n = draw(st.integers(0, 40))
    return b"\x80\x02" + b"".join(_atom(draw) for _ in range(n)) + pickle.STOP


@FUZZ
@given(streams(), st.binary(max_size=256))
def test_any_opcode_stream_is_a_dict_of_arrays_or_refused(data: bytes, storage: bytes) -> None:
    try:
        state = read_state_dict(pth(data, {"0": storage}))
    except WeightsError:
        return
    assert all(isinstance(k, str) and isinstance(a, np.ndarray) for k, a in state.items())


CHUNK_CAP = 1 << 20


@st.composite
def chunks(draw: st.DrawFn) -> tuple[Chunk, bytes | None]:
    """A chunk record as a file could hold one, and the records it truly holds (None when
    its data cannot be what it declares)."""
    payload = draw(st.binary(max_size=2048))
    how = draw(st.sampled_from(["zstd", "zstd-no-size", "none", "garbage", "other"]))
    if how == "zstd":
        data, compression = zstandard.ZstdCompressor().compress(payload), "zstd"
    elif how == "zstd-no-size":
        data = zstandard.ZstdCompressor(write_content_size=False).compress(payload)
        compression = "zstd"
    elif how == "none":
        data, compression = payload, ""
    else:
        data = draw(st.binary(max_size=256))
        compression = "zstd" if how == "garbage" else draw(st.sampled_from(["lz4", "gzip", "x"]))
    declared = draw(
        st.sampled_from([len(payload), len(payload) + 1, max(len(payload) - 1, 0)])
        | st.integers(0, 2**64 - 1)
        | st.integers(CHUNK_CAP - 2, CHUNK_CAP + 2)
    )
    crc = draw(st.sampled_from([0, zlib.crc32(payload), 12345]))
    chunk = Chunk(
        compression=compression,
        data=data,
        message_start_time=0,
        message_end_time=0,
        uncompressed_crc=crc,
        uncompressed_size=declared,
    )
    truly = payload if how in ("zstd", "zstd-no-size", "none") else None
    return chunk, truly


@FUZZ
@given(chunks())
def test_a_chunk_is_its_records_none_or_refused_by_the_cap(
    case: tuple[Chunk, bytes | None],
) -> None:
    chunk, truly = case
    with mock.patch.dict(os.environ, {"SHAPDRIVE_MAX_CHUNK_BYTES": str(CHUNK_CAP)}):
        try:
            data = chunk_data(chunk, "fuzz.mcap")
        except DriveFileError as e:
            assert chunk.uncompressed_size > CHUNK_CAP and "over the cap" in str(e)
            return
    assert chunk.uncompressed_size <= CHUNK_CAP
    if data is None:
        return
    assert len(data) == chunk.uncompressed_size
    assert not chunk.uncompressed_crc or zlib.crc32(data) == chunk.uncompressed_crc
    if truly is not None:
        assert data == truly
    elif chunk.compression == "zstd":
        assert data == zstandard.ZstdDecompressor().decompressobj().decompress(chunk.data)


SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
SAMPLE_BYTES = SAMPLE.read_bytes()
POSITIONS = st.integers(0, 4095) | st.integers(0, len(SAMPLE_BYTES) - 1)
"""Where bytes change: often in the first 4 KB (the header, the metadata record, the
model's record and the first chunk's), else anywhere."""


@FUZZ
@given(
    st.lists(st.tuples(POSITIONS, st.integers(0, 255)), max_size=8),
    st.integers(0, len(SAMPLE_BYTES)),
    st.sampled_from([".mcap", ".mcap.part"]),
)
def test_a_damaged_drive_file_is_read_or_refused(
    flips: list[tuple[int, int]], keep: int, suffix: str
) -> None:
    """Bytes of the sample changed and the file cut: its header and its drives are read,
    or refused with the reader's own error."""
    raw = bytearray(SAMPLE_BYTES)
    for at, value in flips:
        raw[at] = value
    folder = Path(os.environ.get("TMPDIR", "/tmp")) / f"shapdrive-fuzz-{os.getpid()}"
    folder.mkdir(exist_ok=True)
    path = folder / f"damaged{suffix}"
    path.write_bytes(bytes(raw[:keep]))
    try:
        read_header(path)
        read_session(path)
    except DriveFileError:
        pass
