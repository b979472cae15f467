"""``shapdrive recover``: a damaged ``.part`` becomes a ``.mcap`` that rerun and the mcap
library's indexed reader accept, holding exactly the messages of its whole chunks; and
``drives`` and ``analyze`` agree on what a damaged file holds."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from recorder.reader import DriveFileError, find_drive_files, read_header, read_session
from recorder.recover import recover
from recorder.schema import END_METADATA_NAME, EVENT_TOPIC, STEP_TOPIC, classes_from_schema
from service.entry import main

RERUN = Path(sys.executable).with_name("rerun")
SAMPLE = Path(__file__).resolve().parents[2] / "data" / "drives" / "sample.mcap"


def rerun_check(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(RERUN), "mcap", "check", str(path)], capture_output=True, text=True, timeout=120
    )


@dataclass
class Damaged:
    """A ``.part`` cut from a sound file, and what its whole chunks hold, worked out from
    the sound file with the mcap library alone."""

    part: Path
    messages: list[tuple[str, int, bytes]]
    """``(topic, log_time, data)`` of every message of the chunks that survive, in order."""
    chunks_kept: int
    chunks_damaged: int
    bytes_discarded: int


def chunk_records(path: Path) -> list[tuple[int, int, Chunk]]:
    """``(start, end, chunk)`` of each chunk record of a sound file, by byte offset."""
    out = []
    with open(path, "rb") as f:
        start = 8  # after the magic
        for rec in StreamReader(f, emit_chunks=True).records:
            end = f.tell()
            if isinstance(rec, Chunk):
                out.append((start, end, rec))
            start = end
    return out


def damage(source: Path, part: Path, *, corrupt: tuple[int, ...], cut_in: int | None) -> Damaged:
    """Copy ``source`` to ``part``, flip bytes in the middle of the data of the chunks
    ``corrupt`` and cut the file in the middle of chunk ``cut_in``."""
    data = bytearray(source.read_bytes())
    chunks = chunk_records(source)
    for i in corrupt:
        _, end, chunk = chunks[i]
        mid = end - len(chunk.data) // 2
        data[mid : mid + 16] = bytes(b ^ 0xFF for b in data[mid : mid + 16])
    discarded = sum(end - start for i, (start, end, _) in enumerate(chunks) if i in corrupt)
    if cut_in is not None:
        start, end, _ = chunks[cut_in]
        cut = (start + end) // 2
        discarded += cut - start  # the message indexes before the cut chunk are whole
        del data[cut:]
    part.write_bytes(bytes(data))
    with open(source, "rb") as f:
        topics = {i: c.topic for i, c in make_reader(f).get_summary().channels.items()}
    whole = [i for i in range(len(chunks) if cut_in is None else cut_in) if i not in corrupt]
    messages = [
        (topics[m.channel_id], m.log_time, bytes(m.data))
        for i in whole
        for m in breakup_chunk(chunks[i][2], validate_crc=True)
        if isinstance(m, Message)
    ]
    return Damaged(part, messages, len(whole), len(corrupt), discarded)


@pytest.fixture
def damaged(tmp_path: Path) -> Damaged:
    """The shipped sample (8 chunks), its 3rd chunk corrupted and cut inside its 7th."""
    return damage(SAMPLE, tmp_path / "s.mcap.part", corrupt=(2,), cut_in=6)


def indexed_messages(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages()]


def session_end(path: Path) -> dict:
    with open(path, "rb") as f:
        (end,) = [m for m in make_reader(f).iter_metadata() if m.name == END_METADATA_NAME]
    return {k: json.loads(v) for k, v in end.metadata.items()}


def drive_counts(messages: list[tuple[str, int, bytes]], source: Path) -> tuple[int, int, int]:
    """``(whole, cut short, damaged)`` drives among ``messages``, decoded with the schemas
    of the sound ``source``."""
    with open(source, "rb") as f:
        summary = make_reader(f).get_summary()
    cls = {
        c.topic: classes_from_schema(
            summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].data
        )
        for c in summary.channels.values()
        if c.topic in (STEP_TOPIC, EVENT_TOPIC)
    }
    steps: Counter[str] = Counter()
    starts, ends = set(), {}
    for topic, _, data in messages:
        if topic == STEP_TOPIC:
            steps[cls[topic].FromString(data).drive] += 1
        elif topic == EVENT_TOPIC:
            ev = cls[topic].FromString(data)
            if ev.kind == 0:
                starts.add(ev.drive)
            else:
                ends[ev.drive] = ev.length
    drives = starts | set(ends) | set(steps)
    whole = {d for d in drives if d in starts and d in ends and steps[d] == ends[d]}
    cut = {d for d in drives if d not in ends}
    return len(whole), len(cut), len(drives - whole - cut)


def test_recovered_file_is_whole_and_holds_every_whole_chunk(damaged: Damaged) -> None:
    report = recover(damaged.part)
    path = damaged.part.with_name("s.mcap")
    assert report.path == path and path.is_file() and damaged.part.is_file()
    r = rerun_check(path)
    assert r.returncode == 0, r.stdout + r.stderr
    got = indexed_messages(path)
    assert len(got) == len(damaged.messages) > 0
    assert sorted(got) == sorted(damaged.messages)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) == damaged.chunks_kept == 5
    assert summary.statistics.message_count == len(damaged.messages)
    with open(path, "rb") as f, open(SAMPLE, "rb") as g:
        new, old = make_reader(f), make_reader(g)
        assert [a.data for a in new.iter_attachments()] == [a.data for a in old.iter_attachments()]
        meta = {m.name: m.metadata for m in new.iter_metadata()}
        assert meta["shapdrive"] == {m.name: m.metadata for m in old.iter_metadata()}["shapdrive"]


def test_session_end_says_recovered_with_the_counts(damaged: Damaged) -> None:
    report = recover(damaged.part)
    end = session_end(report.path)
    topics = Counter(t for t, _, _ in damaged.messages)
    whole, cut, broken = drive_counts(damaged.messages, SAMPLE)
    assert end["status"] == "recovered" and end["recovered_from"] == "s.mcap.part"
    assert end["steps"] == topics[STEP_TOPIC] == report.steps == 1000
    assert end["messages"] == dict(topics) == report.messages
    assert (end["drives"], end["drives_cut_short"], end["drives_damaged"]) == (whole, cut, broken)
    assert whole > 0 and cut > 0 and broken > 0  # the corruption and the cut both cost drives
    assert (end["chunks_kept"], end["chunks_damaged"]) == (damaged.chunks_kept, 1)
    assert end["bytes_discarded"] == damaged.bytes_discarded == report.bytes_discarded
    assert end["messages_orphaned"] == 0


@pytest.mark.slow  # recovers a 1000-step part, then analyses it
def test_drives_and_analyze_report_the_same_steps(
    damaged: Damaged, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["recover", str(damaged.part)]) == 0
    line = capsys.readouterr().out
    assert "kept 1000 steps" in line and "1 damaged chunk" in line and "s.mcap.part kept" in line
    path = damaged.part.with_name("s.mcap")
    assert main(["drives", str(path)]) == 0
    listing = capsys.readouterr().out
    steps = int(re.search(r"(\d+) steps", listing).group(1))
    assert steps == 1000 and "recovered," in listing and "cut short" in listing
    assert "5 chunks kept; lost 1 damaged chunk" in listing
    out = tmp_path / "analysis"
    args = ["--episodes", "0", "--no-viper", "--trees", "5", "--background", "20"]
    assert main(["analyze", str(path), "--out", str(out), *args, "--timelines", "none"]) == 0
    analyzed = capsys.readouterr().out
    assert f" {steps} steps, " in analyzed
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["steps"] == steps
    (source,) = manifest["inputs"]
    assert source["recovered"] and source["status"] == "recovered" and source["steps"] == steps
    assert "recovered 1000 steps from an unfinished recording" in manifest["warnings"][0]


def test_a_recorded_v2_file_cut_mid_chunk(tmp_path: Path, paper_model: Path) -> None:
    """A recording of today's recorder (scene included), cut as a SIGKILL would, reads
    back the same as a .part and as its recovered .mcap, through both decoders."""
    from analyzer.ingest import load
    from recorder.record import RecordConfig, record

    (r,) = record(RecordConfig(model=paper_model, out=tmp_path, drives=2, seed=3, flush_steps=15))
    chunks = chunk_records(r.path)
    assert len(chunks) >= 5
    d = damage(r.path, tmp_path / "cut.mcap.part", corrupt=(), cut_in=len(chunks) - 2)
    report = recover(d.part)
    assert rerun_check(report.path).returncode == 0
    assert indexed_messages(report.path) == d.messages  # unchanged, in order
    assert report.chunks_damaged == 0 and report.bytes_discarded == d.bytes_discarded
    assert (report.drives, report.drives_cut_short) == drive_counts(d.messages, r.path)[:2]
    part, mcap = read_session(d.part), read_session(report.path)
    assert [repr(d) for d in part.drives] == [repr(d) for d in mcap.drives]  # nan returns
    assert mcap.steps == report.steps and any(d.outcome == "cut short" for d in mcap.drives)
    assert mcap.status == "recovered" and part.status == "partial (recovered)"
    via_python, via_rerun = load([d.part]), load([report.path])
    assert via_python.steps.equals(via_rerun.steps)
    assert via_python.scene.equals(via_rerun.scene) and via_rerun.scene.num_rows > 0
    assert via_rerun.sources[0].recovered and "recovered" in via_rerun.warnings[0]


def test_a_killed_recording(tmp_path: Path, paper_model: Path) -> None:
    """SIGKILL a real recording; its .part recovers to what `drives` read of the .part."""
    from tests.recorder.test_record import _record_cmd, _wait_for_flushed_part

    proc = subprocess.Popen(
        _record_cmd(paper_model, tmp_path, 500), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    part = tmp_path / "s.mcap.part"
    _wait_for_flushed_part(part, proc, paper_model.stat().st_size + 20_000)
    proc.kill()
    proc.wait()
    before = read_session(part)
    report = recover(part, remove_part=True)
    assert not part.exists() and report.part_removed
    assert rerun_check(report.path).returncode == 0
    after = read_session(report.path)
    assert after.status == "recovered" and after.steps == before.steps == report.steps > 0
    assert [d.id for d in after.drives] == [d.id for d in before.drives]
    assert report.drives == sum(d.complete for d in before.drives) > 0
    assert report.chunks_damaged == 0 and report.chunks_kept > 0
    with open(report.path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) == report.chunks_kept
    assert summary.statistics.message_count == sum(report.messages.values())


def test_same_part_same_bytes(damaged: Damaged, tmp_path: Path) -> None:
    first = recover(damaged.part).path.read_bytes()
    damaged.part.with_name("s.mcap").rename(tmp_path / "first.mcap")
    again = recover(damaged.part).path.read_bytes()
    assert first == again


def test_refuses_an_existing_mcap_and_removes_the_part_only_when_asked(
    damaged: Damaged, capsys: pytest.CaptureFixture[str]
) -> None:
    path = damaged.part.with_name("s.mcap")
    old = os.umask(0o027)
    try:
        recover(damaged.part)
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o640  # the umask's mode, not mkstemp's 0600
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match=r"s\.mcap already exists; move it away"):
        recover(damaged.part)
    assert main(["recover", str(damaged.part), "--remove-part"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert damaged.part.is_file() and path.read_bytes() == before
    path.unlink()
    assert main(["recover", str(damaged.part), "--remove-part"]) == 0
    assert "s.mcap.part removed" in capsys.readouterr().out
    assert not damaged.part.exists() and path.read_bytes() == before
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]


def test_a_crash_while_writing_leaves_no_mcap(
    damaged: Damaged, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mcap.writer import Writer

    def fail(self: Writer) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Writer, "finish", fail)
    with pytest.raises(OSError, match="No space left"):
        recover(damaged.part)
    assert sorted(p.name for p in damaged.part.parent.iterdir()) == ["s.mcap.part"]


def test_refuses_what_is_not_a_part(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = tmp_path / "notes.txt"
    text.write_text("x")
    whole = tmp_path / "whole.mcap"
    shutil.copy(SAMPLE, whole)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(SAMPLE.read_bytes()[:150_000])
    assert main(["recover", str(text), str(whole), str(cut), str(tmp_path / "none.part")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert "takes the .mcap.part file a killed `shapdrive record` leaves" in err[0]
    assert "whole.mcap is a whole drive file; there is nothing to recover" in err[1]
    assert f"rename it to cut.mcap.part and run `shapdrive recover {cut}.part`" in err[2]
    assert "none.part does not exist" in err[3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "notes.txt", "whole.mcap"]


@pytest.mark.parametrize(
    ("corrupt", "cut_in", "why"),
    [
        ((), 4, "does not end with the MCAP magic"),
        ((2,), None, "damaged data in 1 of its 8 chunks"),
    ],
    ids=["cut", "corrupt-chunk"],
)
def test_drives_and_analyze_refuse_a_damaged_mcap_alike(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    corrupt: tuple[int, ...],
    cut_in: int | None,
    why: str,
) -> None:
    """Before, ``drives`` listed 800 steps of the cut file, exit 0, while ``analyze``
    refused it; rerun's reader hung on the corrupt one."""
    from analyzer.ingest import load

    bad = tmp_path / "bad.mcap"
    d = damage(SAMPLE, bad, corrupt=corrupt, cut_in=cut_in)
    assert main(["drives", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    with pytest.raises(DriveFileError) as refused:
        load([bad])
    assert err == f"shapdrive drives: error: {refused.value}"
    assert main(["analyze", str(bad), "--out", str(tmp_path / "a"), "--episodes", "0"]) == 2
    assert capsys.readouterr().err.strip().endswith(str(refused.value))
    assert f"shapdrive recover {bad}.part" in err and why in err
    part = tmp_path / "bad.mcap.part"
    bad.rename(part)  # as the message says
    assert main(["recover", str(part)]) == 0
    steps = Counter(t for t, _, _ in d.messages)[STEP_TOPIC]
    assert read_session(bad).steps == read_session(part).steps == steps
    assert steps == (800 if cut_in else 1364)


def test_drives_names_recover_for_a_part(
    damaged: Damaged, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["drives", str(damaged.part)]) == 0
    out = capsys.readouterr().out
    assert "partial (recovered)" in out and " 1000 steps" in out
    assert out.rstrip().endswith(
        f"1 damaged chunk skipped); make it a .mcap: shapdrive recover {damaged.part}"
    )
    recover(damaged.part)  # a folder lists the .mcap, not the .part kept beside it
    assert find_drive_files([damaged.part.parent]) == [damaged.part.with_name("s.mcap")]


def test_a_damaged_first_chunk_orphans_what_needs_its_schemas(tmp_path: Path) -> None:
    """The recorder registers schemas and channels in the first chunk: when it is lost,
    later messages cannot be decoded, and are counted as lost, not kept."""
    d = damage(SAMPLE, tmp_path / "s.mcap.part", corrupt=(0,), cut_in=None)
    report = recover(d.part)
    assert report.chunks_kept == 7 and report.steps == 0 and report.messages == {}
    assert report.messages_orphaned == len(d.messages) > 0
    assert rerun_check(report.path).returncode == 0
    _, model, end = read_header(report.path)
    assert end["messages_orphaned"] == report.messages_orphaned and model is not None


def test_an_empty_folder_names_itself(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError) as e:
        find_drive_files([tmp_path])
    assert f"--out {tmp_path}`" in str(e.value) and "{p}" not in str(e.value)
