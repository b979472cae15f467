"""The service on a big analysis (issue 26), for ``bench/scale.py``: at each size, the
compute process' load time (the step store built, and found built), the resident memory
of every process of ``shapdrive serve`` once it has answered, and ``POST /explain``'s
p50/p99 at 16 connections (wrk) for recorded steps and for posted states.

**The big analyses are replicated, not analysed** (:func:`common.summary_bench.replicate`):
the sample's small analysis written again under new drive ids until it has the steps
asked for, its steps and interactions tables copied row for row, every file hashed
again. The service's work at load and per request does not depend on whether the values
repeat; the drives are 1,564 steps' worth of the sample's 40, so 10M steps are about
256,000 drives.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from common.loadgen import WRK_LUA, find_wrk, throughput_wrk
from common.procs import Children
from common.servers import free_port, service_cmd, wait_ready
from common.summary_bench import replicate, small_analysis

SECONDS = 10
"""wrk's seconds a run, for each kind of request at each size."""
RUNS = 5
"""wrk runs a kind and size: the p99 compared is their median. One run's p99 swings
between runs of the same service (24 to 54 ms measured here at 10M steps, 24 to 27 at
100k; on uvloop 7.5 to 11.0 ms at 100k), more than the 1.2x the goal allows, and the
median of 3 still moved the recorded ratio from 0.74x to 1.28x between two runs."""
CONNECTIONS = 16
MEDIANS = ("latency_p99_ms", "latency_p50_ms", "req_per_s")
"""What a kind and size reports over its runs: the median."""
BODIES = 2000
"""Distinct request bodies a kind: recorded steps drawn over every drive, or their states."""

LOAD = r"""
import json, sys, time
t0 = time.perf_counter()
from service.analysis import Analysis
t1 = time.perf_counter()
a = Analysis(sys.argv[1], verify=False)  # as a compute process loads it
t2 = time.perf_counter()
def kb(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
c = a.catalogue
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "steps": len(c.x),
                  "drives": len(c.drive_rows), "first": c.first_drive,
                  "hwm_kb": kb("VmHWM"), "rss_kb": kb("VmRSS"), "anon_kb": kb("RssAnon")}))
"""


FLOOR = r"""
import json, sys
import numpy, pyarrow, pyarrow.parquet, scipy.special, numba
if sys.argv[1:] == ["torch"]:
    import torch
@numba.njit(cache=False)
def one(x):
    return x.sum()
one(numpy.zeros(3))  # numba's CPU target and LLVM, as the kernels' first call loads them
def kb(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1])
print(json.dumps({"rss_kb": kb("VmRSS"), "anon_kb": kb("RssAnon")}))
"""


def library_floor(*extra: str) -> dict[str, float]:
    """Resident MB of a fresh process that has only loaded the libraries every compute
    process needs (numpy, pyarrow, scipy; numba with one function compiled): the part of
    its memory that no analysis, of any size, adds to. ``"torch"`` adds torch, which the
    compute processes no longer import: what it would cost them."""
    cmd = [sys.executable, "-c", FLOOR, *extra]
    run = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if run.returncode != 0:
        raise RuntimeError(f"the library floor's process failed:\n{run.stderr[-3000:]}")
    got = json.loads(run.stdout.strip().splitlines()[-1])
    return {"rss_mb": round(got["rss_kb"] / 1024, 1), "anon_mb": round(got["anon_kb"] / 1024, 1)}


