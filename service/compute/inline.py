"""The ``inline`` backend: explanations computed on the event loop, no second process
(tests, small deployments)."""

from __future__ import annotations

import asyncio
from typing import cast

from service.analysis import Analysis
from service.compute.protocol import BackendHealth
from service.compute.queue import Queue, run_here, settle


class InlineCompute:
    """Computes on the event loop, batching the single states that queue meanwhile."""

    def __init__(self, analysis: Analysis) -> None:
        self.analysis = analysis
        self._q = Queue()

    async def start(self) -> None:
        """Nothing to start: the analysis is loaded."""

    async def close(self) -> None:
        """Nothing to stop: a queued job is computed on the event loop's next turn."""

    def health(self) -> BackendHealth:
        return {"mode": "inline", "processes": 0, "expected": 0, "restarts": 0}

    async def submit(self, kind: str, *args: object) -> bytes:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._q.add(kind, args, fut)
        if not self._q.busy:
            self._q.busy = True
            loop.call_soon(self._drain)  # after the requests already read have queued
        return cast(bytes, await fut)

    def _drain(self) -> None:
        try:
            while (job := self._q.next()) is not None:
                settle(job, run_here(self.analysis, job))
        finally:
            self._q.busy = False
