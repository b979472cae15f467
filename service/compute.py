"""Where explanations are computed: on the event loop (``inline``) or in a compute process
(``process``, the default for ``shapdrive serve``).

Measured here, a compute *thread* beside the event loop ran at a third of its standalone
speed: every one of the ~25 torch calls of a chunk re-takes the GIL, and the event loop
holds it while it parses HTTP. A process has its own interpreter, so HTTP work and
numerical work use the two cores without waiting for each other.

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

from service.jobs import JOBS

log = logging.getLogger(__name__)

MAX_STATES = 64
"""Most single-state jobs in one computation."""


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


class ProcessCompute:
    """Computes in a child process, fed over a pipe that the event loop watches."""

    def __init__(self, folder: Path, threads: int = 2, start_timeout: float = 300.0) -> None:
        self.folder = Path(folder)
        self.threads = threads
        self.start_timeout = start_timeout
        self._q = _Queue()
        self._inflight: tuple[str, list[asyncio.Future]] | None = None
        self._proc: Any = None
        self._conn: Any = None

    async def start(self) -> None:
        ctx = mp.get_context("spawn")  # a fresh interpreter: no inherited torch or locks
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_child,
            args=(child, str(self.folder), self.threads),
            name="shapdrive-compute",
            daemon=True,
        )
        self._proc.start()
        child.close()
        loop = asyncio.get_running_loop()
        ready = await asyncio.wait_for(
            loop.run_in_executor(None, self._conn.recv), self.start_timeout
        )
        if ready[0] != "ready":
            raise ComputeError(f"the compute process could not load the analysis: {ready[1]}")
        loop.add_reader(self._conn.fileno(), self._on_reply)
        log.info("compute process %s ready", self._proc.pid)

    async def close(self) -> None:
        if self._conn is None:
            return
        try:
            asyncio.get_running_loop().remove_reader(self._conn.fileno())
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()
        self._conn = None
        self._fail_all(ComputeError("the service is shutting down"))

    async def submit(self, kind: str, *args: Any) -> Any:
        if self._conn is None:
            raise ComputeError("the compute process is not running")
        fut = asyncio.get_running_loop().create_future()
        if kind == "states":
            self._q.states.append((args[0], fut))
        else:
            self._q.others.append((kind, args, fut))
        self._send_next()
        return await fut

    def _send_next(self) -> None:
        if self._inflight is not None:
            return
        job = self._q.next()
        if job is None:
            return
        kind, args, futures = job
        try:
            self._conn.send((kind, args))
        except (OSError, ValueError) as e:
            _settle(futures, kind, ComputeError(f"the compute process is gone: {e}"))
            return
        self._inflight = (kind, futures)

    def _on_reply(self) -> None:
        try:
            status, payload = self._conn.recv()
        except (EOFError, OSError):
            asyncio.get_running_loop().remove_reader(self._conn.fileno())
            self._fail_all(ComputeError("the compute process died; restart the service"))
            return
        assert self._inflight is not None
        kind, futures = self._inflight
        self._inflight = None
        _settle(futures, kind, payload if status == "ok" else ComputeError(payload))
        self._send_next()

    def _fail_all(self, error: Exception) -> None:
        if self._inflight is not None:
            _settle(self._inflight[1], self._inflight[0], error)
            self._inflight = None
        while (job := self._q.next()) is not None:
            _settle(job[2], job[0], error)


def make_compute(mode: str, analysis: Any, folder: Path, threads: int) -> Any:
    if mode == "inline":
        return InlineCompute(analysis)
    if mode == "process":
        return ProcessCompute(folder, threads)
    raise ValueError(f"unknown compute mode {mode!r}; use 'process' or 'inline'")
