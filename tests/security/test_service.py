"""The service against hostile requests (issue 35): a forged ``Host`` (DNS rebinding), a
body over the limit sent chunked, a CORS preflight with an API key; and what held in the
review and must keep holding (loopback by default, a key off it, size and batch caps, no
traceback in a 500, the page writing text with ``textContent`` only).

The Host check and the size limit are tested through the public entry point, a live
``shapdrive serve`` sent raw HTTP, as well as in-process."""

from __future__ import annotations

import asyncio
import http.client
import json
import os
import re
import resource
import socket
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.routing import WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from service.analysis import Analysis
from service.main import create_app
from service.middleware import TrustedHost
from service.settings import LOOPBACK, Settings
from tests.security.harness import MEMORY_LIMIT, SHAPDRIVE, assert_refused, run

LOCAL = "http://127.0.0.1"
STATE = {"d": 11.56, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 21.17, "front_vy": 0.0}
LIMIT = 1 << 20
"""The default body limit [bytes]."""
STATIC = Path(__file__).resolve().parents[2] / "service" / "static"


@pytest.fixture(scope="module")
def served(tiny_analysis_dir: Path) -> Analysis:
    return Analysis(tiny_analysis_dir)


@pytest.fixture(scope="module")
def client(served: Analysis, tiny_analysis_dir: Path) -> Iterator[TestClient]:
    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), served)
    with TestClient(app, base_url=LOCAL) as c:
        yield c


def _refused(r, host: str) -> None:
    """A 400 naming the Host and how to trust a name."""
    assert r.status_code == 400, (host, r.status_code, r.text)
    detail = r.json()["detail"]
    assert repr(host) in detail, detail
    assert "--trusted-host" in detail and "SHAPDRIVE_TRUSTED_HOSTS" in detail, detail


# -- DNS rebinding: the Host check ---------------------------------------------------------


@pytest.mark.parametrize(
    "host", ["attacker.example:8000", "attacker.example", "testserver", "127.0.0.1.nip.io"]
)
def test_a_forged_host_is_refused_on_every_route(client: TestClient, host: str) -> None:
    """The fast /explain path included: the check sits outside it."""
    h = {"Host": host}
    for path in ("/model", "/drives", "/healthz", "/", "/docs", "/metrics"):
        _refused(client.get(path, headers=h), host)
    for body in ({"state": STATE}, {"state": STATE, "counterfactual": True}):
        _refused(client.post("/explain", json=body, headers=h), host)
    _refused(client.post("/explain/batch", json={"states": [STATE]}, headers=h), host)
    assert client.post("/explain", json={"state": STATE}).status_code == 200


@pytest.mark.parametrize(
    "host", ["127.0.0.1", "127.0.0.1:8000", "localhost", "LocalHost:1", "[::1]", "[::1]:8000"]
)
def test_the_loopback_names_pass(client: TestClient, host: str) -> None:
    assert client.get("/model", headers={"Host": host}).status_code == 200


def test_the_bound_address_and_trusted_names_pass(
    served: Analysis, tiny_analysis_dir: Path
) -> None:
    settings = Settings(
        analysis=tiny_analysis_dir,
        host="192.0.2.7",
        api_key="k",
        trusted_hosts=["my.box", "[fe80::1]"],
        compute="inline",
    )
    key = {"X-API-Key": "k"}
    with TestClient(create_app(settings, served), base_url=LOCAL) as c:
        for host in ("192.0.2.7:8000", "my.box", "MY.BOX:80", "[fe80::1]:8000", "localhost"):
            assert c.get("/model", headers={**key, "Host": host}).status_code == 200, host
        _refused(c.get("/model", headers={**key, "Host": "other.box"}), "other.box")
    wildcard = Settings(analysis=tiny_analysis_dir, host="0.0.0.0", api_key="k", compute="inline")
    with TestClient(create_app(wildcard, served), base_url=LOCAL) as c:
        _refused(c.get("/model", headers={**key, "Host": "0.0.0.0:8000"}), "0.0.0.0:8000")
        assert c.get("/model", headers=key).status_code == 200


async def _ok(scope: dict, receive, send) -> None:
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"ok"})


def _status(headers: list[tuple[bytes, bytes]]) -> tuple[int, bytes]:
    """``TrustedHost(LOOPBACK)`` on one GET with exactly these headers."""
    out: dict = {"body": b""}

    async def send(msg: dict) -> None:
        out["status"] = out.get("status", msg.get("status"))
        out["body"] += msg.get("body", b"")

    async def receive() -> dict:
        return {"type": "http.request", "body": b"", "more_body": False}

    scope = {"type": "http", "method": "GET", "path": "/", "headers": headers}
    asyncio.run(TrustedHost(_ok, LOOPBACK)(scope, receive, send))
    return out["status"], out["body"]


