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
connection p50 <= 1.5 ms and p99 <= 5 ms; a batch of 1000 in <= 0.5 s.

Prints a short table, then one JSON line (`ratio_vs_naive`, `ratio_vs_echo`, every raw
figure, the goals, whether each is met, and the error counts). The two baseline apps
live in this file (`make_naive_app`, `make_echo_app`, loaded by uvicorn with `--factory`)
so that `make bench`, which runs every `bench/*.py`, finds no helper module to run.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import http.client
import itertools
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import create_model

from recorder.envs.car_following import ACTIONS, FEATURES

if TYPE_CHECKING:
    from fastapi import FastAPI

ROOT = Path(__file__).resolve().parents[1]
BENCH = Path(__file__).resolve().parent
DEFAULT_ANALYSIS = ROOT / "out" / "demo" / "analysis"
ANALYSIS_ENV = "SHAPDRIVE_BENCH_ANALYSIS"
HOST = "127.0.0.1"
APPS = ("service", "naive", "echo")

RANGES: dict[str, tuple[float, float]] = {
    "d": (1.0, 60.0),
    "ego_vx": (10.0, 30.0),
    "ego_vy": (-1.0, 1.0),
    "front_vx": (10.0, 30.0),
    "front_vy": (-1.0, 1.0),
}
CONNECTIONS = 16
WRK_THREADS = 2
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
    "batch_1000_s": {
        "op": "<=",
        "value": 0.5,
        "on": "measured",
        "what": "wall time of one POST /explain/batch of 1000 states, best of 3",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


# -- the two baseline apps (run inside uvicorn, not in this process) ---------------------

State = create_model("State", **{name: (float, ...) for name in FEATURES})
"""The 5 features as float fields, named as car-following-v0 names them."""
ExplainRequest = create_model("ExplainRequest", state=(State, ...))
"""The body of ``POST /explain``: ``{"state": {<the 5 features>: float}}``."""


def _analysis_dir() -> Path:
    return Path(os.environ.get(ANALYSIS_ENV, str(DEFAULT_ANALYSIS)))


def make_echo_app() -> FastAPI:
    """The framework's own limit: parse the body into the 5-float model and return it."""
    from fastapi import FastAPI

    app = FastAPI()

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    async def explain(body: ExplainRequest) -> ExplainRequest:  # type: ignore[valid-type]
        return body

    app.post("/explain")(explain)
    return app


def make_naive_app() -> FastAPI:
    """The first thing one would write: shap's KernelExplainer and scikit-learn, per request.

    Everything is loaded and the explainer is built once, at startup; each request then
    calls ``shap_values`` for its one state, the Q-network, and the forest's
    ``predict_proba`` and ``decision_path``, all on the event loop.
    """
    import pandas as pd
    import shap
    import torch
    from fastapi import FastAPI
    from shap.utils._legacy import DenseData

    from analyzer.forest import load_skops
    from recorder.qnet import load_qnet

    folder = _analysis_dir()
    manifest = json.loads((folder / "manifest.json").read_text())
    selected = [FEATURES.index(f) for f in manifest["selection"]["selected"]]
    bg = pd.read_parquet(folder / "background.parquet")
    background = bg[list(FEATURES)].to_numpy(np.float64)
    weights = bg["weight"].to_numpy(np.float64).copy()
    qnet = load_qnet(folder / "model.zip").qnet
    forest = load_skops(folder / "surrogate.skops")
    classes = [ACTIONS[int(c)] for c in forest.classes_]

    @torch.inference_mode()
    def f(z: np.ndarray) -> np.ndarray:
        # The Q-network's own forward pass (nn.Linear, one GEMM a layer), as one would
        # first write it: not ``QNetwork.q_values``, whose batch-invariant kernel is far
        # slower on shap's batches of 3000 rows and would make this baseline a straw man.
        return qnet(torch.as_tensor(np.asarray(z, dtype=np.float32))).numpy().astype(np.float64)

    explainer = shap.KernelExplainer(f, DenseData(background, list(FEATURES), None, weights))
    app = FastAPI()

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    async def explain(body: ExplainRequest) -> dict[str, Any]:  # type: ignore[valid-type]
        state = body.state  # type: ignore[attr-defined]
        x = np.array([[getattr(state, name) for name in FEATURES]], dtype=np.float64)
        phi = np.asarray(explainer.shap_values(x, silent=True)).reshape(len(FEATURES), -1)
        q = f(x)[0]
        xs = x[:, selected]
        proba = forest.predict_proba(xs)[0]
        indicator, ptr = forest.decision_path(xs)
        nodes = indicator.indices
        paths = [
            (nodes[(nodes >= lo) & (nodes < hi)] - lo).tolist()
            for lo, hi in itertools.pairwise(ptr)
        ]
        base = np.asarray(explainer.expected_value, dtype=np.float64).ravel()
        return {
            "state": {name: float(x[0, i]) for i, name in enumerate(FEATURES)},
            "q_values": dict(zip(ACTIONS, q.tolist(), strict=True)),
            "action": ACTIONS[int(np.argmax(q))],
            "base_values": dict(zip(ACTIONS, base.tolist(), strict=True)),
            "shap": {
                a: dict(zip(FEATURES, phi[:, k].tolist(), strict=True))
                for k, a in enumerate(ACTIONS)
            },
            "surrogate": {
                "proba": dict(zip(classes, proba.tolist(), strict=True)),
                "action": classes[int(np.argmax(proba))],
                "decision_path": paths,
            },
        }

    app.post("/explain")(explain)
    return app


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


# -- subprocesses -----------------------------------------------------------------------


class Interrupted(Exception):
    """SIGTERM or SIGHUP arrived; unwinds like Ctrl-C so that every child is stopped."""


def _raise_interrupted(signum: int, _frame: object) -> None:
    raise Interrupted(signal.Signals(signum).name)


@dataclass
class Children:
    """Every subprocess this run started; ``stop_all`` ends each by its own process group."""

    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def start(self, cmd: Sequence[str], log: Path | None = None) -> subprocess.Popen[bytes]:
        out = open(log, "wb") if log is not None else subprocess.PIPE  # noqa: SIM115
        try:
            proc = subprocess.Popen(
                list(cmd),
                cwd=ROOT,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # Ctrl-C reaches us only; we stop the children
            )
        finally:
            if log is not None:
                out.close()  # type: ignore[union-attr]
        self.procs.append(proc)
        return proc

    @staticmethod
    def stop(proc: subprocess.Popen[bytes], grace: float = 5.0) -> None:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(grace)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()

    def stop_all(self) -> None:
        while self.procs:
            self.stop(self.procs.pop())


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def _tail(path: Path, lines: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def wait_ready(proc: subprocess.Popen[bytes], port: int, timeout: float, log: Path) -> float:
    """Poll ``GET /healthz`` until 200; seconds it took. A clear error if the app died."""
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if proc.poll() is not None:
            raise RuntimeError(f"exited with code {proc.returncode} before ready:\n{_tail(log)}")
        conn = http.client.HTTPConnection(HOST, port, timeout=2)
        try:
            conn.request("GET", "/healthz")
            if conn.getresponse().status == 200:
                return time.perf_counter() - t0
        except (OSError, http.client.HTTPException):
            pass
        finally:
            conn.close()
        time.sleep(0.1)
    raise RuntimeError(f"not ready after {timeout:.0f} s:\n{_tail(log)}")


def uvicorn_cmd(factory: str, port: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "uvicorn",
        f"service_load:{factory}",
        "--factory",
        "--app-dir",
        str(BENCH),
        "--host",
        HOST,
        "--port",
        str(port),
        "--workers",
        "1",
        "--log-level",
        "warning",
    ]


def shapdrive_exe() -> str:
    exe = Path(sys.executable).with_name("shapdrive")
    return str(exe) if exe.exists() else (shutil.which("shapdrive") or "shapdrive")


def service_cmd(analysis: Path, port: int) -> list[str]:
    """``shapdrive serve``; with ``--workers 1 --log-level warning`` if it takes them."""
    exe = shapdrive_exe()
    cmd = [exe, "serve", "--analysis", str(analysis), "--host", HOST, "--port", str(port)]
    try:
        usage = subprocess.run(
            [exe, "serve", "--help"], capture_output=True, text=True, timeout=60, cwd=ROOT
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        raise RuntimeError(f"cannot run {exe} serve --help: {e}") from e
    if usage.returncode != 0:
        raise RuntimeError(
            f"`shapdrive serve` is not available yet (exit {usage.returncode}): "
            + ((usage.stderr or usage.stdout).strip().splitlines() or [""])[-1]
        )
    if re.search(r"--workers\b", usage.stdout):
        cmd += ["--workers", "1"]
    if re.search(r"--log-level\b", usage.stdout):
        cmd += ["--log-level", "warning"]
    return cmd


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


WRK_LUA = r"""-- written by bench/service_load.py: POST pre-generated bodies round-robin
local threads, made = {}, 0
function setup(thread)
  thread:set("tid", made)
  made = made + 1
  table.insert(threads, thread)
end

local reqs, n, i = {}, 0, 0
function init(args)
  local headers = {["Content-Type"] = "application/json"}
  for line in io.lines(args[1]) do
    n = n + 1
    reqs[n] = wrk.format("POST", args[2], headers, line)
  end
  i = (tid or 0) * math.floor(n / 2)
end

function request()
  i = i % n + 1
  return reqs[i]
end

function done(summary, latency, requests)
  local e = summary.errors
  io.write(string.format(
    'WRK_JSON {"duration_us":%.0f,"requests":%.0f,"bytes":%.0f,"connect":%.0f,' ..
    '"read":%.0f,"write":%.0f,"status":%.0f,"timeout":%.0f,"p50_us":%.1f,' ..
    '"p90_us":%.1f,"p99_us":%.1f,"max_us":%.1f}\n',
    summary.duration, summary.requests, summary.bytes, e.connect, e.read, e.write,
    e.status, e.timeout, latency:percentile(50), latency:percentile(90),
    latency:percentile(99), latency.max))
end
"""


def throughput_wrk(
    children: Children, wrk: str, port: int, bodies_file: Path, lua: Path, seconds: int
) -> dict[str, Any]:
    cmd = [
        wrk,
        f"-t{WRK_THREADS}",
        f"-c{CONNECTIONS}",
        f"-d{seconds}s",
        "--timeout",
        "10s",
        "-s",
        str(lua),
        f"http://{HOST}:{port}/explain",
        "--",
        str(bodies_file),
        "/explain",
    ]
    proc = children.start(cmd)
    try:
        out, _ = proc.communicate(timeout=seconds + 60)
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"wrk did not finish within {seconds + 60} s") from e
    finally:
        children.stop(proc)
        children.procs.remove(proc)
    text = out.decode(errors="replace")
    m = re.search(r"^WRK_JSON (\{.*\})$", text, re.MULTILINE)
    if proc.returncode != 0 or m is None:
        raise RuntimeError(f"wrk failed (exit {proc.returncode}):\n{text[-2000:]}")
    w = json.loads(m.group(1))
    elapsed = w["duration_us"] / 1e6
    socket_errors = {k: int(w[k]) for k in ("connect", "read", "write", "timeout")}
    return {
        "tool": "wrk",
        "command": " ".join(cmd[:-3]) + " -- BODIES /explain",
        "connections": CONNECTIONS,
        "threads": WRK_THREADS,
        "seconds": round(elapsed, 3),
        "requests": int(w["requests"]),
        "req_per_s": round(w["requests"] / elapsed, 1),
        "non_2xx": int(w["status"]),  # wrk: responses with status > 399
        "socket_errors": socket_errors,
        "errors": int(w["status"]) + sum(socket_errors.values()),
        "latency_p50_ms": round(w["p50_us"] / 1e3, 3),
        "latency_p99_ms": round(w["p99_us"] / 1e3, 3),
        "latency_max_ms": round(w["max_us"] / 1e3, 3),
    }


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, bool]:
    """Read one HTTP/1.1 response; (status, whether the server keeps the connection)."""
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    headers = {}
    for line in lines[1:]:
        if ":" in line:
            k, v = line.split(":", 1)
            headers[k.strip().lower()] = v.strip().lower()
    if "content-length" in headers:
        await reader.readexactly(int(headers["content-length"]))
    elif headers.get("transfer-encoding") == "chunked":
        while True:
            size = int((await reader.readuntil(b"\r\n")).split(b";")[0], 16)
            await reader.readexactly(size + 2)
            if size == 0:
                break
    return status, headers.get("connection") != "close"


async def _python_load(port: int, bodies: Sequence[bytes], seconds: float) -> dict[str, Any]:
    reqs = [
        b"POST /explain HTTP/1.1\r\nHost: %s:%d\r\nContent-Type: application/json\r\n"
        b"Content-Length: %d\r\n\r\n%s" % (HOST.encode(), port, len(b), b)
        for b in bodies
    ]
    counts = {"requests": 0, "non_2xx": 0, "errors": 0}
    t_start = time.perf_counter()
    deadline = t_start + seconds

    async def one(start: int) -> None:
        i = start
        writer: asyncio.StreamWriter | None = None
        while time.perf_counter() < deadline:
            try:
                if writer is None:
                    reader, writer = await asyncio.open_connection(HOST, port)
                writer.write(reqs[i % len(reqs)])
                i += 1
                status, keep = await asyncio.wait_for(_read_response(reader), 10)
            except (TimeoutError, OSError, asyncio.IncompleteReadError, ValueError):
                counts["errors"] += 1
                if writer is not None:
                    writer.close()
                writer = None
                continue
            if time.perf_counter() <= deadline:
                counts["requests"] += 1
                counts["non_2xx"] += not 200 <= status < 300
            if not keep:
                writer.close()
                writer = None
        if writer is not None:
            writer.close()

    step = max(1, len(reqs) // CONNECTIONS)
    await asyncio.gather(*(one(k * step) for k in range(CONNECTIONS)))
    elapsed = min(time.perf_counter(), deadline) - t_start
    return {**counts, "seconds": round(elapsed, 3)}


def throughput_python(port: int, bodies: Sequence[bytes], seconds: int) -> dict[str, Any]:
    r = asyncio.run(_python_load(port, bodies, seconds))
    return {
        "tool": "python-asyncio (LESS ACCURATE than wrk: it shares the CPU with the server)",
        "connections": CONNECTIONS,
        "threads": 1,
        "seconds": r["seconds"],
        "requests": r["requests"],
        "req_per_s": round(r["requests"] / r["seconds"], 1),
        "non_2xx": r["non_2xx"],
        "socket_errors": {"any": r["errors"]},
        "errors": r["non_2xx"] + r["errors"],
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
            result["throughput"] = throughput_wrk(
                children, plan.wrk, port, plan.bodies_file, plan.lua, plan.seconds
            )
        else:
            result["throughput"] = throughput_python(port, plan.bodies, plan.seconds)
        if name == "service":
            result["batch"] = batch_wall_time(port, plan.batch_states)
        if proc.poll() is not None:
            raise RuntimeError(f"exited with code {proc.returncode} during the run")
    finally:
        children.stop(proc)
        children.procs.remove(proc)


# -- report -----------------------------------------------------------------------------


def _get(d: dict[str, Any], *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 3) if a is not None and b else None


def _met(goal: dict[str, str | float], v: float | None) -> bool | None:
    if v is None:
        return None
    value = float(goal["value"])
    return v >= value if goal["op"] == ">=" else v <= value


def summarise(apps: dict[str, dict[str, Any]], plan: Plan, seed: int) -> dict[str, Any]:
    fig: dict[str, Any] = {}
    errors: dict[str, Any] = {}
    for name in APPS:
        r = apps.get(name)
        fig[f"{name}_req_per_s"] = _get(r or {}, "throughput", "req_per_s")
        fig[f"{name}_non_2xx"] = _get(r or {}, "throughput", "non_2xx")
        fig[f"{name}_p50_ms"] = _get(r or {}, "latency", "p50_ms")
        fig[f"{name}_p99_ms"] = _get(r or {}, "latency", "p99_ms")
        if r is None:
            continue
        errors[name] = {
            "failed": r.get("error"),
            "throughput_non_2xx": _get(r, "throughput", "non_2xx"),
            "throughput_socket_errors": _get(r, "throughput", "socket_errors"),
            "latency_non_2xx": _get(r, "latency", "non_2xx"),
            "latency_errors": _get(r, "latency", "errors"),
        }
    fig["service_batch_1000_s"] = _get(apps.get("service") or {}, "batch", "best_s")
    ratio_naive = _ratio(fig["service_req_per_s"], fig["naive_req_per_s"])
    ratio_echo = _ratio(fig["service_req_per_s"], fig["echo_req_per_s"])
    values = {
        "ratio_vs_naive": ratio_naive,
        "ratio_vs_echo": ratio_echo,
        "p50_ms": fig["service_p50_ms"],
        "p99_ms": fig["service_p99_ms"],
        "batch_1000_s": fig["service_batch_1000_s"],
    }
    met = {k: _met(GOALS[k], v) for k, v in values.items()}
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


def find_wrk(choice: str) -> str | None:
    if choice == "python":
        return None
    wrk = shutil.which("wrk") or ("/usr/bin/wrk" if Path("/usr/bin/wrk").exists() else None)
    if wrk is None:
        msg = "wrk is not installed; install it with: apt-get install -y wrk"
        if choice == "wrk":
            raise SystemExit(f"service_load: {msg}")
        print(
            f"WARNING: {msg}\nWARNING: falling back to a Python asyncio load generator, "
            "LESS ACCURATE than wrk (it competes with the server for the CPU)",
            file=sys.stderr,
        )
    return wrk


@contextlib.contextmanager
def signals_unwind() -> Iterator[None]:
    old = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGTERM, signal.SIGHUP)}
    old[signal.SIGINT] = signal.signal(signal.SIGINT, signal.default_int_handler)  # even if
    # started with SIGINT ignored (a background job of a script): Ctrl-C must stop the run
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def bench_analysis() -> Path:
    """The analysis the bench serves when ``make demo`` has not made one: the shipped
    sample, analysed once into ``out/bench/analysis`` (the serving path does not depend
    on the closed loop, VIPER or timelines, which are skipped)."""
    out = ROOT / "out" / "bench" / "analysis"
    if not (out / "manifest.json").is_file():
        exe = str(Path(sys.executable).with_name("shapdrive"))
        sample = ROOT / "data" / "drives" / "sample.mcap"
        print(f"service_load: no {DEFAULT_ANALYSIS}; analysing {sample} into {out}", flush=True)
        subprocess.run(
            [
                exe,
                "analyze",
                str(sample),
                "--out",
                str(out),
                "--seed",
                "0",
                "--episodes",
                "0",
                "--timelines",
                "none",
                "--overwrite",
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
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
    children = Children()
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
