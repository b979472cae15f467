"""Hostile drive files (issue 35, defect 7): a chunk whose declared uncompressed size
would make zstd allocate it, and a record field whose declared length would make a
buffered read allocate it. ``drives``, ``analyze`` and ``recover`` refuse each cleanly
under a 1.5 GiB address-space limit."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader

from tests.security import harness
from tests.security.craft import ROOT, chunk_bomb, drive_records, part_file

SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
SAMPLE_V1 = ROOT / "tests" / "data" / "drives" / "sample_v1.mcap"
BOMB = 256 << 20
OVER = r"a chunk, uncompressed: 268,435,456 bytes, over the cap .*SHAPDRIVE_MAX_CHUNK_BYTES"


def _patched_mcap(dst: Path, declared: int) -> Path:
    """The sample, whole (summary and all), with its first chunk's declared uncompressed
    size changed in place."""
    raw = bytearray(SAMPLE.read_bytes())
    with open(SAMPLE, "rb") as f:
        first = make_reader(f).get_summary().chunk_indexes[0].chunk_start_offset
    raw[first + 1 + 8 + 16 : first + 1 + 8 + 24] = struct.pack("<Q", declared)
    dst.write_bytes(bytes(raw))
    return dst


@pytest.mark.parametrize("command", ["drives", "analyze", "recover"])
def test_a_chunk_bomb_in_a_part_is_refused(command: str, tmp_path: Path) -> None:
    part = chunk_bomb(SAMPLE, tmp_path / "bomb.mcap.part", BOMB)
    assert part.stat().st_size < 256 << 10  # the attached model, and one small chunk
    out = tmp_path / "out"
    args = {"drives": [part], "analyze": [part, "--out", out], "recover": [part]}[command]
    r = harness.run(command, *args)
    harness.assert_refused(r, r"bomb\.mcap\.part", OVER)
    harness.assert_nothing_written(out)
    assert not (tmp_path / "bomb.mcap").exists()


@pytest.mark.parametrize("command", ["drives", "analyze"])
def test_a_chunk_bomb_in_a_whole_file_is_refused(command: str, tmp_path: Path) -> None:
    mcap = _patched_mcap(tmp_path / "bomb.mcap", BOMB)
    out = tmp_path / "out"
    r = harness.run(command, mcap, *(["--out", out] if command == "analyze" else []))
    harness.assert_refused(r, r"bomb\.mcap", OVER)
    harness.assert_nothing_written(out)


def test_a_genuine_large_chunk_reads_once_the_cap_is_raised(tmp_path: Path) -> None:
    """The cap is what refused the bomb: with a cap above what it declares, the same file
    is read (its chunk then fails its size check: skipped as damaged, not allocated)."""
    part = chunk_bomb(SAMPLE, tmp_path / "bomb.mcap.part", 1 << 20)
    r = harness.run("drives", part, env={"SHAPDRIVE_MAX_CHUNK_BYTES": "512K"})
    harness.assert_refused(r, "over the cap of 524,288;")
    r = harness.run("drives", part)
    assert r.returncode == 0 and "1 damaged chunk skipped" in r.stdout, str(r)


def test_a_huge_field_length_allocates_nothing(tmp_path: Path) -> None:
    """An attachment record of a few bytes declaring 1 TiB of data: the read is clamped
    to what the file holds, so the file reads as damaged, not as a MemoryError."""
    from mcap.data_stream import RecordBuilder
    from mcap.opcode import Opcode

    records = drive_records(SAMPLE)
    b = RecordBuilder()
    b.start_record(Opcode.ATTACHMENT)
    b.write8(0)
    b.write8(0)
    b.write_prefixed_string("x")
    b.write_prefixed_string("application/zip")
    b.write8(1 << 40)
    b.write(b"\0" * 16)
    b.finish_record()
    part = part_file(tmp_path / "field.mcap.part", records[:1])
    part.write_bytes(part.read_bytes() + b.end())
    r = harness.run("drives", part)
    harness.assert_refused(r, r"field\.mcap\.part", "not a readable MCAP file|damaged")


def _without(key: str, value: str | None = None):  # type: ignore[no-untyped-def]
    from recorder.schema import METADATA_NAME

    def edit(name: str, content: dict[str, str]) -> dict[str, str]:
        if name != METADATA_NAME:
            return content
        content = {k: v for k, v in content.items() if k != key}
        return content if value is None else {**content, key: value}

    return edit


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("seed", None, r"metadata record lacks \['seed'\]"),
        ("seed", "zero", "seed or model_sha256 is damaged"),
        ("env_config", "{not json", r"metadata record is damaged \(JSONDecodeError"),
        ("features", '{"a": 1}', "the metadata's feature_specs and features disagree"),
        ("v1:features", '{"a": 1}', "a version-1 file with features other than car-following's"),
        ("actions", "7", "metadata record is damaged"),
    ],
)
@pytest.mark.parametrize("command", ["drives", "analyze"])
def test_a_damaged_metadata_record_is_refused(
    command: str, key: str, value: str | None, message: str, tmp_path: Path
) -> None:
    """Found by the fuzz test: a metadata record without its seed raised a KeyError."""
    from tests.security.craft import rewrite_mcap

    source = SAMPLE
    if key.startswith("v1:"):  # the sample as first shipped, without feature_specs
        source, key = SAMPLE_V1, key.removeprefix("v1:")
    mcap = rewrite_mcap(source, tmp_path / "meta.mcap", metadata=_without(key, value))
    out = tmp_path / "out"
    r = harness.run(command, mcap, *(["--out", out] if command == "analyze" else []))
    harness.assert_refused(r, r"meta\.mcap", message)
    harness.assert_nothing_written(out)