@pytest.mark.parametrize(
    "host",
    [
        b"127.0.0.1@attacker.example",
        b"attacker.example@127.0.0.1",
        b"attacker.example#127.0.0.1",
        b"127.0.0.1:8000:1",
        b"127.0.0.1:",
        b"127.0.0.1:port",
        b"127.0.0.1 ",
        b"::1",  # an IPv6 address goes in brackets
        b"[::1",
        b"[::1]x",
        b"",
    ],
)
def test_a_malformed_host_is_refused(host: bytes) -> None:
    status, body = _status([(b"host", host)])
    assert status == 400 and "--trusted-host" in json.loads(body)["detail"]


def test_no_host_is_refused() -> None:
    status, body = _status([(b"accept", b"*/*")])
    assert status == 400 and json.loads(body)["detail"].startswith("no Host header")
    assert _status([(b"host", b"[::1]:8000")]) == (200, b"ok")


def test_a_websocket_with_a_forged_host_is_refused() -> None:
    async def hello(ws: WebSocket) -> None:
        await ws.accept()
        await ws.send_text("hello")
        await ws.close()

    app = Starlette(
        routes=[WebSocketRoute("/ws", hello)], middleware=[Middleware(TrustedHost, LOOPBACK)]
    )
    with TestClient(app, base_url=LOCAL) as c:
        with c.websocket_connect("ws://127.0.0.1/ws") as ws:
            assert ws.receive_text() == "hello"
        with (
            pytest.raises(WebSocketDisconnect) as refused,
            c.websocket_connect("ws://127.0.0.1/ws", headers={"Host": "attacker.example"}),
        ):
            pass
    assert refused.value.code == 1008


