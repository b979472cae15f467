"""``shapdrive analyze`` at 10k, 100k and 1M recorded steps, on this machine's 2 cores,
and the service on analyses of 100k, 1M and 10M steps (:mod:`common.service_scale`).
Ends with one JSON line.

Goals (issue 26): a compute process' resident memory at 10M steps <= 400 MB and <= 1.2x
that at 100k; its load <= 2 s with the step store built and <= 60 s the first time;
``POST /explain`` p99 at 16 connections at 10M within 1.2x of 100k, for a recorded step
and for a posted state. The service's analyses are replicated at the analysis' level (the
sample's small analysis written again under new drive ids), not analysed: see there.

Goals (issue 13): ``analyze_1m_s`` <= 300 s; ``peak_rss_gb`` <= 4 (the analyze process
and its children, sampled every 0.2 s); ``per_step_1m_vs_10k`` <= 1.3 (seconds a step at
1M against at 10k, in the same run); ``ray_vs_local`` >= 0.8 (the Ray executor's
throughput on this one node against the local executor's, at the middle size).

**The inputs are replicated, not recorded.** Recording a million steps takes about 30
minutes here, so the big inputs are the shipped sample's 40 recorded drives (1,564 steps)
written again under new drive ids, each copy on its own stretch of the log_time clock,
into session files of about 64k steps. Every step message is a real recorded one; the
scene messages are copied as they are. The SHAP kernels do not cache states, so repeated
states cost what new ones would.

**Two stages are left out: ``--outcomes none --no-viper-depth-sweep``.** Both cost
episodes, not steps: the outcomes stage replays every crashed drive (the replicated inputs
repeat the sample's crashes 640 times at 1M steps), and the depth sweep drives 11 trees on
the closed loop's episodes (about 120 s here whatever the steps). ``bench/outcomes.py``
measures the outcomes' cost; the sweep's is every analysis' ``timings.viper_depth_sweep_s``.

The projection for N nodes is computed from the measured stage timings of the Ray run
(``manifest.json``'s ``timings``): ingest, SHAP and the closed loop are spread over the
nodes, the rest (forest, tables, figures, timelines) runs on the driver. It is labelled a
projection: it was not measured on N machines.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from common.figures import Figures, Row, num
from common.procs import shapdrive_exe
from common.service_scale import RUNS

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
FILE_STEPS = 65_536
PARALLEL_STAGES = ("ingest_s", "shap_s", "closed_loop_s")
GOALS: dict[str, dict[str, str | float]] = {
    "analyze_1m_s": {
        "op": "<=",
        "value": 300,
        "on": "measured",
        "what": "seconds of analyze on 1M recorded steps, local executor (issue 13)",
    },
    "per_step_1m_vs_10k": {
        "op": "<=",
        "value": 1.3,
        "on": "measured",
        "what": "seconds a step at 1M against at 10k, same run (issue 13)",
    },
    "peak_rss_gb": {
        "op": "<=",
        "value": 4,
        "on": "measured",
        "what": "peak RSS of analyze and its children, largest of the local runs (issue 13)",
    },
    "ray_vs_local": {
        "op": ">=",
        "value": 0.8,
        "on": "ratio",
        "what": "the Ray executor's throughput on this one node against the local "
        "executor's, at the Ray run's size (issue 13)",
    },
    "service_rss_mb": {
        "op": "<=",
        "value": 400,
        "on": "measured",
        "what": "resident MB of the service's compute process at 10M steps (issue 26)",
    },
    "service_rss_vs_small": {
        "op": "<=",
        "value": 1.2,
        "on": "ratio",
        "what": "the compute process' resident memory at 10M steps against 100k (issue 26)",
    },
    "service_load_s": {
        "op": "<=",
        "value": 2,
        "on": "measured",
        "what": "seconds a compute process takes to load 10M steps, step store built (issue 26)",
    },
    "service_first_load_s": {
        "op": "<=",
        "value": 60,
        "on": "measured",
        "what": "seconds of the first load of 10M steps, the step store built in it (issue 26)",
    },
    "explain_recorded_p99_vs_small": {
        "op": "<=",
        "value": 1.2,
        "on": "ratio",
        "what": "POST /explain p99 of a recorded step at 16 connections, 10M vs 100k (issue 26)",
    },
    "explain_posted_p99_vs_small": {
        "op": "<=",
        "value": 1.2,
        "on": "ratio",
        "what": "POST /explain p99 of a posted state at 16 connections, 10M vs 100k (issue 26)",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone (old runs re-render)."""
    local_10k = f.get("runs", "local_10000") or {}
    local_100k = f.get("runs", "local_100000") or {}
    ray_100k = f.get("runs", "ray_100000") or {}
    return [
        Row(
            "analyze 1M recorded steps (replicated drives), local executor, 2 cores; "
            "baseline: 10k steps",
            f.get("analyze_1m_s"),
            local_10k.get("seconds"),
            goal=f.goal("analyze_1m_s"),
            unit="s",
        ),
        Row(
            "seconds a step at 1M vs at 10k",
            f.get("per_step_1m_vs_10k"),
            goal=f.goal("per_step_1m_vs_10k"),
            baseline_label="10k steps, same run",
        ),
        Row(
            "peak RSS of analyze and its children, largest of the local runs",
            f.get("peak_rss_gb"),
            goal=f.goal("peak_rss_gb"),
            unit="GB",
        ),
        Row(
            "Ray executor on this one node vs the local executor, 100k steps "
            "(ratio = local s / Ray s: throughput)",
            ray_100k.get("seconds"),
            local_100k.get("seconds"),
            f.get("ray_vs_local"),
            f.goal("ray_vs_local"),
            unit="s",
        ),
        *service_rows(f),
    ]


