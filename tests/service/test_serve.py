"""``shapdrive serve`` as a real process: startup, fail-fast, and schemathesis against it."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(analysis_dir: Path):
    port = free_port()
    proc = subprocess.Popen(
        [str(BIN / "shapdrive"), "serve", "--analysis", str(analysis_dir), "--port", str(port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    else:
        proc.kill()
        raise AssertionError("the service did not come up")
    yield url, proc
    proc.terminate()
    proc.wait(timeout=30)


def test_serves_and_prints_how_to_use_it(server) -> None:
    url, _proc = server
    body = {
        "state": {"d": 11.56, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 21.17, "front_vy": 0.0}
    }
    r = httpx.post(f"{url}/explain", json=body, timeout=10)
    assert r.status_code == 200 and r.json()["action"] in {"Slower", "Idle", "Faster"}


def test_schemathesis_finds_no_server_error(server, tmp_path: Path) -> None:
    url, _ = server
    r = subprocess.run(
        [
            str(BIN / "schemathesis"),
            "run",
            f"{url}/openapi.json",
            "--checks",
            "not_a_server_error",
            "--max-examples",
            "25",
            "--seed",
            "1",
            "--workers",
            "1",
            "--report-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert re.search(r"\d+ passed", r.stdout) and " failed" not in r.stdout, r.stdout[-2000:]


def test_fails_fast_on_a_missing_analysis(tmp_path: Path) -> None:
    r = subprocess.run(
        [str(BIN / "shapdrive"), "serve", "--analysis", str(tmp_path / "none")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_refuses_a_public_address_without_a_key(analysis_dir: Path) -> None:
    r = subprocess.run(
        [str(BIN / "shapdrive"), "serve", "--analysis", str(analysis_dir), "--host", "0.0.0.0"],
        capture_output=True,
        text=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin"},
    )
    assert r.returncode == 2 and "API key" in r.stderr


def _states(n: int, seed: int) -> list[dict[str, float]]:
    import numpy as np

    rng = np.random.default_rng(seed)
    names = ("d", "ego_vx", "ego_vy", "front_vx", "front_vy")
    lo, hi = [1, 10, -1, 10, -1], [60, 30, 1, 30, 1]
    return [dict(zip(names, map(float, rng.uniform(lo, hi)), strict=True)) for _ in range(n)]


def test_split_batch_and_concurrency_give_the_inline_answers(server, analysis_dir: Path) -> None:
    """The live service shares work between its event loop and a compute process; the
    answers must be those of the plain inline computation, bit for bit."""
    from concurrent.futures import ThreadPoolExecutor

    from fastapi.testclient import TestClient

    from service.analysis import Analysis
    from service.main import create_app
    from service.settings import Settings

    url, _ = server
    states = _states(100, seed=11)
    live = httpx.post(f"{url}/explain/batch", json={"states": states}, timeout=60).json()
    app = create_app(Settings(analysis=analysis_dir, compute="inline"), Analysis(analysis_dir))
    with TestClient(app) as c:
        inline = c.post("/explain/batch", json={"states": states}).json()
        singles = [c.post("/explain", json={"state": s}).json() for s in states[:40]]
    assert live == inline
    with httpx.Client(timeout=60) as client, ThreadPoolExecutor(16) as pool:
        concurrent = list(
            pool.map(lambda s: client.post(f"{url}/explain", json={"state": s}).json(), states[:40])
        )
    assert concurrent == singles
