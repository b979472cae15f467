"""Load test of the explanation service: `POST /explain` under load, against two baselines.

What is measured, on loopback only, in one run, each app in its own uvicorn subprocess
(1 worker, started on a free port of 127.0.0.1 and stopped at the end, also on error or
Ctrl-C):

- **service**: the real service, `shapdrive serve --analysis DIR --host 127.0.0.1 --port P`;
- **naive**: a FastAPI app whose `async def POST /explain` does, per request, what one
  would write first: `shap.KernelExplainer(Q-network, background).shap_values(state)`
  (the explainer is built once at startup, over the analysis' `background.parquet` with
  its weights; the Q-network is its plain torch forward pass), the Q-values, and
  scikit-learn's `predict_proba` and `decision_path` of the surrogate forest on the
  selected features. The service must beat this by a wide margin, or its own
  engineering buys nothing;
- **echo**: a FastAPI app whose `async def POST /explain` parses the same body into a
  pydantic model with the 5 float fields and returns it: what FastAPI itself costs on
  this machine, the ceiling of any endpoint written the ordinary FastAPI way.

Every request body is a what-if state in which all 5 features vary (seeded uniform draws
within physical ranges: d in [1, 60] m, ego_vx and front_vx in [10, 30] m/s, ego_vy and
front_vy in [-1, 1] m/s), pre-generated as distinct bodies and sent round-robin. By
default there are more distinct bodies than requests in a throughput run, so that a
cache keyed on the state cannot answer from memory what a real what-if client would not
repeat (`--bodies 256` gives the brief's smaller set).

For each app:

- throughput at 16 concurrent connections: `wrk -t2 -c16 -d<seconds>` with a Lua script
  whose `request()` sends the pre-generated bodies round-robin; req/s and the non-2xx
  count (wrk's own count, responses with status >= 400) and socket errors. Without wrk
  a Python asyncio generator on raw keep-alive sockets stands in, labelled as less
  accurate (it shares the 2 cores with the server and is slower than wrk);
- latency at 1 connection: p50 and p99 of N sequential requests on one keep-alive
  `http.client` connection, after a warm-up, bounded by a time budget. This includes the
  Python client's own overhead (see the echo figure for the floor);
- service only: the wall time of one `POST /explain/batch` of 1000 states, best of 3.

Goals: throughput at 16 connections >= 8x naive and >= 0.4x echo; latency at 1
connection p50 <= 1.5 ms and p99 <= 5 ms; a batch of 1000 in <= 0.5 s; and (issue 26)
the service's p99 at 16 connections <= 25 ms in each of three wrk runs.

Prints a short table, then one JSON line (`ratio_vs_naive`, `ratio_vs_echo`, every raw
figure, the goals, whether each is met, and the error counts). The parts live in
`bench/common/`: the two baseline apps in `apps.py` (loaded by uvicorn with `--factory`),
starting and stopping the servers in `servers.py` and `procs.py`, the two throughput
generators in `loadgen.py`. This file keeps the measurement and its report rows.
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from common.apps import ANALYSIS_ENV
from common.figures import Figures, Goal, Row, dig, div, num
from common.loadgen import WRK_LUA, find_wrk, throughput_python, throughput_wrk
from common.procs import Children, Interrupted, shapdrive_exe, signals_unwind
from common.servers import HOST, free_port, service_cmd, uvicorn_cmd, wait_ready

from recorder.envs.car_following import FEATURES

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ANALYSIS = ROOT / "out" / "demo" / "analysis"
APPS = ("service", "naive", "echo")

RANGES: dict[str, tuple[float, float]] = {
    "d": (1.0, 60.0),
    "ego_vx": (10.0, 30.0),
    "ego_vy": (-1.0, 1.0),
    "front_vx": (10.0, 30.0),
    "front_vy": (-1.0, 1.0),
}
CONNECTIONS = 16
SERVICE_RUNS = 3
"""wrk runs of the service at 16 connections: its p99 must hold in each (issue 26)."""
BATCH_STATES = 1000
BATCH_REPEAT = 3
GOALS: dict[str, dict[str, str | float]] = {
    "ratio_vs_naive": {
        "op": ">=",
        "value": 8.0,
        "on": "ratio",
        "what": "POST /explain throughput at 16 connections against the naive app",
    },
    "ratio_vs_echo": {
        "op": ">=",
        "value": 0.4,
        "on": "ratio",
        "what": "POST /explain throughput at 16 connections against the echo app",
    },
    "p50_ms": {
        "op": "<=",
        "value": 1.5,
        "on": "measured",
        "what": "the service's p50 latency at 1 connection",
    },
    "p99_ms": {
        "op": "<=",
        "value": 5.0,
        "on": "measured",
        "what": "the service's p99 latency at 1 connection",
    },
    "p99_16_ms": {
        "op": "<=",
        "value": 25.0,
        "on": "measured",
        "what": "the service's p99 latency at 16 connections (wrk), largest of 3 runs (issue 26)",
    },
    "batch_1000_s": {
        "op": "<=",
        "value": 0.5,
        "on": "measured",
        "what": "wall time of one POST /explain/batch of 1000 states, best of 3",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone (old runs re-render)."""
    svc, naive, echo = f.get("service_req_per_s"), f.get("naive_req_per_s"), f.get("echo_req_per_s")
    p50, p99 = f.get("service_p50_ms"), f.get("service_p99_ms")
    e50, e99 = f.get("echo_p50_ms"), f.get("echo_p99_ms")
    conns = f.get("connections")
    batch = f.get("apps", "service", "batch") or {}
    return [
        Row(
            f"POST /explain throughput at {num(conns)} connections vs naive "
            "(shap.KernelExplainer per request)",
            svc,
            naive,
            f.get("ratio_vs_naive"),
            f.goal("ratio_vs_naive"),
            unit="req/s",
        ),
        Row(
            f"POST /explain throughput at {num(conns)} connections vs echo "
            "(FastAPI parse and return)",
            svc,
            echo,
            f.get("ratio_vs_echo"),
            f.goal("ratio_vs_echo"),
            unit="req/s",
        ),
        Row(
            "p50 latency at 1 connection (baseline: echo; ratio = ours / echo)",
            p50,
            e50,
            div(p50, e50),
            f.goal("p50_ms"),
            unit="ms",
        ),
        Row(
            "p99 latency at 1 connection (baseline: echo; ratio = ours / echo)",
            p99,
            e99,
            div(p99, e99),
            f.goal("p99_ms"),
            unit="ms",
        ),
        Row(
            f"p99 latency at {num(conns)} connections (wrk), largest of "
            f"{num(len(f.get('service_p99_16_runs_ms') or []))} runs "
            "(baseline: echo's, one run)",
            f.get("service_p99_16_ms"),
            f.get("apps", "echo", "throughput", "latency_p99_ms"),
            div(f.get("service_p99_16_ms"), f.get("apps", "echo", "throughput", "latency_p99_ms")),
            f.goal("p99_16_ms"),
            unit="ms",
        ),
        Row(
            f"POST /explain/batch of {num(batch.get('states'))} states, best of "
            f"{num(len(batch.get('all_s') or []))}",
            f.get("service_batch_1000_s"),
            goal=f.goal("batch_1000_s"),
            unit="s",
        ),
    ]