def load_once(folder: Path) -> dict[str, Any]:
    """A fresh process loading ``folder`` as a compute process does (without the parent's
    hash check); seconds of the load alone, and its memory after."""
    run = subprocess.run(
        [sys.executable, "-c", LOAD, str(folder)], capture_output=True, text=True, check=False
    )
    if run.returncode != 0:
        raise RuntimeError(f"loading {folder} failed:\n{run.stderr[-3000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def _status(pid: int) -> dict[str, int]:
    """VmRSS, VmHWM, RssAnon, RssFile [kB] from status; Pss (each shared page divided
    among the processes that map it) from smaps_rollup."""
    out = {}
    for name, keys in (
        ("status", ("VmRSS", "VmHWM", "RssAnon", "RssFile")),
        ("smaps_rollup", ("Pss",)),
    ):
        with open(f"/proc/{pid}/{name}") as f:
            for line in f:
                key, _, rest = line.partition(":")
                if key in keys:
                    out[key] = int(rest.split()[0])
    return out


def _descendants(pid: int) -> list[int]:
    found, stack = [], [pid]
    while stack:
        p = stack.pop()
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                kids = [int(c) for c in f.read().split()]
        except OSError:
            kids = []
        found += kids
        stack += kids
    return found


def processes(pid: int) -> list[dict[str, Any]]:
    """Memory of the server (``pid``) and each of its descendants [MB]: resident, peak,
    anonymous (its own heap) and file-backed (pages of mapped files, the step store's
    among them, shared with every other process that maps them)."""
    out = []
    for p in [pid, *_descendants(pid)]:
        try:
            s = _status(p)
            cmd = Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:80]
        except OSError:
            continue
        if "resource_tracker" in cmd:
            continue  # multiprocessing's helper, not a compute process
        out.append(
            {
                "pid": p,
                "role": "server" if p == pid else "compute",
                "cmd": cmd,
                **{k.lower() + "_mb": round(v / 1024, 1) for k, v in s.items()},
            }
        )
    return out


def bodies(folder: Path, seed: int = 0) -> dict[str, list[bytes]]:
    """Recorded-step bodies over the whole analysis (seeded row groups, 50 steps of each),
    and posted bodies of the same steps' states, read from the Parquet."""
    import pyarrow.parquet as pq

    from analyzer.artefacts import STEPS, AnalysisFolder

    store = AnalysisFolder(folder)
    features = list(store.manifest.features)
    steps = store.require(STEPS)  # a file, or a dataset folder of parts
    files = sorted(steps.glob("part-*.parquet")) if steps.is_dir() else [steps]
    rng = random.Random(seed)
    recorded, posted = [], []
    while len(recorded) < BODIES:
        f = pq.ParquetFile(rng.choice(files))
        g = f.read_row_group(rng.randrange(f.num_row_groups), ["drive", "step", *features])
        cols = g.to_pydict()
        for i in rng.sample(range(g.num_rows), min(50, g.num_rows)):
            recorded.append(json.dumps({"drive": cols["drive"][i], "step": cols["step"][i]}))
            posted.append(json.dumps({"state": {k: cols[k][i] for k in features}}))
    return {
        "recorded": [b.encode() for b in recorded[:BODIES]],
        "posted": [b.encode() for b in posted[:BODIES]],
    }


