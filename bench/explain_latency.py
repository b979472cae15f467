"""``/explain`` latency at one connection, for an analysis beyond exact SHAP: the
25-feature network of highway-env's quickstart (``data/models/dqn_highway_fast.zip``,
MlpPolicy [256, 256]), whose analysis samples the values and enumerates the 5 Kinematics
rows exactly (``--shap auto``), against the paper model's exact analysis, served the same
way in the same run. Ends with one JSON line.

Both analyses are made here from drives recorded here (10 drives each, background 100).
Each service runs as ``shapdrive serve`` in its own process; one client sends distinct
what-if states one after another (each a recorded state with one feature moved within its
range), so no answer comes from a cache and the latency is the service's own.

Goal (issue 12): p99 <= 25 ms a state for the quickstart network; (issue 37) p50 <= 25
ms. The quickstart drives are analysed twice, with the default estimator and with
``--shap-estimator permutation`` (the one before issue 37), served one after the other:
p50 and p99 at one connection and what-ifs/s at 4 connections (wrk, ``--whatif-seconds``)
of each, the goal 4x the permutation analysis' throughput.

Then (issue 37) each service answers recorded steps (``{"drive", "step"}``, the page's
scrubbing) at 16 connections: ``wrk`` (``common/loadgen.py``) over recorded-step bodies
drawn from every drive (``common/service_scale.py``'s), ``--wrk-runs`` runs of
``--wrk-seconds`` after a warm-up, the largest p99 kept. Goal: the quickstart network's
p99 <= 25 ms (a recorded step's answer is 11 to 13 KB of JSON, fixed for the analysis); the
paper network's, measured the same way in the same run, is the baseline.

Then (issue 25, ``common/summary_bench.py``, under ``summary_endpoints``): the Analysis
view's ``GET /summary``, ``GET /dependence/{feature}`` and ``GET /drives`` at one
connection on a replicated analysis of ``--summary-steps`` (1M) steps, each against
``GET /healthz`` in the same run; ``--summary-only`` times only those. No goal is set for
them here (the issue's: under 100 ms at a million steps); they are not rows of
BENCHMARKS.md's table until a full ``make bench`` publishes their JSON.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from common import summary_bench
from common.figures import Figures, Row, div
from common.loadgen import WRK_LUA, find_wrk, throughput_wrk
from common.procs import Children, shapdrive_exe
from common.servers import HOST, free_port, wait_ready
from common.service_scale import bodies as scale_bodies

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "data" / "models"
STARTUP_TIMEOUT = 120.0  # seconds for a service to answer GET /healthz
CONNECTIONS = 16  # wrk's, for recorded steps
WHATIF_CONNECTIONS = 4  # wrk's, for what-ifs (issue 37)
GOALS: dict[str, dict[str, str | float]] = {
    "quickstart_p99_ms": {
        "op": "<=",
        "value": 25.0,
        "on": "measured",
        "what": "p99 of /explain at 1 connection, 25-feature quickstart network (issue 12)",
    },
    "quickstart_p50_ms": {
        "op": "<=",
        "value": 25.0,
        "on": "measured",
        "what": "p50 of what-if /explain at 1 connection, 25-feature quickstart network (issue 37)",
    },
    "whatif_throughput_4_vs_permutation": {
        "op": ">=",
        "value": 4.0,
        "on": "ratio",
        "what": "what-ifs/s at 4 connections, quickstart network, against the same analysis "
        "made with --shap-estimator permutation (issue 37)",
    },
    "quickstart_recorded_p99_16_ms": {
        "op": "<=",
        "value": 25.0,
        "on": "measured",
        "what": "p99 of /explain of recorded steps at 16 connections (wrk), largest of the "
        "runs, 25-feature quickstart network (issue 37)",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone (old runs re-render)."""
    return [
        Row(
            "/explain p99 at 1 connection, 25-feature quickstart network vs the paper's "
            "exact 5-feature network (ratio = theirs / paper's)",
            f.get("quickstart_p99_ms"),
            f.get("paper_p99_ms"),
            f.get("quickstart_vs_paper_p99"),
            f.goal("quickstart_p99_ms"),
            unit="ms",
        ),
        Row(
            "/explain p50 at 1 connection, quickstart vs paper",
            f.get("quickstart_p50_ms"),
            f.get("paper_p50_ms"),
            div(f.get("quickstart_p50_ms"), f.get("paper_p50_ms")),
            f.goal("quickstart_p50_ms"),
            unit="ms",
        ),
        *(
            [
                Row(
                    "what-if /explain p50 at 1 connection, quickstart: the default estimator "
                    "vs --shap-estimator permutation (ratio = permutation's / new)",
                    f.get("quickstart_p50_ms"),
                    f.get("permutation_p50_ms"),
                    f.get("quickstart_p50_vs_permutation"),
                    unit="ms",
                ),
                Row(
                    f"what-ifs at {WHATIF_CONNECTIONS} connections (wrk), quickstart: the "
                    "default estimator vs --shap-estimator permutation (ratio = new / "
                    "permutation's)",
                    f.get("quickstart_whatif_req_per_s_4"),
                    f.get("permutation_whatif_req_per_s_4"),
                    f.get("whatif_throughput_4_vs_permutation"),
                    f.goal("whatif_throughput_4_vs_permutation"),
                    unit="req/s",
                ),
            ]
            if "whatif_throughput_4_vs_permutation" in f.data
            else []
        ),
        Row(
            f"/explain of recorded steps, p99 at {CONNECTIONS} connections (wrk, largest of "
            f"{len(f.get('quickstart_recorded_p99_16_runs_ms') or [])} runs), quickstart vs paper",
            f.get("quickstart_recorded_p99_16_ms"),
            f.get("paper_recorded_p99_16_ms"),
            div(f.get("quickstart_recorded_p99_16_ms"), f.get("paper_recorded_p99_16_ms")),
            f.goal("quickstart_recorded_p99_16_ms"),
            unit="ms",
        ),
    ]