def notes(d: dict[str, Any]) -> list[str]:
    """Lines under the table: which load generator ran, and every error it counted."""
    out = [
        f"Load generator: {d.get('load_generator', 'n/a')}.",
        f"Errors counted by the benchmark (non-2xx, socket): {d.get('errors_total')}.",
    ]
    for app, r in (d.get("apps") or {}).items():
        if isinstance(r, dict) and r.get("error"):
            out.append(f"App `{app}` failed: {str(r['error']).splitlines()[0]}")
    return out


# -- request bodies ---------------------------------------------------------------------


def what_if_states(n: int, seed: int) -> list[dict[str, float]]:
    """``n`` distinct seeded states, every feature uniform in its physical range."""
    rng = np.random.default_rng(seed)
    lo = np.array([RANGES[f][0] for f in FEATURES])
    hi = np.array([RANGES[f][1] for f in FEATURES])
    states: list[dict[str, float]] = []
    seen: set[tuple[float, ...]] = set()
    while len(states) < n:
        for row in np.round(rng.uniform(lo, hi, (n, len(FEATURES))), 4):
            key = tuple(float(v) for v in row)
            if key not in seen and len(states) < n:
                seen.add(key)
                states.append(dict(zip(FEATURES, key, strict=True)))
    return states


def explain_bodies(states: Sequence[dict[str, float]]) -> list[bytes]:
    return [json.dumps({"state": s}, separators=(",", ":")).encode() for s in states]


