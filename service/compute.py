"""Where explanations are computed: on the event loop (``inline``), in compute processes
(``process``), or both (``hybrid``, the default for ``shapdrive serve``).

Measured here, a compute *thread* beside the event loop ran at a third of its standalone
speed: every one of the ~25 torch calls of a chunk re-takes the GIL, and the event loop
holds it while it parses HTTP. With the SHAP kernel in one call without the GIL, a thread
still cost 1.6x the CPU a request of a process (the Q-network's torch calls, the forest
and the JSON around the kernel hold the GIL). A process has its own interpreter, so HTTP
work and numerical work use the two cores without waiting for each other.

Both backends batch: single-state jobs that arrive while a computation runs are sent
together as the next one, and an idle service starts at once. Batching cannot change an
answer: the explainer is batch-invariant (tested).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing as mp
from pathlib import Path
from typing import Any

from service.jobs import JOBS, join_batch

log = logging.getLogger(__name__)

MAX_STATES = 64
"""Most single-state jobs in one computation."""
SPLIT_BATCH = 64
"""Batch requests at least this large are shared between the two cores."""


class ComputeError(RuntimeError):
    """The computation failed; the message says why."""


class _Queue:
    """Single-state jobs wait here; everything else runs in turn, one at a time."""

    def __init__(self) -> None:
        self.states: list[tuple[Any, asyncio.Future]] = []
        self.others: list[tuple[str, tuple, asyncio.Future]] = []
        self.busy = False

    def next(self) -> tuple[str, Any, list[asyncio.Future]] | None:
        if self.others:
            kind, args, fut = self.others.pop(0)
            return kind, args, [fut]
        if self.states:
            take, self.states = self.states[:MAX_STATES], self.states[MAX_STATES:]
            return "states", ([job for job, _ in take],), [f for _, f in take]
        return None


def _settle(futures: list[asyncio.Future], kind: str, result: Any) -> None:
    if isinstance(result, BaseException):
        for f in futures:
            if not f.done():
                f.set_exception(result)
        return
    values = result if kind == "states" else [result]
    for f, v in zip(futures, values, strict=True):
        if not f.done():
            f.set_result(v)


class InlineCompute:
    """Computes on the event loop: no second process (tests, small deployments)."""

    def __init__(self, analysis: Any) -> None:
        self.analysis = analysis
        self._q = _Queue()

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass

    async def submit(self, kind: str, *args: Any) -> Any:
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        if kind == "states":
            self._q.states.append((args[0], fut))
        else:
            self._q.others.append((kind, args, fut))
        if not self._q.busy:
            self._q.busy = True
            loop.call_soon(self._drain)  # after the requests already read have queued
        return await fut

    def _drain(self) -> None:
        try:
            while (job := self._q.next()) is not None:
                kind, args, futures = job
                try:
                    result: Any = JOBS[kind](self.analysis, *args)
                except Exception as e:  # every waiter learns of it; the service goes on
                    result = e
                _settle(futures, kind, result)
        finally:
            self._q.busy = False


def _child(conn: Any, folder: str, threads: int) -> None:
    """The compute process: load the analysis, then answer jobs until told to stop."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us on Ctrl-C
    import torch

    from service.analysis import Analysis

    torch.set_num_threads(threads)
    try:
        analysis = Analysis(folder, verify=False)  # the parent verified the files
        single_threaded_blas()
    except Exception as e:
        conn.send(("failed", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", analysis.analysis_id))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        kind, args = msg
        try:
            conn.send(("ok", JOBS[kind](analysis, *args)))
        except Exception as e:
            conn.send(("error", f"{type(e).__name__}: {e}"))


class _Worker:
    """One compute process and the job it is working on."""

    def __init__(self, proc: Any, conn: Any) -> None:
        self.proc, self.conn = proc, conn
        self.inflight: tuple[str, list[asyncio.Future]] | None = None


class ProcessCompute:
    """Computes in child processes, fed over pipes that the event loop watches.

    With ``workers`` processes, a new batch goes to whichever is idle, so the compute can
    use both cores when the event loop leaves one free.
    """

    def __init__(
        self, folder: Path, threads: int = 1, workers: int = 2, start_timeout: float = 300.0
    ) -> None:
        self.folder = Path(folder)
        self.threads = threads
        self.n_workers = max(1, workers)
        self.start_timeout = start_timeout
        self._q = _Queue()
        self._workers: list[_Worker] = []

    async def start(self) -> None:
        ctx = mp.get_context("spawn")  # a fresh interpreter: no inherited torch or locks
        loop = asyncio.get_running_loop()
        for i in range(self.n_workers):
            conn, child = ctx.Pipe()
            proc = ctx.Process(
                target=_child,
                args=(child, str(self.folder), self.threads),
                name=f"shapdrive-compute-{i}",
                daemon=True,
            )
            proc.start()
            child.close()
            self._workers.append(_Worker(proc, conn))
        for w in self._workers:
            ready = await asyncio.wait_for(
                loop.run_in_executor(None, w.conn.recv), self.start_timeout
            )
            if ready[0] != "ready":
                await self.close()
                raise ComputeError(f"the compute process could not load the analysis: {ready[1]}")
            loop.add_reader(w.conn.fileno(), self._on_reply, w)
        log.info("%d compute processes ready", len(self._workers))

    async def close(self) -> None:
        loop = asyncio.get_running_loop()
        for w in self._workers:
            try:
                loop.remove_reader(w.conn.fileno())
                w.conn.send(None)
            except (OSError, ValueError):
                pass
        for w in self._workers:
            w.proc.join(timeout=5)
            if w.proc.is_alive():
                w.proc.kill()
            w.conn.close()
        self._fail_all(ComputeError("the service is shutting down"))
        self._workers = []

    async def submit(self, kind: str, *args: Any) -> Any:
        if not self._workers:
            raise ComputeError("the compute process is not running")
        fut = asyncio.get_running_loop().create_future()
        if kind == "states":
            self._q.states.append((args[0], fut))
        else:
            self._q.others.append((kind, args, fut))
        self._dispatch()
        return await fut

    def _dispatch(self) -> None:
        for w in self._workers:
            if w.inflight is not None:
                continue
            job = self._q.next()
            if job is None:
                return
            kind, args, futures = job
            try:
                w.conn.send((kind, args))
            except (OSError, ValueError) as e:
                _settle(futures, kind, ComputeError(f"the compute process is gone: {e}"))
                continue
            w.inflight = (kind, futures)

    def _on_reply(self, w: _Worker) -> None:
        try:
            status, payload = w.conn.recv()
        except (EOFError, OSError):
            asyncio.get_running_loop().remove_reader(w.conn.fileno())
            self._workers.remove(w)
            if w.inflight is not None:
                _settle(
                    w.inflight[1],
                    w.inflight[0],
                    ComputeError("a compute process died; restart the service"),
                )
            if not self._workers:
                self._fail_all(ComputeError("the compute processes died; restart the service"))
            return
        assert w.inflight is not None
        kind, futures = w.inflight
        w.inflight = None
        _settle(futures, kind, payload if status == "ok" else ComputeError(payload))
        self._dispatch()

    def _fail_all(self, error: Exception) -> None:
        for w in self._workers:
            if w.inflight is not None:
                _settle(w.inflight[1], w.inflight[0], error)
                w.inflight = None
        while (job := self._q.next()) is not None:
            _settle(job[2], job[0], error)


class HybridCompute(ProcessCompute):
    """Both cores, without giving up the event loop's low latency.

    A lone job is computed on the event loop at once (no process hop: 1.4 ms against
    2.5 ms at one connection, measured here). Under load, queued jobs go to the compute
    process when it is free, and the event loop computes the next batch itself while the
    process works, so neither core waits for the other.
    """

    def __init__(self, analysis: Any, folder: Path, threads: int = 1) -> None:
        super().__init__(folder, threads, workers=1)
        self.analysis = analysis
        self._draining = False

    async def submit(self, kind: str, *args: Any) -> Any:
        if not self._workers:
            raise ComputeError("the compute process is not running")
        loop = asyncio.get_running_loop()
        if kind == "batch" and len(args[0]) >= SPLIT_BATCH:
            return await self._split_batch(*args)
        fut = loop.create_future()
        if kind == "states":
            self._q.states.append((args[0], fut))
        else:
            self._q.others.append((kind, args, fut))
        if not self._draining:
            self._draining = True
            loop.call_soon(self._drain)  # after the requests already read have queued
        return await fut

    def _drain(self) -> None:
        self._draining = False
        worker = self._workers[0] if self._workers else None
        pending = len(self._q.states) + len(self._q.others)
        if worker is not None and worker.inflight is None and pending > 1:
            self._dispatch()  # the process takes this batch; the loop stays free
            if not (self._q.states or self._q.others):
                return
        job = self._q.next()  # the loop computes this one itself
        if job is None:
            return
        kind, args, futures = job
        try:
            result: Any = JOBS[kind](self.analysis, *args)
        except Exception as e:
            result = e
        _settle(futures, kind, result)
        if self._q.states or self._q.others:
            self._draining = True
            asyncio.get_running_loop().call_soon(self._drain)

    async def _split_batch(self, states: list, *options: Any) -> bytes:
        """Half to the compute process, half on the event loop; the same items either way
        (the explainer is batch-invariant)."""
        half = len(states) // 2
        fut = asyncio.get_running_loop().create_future()
        self._q.others.append(("items", (states[:half], *options), fut))
        self._dispatch()
        mine = JOBS["items"](self.analysis, states[half:], *options)
        return join_batch([*(await fut), *mine])


def single_threaded_blas() -> None:
    """One BLAS thread in a compute process: the exact SHAP kernel calls BLAS on one
    coalition at a time, too little work to share, and a second thread per process would
    only take the other core from the event loop. (The BLAS must be loaded for the limit
    to reach it, hence the import.)"""
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    threadpool_limits(1, user_api="blas")


def make_compute(mode: str, analysis: Any, folder: Path, threads: int, workers: int = 2) -> Any:
    if mode == "inline":
        return InlineCompute(analysis)
    if mode == "hybrid":
        return HybridCompute(analysis, folder, threads)
    if mode == "process":
        return ProcessCompute(folder, threads, workers)
    raise ValueError(f"unknown compute mode {mode!r}; use 'hybrid', 'process' or 'inline'")
