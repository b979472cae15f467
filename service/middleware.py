"""ASGI middleware: request-size limit, API key, Prometheus metrics."""

from __future__ import annotations

import hmac
import time
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram

from service.routes.docs import ASSET_PATHS
from service.routes.page import FILES

Scope = dict[str, Any]
ASGIApp = Callable[[Scope, Callable, Callable], Awaitable[None]]

OPEN_PATHS = (
    frozenset({"/healthz", "/", "/favicon.ico", *(f"/static/{name}" for name in FILES)})
    | ASSET_PATHS
)
"""Paths served without the API key: the health check, and the static files of the page
and of the docs pages, which hold no data (every call the page makes sends the key; the
docs pages and their schema need it, as before)."""


async def _send_json(send: Callable, status: int, body: bytes) -> None:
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


class BodyLimit:
    """413 for a body over ``limit`` bytes, by its Content-Length or as it streams in."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for name, value in scope.get("headers", []):
            if name == b"content-length" and value.isdigit() and int(value) > self.limit:
                return await _send_json(send, 413, self._message())
        seen = 0

        async def limited() -> dict:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge
            return msg

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await _send_json(send, 413, self._message())

    def _message(self) -> bytes:
        return (
            b'{"detail":"request body over the limit of '
            + str(self.limit).encode()
            + b' bytes; send fewer states per call"}'
        )


class _TooLarge(Exception):
    pass


class ApiKey:
    """Every path but ``/healthz`` needs the key, as ``X-API-Key`` or ``Authorization:
    Bearer``; compared in constant time."""

    def __init__(self, app: ASGIApp, key: str) -> None:
        self.app, self.key = app, key.encode()

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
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

    def __init__(self, app: Callable) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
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

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = [500]

        async def capture(msg: dict) -> None:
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

    def __init__(self, app: Any) -> None:
        self.app = app

    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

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