# -- measurements -----------------------------------------------------------------------


def _post(conn: http.client.HTTPConnection, path: str, body: bytes) -> tuple[int, bytes]:
    conn.request("POST", path, body=body, headers={"Content-Type": "application/json"})
    resp = conn.getresponse()
    return resp.status, resp.read()


def check_explain(port: int, body: bytes) -> dict[str, Any]:
    """One request: status 200 and a JSON object, or a clear error naming what came back."""
    conn = http.client.HTTPConnection(HOST, port, timeout=60)
    try:
        status, data = _post(conn, "/explain", body)
    finally:
        conn.close()
    if status != 200:
        raise RuntimeError(f"POST /explain answered {status}: {data[:300]!r}")
    try:
        out = json.loads(data)
    except ValueError as e:
        raise RuntimeError(f"POST /explain answered non-JSON: {data[:300]!r}") from e
    if not isinstance(out, dict):
        raise RuntimeError(f"POST /explain answered a {type(out).__name__}, not an object")
    return {"response_bytes": len(data), "response_keys": sorted(out)[:20]}


def _percentile_ms(samples_ns: np.ndarray, q: float) -> float:
    return round(float(np.percentile(samples_ns, q)) / 1e6, 3)


def latency_one_connection(
    port: int, bodies: Sequence[bytes], requests: int, budget: float, warmup: int
) -> dict[str, Any]:
    """N sequential requests on one keep-alive connection; p50/p99 of the wall time each."""
    conn = http.client.HTTPConnection(HOST, port, timeout=30)  # connect() sets TCP_NODELAY
    samples: list[int] = []
    errors = non_2xx = 0
    n = len(bodies)
    try:
        t_warm = time.perf_counter()
        for i in range(warmup):
            if time.perf_counter() - t_warm > min(3.0, budget / 2):
                break
            _post(conn, "/explain", bodies[(n - 1 - i) % n])
        t_end = time.perf_counter() + budget
        for i in range(requests):
            if time.perf_counter() > t_end:
                break
            t0 = time.perf_counter_ns()
            try:
                status, _ = _post(conn, "/explain", bodies[i % n])
            except (OSError, http.client.HTTPException):
                errors += 1
                conn.close()
                conn = http.client.HTTPConnection(HOST, port, timeout=30)
                continue
            samples.append(time.perf_counter_ns() - t0)
            if not 200 <= status < 300:
                non_2xx += 1
    finally:
        conn.close()
    if not samples:
        raise RuntimeError(f"no latency sample ({errors} errors)")
    a = np.asarray(samples, dtype=np.float64)
    return {
        "client": "http.client, 1 keep-alive connection, sequential",
        "requests": len(samples),
        "requests_asked": requests,
        "bounded_by_time": len(samples) + errors < requests,
        "p50_ms": _percentile_ms(a, 50),
        "p90_ms": _percentile_ms(a, 90),
        "p99_ms": _percentile_ms(a, 99),
        "mean_ms": round(float(a.mean()) / 1e6, 3),
        "max_ms": round(float(a.max()) / 1e6, 3),
        "non_2xx": non_2xx,
        "errors": errors,
    }


