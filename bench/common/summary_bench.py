"""The Analysis view's endpoints on a big analysis (issue 25): ``GET /summary``,
``GET /dependence/{feature}`` and ``GET /drives`` (paged and whole), each at one
connection against ``GET /healthz`` in the same run, served by ``shapdrive serve``.

**The big analysis is replicated, not analysed.** Analysing a million steps takes about
three minutes here (``bench/scale.py``), so a small analysis of the shipped sample
(1,564 steps) is written again under new drive ids until it has the steps asked for: its
steps and interactions tables copied row for row into Parquet dataset folders, as
``analyze`` writes them past 262,144 rows, its manifest saying how many steps and drives
there are and that the figures drew a seeded sample of 20,000, and every file hashed
again. What the service does at load (the steps table read whole, the interactions read a
row group at a time) and per request does not depend on whether the values repeat.
"""

from __future__ import annotations

import http.client
import json
import math
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from common.procs import shapdrive_exe
from common.servers import HOST, free_port, wait_ready

FIGURE_STEPS = 20_000  # as analyzer.pipeline.shap_sink
STARTUP_TIMEOUT = 600.0


def small_analysis(out: Path, sample: Path) -> Path:
    from analyzer.pipeline import AnalyzeConfig, analyze

    return analyze(
        AnalyzeConfig(
            inputs=(sample,),
            out=out,
            background="40",
            closed_loop_episodes=0,
            timelines="none",
            outcomes="none",
        )
    )


def replicate(src: Path, out: Path, steps: int) -> Path:
    """``src`` written again under new drive ids until it holds at least ``steps`` steps."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from analyzer import artefacts as art
    from recorder.qnet import sha256_file

    manifest = json.loads((src / art.MANIFEST).read_text())
    assert manifest["tables"]["steps"] == art.STEPS, "replicate a small analysis"
    shutil.copytree(
        src, out, ignore=shutil.ignore_patterns(art.STEPS, art.INTERACTIONS, "timelines")
    )
    table = pq.read_table(src / art.STEPS)
    inter = pq.read_table(src / art.INTERACTIONS)
    copies = math.ceil(steps / table.num_rows)
    n = copies * table.num_rows
    drives = table.column("drive").to_pylist()
    inter_drives = inter.column("drive").to_pylist()
    sink = art.TableSink(out, art.STEPS, n)
    inter_sink = art.TableSink(out, art.INTERACTIONS, copies * inter.num_rows)
    for c in range(copies):
        ids = pa.array([f"r{c:05d}-{d}" for d in drives])  # sorted by id, as ingest writes
        sink.write(table.set_column(table.schema.get_field_index("drive"), "drive", ids))
        ids = pa.array([f"r{c:05d}-{d}" for d in inter_drives])
        inter_sink.write(inter.set_column(inter.schema.get_field_index("drive"), "drive", ids))
    sink.close()
    inter_sink.close()
    manifest["steps"] = n
    manifest["drives"] = copies * len(set(drives))
    manifest["figure_sample"] = {
        **manifest["figure_sample"],
        "steps": min(n, FIGURE_STEPS),
        "of": n,
    }
    manifest["tables"] = {
        **manifest["tables"],
        "steps": sink.relative,
        "interactions": inter_sink.relative,
    }
    manifest["shap"] = {**manifest["shap"], "interactions_table": inter_sink.relative}
    manifest["artefacts"] = {
        name: sha256_file(p)
        for p in sorted(out.rglob("*"))
        if p.is_file()
        and (name := p.relative_to(out).as_posix()) != art.MANIFEST
        and art.hashed(name)
    }
    (out / art.MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return out


def load_seconds(folder: Path) -> dict[str, float]:
    """Seconds to load the analysis in this process, and of them the overview's (what
    ``/summary``, ``/dependence`` and ``/drives`` answer from), made a second time."""
    from service import summary
    from service.analysis import Analysis

    t0 = time.perf_counter()
    a = Analysis(folder)
    t1 = time.perf_counter()
    summary.load(a.artefacts, a.catalogue)
    t2 = time.perf_counter()
    return {"analysis_load_s": round(t1 - t0, 2), "overview_load_s": round(t2 - t1, 2)}


def _times(conn: http.client.HTTPConnection, path: str, n: int, warm: int = 10) -> dict[str, Any]:
    times, size = [], 0
    for i in range(n + warm):
        t0 = time.perf_counter()
        conn.request("GET", path)
        r = conn.getresponse()
        body = r.read()
        dt = time.perf_counter() - t0
        assert r.status == 200, (path, r.status, body[:300])
        size = len(body)
        if i >= warm:
            times.append(dt)
    ms = np.asarray(times) * 1e3
    return {
        "p50_ms": round(float(np.percentile(ms, 50)), 3),
        "p99_ms": round(float(np.percentile(ms, 99)), 3),
        "bytes": size,
    }


def endpoints(drives: int) -> dict[str, str]:
    return {
        "healthz": "/healthz",
        "summary": "/summary",
        "dependence_2000": "/dependence/d?action=Faster",
        "dependence_5000": "/dependence/ego_vx?action=Idle&points=5000",
        "drives_page": "/drives?offset=0&limit=100",
        "drives_last_page": f"/drives?offset={max(0, drives - 100)}&limit=100",
        "drives_collisions_page": "/drives?collision=true&limit=100",
        "drives_cursor_page": f"/drives?cursor=r{max(0, drives // 40 - 3):05d}&limit=100",
        "drives_most": "/drives?limit=10000",
    }


def measure(folder: Path, requests: int) -> dict[str, Any]:
    """Each endpoint's latency at one connection, served by ``shapdrive serve``, and its
    ratio against ``/healthz`` in the same run."""
    drives = json.loads((folder / "manifest.json").read_text())["drives"]
    port = free_port()
    log = folder.parent / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [shapdrive_exe(), "serve", "--analysis", str(folder), "--port", str(port)],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        ready_s = wait_ready(proc, port, STARTUP_TIMEOUT, log)
        conn = http.client.HTTPConnection(HOST, port, timeout=120)
        got = {
            k: _times(conn, path, requests if k != "drives_most" else max(10, requests // 10))
            for k, path in endpoints(drives).items()
        }
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    base = got["healthz"]["p50_ms"]
    for v in got.values():
        v["p50_vs_healthz"] = round(v["p50_ms"] / base, 2)
    return {"serve_ready_s": round(ready_s, 1), "drives": drives, "endpoints": got}


def run(tmp: Path, sample: Path, steps: int, requests: int) -> dict[str, Any]:
    small = small_analysis(tmp / "small", sample)
    t0 = time.perf_counter()
    big = replicate(small, tmp / "big", steps)
    built = time.perf_counter() - t0
    n = json.loads((big / "manifest.json").read_text())["steps"]
    return {
        "steps": n,
        "build_s": round(built, 1),
        **load_seconds(big),
        **measure(big, requests),
    }