def make_analysis(
    model: Path, env: str | None, out: Path, drives: int, estimator: str = "row-permutation"
) -> Path:
    """Record ``drives`` drives (once per ``out``) and analyse them with ``estimator``."""
    from analyzer.pipeline import AnalyzeConfig, analyze
    from recorder.record import RecordConfig, record

    if not (out / "drives").exists():
        record(
            RecordConfig(
                model=model, out=out / "drives", drives=drives, seed=0, workers=2, env_id=env
            )
        )
    return analyze(
        AnalyzeConfig(
            inputs=(out / "drives",),
            out=out / f"analysis-{estimator}",
            closed_loop_episodes=0,
            timelines="none",
            shap_estimator=estimator,  # type: ignore[arg-type]  # one of the Literal's
        )
    )


def bodies(analysis: Path, n: int, seed: int = 0) -> list[bytes]:
    """Distinct what-if states: recorded states with one feature moved within its range."""
    from analyzer.artefacts import AnalysisFolder

    a = AnalysisFolder(analysis)
    m = a.manifest
    x = a.states(a.read_steps())
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        row = x[rng.integers(len(x))].copy()
        j = int(rng.integers(len(m.features)))
        lo, hi = m.ranges[m.features[j]]
        lo = float(x[:, j].min()) if lo is None else lo
        hi = float(x[:, j].max()) if hi is None else hi
        row[j] = float(rng.uniform(lo, hi)) if hi > lo else lo
        state = {f: float(v) for f, v in zip(m.features, row, strict=True)}
        out.append(json.dumps({"state": state, "counterfactual": i % 2 == 0}).encode())
    return out


