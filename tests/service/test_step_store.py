"""The memory-mapped step store (analyzer/step_store.py): the same answers, to the byte, as
the Parquet tables read into memory; a store that must not be served is rebuilt; a
read-only analysis keeps its store in the user's cache."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from fastapi.testclient import TestClient

from analyzer import step_store as ss
from analyzer.artefacts import AnalysisFolder
from service.analysis import Analysis
from service.main import create_app
from service.settings import Settings


def copy(analysis_dir: Path, tmp_path: Path) -> Path:
    """The shared analysis without its caches, to spoil."""
    out = tmp_path / "analysis"
    shutil.copytree(analysis_dir, out, ignore=shutil.ignore_patterns(ss.CACHE, "timelines"))
    return out


@pytest.fixture(scope="module")
def both(analysis_dir: Path):
    """A client of the store's analysis and one of the Parquet-read analysis."""
    mapped = Analysis(analysis_dir)
    parquet = Analysis(analysis_dir, verify=False, step_store=False)
    clients = []
    for a in (mapped, parquet):
        clients.append(TestClient(create_app(Settings(analysis=analysis_dir, compute="inline"), a)))
    with clients[0] as c1, clients[1] as c2:
        yield mapped, parquet, c1, c2


def test_the_store_is_a_mapping_not_a_copy(both, analysis_dir: Path) -> None:
    mapped, parquet, _, _ = both
    assert (analysis_dir / ss.CACHE / ss.STORE).is_file()
    for name in ss.MATRICES:
        got, want = getattr(mapped, name), getattr(parquet, name)
        if want is None:
            assert got is None
            continue
        assert got.dtype == want.dtype and np.array_equal(got, want), name
        assert not got.flags.writeable and not got.flags.owndata, name  # a view of the file
    assert {d: list(r) for d, r in mapped.drive_rows.items()} == parquet.drive_rows
    assert not hasattr(mapped, "_row")


def test_every_recorded_step_answers_the_same_bytes(both) -> None:
    """``/explain {drive, step}`` (with a contrast, so that the stored SHAP values are
    subtracted too) for every step of the sample, and ``/drives/{id}`` for every drive."""
    mapped, parquet, c1, c2 = both
    other = mapped.actions[0]
    steps = 0
    for drive, rows in parquet.drive_rows.items():
        a, b = c1.get(f"/drives/{drive}"), c2.get(f"/drives/{drive}")
        assert a.status_code == 200 and a.content == b.content, drive
        for step in range(len(rows)):
            body = {"drive": drive, "step": step, "contrast": other}
            a, b = c1.post("/explain", json=body), c2.post("/explain", json=body)
            assert a.status_code == 200 and a.content == b.content, (drive, step)
            steps += 1
    assert steps == len(parquet.x) == len(mapped.x)
    for url in ("/drives", "/summary", f"/dependence/{mapped.features[0]}?points=5000"):
        a, b = c1.get(url), c2.get(url)
        assert a.status_code == 200 and a.content == b.content, url
    drive = next(iter(parquet.drive_rows))
    for body in ({"drive": drive, "step": len(parquet.drive_rows[drive])}, {"drive": "no-such"}):
        body.setdefault("step", 0)
        a, b = c1.post("/explain", json=body), c2.post("/explain", json=body)
        assert a.status_code == 404 and a.content == b.content


def rewrite(path: Path, **meta: str) -> None:
    """The store at ``path`` with its metadata changed."""
    with pa.memory_map(str(path)) as src:
        batch = pa.ipc.open_file(src).get_batch(0)
        old = dict(batch.schema.metadata)
    new = {**old, **{ss._META[k]: v.encode() for k, v in meta.items()}}
    batch = batch.replace_schema_metadata(new)
    tmp = path.with_suffix(".new")
    with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, batch.schema) as w:
        w.write_batch(batch)
    tmp.replace(path)