def batch_wall_time(port: int, states: Sequence[dict[str, float]]) -> dict[str, Any]:
    body = json.dumps({"states": list(states)}, separators=(",", ":")).encode()
    times: list[float] = []
    statuses: list[int] = []
    size = 0
    for _ in range(BATCH_REPEAT):
        conn = http.client.HTTPConnection(HOST, port, timeout=60)
        try:
            conn.connect()
            t0 = time.perf_counter()
            status, data = _post(conn, "/explain/batch", body)
            times.append(time.perf_counter() - t0)
        finally:
            conn.close()
        statuses.append(status)
        size = len(data)
        if status != 200:
            raise RuntimeError(f"POST /explain/batch answered {status}: {data[:300]!r}")
    return {
        "states": len(states),
        "best_s": round(min(times), 4),
        "all_s": [round(t, 4) for t in times],
        "request_bytes": len(body),
        "response_bytes": size,
        "non_2xx": sum(not 200 <= s < 300 for s in statuses),
    }


@dataclass(frozen=True)
class Plan:
    analysis: Path
    seconds: int
    requests: int
    latency_seconds: float
    warmup: int
    startup_timeout: float
    bodies: list[bytes]
    bodies_file: Path
    lua: Path
    batch_states: list[dict[str, float]]
    wrk: str | None
    logs: Path


def measure_app(children: Children, name: str, plan: Plan, result: dict[str, Any]) -> None:
    """Start ``name``, measure it into ``result`` (kept as far as it got on an error), stop it."""
    port = free_port()
    if name == "service":
        cmd = service_cmd(plan.analysis, port)
    else:
        cmd = uvicorn_cmd(f"make_{name}_app", port)
    log = plan.logs / f"{name}.log"
    result["command"] = " ".join(cmd)
    proc = children.start(cmd, log)
    try:
        result["startup_s"] = round(wait_ready(proc, port, plan.startup_timeout, log), 2)
        result["check"] = check_explain(port, plan.bodies[0])
        print(f"  {name}: ready in {result['startup_s']} s; latency at 1 connection ...")
        result["latency"] = latency_one_connection(
            port, plan.bodies, plan.requests, plan.latency_seconds, plan.warmup
        )
        print(f"  {name}: throughput at {CONNECTIONS} connections, {plan.seconds} s ...")
        if plan.wrk is not None:
            runs = [
                throughput_wrk(
                    children, plan.wrk, port, plan.bodies_file, plan.lua, plan.seconds, CONNECTIONS
                )
                for _ in range(SERVICE_RUNS if name == "service" else 1)
            ]
            # the run of median throughput stands for the app; every run's p99 is kept
            result["throughput"] = sorted(runs, key=lambda r: r["req_per_s"])[len(runs) // 2]
            result["throughput_runs"] = runs
        else:
            result["throughput"] = throughput_python(port, plan.bodies, plan.seconds, CONNECTIONS)
        if name == "service":
            result["batch"] = batch_wall_time(port, plan.batch_states)
        if proc.poll() is not None:
            raise RuntimeError(f"exited with code {proc.returncode} during the run")
    finally:
        children.stop(proc)


# -- report -----------------------------------------------------------------------------


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 3) if a is not None and b else None


