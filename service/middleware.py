"""ASGI middleware: trusted hosts, request-size limit, API key, Prometheus metrics."""

from __future__ import annotations

import hmac
import json
import re
import time
from collections.abc import Iterable, Iterator

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.metrics_core import Metric
from starlette.applications import Starlette

from service.asgi import ASGIApp, Message, Receive, Scope, Send
from service.routes.docs import ASSET_PATHS
from service.routes.page import FILES

OPEN_PATHS = (
    frozenset({"/healthz", "/", "/favicon.ico", *(f"/static/{name}" for name in FILES)})
    | ASSET_PATHS
)
"""Paths served without the API key: the health check, and the static files of the page
and of the docs pages, which hold no data (every call the page makes sends the key; the
docs pages and their schema need it, as before)."""


async def _send_json(send: Send, status: int, body: bytes) -> None:
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


_HOST = re.compile(rb"(?:\[(?P<ip6>[0-9A-Fa-f:.]+)\]|(?P<name>[A-Za-z0-9._-]+))(?::[0-9]{1,5})?")
"""A ``Host`` header: a name or an IPv4 address, or an IPv6 one in brackets; then a port."""


def _bare(name: str) -> str:
    """A host name as compared: lower case, an IPv6 address without its brackets."""
    return name.lower().removeprefix("[").removesuffix("]")


class TrustedHost:
    """400 for a request whose ``Host`` is none of ``names`` (or that has none), so that a
    web page cannot reach the service by rebinding its own name to this machine's address
    (DNS rebinding): the browser then still sends the page's name as ``Host``."""

    # not starlette's TrustedHostMiddleware: its 400 is plain text naming neither host nor fix

    def __init__(self, app: ASGIApp, names: Iterable[str]) -> None:
        self.app = app
        self.names = frozenset(_bare(n) for n in names)
        self.passed: set[bytes] = set()  # Host values trusted already: skips the parse

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        host: bytes | None = None
        for name, value in scope.get("headers", []):
            if name == b"host":
                host = value
                break
        if host in self.passed:
            return await self.app(scope, receive, send)
        m = _HOST.fullmatch(host) if host is not None else None
        if (
            host is not None
            and m is not None
            and _bare((m["ip6"] or m["name"]).decode()) in self.names
        ):
            if len(self.passed) < 64:
                self.passed.add(host)
            return await self.app(scope, receive, send)
        if scope["type"] == "websocket":  # refused before the handshake: a 403 to the client
            return await send({"type": "websocket.close", "code": 1008})
        await _send_json(send, 400, _refusal(host, m))


def _refusal(host: bytes | None, m: re.Match[bytes] | None) -> bytes:
    """The 400's body: the Host refused, and how to trust a name."""
    name = (m["ip6"] or m["name"]).decode() if m is not None else "NAME"
    given = "no Host header" if host is None else f"Host {host[:200].decode('latin-1')!r}"
    return json.dumps(
        {
            "detail": f"{given} is not a name this service answers to (a guard against DNS "
            f"rebinding); to trust it, serve with --trusted-host {name} or set "
            f"SHAPDRIVE_TRUSTED_HOSTS='[\"{name}\"]'"
        }
    ).encode()


class BodyLimit:
    """413 for a body over ``limit`` bytes, by its Content-Length or, when it has none or is
    chunked, as it streams in.

    Such a body is read whole here, then replayed to the app: FastAPI answers any error
    raised while it reads a body with 400, so the limit cannot be enforced from inside its
    reads. It is at most ``limit`` bytes; a body with a Content-Length passes untouched."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length, chunked = b"", False
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                length = value
            elif name == b"transfer-encoding":
                chunked = True
        if length.isdigit() and int(length) > self.limit:
            return await _send_json(send, 413, self._message())
        if length.isdigit() and not chunked:  # the server reads no more than it says
            return await self.app(scope, receive, send)
        chunks, seen = [], 0
        while True:
            msg = await receive()
            if msg["type"] != "http.request":
                return  # the client has gone
            chunks.append(msg.get("body", b""))
            seen += len(chunks[-1])
            if seen > self.limit:
                return await _send_json(send, 413, self._message())
            if not msg.get("more_body", False):
                break
        whole = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

        async def replay() -> Message:
            return whole.pop() if whole else await receive()

        await self.app(scope, replay, send)

    def _message(self) -> bytes:
        return (
            b'{"detail":"request body over the limit of '
            + str(self.limit).encode()
            + b' bytes; send fewer states per call"}'
        )


class ApiKey:
    """Every path but ``/healthz`` needs the key, as ``X-API-Key`` or ``Authorization:
    Bearer``; compared in constant time."""

    def __init__(self, app: ASGIApp, key: str) -> None:
        self.app, self.key = app, key.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS:
            return await self.app(scope, receive, send)
        given = b""
        for name, value in scope.get("headers", []):
            if name == b"x-api-key":
                given = value
            elif name == b"authorization" and value.lower().startswith(b"bearer "):
                given = value[7:].strip()
        if not given or not hmac.compare_digest(given, self.key):
            return await _send_json(
                send,
                401,
                b'{"detail":"missing or wrong API key: send it '
                b'as X-API-Key or Authorization: Bearer"}',
            )
        return await self.app(scope, receive, send)


class TrimPages:
    """After each GET, :meth:`service.analysis.Analysis.trim`: the pages of the step store
    that a listing, a drive's page or a dependence answer mapped in this process, given
    back past a budget. Explanations trim where they are computed
    (:func:`service.compute.queue.run_here`, the compute process' loop), so a POST passes
    straight through."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "GET":
            return await self.app(scope, receive, send)
        try:
            await self.app(scope, receive, send)
        finally:
            analysis = getattr(getattr(scope.get("app"), "state", None), "analysis", None)
            if analysis is not None:
                analysis.trim()


class Metrics:
    """Request counts and latencies by route template and status."""

    def __init__(self, app: ASGIApp, registry: CollectorRegistry) -> None:
        self.app = app
        self.requests = Counter(
            "shapdrive_requests", "HTTP requests", ["method", "route", "status"], registry=registry
        )
        self.latency = Histogram(
            "shapdrive_request_seconds",
            "HTTP request latency",
            ["route"],
            registry=registry,
            buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.05, 0.25, 1, 5),
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = [500]

        async def capture(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                status[0] = msg["status"]
            await send(msg)

        try:
            await self.app(scope, receive, capture)
        finally:
            route = scope.get("route")
            name = getattr(route, "path", None) or "unmatched"
            self.requests.labels(scope["method"], name, str(status[0])).inc()
            self.latency.labels(name).observe(time.perf_counter() - start)


class ComputeCollector:
    """The compute processes up and replaced, read from the app's backend at each scrape
    (``shapdrive_compute_processes``, ``shapdrive_compute_restarts_total``)."""

    def __init__(self, app: Starlette) -> None:
        self.app = app

    def collect(self) -> Iterator[Metric]:
        compute = getattr(self.app.state, "compute", None)
        if compute is None:
            return
        h = compute.health()
        up = GaugeMetricFamily(
            "shapdrive_compute_processes", "compute processes up", labels=["mode"]
        )
        up.add_metric([h["mode"]], h["processes"])
        yield up
        lost = CounterMetricFamily(
            "shapdrive_compute_restarts", "compute processes lost and replaced", labels=["mode"]
        )
        lost.add_metric([h["mode"]], h["restarts"])
        yield lost