def truncate(path: Path) -> None:
    data = path.read_bytes()
    tmp = path.with_suffix(".new")
    tmp.write_bytes(data[: len(data) // 2])
    tmp.replace(path)  # a new file: the mapping of one being served is never cut short


@pytest.mark.parametrize(
    ("spoil", "reason"),
    [
        (truncate, "unreadable"),
        (lambda p: rewrite(p, id="0123456789abcdef"), "made for analysis 0123456789abcdef"),
        (lambda p: rewrite(p, version="0"), "format version 0"),
        (lambda p: rewrite(p, rows="7"), "its metadata says 7"),
    ],
    ids=["truncated", "another-analysis", "another-version", "wrong-rows"],
)
def test_a_spoilt_store_is_rebuilt_and_logged(
    analysis_dir: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture, spoil, reason: str
) -> None:
    folder = AnalysisFolder(copy(analysis_dir, tmp_path))
    path = ss.open_store(folder).path
    assert path == folder.path(ss.CACHE) / ss.STORE
    spoil(path)
    with pytest.raises(ss.StaleStore, match=reason):
        ss.read(folder, path)
    with caplog.at_level("INFO", logger="analyzer.step_store"):
        store = ss.open_store(folder)
    assert store.path == path
    warned = [r for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and reason in warned[0].getMessage()
    assert "rebuilding" in warned[0].getMessage() and str(path) in warned[0].getMessage()
    assert "wrote the step store" in caplog.text
    want = ss.arrays(folder, folder.read_steps())
    for name in ss.MATRICES:
        got = getattr(store, name)
        assert (got is None) == (want[name] is None)
        assert got is None or np.array_equal(got, want[name])
    assert ss.read(folder, path).table.equals(store.table)  # the file now serves
    caplog.clear()
    with caplog.at_level("INFO", logger="analyzer.step_store"):
        ss.open_store(folder)
    assert not caplog.records  # found, not rebuilt again


def test_a_spoilt_store_is_never_served(analysis_dir: Path, tmp_path: Path) -> None:
    """Through the service: after the cache was made for another analysis, the answers are
    still the Parquet's."""
    folder = copy(analysis_dir, tmp_path)
    ss.open_store(AnalysisFolder(folder))
    path = folder / ss.CACHE / ss.STORE
    rewrite(path, id="0123456789abcdef")
    mapped = Analysis(folder, verify=False)
    parquet = Analysis(folder, verify=False, step_store=False)
    drive = next(iter(parquet.drive_rows))
    assert mapped.drive(drive) == parquet.drive(drive)
    assert ss.read(AnalysisFolder(folder), path).path == path


def test_a_read_only_analysis_keeps_its_store_in_the_user_cache(
    analysis_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog
) -> None:
    """A file where ``cache/`` should be stands for a read-only folder (chmod does not stop
    root); the store goes to ``$XDG_CACHE_HOME/shapdrive/steps/<id>/``."""
    root = copy(analysis_dir, tmp_path)
    (root / ss.CACHE).write_text("not a folder")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    folder = AnalysisFolder(root)
    with caplog.at_level("INFO", logger="analyzer.step_store"):
        store = ss.open_store(folder)
    want = tmp_path / "xdg" / "shapdrive" / "steps" / folder.manifest.analysis_id / ss.STORE
    assert store.path == want and want.is_file()
    assert "is not writable" in caplog.text and str(want) in caplog.text
    assert (root / ss.CACHE).read_text() == "not a folder"
    caplog.clear()
    with caplog.at_level("INFO", logger="analyzer.step_store"):
        assert ss.open_store(folder).path == want  # found in the cache, not rebuilt
    assert not caplog.records
    folder.verify()  # the analysis itself is untouched


CHILD = """
import json, sys
from pathlib import Path
from service.analysis import Analysis
from service.jobs import explain_recorded
a = Analysis(sys.argv[1], verify=False)  # as a compute process loads it
drive = max(a.drive_rows)
explain_recorded(a, a.recorded(drive, 0), None, None, True)
status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines())
kb = lambda k: int(status[k].split()[0])
print(json.dumps({"steps": len(a.x), "peak_kb": kb("VmHWM"), "rss_kb": kb("VmRSS"),
                  "anon_kb": kb("RssAnon")}))
"""
# VmHWM, not getrusage's ru_maxrss: Linux keeps ru_maxrss across exec, so a child would
# report the test process' own peak.


def synthetic(analysis_dir: Path, out: Path, steps: int) -> Path:
    """The sample analysis with its drives re-written under new ids until it has ``steps``
    steps (as ``bench/scale.py`` makes its large analyses): the sample's own rows first, in
    their order, so the figure sample, the interactions and the outcomes still line up."""
    import pyarrow.parquet as pq

    from analyzer.artefacts import STEPS, TableSink

    shutil.copytree(analysis_dir, out, ignore=shutil.ignore_patterns(ss.CACHE, "timelines"))
    base = pq.read_table(out / STEPS)
    (out / STEPS).unlink()
    copies, k = [base], 0
    while sum(t.num_rows for t in copies) < steps:
        k += 1
        ids = pa.array([f"z{k:05d}-{d}" for d in base.column("drive").to_pylist()])
        copies.append(base.set_column(base.schema.get_field_index("drive"), "drive", ids))
    table = pa.concat_tables(copies).slice(0, steps)  # the last drive may be cut short
    sink = TableSink(out, STEPS, table.num_rows)
    sink.write(table)
    sink.close()
    ss.open_store(AnalysisFolder(out))  # built once, as the service's parent process does
    return out


def test_rss_does_not_grow_with_the_steps(analysis_dir: Path, tmp_path: Path) -> None:
    """A fresh process loading a 300k-step analysis against one loading a 30k-step one:
    the steps stay in the file's pages (shared, reclaimable), not in the process' heap."""
    import json
    import os
    import subprocess
    import sys

    got = {}
    for n in (30_000, 300_000):
        folder = synthetic(analysis_dir, tmp_path / f"a{n}", n)
        run = subprocess.run(
            [sys.executable, "-c", CHILD, str(folder)],
            capture_output=True,
            text=True,
            check=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        got[n] = json.loads(run.stdout.strip().splitlines()[-1])
        assert got[n]["steps"] == n
    small, large = got[30_000], got[300_000]
    growth = {k: (large[k] - small[k]) / 1024 for k in ("peak_kb", "rss_kb", "anon_kb")}
    print(f"30k: {small}\n300k: {large}\ngrowth MB: {growth}")
    # The bounds: a few % of a process (about 460 MB peak, 250 MB of it anonymous, mostly
    # torch) plus a few MB for what still grows per drive (the /drives rows: about 7,000
    # more drives here) and the pages of the columns the summary sums. Measured on
    # 2026-12-17: the store grows 10 MB peak, 6 MB anonymous; the Parquet read into
    # memory (Analysis(step_store=False)) grows 240 MB and 212 MB, ten times the bounds.
    assert growth["anon_kb"] < 0.02 * small["anon_kb"] / 1024 + 16, growth
    assert growth["peak_kb"] < 0.02 * small["peak_kb"] / 1024 + 24, growth