def latency(
    analysis: Path,
    requests: int,
    wrk_seconds: int = 0,
    wrk_runs: int = 0,
    whatif_seconds: int = 0,
) -> dict:
    """p50 and p99 at 1 connection of what-if states; with ``wrk_runs``, then those of
    recorded steps at :data:`CONNECTIONS` (:func:`recorded_at_16`); with
    ``whatif_seconds``, what-ifs at :data:`WHATIF_CONNECTIONS`; on the same server."""
    port = free_port()
    log = analysis.parent / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [shapdrive_exe(), "serve", "--analysis", str(analysis), "--port", str(port)],
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_ready(proc, port, STARTUP_TIMEOUT, log)
        figures = one_connection(analysis, port, requests)
        if wrk_runs:
            figures |= recorded_at_16(analysis, port, wrk_seconds, wrk_runs)
        if whatif_seconds:
            figures |= whatifs_at_4(analysis, port, whatif_seconds)
        return figures
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def recorded_at_16(analysis: Path, port: int, seconds: int, runs: int) -> dict:
    """wrk at :data:`CONNECTIONS` connections over recorded-step bodies, after a 2-s
    warm-up: each run's p50 and p99 and req/s, and the largest p99."""
    wrk = find_wrk("wrk")
    assert wrk is not None  # find_wrk("wrk") exits without it
    work = analysis.parent
    lua, path = work / "wrk.lua", work / "recorded.bodies"
    lua.write_text(WRK_LUA)
    path.write_bytes(b"\n".join(scale_bodies(analysis)["recorded"]) + b"\n")
    children = Children(ROOT)
    try:
        throughput_wrk(children, wrk, port, path, lua, 2, CONNECTIONS)  # warm-up
        got = [
            throughput_wrk(children, wrk, port, path, lua, seconds, CONNECTIONS)
            for _ in range(runs)
        ]
    finally:
        children.stop_all()
    bad = sum(r["errors"] for r in got)
    if bad:
        raise RuntimeError(f"recorded steps at {CONNECTIONS} connections: {bad} errors")
    p99s = [r["latency_p99_ms"] for r in got]
    return {
        "recorded_p99_16_ms": max(p99s),
        "recorded_p99_16_runs_ms": p99s,
        "recorded_p50_16_runs_ms": [r["latency_p50_ms"] for r in got],
        "recorded_req_per_s_16_runs": [r["req_per_s"] for r in got],
    }


def whatifs_at_4(analysis: Path, port: int, seconds: int) -> dict:
    """wrk at :data:`WHATIF_CONNECTIONS` connections over distinct what-if bodies (a few
    people at the page), after a 2-s warm-up: req/s, p50 and p99."""
    wrk = find_wrk("wrk")
    assert wrk is not None
    work = analysis.parent
    lua, path = work / "wrk.lua", work / f"{analysis.name}.whatif.bodies"
    lua.write_text(WRK_LUA)
    path.write_bytes(b"\n".join(bodies(analysis, 2000, seed=1)) + b"\n")
    children = Children(ROOT)
    try:
        throughput_wrk(children, wrk, port, path, lua, 2, WHATIF_CONNECTIONS)
        got = throughput_wrk(children, wrk, port, path, lua, seconds, WHATIF_CONNECTIONS)
    finally:
        children.stop_all()
    if got["errors"]:
        raise RuntimeError(f"what-ifs at {WHATIF_CONNECTIONS} connections: {got['errors']} errors")
    return {
        "whatif_req_per_s_4": got["req_per_s"],
        "whatif_p50_4_ms": got["latency_p50_ms"],
        "whatif_p99_4_ms": got["latency_p99_ms"],
    }


def one_connection(analysis: Path, port: int, requests: int) -> dict:
    """p50 and p99 of distinct what-if states, one after another on one connection."""
    conn = http.client.HTTPConnection(HOST, port, timeout=60)
    payloads = bodies(analysis, requests + 20)
    headers = {"content-type": "application/json"}
    times = []
    for i, body in enumerate(payloads):
        t0 = time.perf_counter()
        conn.request("POST", "/explain", body=body, headers=headers)
        r = conn.getresponse()
        data = r.read()
        dt = time.perf_counter() - t0
        assert r.status == 200, data[:300]
        if i >= 20:  # the first ones warm the caches
            times.append(dt)
    ms = np.asarray(times) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--drives", type=int, default=10)
    ap.add_argument(
        "--summary-steps",
        type=int,
        default=1_000_000,
        help="steps of the replicated analysis on which GET /summary, /dependence and "
        "/drives are timed (common/summary_bench.py); 0 skips them",
    )
    ap.add_argument("--summary-only", action="store_true", help="time only those, not /explain")
    ap.add_argument(
        "--wrk-runs",
        type=int,
        default=3,
        help=f"wrk runs of recorded steps at {CONNECTIONS} connections per network; 0 skips",
    )
    ap.add_argument("--wrk-seconds", type=int, default=10, help="seconds a wrk run")
    ap.add_argument(
        "--whatif-seconds",
        type=int,
        default=10,
        help=f"seconds of what-ifs at {WHATIF_CONNECTIONS} connections per quickstart "
        "analysis (the default estimator's and --shap-estimator permutation's); 0 skips",
    )
    args = ap.parse_args()
    quickstart = MODELS / "dqn_highway_fast.zip"
    if not args.summary_only and not quickstart.is_file():
        raise SystemExit(f"{quickstart} is missing: make it with `make quickstart`")
    figures: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        if not args.summary_only:
            figures = explain_figures(quickstart, Path(tmp), args)
        if args.summary_steps:
            figures["summary_endpoints"] = summary = summary_bench.run(
                Path(tmp) / "summary",
                ROOT / "data" / "drives" / "sample.mcap",
                args.summary_steps,
                args.requests,
            )
            for k, v in summary["endpoints"].items():
                print(
                    f"GET {k} at {summary['steps']} steps: p50 {v['p50_ms']:.2f} ms, "
                    f"p99 {v['p99_ms']:.2f} ms, {v['bytes']} bytes, "
                    f"{v['p50_vs_healthz']}x /healthz"
                )
    print(
        json.dumps(
            {
                "bench": "explain_latency",
                "cpus": os.cpu_count(),
                "requests": args.requests,
                **figures,
                "goals": GOALS,
            }
        )
    )


