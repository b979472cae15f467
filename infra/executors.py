"""Where jobs run: inline, in local worker processes, or on Ray (:mod:`infra.ray_cluster`),
picked in one place, :meth:`Executor.map`.

A job function is ``fn(job, channel)``: the :class:`Channel` is its line back to whoever runs
it (report progress, ask whether to stop), passed as an argument, so that the same function
runs inline, in a pool process or in a Ray task unchanged; :func:`plain` adapts a function of
the job alone. Results come back in job order and ``on_result`` sees them in job order, on
every executor, so a caller that accumulates in it gets the same bytes from one process, a
pool or a cluster.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from multiprocessing import get_context
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event as ProcessEvent
from types import TracebackType
from typing import Protocol, TypeVar

from infra.flags import flag

J = TypeVar("J")
R = TypeVar("R")

ProgressFn = Callable[[int, int], None]
"""``progress(done, amount)``: the recorder reports ``(1 drive, its steps)``."""

EXECUTORS = ("local", "ray")
"""Where jobs run: processes and threads on this machine, or Ray (:mod:`infra.ray_cluster`)."""

EXECUTOR_FLAG = flag(
    choices=EXECUTORS,
    result=False,
    help="local: processes and threads on this machine; ray: Ray tasks and actors, on a local "
    "Ray or the cluster at --ray-address; the same bytes either way",
)
"""``--executor``, shared by the configs of ``record`` and ``analyze``."""

RAY_ADDRESS_FLAG = flag(
    metavar="ADDR",
    result=False,
    help="join this Ray cluster (HOST:PORT from `ray start --head`, or auto); default: start "
    "a local Ray. Paths must be on storage every node sees",
)
"""``--ray-address``, shared by the configs of ``record`` and ``analyze``."""


def check_executor(executor: str, ray_address: str | None) -> None:
    """Refuse an unknown executor, or a Ray address without the Ray executor."""
    if executor not in EXECUTORS:
        raise ValueError(f"--executor must be one of {list(EXECUTORS)}, got {executor!r}")
    if ray_address is not None and executor != "ray":
        raise ValueError("--ray-address needs --executor ray")


class StopFlag(Protocol):
    """Anything with ``is_set()``: an event, or a flag held by a Ray actor."""

    def is_set(self) -> bool: ...


@dataclass(frozen=True)
class Channel:
    """A running job's line to its runner: ``report(done, amount)`` and ``stop``."""

    report: ProgressFn | None = None
    stop: StopFlag | None = None

    def progress(self, done: int, amount: int) -> None:
        if self.report is not None:
            self.report(done, amount)

    def stopping(self) -> bool:
        return bool(self.stop is not None and self.stop.is_set())


JobFn = Callable[[J, Channel], R]
"""``fn(job, channel) -> result``, a module-level function (or a partial of one), so that
it pickles to a worker process or a Ray task."""


class Remote(Protocol):
    """Where an :class:`Executor` sends every job when it has one: Ray
    (:class:`infra.ray_cluster.RayCluster`)."""

    def map(
        self,
        fn: JobFn[J, R],
        jobs: Sequence[J],
        on_result: Callable[[R], None] | None = None,
        *,
        on_progress: ProgressFn | None = None,
    ) -> list[R]: ...

    def request_stop(self) -> None: ...


def plain(fn: Callable[[J], R]) -> JobFn[J, R]:
    """``fn(job)`` as a job function that does not use its channel."""
    return partial(_without_channel, fn)


def _without_channel(fn: Callable[[J], R], job: J, channel: Channel) -> R:
    return fn(job)


def name_job(error: BaseException, index: int, jobs: Sequence[object]) -> None:
    """Add to ``error`` a note naming the job it came from (its type and message stay)."""
    text = repr(jobs[index])
    if len(text) > 200:
        text = text[:200] + "..."
    error.add_note(f"in job {index + 1} of {len(jobs)}: {text}")


def _in_order(
    results: Iterator[R], jobs: Sequence[object], on_result: Callable[[R], None] | None
) -> list[R]:
    """``results`` (one a job, in job order) as a list, each handed to ``on_result`` as it
    comes; a job's exception is raised with a note naming the job."""
    out: list[R] = []
    for i in range(len(jobs)):
        try:
            out.append(next(results))
        except Exception as e:
            name_job(e, i, jobs)
            raise
        if on_result is not None:
            on_result(out[-1])
    return out