def test_trusted_hosts_from_the_environment_and_the_flag(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.cli import _settings
    from service.entry import build_parser

    monkeypatch.delenv("SHAPDRIVE_API_KEY", raising=False)
    monkeypatch.setenv("SHAPDRIVE_TRUSTED_HOSTS", '["env.box"]')
    assert Settings().trusted_hosts == ["env.box"]
    assert "env.box" in Settings().trusted_names() and "127.0.0.1" in Settings().trusted_names()
    parser = build_parser()
    for command in (["serve", "--analysis", "a"], ["demo"]):
        args = parser.parse_args(command)
        args.analysis = "a"  # as cmd_demo sets it
        assert _settings(args).trusted_hosts == ["env.box"]
        args = parser.parse_args([*command, "--trusted-host", "a.box", "--trusted-host", "b.box"])
        args.analysis = "a"
        assert _settings(args).trusted_hosts == ["a.box", "b.box"]  # the flag wins
    for bad in ("my.box:8000", "http://my.box", "my.box/x", "*.box", ""):
        with pytest.raises(ValueError, match="is not a host name"):
            Settings(trusted_hosts=[bad])


def test_a_trusted_host_with_a_port_exits_2(tiny_analysis_dir: Path) -> None:
    r = run("serve", "--analysis", tiny_analysis_dir, "--trusted-host", "my.box:8000")
    assert_refused(r, r"trusted host 'my\.box:8000' is not a host name")


# -- a live `shapdrive serve`, sent raw HTTP ------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def _serve(analysis_dir: Path, *extra: str) -> Iterator[int]:
    """``shapdrive serve`` on a free port, under the harness' memory limit, until the test
    module ends; its port once it says it is serving."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("SHAPDRIVE_")}
    proc = subprocess.Popen(
        [str(SHAPDRIVE), "serve", "--analysis", str(analysis_dir), "--port", str(port), *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_limit,
    )
    try:
        if not proc.stdout.readline().startswith("serving analysis"):
            proc.wait(30)
            raise AssertionError(f"shapdrive serve exited: {proc.stderr.read()[-3000:]}")
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


@pytest.fixture(scope="module")
def live(analysis_dir: Path) -> Iterator[int]:
    yield from _serve(analysis_dir)


@pytest.fixture(scope="module")
def live_trusting(analysis_dir: Path) -> Iterator[int]:
    yield from _serve(analysis_dir, "--trusted-host", "my.box")


def _send(port: int, request: bytes) -> tuple[int, bytes]:
    """``request`` sent as is to the service; its answer's status and body."""
    with socket.create_connection(("127.0.0.1", port), timeout=60) as s:
        s.sendall(request)
        r = http.client.HTTPResponse(s)
        r.begin()
        return r.status, r.read()


def _get(port: int, host: str, path: str = "/model") -> tuple[int, bytes]:
    return _send(port, f"GET {path} HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())


def _post(port: int, path: str, body: bytes, chunked: bool) -> tuple[int, bytes]:
    """A POST from 127.0.0.1, its body in 64 KiB chunks or with its Content-Length."""
    head = f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
    if not chunked:
        return _send(port, f"{head}Content-Length: {len(body)}\r\n\r\n".encode() + body)
    pieces = (body[i : i + (64 << 10)] for i in range(0, len(body), 64 << 10))
    data = b"".join(b"%x\r\n%s\r\n" % (len(p), p) for p in pieces) + b"0\r\n\r\n"
    return _send(port, f"{head}Transfer-Encoding: chunked\r\n\r\n".encode() + data)


def test_the_live_service_refuses_a_forged_host(live: int) -> None:
    port = live
    for host in (f"attacker.example:{port}", "attacker.example", "my.box"):
        for path in ("/model", "/drives", "/healthz"):
            status, body = _get(port, host, path)
            assert status == 400, (host, path, body)
            detail = json.loads(body)["detail"]
            assert repr(host) in detail and "--trusted-host" in detail, detail
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", "localhost"):
        status, body = _get(port, host)
        assert status == 200 and "features" in json.loads(body), (host, body)
    status, body = _send(port, b"GET /model HTTP/1.0\r\n\r\n")
    assert status == 400 and json.loads(body)["detail"].startswith("no Host header")
    fast = json.dumps({"state": STATE}).encode()
    forged = (
        f"POST /explain HTTP/1.1\r\nHost: attacker.example:{port}\r\nContent-Type: "
        f"application/json\r\nContent-Length: {len(fast)}\r\n\r\n"
    ).encode()
    assert _send(port, forged + fast)[0] == 400
    assert _post(port, "/explain", fast, chunked=False)[0] == 200


def test_the_live_service_answers_a_trusted_host(live_trusting: int) -> None:
    port = live_trusting
    for host in (f"my.box:{port}", "my.box", f"127.0.0.1:{port}", f"[::1]:{port}"):
        assert _get(port, host)[0] == 200, host
    assert _get(port, f"attacker.example:{port}")[0] == 400


# -- bodies over the limit ------------------------------------------------------------------


def _over_limit() -> bytes:
    """A valid batch just over 1 MiB (its states also over the batch cap)."""
    one = json.dumps(STATE).encode()
    n = LIMIT // (len(one) + 1) + 1
    body = b'{"states": [' + b",".join([one] * n) + b"]}"
    assert LIMIT < len(body) < LIMIT + 2 * len(one)
    return body


@pytest.mark.parametrize("path", ["/explain", "/explain/batch", "/model"])
def test_a_body_over_1_mb_is_413_chunked_or_not(client: TestClient, path: str) -> None:
    body = _over_limit()
    headers = {"Host": "127.0.0.1", "Content-Type": "application/json"}
    by_length = client.post(path, content=body, headers=headers)
    chunked = client.post(path, content=iter([body[:1000], body[1000:]]), headers=headers)
    for r in (by_length, chunked):
        assert r.status_code == 413, (path, r.status_code, r.text)
        assert f"limit of {LIMIT} bytes" in r.json()["detail"]
    small = json.dumps({"states": [STATE, STATE]}).encode()
    r = client.post("/explain/batch", content=iter([small[:9], small[9:]]), headers=headers)
    assert r.status_code == 200 and len(r.json()["explanations"]) == 2


def test_the_live_service_answers_413_to_a_chunked_body(live: int) -> None:
    body = _over_limit()
    for path in ("/explain/batch", "/explain"):
        for chunked in (True, False):
            status, answer = _post(live, path, body, chunked)
            assert status == 413, (path, chunked, answer)
            assert f"limit of {LIMIT} bytes".encode() in answer
    status, answer = _send(
        live,
        b"POST /explain/batch HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        b"Content-Length: %d\r\n\r\n" % (LIMIT + 1),  # the body never sent: refused at once
    )
    assert status == 413
    small = json.dumps({"states": [STATE] * 3}).encode()
    status, answer = _post(live, "/explain/batch", small, chunked=True)
    assert status == 200 and len(json.loads(answer)["explanations"]) == 3
    status, answer = _post(live, "/explain", json.dumps({"state": STATE}).encode(), chunked=True)
    assert status == 200 and "shap" in json.loads(answer)


def test_the_batch_is_capped_at_1024_states(client: TestClient) -> None:
    r = client.post("/explain/batch", json={"states": [STATE] * 1025})
    assert r.status_code == 413 and "cap of 1024" in r.json()["detail"]


# -- CORS with an API key -------------------------------------------------------------------


def test_a_cors_preflight_passes_without_the_key(served: Analysis, tiny_analysis_dir: Path) -> None:
    """Browsers send a preflight without credentials: CORS answers it; the request itself
    still needs the key, and every answer to the origin carries CORS' headers (the 401 and
    the fast /explain too)."""
    origin = "https://ok.example"
    settings = Settings(
        analysis=tiny_analysis_dir,
        host="0.0.0.0",
        api_key="s3cret",
        cors_origins=[origin],
        compute="inline",
    )
    preflight = {
        "Origin": origin,
        "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "content-type, x-api-key",
    }
    with TestClient(create_app(settings, served), base_url=LOCAL) as c:
        for path in ("/explain", "/model", "/explain/batch"):
            r = c.options(path, headers=preflight)
            assert r.status_code == 200, (path, r.text)
            assert r.headers["access-control-allow-origin"] == origin
            assert "POST" in r.headers["access-control-allow-methods"]
        other = {**preflight, "Origin": "https://evil.example"}
        assert c.options("/explain", headers=other).status_code == 400  # CORS' own refusal
        assert c.options("/model", headers={"Origin": origin}).status_code == 401  # no preflight
        r = c.get("/model", headers={"Origin": origin})
        assert r.status_code == 401 and r.headers["access-control-allow-origin"] == origin
        r = c.post("/explain", json={"state": STATE}, headers={"Origin": origin})
        assert r.status_code == 401
        key = {"Origin": origin, "X-API-Key": "s3cret"}
        for r in (
            c.get("/model", headers=key),
            c.post("/explain", json={"state": STATE}, headers=key),  # the fast path
            c.post("/explain", json={"state": STATE, "counterfactual": True}, headers=key),
        ):
            assert r.status_code == 200 and r.headers["access-control-allow-origin"] == origin
    no_cors = Settings(
        analysis=tiny_analysis_dir, host="0.0.0.0", api_key="s3cret", compute="inline"
    )
    with TestClient(create_app(no_cors, served), base_url=LOCAL) as c:
        assert c.options("/explain", headers=preflight).status_code == 401


# -- what held in the review ----------------------------------------------------------------


def test_loopback_by_default_and_a_key_required_off_it(
    tiny_analysis_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.cli import ServiceOptions

    assert Settings().host == ServiceOptions().host == "127.0.0.1"
    monkeypatch.delenv("SHAPDRIVE_API_KEY", raising=False)
    r = run("serve", "--analysis", tiny_analysis_dir, "--host", "0.0.0.0")
    assert_refused(r, "exposes the service beyond this machine", "API key")
    assert "serving" not in r.stdout


def test_a_500_carries_no_traceback(served: Analysis, tiny_analysis_dir: Path) -> None:
    class Broken:
        async def submit(self, *_: object) -> bytes:
            raise RuntimeError(f"secret detail in {tiny_analysis_dir}")

    app = create_app(Settings(analysis=tiny_analysis_dir, compute="inline"), served)
    app.state.compute = Broken()
    c = TestClient(app, base_url=LOCAL, raise_server_exceptions=False)  # no lifespan
    for body in ({"state": STATE}, {"state": STATE, "counterfactual": True}):  # fast, route
        r = c.post("/explain", json=body)
        assert r.status_code == 500, r.text
        assert "Traceback" not in r.text and "secret" not in r.text and "File " not in r.text
        assert str(tiny_analysis_dir) not in r.text and "RuntimeError" not in r.text


def test_the_page_writes_text_with_textcontent_only() -> None:
    """No HTML is built from strings: the page's scripts set text with ``textContent``."""
    sinks = re.compile(r"innerHTML|outerHTML|insertAdjacentHTML|document\.write|\beval\(")
    scripts = sorted(STATIC.glob("*.js"))
    assert STATIC / "app.js" in scripts
    for js in scripts:
        assert not sinks.findall(js.read_text()), js
    assert "textContent" in (STATIC / "app.js").read_text()
