"""The memory-mapped step store (analyzer/step_store.py): the same answers, to the byte, as
the Parquet tables read into memory; a store that must not be served is rebuilt; a
read-only analysis keeps its store in the user's cache."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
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


@dataclass(frozen=True)
class Parquet:
    """The steps as ``steps.parquet`` holds them, read into memory here: what the mapped
    store must serve, row for row."""

    table: pa.Table
    x: np.ndarray
    q: np.ndarray
    phi: np.ndarray
    se: np.ndarray | None
    group_phi: np.ndarray | None
    drive_rows: dict[str, list[int]]


def read_parquet(folder: Path) -> Parquet:
    store = AnalysisFolder(folder)
    t = store.read_steps()
    made = ss.arrays(store, t)
    rows: dict[str, list[int]] = {}
    for i, d in enumerate(t.column("drive").to_pylist()):
        rows.setdefault(d, []).append(i)
    return Parquet(t, made["x"], made["q"], made["phi"], made["se"], made["group_phi"], rows)


@pytest.fixture(scope="module")
def both(analysis_dir: Path):
    """The store's analysis, the Parquet's steps and a client of the analysis."""
    mapped = Analysis(analysis_dir)
    client = TestClient(
        create_app(Settings(analysis=analysis_dir, compute="inline"), mapped),
        base_url="http://127.0.0.1",
    )
    with client as c:
        yield mapped, read_parquet(analysis_dir), c


def test_the_store_is_a_mapping_not_a_copy(both, analysis_dir: Path) -> None:
    mapped, parquet, _ = both
    steps = mapped.catalogue
    assert (analysis_dir / ss.CACHE / ss.STORE).is_file()
    for name in ss.MATRICES:
        got, want = getattr(steps, name), getattr(parquet, name)
        if want is None:
            assert got is None
            continue
        assert got.dtype == want.dtype and np.array_equal(got, want), name
        assert not got.flags.writeable and not got.flags.owndata, name  # a view of the file
    assert {d: list(r) for d, r in steps.drive_rows.items()} == parquet.drive_rows
    for name in steps.steps.column_names:  # the store's strings are dictionary-encoded
        got = steps.steps.column(name).to_pylist()
        assert got == parquet.table.column(name).to_pylist(), name


def assert_drive_is_parquets(page: dict, parquet: Parquet, features, actions) -> None:
    """A ``/drives/{id}`` page holds the Parquet's values of its rows, to the bit."""
    rows = parquet.drive_rows[page["id"]]
    col = parquet.table.column
    assert page["total_steps"] == len(rows)
    for got in page["steps"]:
        r = rows[got["step"]]
        assert got["state"] == dict(zip(features, parquet.x[r].tolist(), strict=True))
        assert got["scores"] == dict(zip(actions, parquet.q[r].tolist(), strict=True))
        for k, a in enumerate(actions):
            assert got["shap"][a] == dict(zip(features, parquet.phi[r, k].tolist(), strict=True))
        for name in ("t", "action", "surrogate_action", "reward", "collision"):
            assert got[name] == col(name)[r].as_py(), name


def test_every_recorded_step_answers_the_parquets_values(both) -> None:
    """``/explain {drive, step}`` (with a contrast, so that the stored SHAP values are
    subtracted too) for every step of the sample, and ``/drives/{id}`` for every drive: the
    Parquet's values of that row."""
    mapped, parquet, c = both
    features, actions = mapped.artefacts.features, mapped.artefacts.actions
    other = actions[0]
    steps = 0
    col = parquet.table.column
    for drive, rows in parquet.drive_rows.items():
        r = c.get(f"/drives/{drive}?limit=10000")
        assert r.status_code == 200, drive
        assert_drive_is_parquets(r.json(), parquet, features, actions)
        for step, row in enumerate(rows):
            e = c.post("/explain", json={"drive": drive, "step": step, "contrast": other})
            assert e.status_code == 200, (drive, step)
            e = e.json()
            assert e["state"] == dict(zip(features, parquet.x[row].tolist(), strict=True))
            act = actions.index(e["action"])
            diff = parquet.phi[row, act] - parquet.phi[row, 0]
            assert e["contrast"]["shap"] == dict(zip(features, diff.tolist(), strict=True))
            assert e["provenance"]["drive"] == drive and e["provenance"]["step"] == step
            assert e["recorded"]["reward"] == col("reward")[row].as_py()
            steps += 1
    assert steps == len(parquet.x) == len(mapped.catalogue.x)
    dep = c.get(f"/dependence/{features[0]}?points=5000").json()
    at = {(d, s): rows[s] for d, rows in parquet.drive_rows.items() for s in range(len(rows))}
    picked = [at[(d, s)] for d, s in zip(dep["drive"], dep["step"], strict=True)]
    assert dep["value"] == parquet.x[picked, 0].tolist()
    drive = next(iter(parquet.drive_rows))
    for body in ({"drive": drive, "step": len(parquet.drive_rows[drive])}, {"drive": "no-such"}):
        body.setdefault("step", 0)
        assert c.post("/explain", json=body).status_code == 404