class ProgressPump:
    """While jobs run, a thread hands what ``get(timeout)`` receives (None: nothing yet) to
    ``on_progress``; on exit, what the jobs reported last as well."""

    def __init__(
        self, get: Callable[[float], tuple[int, int] | None], on_progress: ProgressFn | None
    ) -> None:
        self.get, self.on_progress = get, on_progress
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)

    def _drain(self, timeout: float) -> bool:
        item = self.get(timeout)
        if item is None:
            return False
        if self.on_progress is not None:
            self.on_progress(*item)
        return True

    def _pump(self) -> None:
        while not self._done.is_set():
            self._drain(0.05)

    def __enter__(self) -> ProgressPump:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join()
        while self._drain(0.1):
            pass


def _get(q: Queue[tuple[int, int]], timeout: float) -> tuple[int, int] | None:
    try:
        return q.get(timeout=timeout)
    except queue.Empty:
        return None


_worker: Channel | None = None
"""A pool process's channel, made by its initializer from the pool's queue and event."""


def _init_worker(q: Queue[tuple[int, int]], stop: StopFlag) -> None:
    global _worker
    _worker = Channel(partial(_put, q), stop)


def _put(q: Queue[tuple[int, int]], done: int, amount: int) -> None:
    q.put((done, amount))


def _in_worker(fn: JobFn[J, R], job: J) -> R:
    return fn(job, _worker or Channel())


class Executor:
    """Runs jobs on Ray (``ray`` given), on a pool of ``workers`` local processes
    (forkserver: no inherited torch or signal state), or in this process (one worker or
    one job). Used as a context manager, the pool outlives one ``map`` call, so its
    start-up (seconds of imports) is paid once.
    """

    def __init__(self, workers: int = 1, ray: Remote | None = None) -> None:
        self.workers = workers
        self.ray = ray
        self._pool: ProcessPoolExecutor | None = None
        self._queue: Queue[tuple[int, int]] | None = None
        self._stop: threading.Event | ProcessEvent = threading.Event()

    def __enter__(self) -> Executor:
        if self.ray is None and self.workers > 1 and self._pool is None:
            self._open(self.workers)
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None = None,
        error: BaseException | None = None,
        tb: TracebackType | None = None,
    ) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def _open(self, workers: int) -> None:
        ctx = get_context("forkserver")
        self._queue, self._stop = ctx.Queue(), ctx.Event()
        self._pool = ProcessPoolExecutor(
            workers, mp_context=ctx, initializer=_init_worker, initargs=(self._queue, self._stop)
        )

    def request_stop(self) -> None:
        """Set every running job's ``channel.stop``."""
        if self.ray is not None:
            self.ray.request_stop()
        self._stop.set()

    def map(
        self,
        fn: JobFn[J, R],
        jobs: Sequence[J],
        on_result: Callable[[R], None] | None = None,
        *,
        on_progress: ProgressFn | None = None,
    ) -> list[R]:
        """``[fn(job, channel) for job in jobs]`` on Ray, a process pool or inline, in job
        order; ``on_result(result)`` once a job, in job order, as the results arrive; a
        job's ``channel.progress`` reaches ``on_progress``. A job's exception is raised
        here, with a note naming the job."""
        if self.ray is not None:
            return self.ray.map(fn, jobs, on_result, on_progress=on_progress)
        if min(self.workers, len(jobs)) <= 1:
            return self._inline(fn, jobs, on_result, on_progress)
        if self._pool is not None:
            return self._in_pool(fn, jobs, on_result, on_progress)
        self._open(min(self.workers, len(jobs)))
        with self:
            return self._in_pool(fn, jobs, on_result, on_progress)

    def _inline(
        self,
        fn: JobFn[J, R],
        jobs: Sequence[J],
        on_result: Callable[[R], None] | None,
        on_progress: ProgressFn | None,
    ) -> list[R]:
        channel = Channel(on_progress, self._stop)
        return _in_order((fn(job, channel) for job in jobs), jobs, on_result)

    def _in_pool(
        self,
        fn: JobFn[J, R],
        jobs: Sequence[J],
        on_result: Callable[[R], None] | None,
        on_progress: ProgressFn | None,
    ) -> list[R]:
        assert self._pool is not None and self._queue is not None
        with ProgressPump(partial(_get, self._queue), on_progress):
            out = _in_order(self._pool.map(partial(_in_worker, fn), jobs), jobs, on_result)
        return out


LocalExecutor = Executor
"""This machine's processes: ``LocalExecutor(workers)``."""
