"""The servers a bench measures: their commands, a free loopback port, and readiness.

Each runs in a subprocess of its own (:class:`common.procs.Children`), on a free port of
127.0.0.1, one uvicorn worker: the real service as ``shapdrive serve``, the load test's
two competitor apps (:mod:`common.apps`) through uvicorn's ``--factory``.
"""

from __future__ import annotations

import http.client
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

from common import BENCH, ROOT
from common.procs import shapdrive_exe

HOST = "127.0.0.1"
APPS_MODULE = "common.apps"  # as uvicorn imports it, with --app-dir bench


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
    """uvicorn serving ``common.apps.<factory>()``, 1 worker."""
    return [
        sys.executable,
        "-m",
        "uvicorn",
        f"{APPS_MODULE}:{factory}",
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