def reference_drives(folder: Path) -> list[dict]:
    """``GET /drives``' rows worked out from the Parquet with plain Python, drive by drive."""
    import pyarrow.parquet as pq

    t = pq.read_table(folder / "steps.parquet").to_pydict()
    out: dict[str, dict] = {}
    for i, d in enumerate(t["drive"]):
        row = out.setdefault(d, {"id": d, "steps": 0, "return": 0.0, "agreed": 0})
        row["steps"] += 1
        row["collision"] = t["collision"][i]  # the last step's
        row["return"] += t["reward"][i]
        row["agreed"] += int(t["surrogate_agrees"][i])
    for row in out.values():
        row["surrogate_agreement"] = row.pop("agreed") / row["steps"]
    return [out[d] for d in sorted(out)]


def walk(client: TestClient, url: str) -> tuple[list[dict], list[bytes]]:
    """Every row of a paged ``/drives`` url, following X-Next-Cursor; and each page's body."""
    rows, bodies, cursor = [], [], None
    while True:
        r = client.get(url + ("" if cursor is None else f"&cursor={cursor}"))
        assert r.status_code == 200, r.text
        rows += r.json()
        bodies.append(r.content)
        cursor = r.headers.get("X-Next-Cursor")
        if cursor is None:
            return rows, bodies
        assert r.json(), "a page with a next cursor is not empty"