def service_rows(f: Figures) -> list[Row]:
    """The service's rows (issue 26): the largest size against the smallest."""
    sizes = f.get("service", "sizes") or [100_000, 10_000_000]
    lo, hi = (f.get("service", "runs", str(n)) or {} for n in (sizes[0], sizes[-1]))
    big, small = num(sizes[-1]), num(sizes[0])
    out = [
        Row(
            f"service: compute process resident MB at {big} steps; baseline: {small} steps",
            hi.get("compute_rss_mb"),
            lo.get("compute_rss_mb"),
            f.get("service", "service_rss_vs_small"),
            f.goal("service_rss_vs_small"),
            unit="MB",
        ),
        Row(
            f"service: compute process resident MB at {big} steps",
            f.get("service", "service_rss_mb"),
            goal=f.goal("service_rss_mb"),
            unit="MB",
        ),
        Row(
            "service: resident MB of a process with only the compute process' libraries "
            "loaded (numpy, pyarrow, scipy, numba), the floor under any analysis; baseline: "
            "the same with torch, which the compute process no longer imports",
            f.get("service", "library_floor", "rss_mb"),
            f.get("service", "library_floor_with_torch", "rss_mb"),
            unit="MB",
        ),
        Row(
            f"service: load of {big} steps, step store built; baseline: {small} steps",
            f.get("service", "service_load_s"),
            lo.get("load_s"),
            goal=f.goal("service_load_s"),
            unit="s",
        ),
        Row(
            f"service: first load of {big} steps (builds the step store); baseline: {small}",
            f.get("service", "service_first_load_s"),
            lo.get("first_load_s"),
            goal=f.goal("service_first_load_s"),
            unit="s",
        ),
    ]
    for kind in ("recorded", "posted"):
        out.append(
            Row(
                f"service: POST /explain p99 at 16 connections, {kind}, {big} steps "
                f"(median of {RUNS} runs); baseline: {small} steps",
                (hi.get(kind) or {}).get("latency_p99_ms"),
                (lo.get(kind) or {}).get("latency_p99_ms"),
                f.get("service", f"explain_{kind}_p99_vs_small"),
                f.goal(f"explain_{kind}_p99_vs_small"),
                unit="ms",
            )
        )
    return out


def notes(d: dict[str, Any]) -> list[str]:
    """Lines under the table: where the inputs come from, and the projection to N nodes."""
    out = [
        f"Inputs: {d.get('inputs')}.",
        "Run with `--outcomes none --no-viper-depth-sweep`: both cost episodes, not steps "
        "(the replicated inputs repeat the sample's crashes; bench/outcomes.py measures the "
        "replays).",
    ]
    proj = d.get("projection") or {}
    if proj:
        by = ", ".join(f"{k} nodes {v} s" for k, v in proj["seconds_by_nodes"].items())
        out.append(f"{proj['label'].capitalize()}, for {num(proj['steps'])} steps: {by}.")
    return out


