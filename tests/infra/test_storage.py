"""Inputs and outputs on URIs (pyarrow filesystems), tested through ``file://``: the same
code path as ``s3://``, without a bucket."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from infra import storage

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"


def uri(p: Path) -> str:
    return f"file://{p}"


def test_is_uri() -> None:
    assert storage.is_uri("s3://bucket/drives") and storage.is_uri("file:///tmp/x")
    assert not storage.is_uri("/tmp/x") and not storage.is_uri("drives/a.mcap")
    assert not storage.is_uri("C://x")  # a drive letter, not a scheme


def test_an_unknown_scheme_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="pyarrow's filesystems understand"):
        storage.filesystem("nope://bucket/x")


def test_listing_and_local_copies(tmp_path: Path) -> None:
    (tmp_path / "a.mcap").write_bytes(b"x" * 10)
    (tmp_path / "b.mcap.part").write_bytes(b"y")
    (tmp_path / "notes.txt").write_text("no")
    found = storage.list_drive_files(uri(tmp_path))
    assert found == [uri(tmp_path / "a.mcap"), uri(tmp_path / "b.mcap.part")]
    with storage.local_copy(found[0]) as local:
        assert local.read_bytes() == b"x" * 10 and local.name == "a.mcap"
    assert not local.exists()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        storage.list_drive_files(uri(tmp_path / "missing"))


def test_record_to_a_uri_writes_the_local_bytes(tmp_path: Path) -> None:
    from recorder.record import RecordConfig, record

    local = record(RecordConfig(model=MODEL, out=tmp_path / "local", drives=2, seed=4))
    remote = record(RecordConfig(model=MODEL, out=uri(tmp_path / "remote"), drives=2, seed=4))
    assert remote[0].path == uri(tmp_path / "remote" / local[0].path.name)
    assert (tmp_path / "remote" / local[0].path.name).read_bytes() == local[0].path.read_bytes()
    with pytest.raises(FileExistsError, match="--overwrite"):
        record(RecordConfig(model=MODEL, out=uri(tmp_path / "remote"), drives=2, seed=4))


@pytest.mark.slow  # two analyses, one through URIs
def test_analyze_from_and_to_uris(tmp_path: Path, tiny_recording: Path) -> None:
    import shutil

    from analyzer.artefacts import AnalysisFolder
    from analyzer.pipeline import AnalyzeConfig, analyze

    (tmp_path / "in").mkdir()
    shutil.copy(tiny_recording, tmp_path / "in" / tiny_recording.name)
    kw = {"background": "20", "closed_loop_episodes": 0, "timelines": 1}
    local = analyze(AnalyzeConfig(inputs=(tmp_path / "in",), out=tmp_path / "local", **kw))
    out = uri(tmp_path / "remote")
    got = analyze(AnalyzeConfig(inputs=(uri(tmp_path / "in"),), out=out, **kw))
    assert got == out
    folder = AnalysisFolder(tmp_path / "remote")
    folder.verify()
    m = json.loads((tmp_path / "remote" / "manifest.json").read_text())
    assert m["inputs"][0]["path"] == uri(tmp_path / "in" / tiny_recording.name)
    assert pq.read_table(tmp_path / "remote" / "steps.parquet").equals(
        pq.read_table(local / "steps.parquet")
    )
    with pytest.raises(FileExistsError, match="--overwrite"):
        analyze(AnalyzeConfig(inputs=(uri(tmp_path / "in"),), out=out, **kw))


def test_an_interrupted_upload_never_looks_complete(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The manifest goes last: a failure before it leaves a folder the readers refuse."""
    from analyzer.artefacts import AnalysisFileError, AnalysisFolder

    src = tmp_path / "built"
    (src / "figures").mkdir(parents=True)
    for name in ("manifest.json", "steps.parquet", "model.zip", "figures/a.png"):
        (src / name).write_text("{}")
    real = storage.filesystem
    opened: list[str] = []

    class Failing:
        def __init__(self, fs) -> None:
            self.fs = fs

        def __getattr__(self, name):
            return getattr(self.fs, name)

        def open_output_stream(self, path: str):
            opened.append(Path(path).name)
            if len(opened) == 4:
                raise OSError("the network went away")
            return self.fs.open_output_stream(path)

    monkeypatch.setattr(storage, "filesystem", lambda u: (Failing(real(u)[0]), real(u)[1]))
    with pytest.raises(OSError, match="network"):
        storage.upload_folder(src, uri(tmp_path / "dest"), last="manifest.json")
    assert opened[-1] == "manifest.json" and len(opened) == 4
    assert not (tmp_path / "dest" / "manifest.json").exists()
    with pytest.raises(AnalysisFileError, match=r"lacks manifest\.json"):
        AnalysisFolder(tmp_path / "dest", require=("manifest.json",))