def serve_all(folders: dict[int, Path], work: Path, children: Children) -> dict[int, Any]:
    """``shapdrive serve`` on every folder at once: seconds to ready, :data:`RUNS` wrk runs
    at 16 connections for each kind of body (their medians, and each run), and every
    process' memory after. The sizes take turns, run by run, forward then backward, so
    that the machine's drift over the minutes of a run (measured: one size's five runs
    falling from 2,949 to 2,304 req/s one after another) falls on every size alike."""
    wrk = find_wrk("auto")
    if wrk is None:
        raise RuntimeError("bench/scale.py's service section needs wrk (apt-get install wrk)")
    lua = work / "wrk.lua"
    lua.write_text(WRK_LUA)
    procs, ports, logs = {}, {}, {}
    out: dict[int, dict[str, Any]] = {n: {} for n in folders}
    try:
        for n, folder in folders.items():
            ports[n], logs[n] = free_port(), work / f"serve_{n}.log"
            t0 = time.perf_counter()
            procs[n] = children.start(service_cmd(folder, ports[n]), logs[n])
            wait_ready(procs[n], ports[n], 600, logs[n])
            out[n]["ready_s"] = round(time.perf_counter() - t0, 2)
        made = {n: bodies(folder) for n, folder in folders.items()}
        for kind in ("recorded", "posted"):
            paths = {}
            for n in folders:
                paths[n] = work / f"{kind}_{n}.bodies"
                paths[n].write_bytes(b"\n".join(made[n][kind]) + b"\n")
                throughput_wrk(children, wrk, ports[n], paths[n], lua, 2, CONNECTIONS)  # warm-up
            runs: dict[int, list[dict[str, Any]]] = {n: [] for n in folders}
            for k in range(RUNS):
                for n in sorted(folders, reverse=bool(k % 2)):
                    r = throughput_wrk(children, wrk, ports[n], paths[n], lua, SECONDS, CONNECTIONS)
                    if r["errors"]:
                        raise RuntimeError(f"{kind}: {r['errors']} errors; see {logs[n]}")
                    runs[n].append({key: r[key] for key in ("requests", *MEDIANS)})
            for n, got in runs.items():
                medians = {key: statistics.median(r[key] for r in got) for key in MEDIANS}
                out[n][kind] = medians | {"runs": got}
        for n, proc in procs.items():
            out[n]["processes"] = processes(proc.pid)
    finally:
        for proc in procs.values():
            children.stop(proc)
    return out


def measure(work: Path, sample: Path, sizes: list[int]) -> dict[str, Any]:
    """Every size's figures, and the goals' values (10M against 100k: the largest against
    the smallest of ``sizes``)."""
    small = work / "service_small"
    if not (small / "manifest.json").is_file():
        small_analysis(small, sample)
    runs: dict[str, Any] = {}
    folders: dict[int, Path] = {}
    children = Children(Path.cwd())
    try:
        for n in sorted(sizes):
            folder = work / f"service_{n}"
            t0 = time.perf_counter()
            if not (folder / "manifest.json").is_file():
                replicate(small, folder, n)
            made_s = round(time.perf_counter() - t0, 1)
            shutil.rmtree(folder / "cache", ignore_errors=True)  # so that the first builds it
            first = load_once(folder)  # builds the step store
            os.sync()  # its gigabytes written back now, not during the load test
            again = load_once(folder)  # finds it built
            run = {
                "steps": again["steps"],
                "drives": again["drives"],
                "replicate_s": made_s,
                "first_load_s": round(first["load_s"], 2),
                "load_s": round(again["load_s"], 2),
                "load_hwm_mb": round(again["hwm_kb"] / 1024, 1),
                "load_anon_mb": round(again["anon_kb"] / 1024, 1),
            }
            runs[str(n)], folders[n] = run, folder
        for n, served in serve_all(folders, work, children).items():
            run = runs[str(n)] | served
            compute = [p for p in run["processes"] if p["role"] == "compute"] or run["processes"]
            run["compute_rss_mb"] = max(p["vmrss_mb"] for p in compute)
            print(f"service {n}: {run}", file=sys.stderr, flush=True)
            runs[str(n)] = run
    finally:
        for p in list(children.procs):
            children.stop(p)
    lo, hi = runs[str(min(sizes))], runs[str(max(sizes))]
    return {
        "runs": runs,
        "sizes": sorted(sizes),
        "library_floor": library_floor(),
        "library_floor_with_torch": library_floor("torch"),
        "service_rss_mb": hi["compute_rss_mb"],
        "service_rss_vs_small": round(hi["compute_rss_mb"] / lo["compute_rss_mb"], 3),
        "service_load_s": hi["load_s"],
        "service_first_load_s": hi["first_load_s"],
        "explain_recorded_p99_vs_small": round(
            hi["recorded"]["latency_p99_ms"] / lo["recorded"]["latency_p99_ms"], 3
        ),
        "explain_posted_p99_vs_small": round(
            hi["posted"]["latency_p99_ms"] / lo["posted"]["latency_p99_ms"], 3
        ),
    }
