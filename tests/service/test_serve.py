"""``shapdrive serve`` as a real process: startup, fail-fast, and schemathesis against it."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

BIN = Path(sys.executable).parent


SERVE = [str(BIN / "shapdrive"), "serve", "--analysis"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(
    analysis_dir: Path, env: dict[str, str] | None = None, extra: tuple[str, ...] = ()
) -> tuple[str, Any, dict]:
    """``shapdrive serve`` on a free port, read up to its two printed lines. The first
    request is sent the moment it says it is serving, with no retry: it must answer."""
    port = free_port()
    proc = subprocess.Popen(
        [*SERVE, str(analysis_dir), "--port", str(port), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**{k: v for k, v in os.environ.items() if k != "SHAPDRIVE_API_KEY"}, **(env or {})},
    )
    url = f"http://127.0.0.1:{port}"
    serving = proc.stdout.readline()
    if not serving:
        proc.wait(30)
        raise AssertionError(f"shapdrive serve exited: {proc.stderr.read()[-3000:]}")
    first = httpx.get(f"{url}/healthz", timeout=30)
    hint = proc.stdout.readline()
    return url, proc, {"serving": serving, "first": first, "hint": hint}


def _stop(proc: Any) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=30)


@pytest.fixture(scope="module")
def server(analysis_dir: Path):
    url, proc, printed = _start(analysis_dir)
    yield url, proc, printed
    _stop(proc)


def test_serves_and_prints_how_to_use_it(server) -> None:
    url, _proc, printed = server
    assert printed["serving"].startswith("serving analysis") and f"at {url} " in printed["serving"]
    assert printed["first"].status_code == 200  # printed only once it listens
    assert printed["hint"].startswith(f"try: curl -s {url}/explain ")
    assert "X-API-Key" not in printed["hint"]  # no key, no key header
    body = {
        "state": {"d": 11.56, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 21.17, "front_vy": 0.0}
    }
    r = httpx.post(f"{url}/explain", json=body, timeout=10)
    assert r.status_code == 200 and r.json()["action"] in {"Slower", "Idle", "Faster"}
    hinted = subprocess.run(
        ["bash", "-c", printed["hint"].removeprefix("try: ")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert hinted.returncode == 0 and json.loads(hinted.stdout)["action"] == r.json()["action"]


def test_compare_with_on_the_command_line(server, analysis_dir: Path) -> None:
    """``serve --compare-with B`` serves ``GET /compare``; without it, a 404."""
    url, _proc, _printed = server
    assert httpx.get(f"{url}/compare", timeout=10).status_code == 404
    url, proc, _printed = _start(analysis_dir, extra=("--compare-with", str(analysis_dir)))
    try:
        r = httpx.get(f"{url}/compare", timeout=60)
    finally:
        _stop(proc)
    assert r.status_code == 200, r.text
    body = r.json()
    aid = json.loads((analysis_dir / "manifest.json").read_text())["analysis_id"]
    assert body["a"]["analysis_id"] == body["b"]["analysis_id"] == aid
    assert body["warnings"] == []


def test_the_printed_curl_hint_sends_the_key(analysis_dir: Path) -> None:
    """With a key, the hint sends ``$SHAPDRIVE_API_KEY`` in double quotes: pasted into a
    shell that has the key, it is answered; with another key, 401. The key itself is not
    printed."""
    key = "k3y-from-the-environment"
    url, proc, printed = _start(analysis_dir, env={"SHAPDRIVE_API_KEY": key})
    try:
        hint = printed["hint"].removeprefix("try: ").strip()
        assert hint.startswith(f"curl -s {url}/explain ")
        assert ' -H "X-API-Key: $SHAPDRIVE_API_KEY"' in hint and key not in hint
        assert printed["first"].status_code == 200  # /healthz needs no key

        def paste(value: str) -> dict:
            r = subprocess.run(
                ["bash", "-c", hint],
                capture_output=True,
                text=True,
                timeout=60,
                env={"PATH": os.environ["PATH"], "SHAPDRIVE_API_KEY": value},
            )
            assert r.returncode == 0, r.stderr
            return json.loads(r.stdout)

        assert paste(key)["action"] in {"Slower", "Idle", "Faster"}
        assert "API key" in paste("wrong")["detail"]
    finally:
        _stop(proc)


def test_a_busy_port_fails_at_once_with_exit_2(analysis_dir: Path) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(
            [str(BIN / "shapdrive"), "serve", "--analysis", str(analysis_dir), "--port", str(port)],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert r.returncode == 2
    assert f"port {port} on 127.0.0.1 is in use; pass --port N" in r.stderr
    assert "serving" not in r.stdout and "try:" not in r.stdout


def test_schemathesis_finds_no_server_error(server, tmp_path: Path) -> None:
    url, _, _ = server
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

    url, _, _ = server
    states = _states(100, seed=11)
    live = httpx.post(f"{url}/explain/batch", json={"states": states}, timeout=60).json()
    app = create_app(Settings(analysis=analysis_dir, compute="inline"), Analysis(analysis_dir))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        inline = c.post("/explain/batch", json={"states": states}).json()
        singles = [c.post("/explain", json={"state": s}).json() for s in states[:40]]
    assert live == inline
    with httpx.Client(timeout=60) as client, ThreadPoolExecutor(16) as pool:
        concurrent = list(
            pool.map(lambda s: client.post(f"{url}/explain", json={"state": s}).json(), states[:40])
        )
    assert concurrent == singles
    # recorded steps, shared between the loop and the process under load: the same bytes
    drive = app.state.analysis.catalogue.first_drive
    steps = len(app.state.analysis.catalogue.drive_rows[drive])
    bodies = [{"drive": drive, "step": k} for k in range(min(30, steps))]
    assert len(bodies) >= 5
    with TestClient(app, base_url="http://127.0.0.1") as c:
        alone = [c.post("/explain", json=b).content for b in bodies]
    with httpx.Client(timeout=60) as client, ThreadPoolExecutor(16) as pool:
        together = list(pool.map(lambda b: client.post(f"{url}/explain", json=b).content, bodies))
    assert together == alone


def _compute_children(pid: int) -> list[int]:
    """The compute processes of the service ``pid`` (multiprocessing's spawned children,
    not its resource tracker)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            cmd = (stat.parent / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and b"spawn_main" in cmd:
            found.append(int(stat.parent.name))
    return found


def test_the_live_service_replaces_a_killed_compute_process(server, analysis_dir: Path) -> None:
    """SIGKILL the running service's compute process: the answers stay those of the
    inline computation, and a new compute process takes its place."""
    import signal

    from fastapi.testclient import TestClient

    from service.analysis import Analysis
    from service.main import create_app
    from service.settings import Settings

    url, proc, _ = server
    (child,) = _compute_children(proc.pid)
    os.kill(child, signal.SIGKILL)
    states = _states(100, seed=5)
    app = create_app(Settings(analysis=analysis_dir, compute="inline"), Analysis(analysis_dir))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        want = c.post("/explain/batch", json={"states": states}).json()
    for _ in range(3):  # before, while and after the replacement starts
        r = httpx.post(f"{url}/explain/batch", json={"states": states}, timeout=60)
        assert r.status_code == 200 and r.json() == want
    deadline = time.monotonic() + 300
    while not (now := _compute_children(proc.pid)) or now == [child]:
        assert time.monotonic() < deadline and proc.poll() is None, "no replacement"
        time.sleep(0.1)
    assert len(now) == 1 and now != [child]
    r = httpx.post(f"{url}/explain/batch", json={"states": states}, timeout=60)
    assert r.status_code == 200 and r.json() == want
