"""The ``hybrid`` backend, the default for ``shapdrive serve``: the event loop and one
compute process share the work, so a lone request has no process hop and a busy service
uses both cores."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from pathlib import Path
from typing import cast

from service.analysis import Analysis
from service.compute.process import ProcessCompute, _Worker
from service.compute.protocol import ComputeError, Mode
from service.compute.queue import run_here, settle
from service.jobs import BatchArgs, explain_items, join_batch

SPLIT_BATCH = 64
"""Batch requests at least this large are shared between the two cores."""

PROCESS_SHARE = 0.7
"""The share of the waiting states that a free compute process takes; the event loop
computes the rest meanwhile. Taking them all left the loop idle while the process worked,
then the process idle while the loop answered: measured with wrk at 16 connections on the
shipped sample's analysis, 0.8 to 1.1k req/s with 45% of the 2 cores idle, against 1.4
to 1.8k req/s and 20% idle at 0.67 and 0.75 (0.5 and 0.85 were no better)."""


class HybridCompute(ProcessCompute):
    """Both cores, without giving up the event loop's low latency.

    A lone job is computed on the event loop at once, with no process hop. Under load, a
    free compute process takes :data:`PROCESS_SHARE` of the queued states, and the event
    loop computes the rest and the next batch while the process works, so neither core
    waits for the other. The process holds two jobs (``depth``), so that it starts the
    next the moment it has answered, not once the busy loop has read the answer:
    measured with wrk at 16 connections on the sample's analysis, 2.0 to 2.2k req/s with
    7 to 9% of the 2 cores idle, against 1.7k req/s and 21% idle with one.
    While the process is being replaced, the event loop computes everything.
    """

    needs_process = False
    mode: Mode = "hybrid"
    process_share = PROCESS_SHARE
    depth = 2
    """Jobs in the compute process at once: the one it computes and the next."""

    def __init__(self, analysis: Analysis, folder: Path, job_timeout: float = 300.0) -> None:
        super().__init__(folder, workers=1, job_timeout=job_timeout)
        self.analysis = analysis
        self._draining = False

    async def submit(self, kind: str, *args: object) -> bytes:
        if not self._running:
            raise ComputeError("the compute process is not running")
        self._revive()
        if kind == "batch":
            batch = cast(BatchArgs, args)  # explain_batch's arguments (service.jobs)
            if len(batch[0]) >= SPLIT_BATCH:
                return await self._split_batch(*batch)
        fut = asyncio.get_running_loop().create_future()
        self._q.add(kind, args, fut)
        self._kick()
        return cast(bytes, await fut)

    def _kick(self) -> None:
        if not self._draining:
            self._draining = True
            asyncio.get_running_loop().call_soon(self._drain)  # after queued requests

    def _on_reply(self, w: _Worker) -> None:
        super()._on_reply(w)  # the process takes its share of what waits
        if self._q.pending():
            self._kick()  # and the loop the rest

    def _drain(self) -> None:
        self._draining = False
        worker = self._workers[0] if self._workers else None
        if worker is not None and len(worker.inflight) < self.depth and self._q.pending() > 1:
            self._dispatch()  # the process takes this batch; the loop stays free
            if not self._q.pending():
                return
        job = self._q.next()  # the loop computes this one itself
        if job is None:
            return
        settle(job, run_here(self.analysis, job))
        if self._q.pending():
            self._kick()

    async def _split_batch(
        self,
        states: Sequence[Sequence[float]],
        baseline: tuple[float, ...] | None,
        contrast: str | None,
        counterfactual: bool,
        target_se: float | None = None,
    ) -> bytes:
        """Half to the compute process, half on the event loop; the same items either way
        (the explainer is batch-invariant)."""
        half = len(states) // 2
        options = (baseline, contrast, counterfactual, target_se)
        fut = asyncio.get_running_loop().create_future()
        self._q.add("items", (states[:half], *options), fut)
        self._dispatch()
        if not self._workers:
            self._kick()  # no process now: the loop computes that half too
        mine = explain_items(self.analysis, states[half:], *options)
        return join_batch([*cast(list[bytes], await fut), *mine])
