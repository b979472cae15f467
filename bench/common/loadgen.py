"""The load test's two throughput generators: wrk, and a Python stand-in without it.

Both keep ``connections`` keep-alive connections busy for ``seconds``, each sending
``POST /explain`` with pre-generated bodies round-robin (every connection from its own
place in the list), and count the responses, the non-2xx ones and the socket errors.
wrk is the accurate one; the Python generator shares the CPU with the server it loads and
is slower than it, so its figures are labelled less accurate.
"""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.procs import Children
from common.servers import HOST

WRK_THREADS = 2


def find_wrk(choice: str) -> str | None:
    """wrk's path; None for ``python``, or for ``auto`` without wrk (with a warning)."""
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
    children: Children,
    wrk: str,
    port: int,
    bodies_file: Path,
    lua: Path,
    seconds: int,
    connections: int,
) -> dict[str, Any]:
    """``wrk -t2 -c<connections>`` running :data:`WRK_LUA` (written to ``lua``) over the
    bodies in ``bodies_file``, one a line; its counts, as the Python generator gives them."""
    cmd = [
        wrk,
        f"-t{WRK_THREADS}",
        f"-c{connections}",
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
        "connections": connections,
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


async def _python_load(
    port: int, bodies: Sequence[bytes], seconds: float, connections: int
) -> dict[str, Any]:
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

    step = max(1, len(reqs) // connections)
    await asyncio.gather(*(one(k * step) for k in range(connections)))
    elapsed = min(time.perf_counter(), deadline) - t_start
    return {**counts, "seconds": round(elapsed, 3)}


def throughput_python(
    port: int, bodies: Sequence[bytes], seconds: int, connections: int
) -> dict[str, Any]:
    """An asyncio client on raw keep-alive sockets, in this process: wrk's stand-in."""
    r = asyncio.run(_python_load(port, bodies, seconds, connections))
    return {
        "tool": "python-asyncio (LESS ACCURATE than wrk: it shares the CPU with the server)",
        "connections": connections,
        "threads": 1,
        "seconds": r["seconds"],
        "requests": r["requests"],
        "req_per_s": round(r["requests"] / r["seconds"], 1),
        "non_2xx": r["non_2xx"],
        "socket_errors": {"any": r["errors"]},
        "errors": r["non_2xx"] + r["errors"],
    }