def summarise(apps: dict[str, dict[str, Any]], plan: Plan, seed: int) -> dict[str, Any]:
    fig: dict[str, Any] = {}
    errors: dict[str, Any] = {}
    for name in APPS:
        r = apps.get(name)
        fig[f"{name}_req_per_s"] = dig(r, "throughput", "req_per_s")
        fig[f"{name}_non_2xx"] = dig(r, "throughput", "non_2xx")
        fig[f"{name}_p50_ms"] = dig(r, "latency", "p50_ms")
        fig[f"{name}_p99_ms"] = dig(r, "latency", "p99_ms")
        if r is None:
            continue
        errors[name] = {
            "failed": r.get("error"),
            "throughput_non_2xx": dig(r, "throughput", "non_2xx"),
            "throughput_socket_errors": dig(r, "throughput", "socket_errors"),
            "latency_non_2xx": dig(r, "latency", "non_2xx"),
            "latency_errors": dig(r, "latency", "errors"),
        }
    fig["service_batch_1000_s"] = dig(apps.get("service"), "batch", "best_s")
    p99s = [r.get("latency_p99_ms") for r in dig(apps.get("service"), "throughput_runs") or []]
    fig["service_p99_16_runs_ms"] = p99s
    fig["service_p99_16_ms"] = max(p99s) if p99s and None not in p99s else None
    ratio_naive = _ratio(fig["service_req_per_s"], fig["naive_req_per_s"])
    ratio_echo = _ratio(fig["service_req_per_s"], fig["echo_req_per_s"])
    values = {
        "ratio_vs_naive": ratio_naive,
        "ratio_vs_echo": ratio_echo,
        "p50_ms": fig["service_p50_ms"],
        "p99_ms": fig["service_p99_ms"],
        "p99_16_ms": fig["service_p99_16_ms"],
        "batch_1000_s": fig["service_batch_1000_s"],
    }
    met = {k: Goal.of(GOALS[k]).met(v) for k, v in values.items()}
    total_errors = sum(
        (e.get("throughput_non_2xx") or 0)
        + sum((e.get("throughput_socket_errors") or {}).values())
        + (e.get("latency_non_2xx") or 0)
        + (e.get("latency_errors") or 0)
        + (1 if e.get("failed") else 0)
        for e in errors.values()
    )
    return {
        "bench": "service_load",
        "cpus": os.cpu_count(),
        "analysis": str(plan.analysis),
        "load_generator": "wrk" if plan.wrk else "python-asyncio (less accurate)",
        "connections": CONNECTIONS,
        "seconds": plan.seconds,
        "bodies": len(plan.bodies),
        "seed": seed,
        "ratio_vs_naive": ratio_naive,
        "ratio_vs_echo": ratio_echo,
        **fig,
        "goals": GOALS,
        "measured": values,
        "met": met,
        "errors_total": total_errors,
        "errors": errors,
        "apps": apps,
    }


def _fmt(v: Any, spec: str, width: int = 0) -> str:
    return format("-" if v is None else format(v, spec), f">{width}")


def print_table(s: dict[str, Any]) -> None:
    print()
    print(
        f"{'app':8} {'req/s @16':>10} {'non-2xx':>8} {'p50 ms':>8} {'p99 ms':>8} "
        f"{'batch 1000 s':>13}  notes"
    )
    for name in APPS:
        r = s["apps"].get(name)
        if r is None:
            continue
        note = f"FAILED: {r['error'].splitlines()[0][:60]}" if "error" in r else ""
        if "throughput" in r and not note:
            note = f"{r['throughput']['tool'].split(' ')[0]}, {r['latency']['requests']} seq. req"
        batch = s["service_batch_1000_s"] if name == "service" else None
        print(
            f"{name:8} {_fmt(s[f'{name}_req_per_s'], '.1f', 10)} "
            f"{_fmt(s[f'{name}_non_2xx'], 'd', 8)} {_fmt(s[f'{name}_p50_ms'], '.3f', 8)} "
            f"{_fmt(s[f'{name}_p99_ms'], '.3f', 8)} {_fmt(batch, '.4f', 13)}  {note}"
        )
    print()
    for k, goal in s["goals"].items():
        met = {True: "met", False: "NOT met", None: "not measured"}[s["met"][k]]
        text = f"{goal['op']} {goal['value']}"
        print(f"goal {k:15} {text:8}  measured {_fmt(s['measured'][k], '')}  {met}")
    print(f"errors: {s['errors_total']}")


# -- main -------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    ap.add_argument("--analysis", type=Path, default=DEFAULT_ANALYSIS, help="analysis folder")
    ap.add_argument("--seconds", type=int, default=8, help="wrk duration per app [s]")
    ap.add_argument(
        "--requests", type=int, default=2000, help="sequential requests at 1 connection"
    )
    ap.add_argument(
        "--latency-seconds", type=float, default=10.0, help="time bound of the latency run [s]"
    )
    ap.add_argument("--warmup", type=int, default=200, help="warm-up requests before latency")
    ap.add_argument("--bodies", type=int, default=65536, help="distinct pre-generated bodies")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--startup-timeout", type=float, default=120.0, help="[s] per app")
    ap.add_argument(
        "--only", action="append", choices=APPS, help="measure only this app (repeatable)"
    )
    ap.add_argument(
        "--loadgen",
        choices=("auto", "wrk", "python"),
        default="auto",
        help="auto: wrk if installed, else the less accurate Python generator",
    )
    args = ap.parse_args(argv)
    if args.seconds < 1 or args.requests < 1 or args.bodies < 1:
        ap.error("--seconds, --requests and --bodies must be at least 1")
    return args