def explain_figures(quickstart: Path, tmp: Path, args: argparse.Namespace) -> dict:
    qs = make_analysis(quickstart, "highway-fast-v0", tmp / "qs", args.drives)
    before = make_analysis(quickstart, "highway-fast-v0", tmp / "qs", args.drives, "permutation")
    paper = make_analysis(MODELS / "dqn_paper.zip", None, tmp / "paper", args.drives)
    from analyzer.artefacts import AnalysisFolder

    method = AnalysisFolder(qs).manifest.raw["shap"]["method"]
    seconds = args.whatif_seconds
    a = latency(qs, args.requests, args.wrk_seconds, args.wrk_runs, seconds)
    old = latency(before, args.requests, whatif_seconds=seconds)
    b = latency(paper, args.requests, args.wrk_seconds, args.wrk_runs)
    print(
        f"quickstart network (25 features, SHAP {method}): p50 {a['p50_ms']:.2f} ms, "
        f"p99 {a['p99_ms']:.2f} ms at 1 connection; with --shap-estimator permutation "
        f"p50 {old['p50_ms']:.2f} ms, p99 {old['p99_ms']:.2f} ms\n"
        f"paper network (5 features, exact): p50 {b['p50_ms']:.2f} ms, p99 {b['p99_ms']:.2f} ms"
    )
    recorded = {}
    if args.wrk_runs:
        print(
            f"recorded steps at {CONNECTIONS} connections, p99 of each run: quickstart "
            f"{a['recorded_p99_16_runs_ms']} ms, paper {b['recorded_p99_16_runs_ms']} ms"
        )
        for name, got in (("quickstart", a), ("paper", b)):
            recorded |= {f"{name}_{k}": v for k, v in got.items() if k.startswith("recorded_")}
        recorded["quickstart_vs_paper_recorded_p99_16"] = round(
            a["recorded_p99_16_ms"] / b["recorded_p99_16_ms"], 2
        )
    whatifs = {}
    if seconds:
        print(
            f"what-ifs at {WHATIF_CONNECTIONS} connections: {a['whatif_req_per_s_4']} req/s, "
            f"with --shap-estimator permutation {old['whatif_req_per_s_4']} req/s"
        )
        whatifs = {f"quickstart_{k}": v for k, v in a.items() if k.startswith("whatif_")}
        whatifs |= {f"permutation_{k}": v for k, v in old.items() if k.startswith("whatif_")}
        whatifs["whatif_throughput_4_vs_permutation"] = round(
            a["whatif_req_per_s_4"] / old["whatif_req_per_s_4"], 2
        )
    return {
        **recorded,
        **whatifs,
        "quickstart_shap_method": method,
        "quickstart_p50_ms": round(a["p50_ms"], 2),
        "quickstart_p99_ms": round(a["p99_ms"], 2),
        "permutation_p50_ms": round(old["p50_ms"], 2),
        "permutation_p99_ms": round(old["p99_ms"], 2),
        "quickstart_p50_vs_permutation": round(old["p50_ms"] / a["p50_ms"], 2),
        "paper_p50_ms": round(b["p50_ms"], 2),
        "paper_p99_ms": round(b["p99_ms"], 2),
        "quickstart_vs_paper_p99": round(a["p99_ms"] / b["p99_ms"], 2),
    }


if __name__ == "__main__":
    main()
