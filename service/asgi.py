"""The ASGI interface the service's own middleware is written against (the ASGI 3.0
spec's callables, typed)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

Scope = dict[str, Any]  # Any: the ASGI spec (and starlette) leave the values untyped
"""A connection's scope: ``type``, ``path``, ``method``, ``headers``, ``app``, ..."""
Message = dict[str, Any]  # Any: as Scope
"""An event sent or received: ``{"type": "http.request", "body": b"..."}`` and the like."""
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]