def bench_analysis() -> Path:
    """The analysis the bench serves when ``make demo`` has not made one: the shipped
    sample, analysed once into ``out/bench/analysis`` (the serving path does not depend
    on the closed loop, VIPER or timelines, which are skipped)."""
    out = ROOT / "out" / "bench" / "analysis"
    if not (out / "manifest.json").is_file():
        exe = shapdrive_exe()
        sample = ROOT / "data" / "drives" / "sample.mcap"
        print(f"service_load: no {DEFAULT_ANALYSIS}; analysing {sample} into {out}", flush=True)
        cmd = [exe, "analyze", str(sample), "--out", str(out), "--seed", "0", "--episodes", "0"]
        cmd += ["--timelines", "none", "--overwrite"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out


def run(args: argparse.Namespace) -> int:
    if args.analysis == DEFAULT_ANALYSIS and not (DEFAULT_ANALYSIS / "manifest.json").is_file():
        args.analysis = bench_analysis()
    analysis = args.analysis.resolve()
    missing = [
        f
        for f in ("manifest.json", "background.parquet", "surrogate.skops", "model.zip")
        if not (analysis / f).is_file()
    ]
    if missing:
        print(
            f"service_load: {analysis} lacks {missing}; make it with `make demo` or "
            f"`shapdrive analyze data/drives/sample.mcap --out DIR` and pass --analysis DIR",
            file=sys.stderr,
        )
        return 2
    names = [a for a in APPS if a in (args.only or APPS)]
    wrk = find_wrk(args.loadgen)
    os.environ[ANALYSIS_ENV] = str(analysis)  # read by the baseline apps
    bodies = explain_bodies(what_if_states(args.bodies, args.seed))
    batch_states = what_if_states(BATCH_STATES, args.seed + 1)
    children = Children(cwd=ROOT)
    apps: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="service_load_") as tmp, signals_unwind():
        tmpd = Path(tmp)
        bodies_file = tmpd / "bodies.jsonl"
        bodies_file.write_bytes(b"\n".join(bodies) + b"\n")
        lua = tmpd / "post_round_robin.lua"
        lua.write_text(WRK_LUA)
        plan = Plan(
            analysis=analysis,
            seconds=args.seconds,
            requests=args.requests,
            latency_seconds=args.latency_seconds,
            warmup=args.warmup,
            startup_timeout=args.startup_timeout,
            bodies=bodies,
            bodies_file=bodies_file,
            lua=lua,
            batch_states=batch_states,
            wrk=wrk,
            logs=tmpd,
        )
        print(
            f"service_load: {', '.join(names)}; {len(bodies)} distinct what-if bodies, "
            f"{'wrk' if wrk else 'python-asyncio (less accurate)'}, analysis {analysis}"
        )
        try:
            for name in names:
                apps[name] = {}
                try:
                    measure_app(children, name, plan, apps[name])
                except (
                    RuntimeError,
                    OSError,
                    http.client.HTTPException,
                    subprocess.SubprocessError,
                ) as e:
                    print(f"  {name}: FAILED: {e}", flush=True)
                    apps[name]["error"] = str(e)
        finally:
            children.stop_all()
        summary = summarise(apps, plan, args.seed)
    print_table(summary)
    print(json.dumps(summary))
    return 1 if any("error" in r for r in apps.values()) else 0


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return run(args)
    except (KeyboardInterrupt, Interrupted) as e:
        print(
            f"service_load: interrupted ({str(e) or 'SIGINT'}); every subprocess stopped",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