def replicate(source: Path, steps: int, out: Path) -> dict[str, Any]:
    """Write ``source``'s drives again under new ids until ``steps`` steps (whole drives)
    are in ``out``; returns what was written."""
    from mcap.writer import CompressionType, Writer
    from mcap_protobuf.schema import register_schema

    from recorder.reader import message_class, read_raw
    from recorder.schema import (
        END_METADATA_NAME,
        EVENT_TOPIC,
        METADATA_NAME,
        MODEL_ATTACHMENT,
        SCENE_TOPIC,
        STEP_TOPIC,
    )

    raw = read_raw(source, topics=(STEP_TOPIC, EVENT_TOPIC, SCENE_TOPIC))
    assert raw.metadata is not None and raw.model is not None
    step_cls, event_cls = message_class(raw, STEP_TOPIC), message_class(raw, EVENT_TOPIC)
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    steps_in = [(t, step_cls.FromString(d)) for t, d in raw.messages[STEP_TOPIC]]
    events_in = [(t, event_cls.FromString(d)) for t, d in raw.messages[EVENT_TOPIC]]
    scene_in = raw.messages[SCENE_TOPIC]
    span = max(t for t, _ in raw.messages[STEP_TOPIC] + raw.messages[EVENT_TOPIC]) + 10**9
    merged = sorted(
        [(t, 0, m) for t, m in events_in]
        + [(t, 1, m) for t, m in steps_in]
        + [(t, 2, d) for t, d in scene_in],
        key=lambda r: (r[0], r[1]),
    )
    per_copy = len(steps_in)
    copies = -(-steps // per_copy)
    copies_per_file = max(1, FILE_STEPS // per_copy)
    out.mkdir(parents=True, exist_ok=True)
    written = drives = 0
    for f0 in range(0, copies, copies_per_file):
        session = f"replica-{f0 // copies_per_file:04d}"
        path = out / f"{session}.mcap"
        with open(path, "wb") as fh:
            w = Writer(fh, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
            w.start(profile="", library="shapdrive bench/scale.py")
            meta = dict(raw.metadata) | {"session": session}
            w.add_metadata(METADATA_NAME, meta)
            w.add_attachment(
                create_time=0,
                log_time=0,
                name=MODEL_ATTACHMENT,
                media_type="application/zip",
                data=raw.model,
            )
            ch = {
                topic: w.register_channel(topic, "protobuf", register_schema(w, cls))
                for topic, cls in (
                    (STEP_TOPIC, step_cls),
                    (EVENT_TOPIC, event_cls),
                    (SCENE_TOPIC, SceneUpdate),
                )
            }
            n_file = d_file = 0
            for c in range(f0, min(copies, f0 + copies_per_file)):
                shift = (c - f0) * span
                rename: dict[str, str] = {}
                for t, kind, m in merged:
                    if kind == 2:
                        w.add_message(ch[SCENE_TOPIC], t + shift, m, t + shift)
                        continue
                    new = rename.setdefault(m.drive, f"{m.drive}-r{c:04d}")
                    m2 = type(m)()
                    m2.CopyFrom(m)
                    m2.drive = new
                    topic = EVENT_TOPIC if kind == 0 else STEP_TOPIC
                    w.add_message(ch[topic], t + shift, m2.SerializeToString(), t + shift)
                    n_file += kind == 1
                d_file += len(rename)
            w.add_metadata(
                END_METADATA_NAME,
                {
                    "status": json.dumps("complete"),
                    "drives": json.dumps(d_file),
                    "steps": json.dumps(n_file),
                },
            )
            w.finish()
        written += n_file
        drives += d_file
    return {"steps": written, "drives": drives, "files": len(list(out.glob("*.mcap")))}


def _tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and all its descendants."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(p))
            rss[int(p)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
    total, stack = 0, [pid]
    while stack:
        q = stack.pop()
        total += rss.get(q, 0)
        stack.extend(children.get(q, []))
    return total


def run_analyze(inputs: Path, out: Path, executor: str) -> dict[str, Any]:
    """``shapdrive analyze`` in a child process; wall time, peak tree RSS, its timings."""
    cmd = [
        shapdrive_exe(),
        "analyze",
        str(inputs),
        "--out",
        str(out),
        "--seed",
        "0",
        "--executor",
        executor,
        "--outcomes",
        "none",  # module docstring: replays cost crashes, not steps
        "--no-viper-depth-sweep",
    ]
    peak = [0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def sample() -> None:
        while proc.poll() is None:
            peak[0] = max(peak[0], _tree_rss(proc.pid))
            time.sleep(0.2)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    _, err = proc.communicate()
    seconds = time.perf_counter() - t0
    sampler.join()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{err[-2000:]}")
    manifest = json.loads((out / "manifest.json").read_text())
    return {
        "seconds": round(seconds, 2),
        "peak_rss_gb": round(peak[0] / 2**30, 3),
        "steps": manifest["steps"],
        "timings": manifest["timings"],
        "steps_table": manifest["tables"]["steps"],
        "folder_mb": round(sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 2**20, 1),
    }


def project(ray_run: dict[str, Any], cpus: int, nodes: tuple[int, ...]) -> dict[str, Any]:
    """Seconds at N nodes of ``cpus`` cores: parallel stages / N, the rest unchanged."""
    t = ray_run["timings"]
    parallel = sum(t.get(k, 0.0) for k in PARALLEL_STAGES)
    serial = ray_run["seconds"] - parallel
    return {
        "label": "projection, not a measurement: the Ray run's parallel stages "
        f"({', '.join(PARALLEL_STAGES)}) divided by N nodes of {cpus} cores, plus its "
        "other seconds (start-up, forest, tables, figures, timelines) unchanged",
        "steps": ray_run["steps"],
        "seconds_by_nodes": {str(n): round(serial + parallel / n, 1) for n in nodes},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default="10000,100000,1000000", help="steps to analyze")
    ap.add_argument("--ray-size", type=int, default=100_000, help="steps of the Ray run")
    ap.add_argument(
        "--service-sizes",
        default="100000,1000000,10000000",
        help="steps of the served analyses ('none': skip the service)",
    )
    ap.add_argument("--keep", help="keep inputs and analyses in this folder")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes != "none" else []
    service_sizes = (
        [int(s) for s in args.service_sizes.split(",")] if args.service_sizes != "none" else []
    )
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="shapdrive-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "bench": "scale",
        "inputs": "replicated: the shipped sample's recorded drives written again under new "
        "ids (see the docstring); not freshly recorded",
        "cpus": os.cpu_count(),
        "goals": GOALS,
        "runs": {},
    }
    try:
        if service_sizes:
            from common.service_scale import measure

            result["service"] = measure(work, SAMPLE, service_sizes)
            for key in GOALS:
                if key in result["service"]:
                    result[key] = result["service"][key]
        for n in sorted(set(sizes) | ({args.ray_size} if sizes else set())):
            inputs = work / f"drives_{n}"
            if not inputs.exists():
                t0 = time.perf_counter()
                info = replicate(SAMPLE, n, inputs)
                info["build_s"] = round(time.perf_counter() - t0, 1)
                print(f"inputs {n}: {info}", file=sys.stderr)
            run = run_analyze(inputs, work / f"analysis_{n}", "local")
            print(f"local {n}: {run}", file=sys.stderr)
            result["runs"][f"local_{n}"] = run
            if n == args.ray_size:
                ray_run = run_analyze(inputs, work / f"analysis_{n}_ray", "ray")
                print(f"ray {n}: {ray_run}", file=sys.stderr)
                result["runs"][f"ray_{n}"] = ray_run
                result["ray_vs_local"] = round(run["seconds"] / ray_run["seconds"], 3)
                result["projection"] = project(ray_run, os.cpu_count() or 1, (1, 2, 4, 8, 16))
            if not args.keep:
                shutil.rmtree(work / f"analysis_{n}", ignore_errors=True)
        runs = result["runs"]
        if not sizes:
            print(json.dumps(result))
            return
        small, big = min(sizes), max(sizes)
        s, b = runs[f"local_{small}"], runs[f"local_{big}"]
        result[f"analyze_{_label(big)}_s"] = b["seconds"]
        result["peak_rss_gb"] = max(r["peak_rss_gb"] for k, r in runs.items() if "local" in k)
        result[f"per_step_{_label(big)}_vs_{_label(small)}"] = round(
            (b["seconds"] / b["steps"]) / (s["seconds"] / s["steps"]), 3
        )
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(result))


def _label(n: int) -> str:
    return f"{n // 1_000_000}m" if n % 1_000_000 == 0 else f"{n // 1000}k"


if __name__ == "__main__":
    main()