def test_drives_are_paged_by_cursor(both, analysis_dir: Path) -> None:
    """``/drives`` pages (by ``limit`` and ``cursor``) add up to every drive, as worked out
    from the Parquet by hand; the filter by collision too."""
    _, _, c1 = both
    want = reference_drives(analysis_dir)
    crashed = [d for d in want if d["collision"]]
    assert 0 < len(crashed) < len(want)
    for url, rows in (("/drives?limit=7", want), ("/drives?limit=3&collision=true", crashed)):
        got, pages = walk(c1, url)
        assert len(pages) == -(-len(rows) // int(url.split("limit=")[1][0]))
        assert [d["id"] for d in got] == [d["id"] for d in rows]
        for g, w in zip(got, rows, strict=True):
            assert {k: g[k] for k in ("steps", "collision")} == {
                k: w[k] for k in ("steps", "collision")
            }
            assert g["return"] == pytest.approx(w["return"], rel=1e-12)
            assert g["surrogate_agreement"] == w["surrogate_agreement"]
        r = c1.get(url)
        assert r.headers["X-Total-Count"] == str(len(rows))
    # a cursor between ids starts at the next one; offset skips from there
    second = want[1]["id"]
    between = second + "0"  # after the second id, before the third
    r = c1.get(f"/drives?cursor={between}&offset=1&limit=2")
    assert r.status_code == 200, r.text
    after = [d["id"] for d in want if d["id"] > between]
    assert after[0] == want[2]["id"]
    assert [d["id"] for d in r.json()] == after[1:3]
    assert len(c1.get("/drives").json()) == min(len(want), 1000)
    for bad in ("limit=10001", "limit=0", "cursor=../x"):
        assert c1.get(f"/drives?{bad}").status_code == 422, bad
    for past in ("offset=113364010478548811776", "offset=99999&collision=true"):  # schemathesis'
        r = c1.get(f"/drives?{past}")
        assert r.status_code == 200 and r.json() == [] and "X-Next-Cursor" not in r.headers


@pytest.mark.parametrize("kind", ["", "/scene"])
def test_a_drive_is_paged_by_step(both, kind: str) -> None:
    """A drive's (and its scene's) pages of 7 steps, followed by ``next_cursor``, are the
    whole drive in one page."""
    mapped, _, c1 = both
    rows = mapped.catalogue.drive_rows
    drive = max(rows, key=lambda d: len(rows[d]))
    n = len(rows[drive])
    whole = c1.get(f"/drives/{drive}{kind}?limit=10000").json()
    assert whole["total_steps"] == n and whole["next_cursor"] is None and len(whole["steps"]) == n
    steps, cursor, pages, scales = [], 0, 0, set()
    while cursor is not None:
        a = c1.get(f"/drives/{drive}{kind}?limit=7&cursor={cursor}")
        assert a.status_code == 200
        page = a.json()
        assert page["total_steps"] == n and len(page["steps"]) == min(7, n - cursor)
        steps += page["steps"]
        scales.add(page.get("scale"))
        cursor, pages = page["next_cursor"], pages + 1
    assert pages == -(-n // 7) and steps == whole["steps"]
    assert scales == {whole.get("scale")}  # one colour scale for every page of a scene
    assert c1.get(f"/drives/{drive}{kind}?limit=10001").status_code == 422


def cached_bytes(path: Path) -> int:
    """Bytes of ``path`` in the page cache, as util-linux's ``fincore`` counts them."""
    import subprocess

    out = subprocess.run(
        ["fincore", "--bytes", "--noheadings", "--output", "RES", str(path)],
        capture_output=True,
        text=True,
        check=True,
    )
    return int(out.stdout.split()[0])


def test_the_built_store_leaves_the_page_cache(analysis_dir: Path, tmp_path: Path) -> None:
    """As written, the store's pages sit in the cache in large folios, each mapped whole by
    a fault; the build drops them, and the mapping reads a page at a time (MADV_RANDOM),
    so a few rows read back cache a few pages, not the file."""
    folder = synthetic(analysis_dir, tmp_path / "a", 60_000)  # built by open_store
    path = folder / ss.CACHE / ss.STORE
    size = path.stat().st_size
    assert size > 8 << 20
    assert cached_bytes(path) < 1 << 20  # what opening it read: the footer, the schema
    store = ss.read(AnalysisFolder(folder), path)
    rows = np.random.default_rng(0).choice(len(store.x), 50, replace=False)
    assert np.isfinite(store.phi[rows]).all()
    # 50 rows of the SHAP values, a page each at most, and the footer and schema
    assert 0 < cached_bytes(path) < 1 << 20, (cached_bytes(path), size)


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
        (lambda p: truncate(p.with_name(ss.DRIVES)), f"{ss.DRIVES} unreadable"),
        (lambda p: rewrite(p.with_name(ss.DRIVES), rows="3"), "its metadata says 3"),
        (lambda p: rewrite(p.with_name(ss.DRIVES), version="1"), "format version 1"),
    ],
    ids=[
        "truncated",
        "another-analysis",
        "another-version",
        "wrong-rows",
        "drives-truncated",
        "drives-wrong-rows",
        "drives-version-1",
    ],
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


def test_an_edited_manifest_remakes_the_store(analysis_dir: Path, tmp_path: Path) -> None:
    """The drives file holds summaries that follow from the manifest (the interaction means
    over its figure sample): a store made from another manifest is rebuilt."""
    import json

    root = copy(analysis_dir, tmp_path)
    path = ss.open_store(AnalysisFolder(root)).path
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["figure_sample"] = {**manifest["figure_sample"], "steps": 100}
    (root / "manifest.json").write_text(json.dumps(manifest))
    folder = AnalysisFolder(root)
    with pytest.raises(ss.StaleStore, match=r"another manifest\.json"):
        ss.read(folder, path)
    store = ss.open_store(folder)
    assert store.interactions is not None
    assert store.interactions == ss.interaction_means(folder, ss.figure_rows(manifest), store.steps)


def test_a_spoilt_store_is_never_served(analysis_dir: Path, tmp_path: Path) -> None:
    """Through the service: after the cache was made for another analysis, the answers are
    still the Parquet's."""
    folder = copy(analysis_dir, tmp_path)
    ss.open_store(AnalysisFolder(folder))
    path = folder / ss.CACHE / ss.STORE
    rewrite(path, id="0123456789abcdef")
    mapped = Analysis(folder, verify=False)
    parquet = read_parquet(folder)
    drive = next(iter(parquet.drive_rows))
    a = mapped.artefacts
    page = mapped.catalogue.drive(drive, limit=10_000)
    assert_drive_is_parquets(page, parquet, a.features, a.actions)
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
def kb(k):
    text = Path("/proc/self/status").read_text().splitlines()
    return int(dict(line.split(":", 1) for line in text)[k].split()[0])
drive = max(a.catalogue.drive_rows)
explain_recorded(a, a.catalogue.recorded(drive, 0), None, None, True)
loaded = kb("VmRSS")
a.catalogue.pages.budget = 4 << 20  # smaller than these stores, so that trimming is exercised
import service.page_budget as pb
pb.TRIM_EVERY = 1  # look after every request, so that the bound below is exact
import random
from service import summary
rng = random.Random(0)
# as a compute process answers: trim after each
for row in rng.sample(range(len(a.catalogue.x)), 400):
    explain_recorded(a, row, None, None, True)
    a.trim()
f, act = a.artefacts.features[0], a.artefacts.actions[0]
summary.dependence(a.artefacts, a.catalogue, a.overview, f, act, summary.MAX_POINTS)
a.trim()
print(json.dumps({"steps": len(a.catalogue.x), "peak_kb": kb("VmHWM"), "rss_kb": kb("VmRSS"),
                  "anon_kb": kb("RssAnon"), "loaded_kb": loaded,
                  "trimmed": a.catalogue.pages.trimmed}))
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
    # more drives here) and the pages of the columns the summary sums (BENCHMARKS.md has
    # the figures, and those of the Parquet read into memory).
    assert growth["anon_kb"] < 0.02 * small["anon_kb"] / 1024 + 16, growth
    assert growth["peak_kb"] < 0.02 * small["peak_kb"] / 1024 + 24, growth
    # 400 random recorded steps and a 5,000-point dependence answer later, the process
    # holds at most the trim budget (4 MB here) of the store's pages more than after
    # loading; the 300k store (66 MB) was given back, and more often than the 30k one
    for n, got_n in got.items():
        served = (got_n["rss_kb"] - got_n["loaded_kb"]) / 1024
        assert served < 4 + 8, (n, served)
    assert large["trimmed"] > small["trimmed"] >= 0 and large["trimmed"] >= 5
