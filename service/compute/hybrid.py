"""The ``hybrid`` backend, the default for ``shapdrive serve``: the event loop and one
compute process share the work, so a lone request has no process hop and a busy service
uses both cores."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from service.analysis import Analysis
from service.compute.process import ProcessCompute
from service.compute.protocol import ComputeError
from service.compute.queue import run_here, settle
from service.jobs import JOBS, join_batch

SPLIT_BATCH = 64
"""Batch requests at least this large are shared between the two cores."""


class HybridCompute(ProcessCompute):
    """Both cores, without giving up the event loop's low latency.

    A lone job is computed on the event loop at once, with no process hop. Under load,
    queued jobs go to the compute process when it is free, and the event loop computes
    the next batch itself while the process works, so neither core waits for the other.
    While the process is being replaced, the event loop computes everything.
    """

    needs_process = False
    mode = "hybrid"

    def __init__(
        self, analysis: Analysis, folder: Path, threads: int = 1, job_timeout: float = 300.0
    ) -> None:
        super().__init__(folder, threads, workers=1, job_timeout=job_timeout)
        self.analysis = analysis
        self._draining = False

    async def submit(self, kind: str, *args: Any) -> bytes:
        if not self._running:
            raise ComputeError("the compute process is not running")
        self._revive()
        if kind == "batch" and len(args[0]) >= SPLIT_BATCH:
            return await self._split_batch(*args)
        fut = asyncio.get_running_loop().create_future()
        self._q.add(kind, args, fut)
        self._kick()
        return await fut

    def _kick(self) -> None:
        if not self._draining:
            self._draining = True
            asyncio.get_running_loop().call_soon(self._drain)  # after queued requests

    def _drain(self) -> None:
        self._draining = False
        worker = self._workers[0] if self._workers else None
        if worker is not None and worker.inflight is None and self._q.pending() > 1:
            self._dispatch()  # the process takes this batch; the loop stays free
            if not self._q.pending():
                return
        job = self._q.next()  # the loop computes this one itself
        if job is None:
            return
        settle(job, run_here(self.analysis, job))
        if self._q.pending():
            self._kick()

    async def _split_batch(self, states: list, *options: Any) -> bytes:
        """Half to the compute process, half on the event loop; the same items either way
        (the explainer is batch-invariant)."""
        half = len(states) // 2
        fut = asyncio.get_running_loop().create_future()
        self._q.add("items", (states[:half], *options), fut)
        self._dispatch()
        if not self._workers:
            self._kick()  # no process now: the loop computes that half too
        mine = JOBS["items"](self.analysis, states[half:], *options)
        return join_batch([*(await fut), *mine])
