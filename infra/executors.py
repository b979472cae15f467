"""Where tasks run: local worker processes, or Ray (:mod:`infra.ray_cluster`), behind one
``map`` seam.

A task is ``fn(task, channel)``: the :class:`Channel` is its line back to whoever runs it
(report progress, ask whether to stop), passed as an argument, so that the same task
function runs inline, in a pool process or in a Ray task unchanged.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from multiprocessing import get_context
from typing import Any, Protocol, TypeVar

from infra.flags import flag

T = TypeVar("T")
R = TypeVar("R")

ProgressFn = Callable[[int, int], None]
"""``progress(done, amount)``: the recorder reports ``(1 drive, its steps)``."""

EXECUTORS = ("local", "ray")
"""Where tasks run: processes and threads on this machine, or Ray (:mod:`infra.ray_cluster`)."""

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


@dataclass(frozen=True)
class Channel:
    """A running task's line to its runner: ``report(done, amount)`` and ``stop``, any
    object with ``is_set()`` (an event, or a flag held by a Ray actor)."""

    report: ProgressFn | None = None
    stop: Any = None

    def progress(self, done: int, amount: int) -> None:
        if self.report is not None:
            self.report(done, amount)

    def stopping(self) -> bool:
        return bool(self.stop is not None and self.stop.is_set())


TaskFn = Callable[[Any, Channel], Any]


class Executor(Protocol):
    """Runs tasks; ``map`` yields one result per task, in task order.

    Each task gets a :class:`Channel` whose reports reach ``on_progress``; ``request_stop``
    sets every running task's ``stop``.
    """

    def map(
        self, fn: TaskFn, tasks: Sequence[Any], on_progress: ProgressFn | None = None
    ) -> Iterator[Any]: ...

    def request_stop(self) -> None: ...


_worker: Channel | None = None
"""A pool process's channel, made by its initializer from the pool's queue and event."""


def _init_worker(queue: Any, stop: Any) -> None:
    global _worker
    _worker = Channel(
        (lambda done, amount: queue.put((done, amount))) if queue is not None else None, stop
    )


def _in_worker(fn: TaskFn, task: Any) -> Any:
    return fn(task, _worker or Channel())


class LocalExecutor:
    """Local worker processes (forkserver: no inherited torch or signal state).

    With one worker the tasks run in this process. Used as a context manager, the pool
    outlives one ``map`` call, so its start-up (about 2 s of imports) is paid once.
    """

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._pool: ProcessPoolExecutor | None = None
        self._queue: Any = None
        self._stop: Any = threading.Event()

    def __enter__(self) -> LocalExecutor:
        if self.workers > 1 and self._pool is None:
            ctx = get_context("forkserver")
            self._queue, self._stop = ctx.Queue(), ctx.Event()
            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=ctx,
                initializer=_init_worker,
                initargs=(self._queue, self._stop),
            )
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def request_stop(self) -> None:
        self._stop.set()

    def map(
        self, fn: TaskFn, tasks: Sequence[Any], on_progress: ProgressFn | None = None
    ) -> Iterator[Any]:
        if self.workers == 1 or len(tasks) == 1:
            channel = Channel(on_progress, self._stop)
            return iter([fn(t, channel) for t in tasks])
        if self._pool is not None:
            return iter(self._map_pool(fn, tasks, on_progress))
        with self:
            return iter(self._map_pool(fn, tasks, on_progress))

    def _map_pool(
        self, fn: TaskFn, tasks: Sequence[Any], on_progress: ProgressFn | None
    ) -> list[Any]:
        import queue

        assert self._pool is not None
        done = threading.Event()

        def drain(timeout: float) -> bool:
            try:
                d, n = self._queue.get(timeout=timeout)
            except queue.Empty:
                return False
            if on_progress:
                on_progress(d, n)
            return True

        def pump() -> None:
            while not done.is_set():
                drain(0.05)

        pumper = threading.Thread(target=pump, daemon=True)
        pumper.start()
        try:
            results = list(self._pool.map(partial(_in_worker, fn), tasks))
        finally:
            done.set()
            pumper.join()
            while drain(0.1):  # what the workers reported last
                pass
        return results
