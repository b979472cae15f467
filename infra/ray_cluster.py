"""Ray, the one wrapper: start or join Ray once (:func:`connect`), run jobs as Ray tasks
with a channel back (:meth:`RayCluster.map`, the Ray branch of
:meth:`infra.executors.Executor.map`), and stream items through a pool of actors
(:meth:`RayCluster.actor_map`).

``connect(None)`` starts a local Ray on this machine's cores; ``connect("HOST:PORT")``
(or ``"auto"``) joins a cluster made with ``ray start --head`` / ``ray start --address``.
Every node needs shapdrive installed in the same Python, and the input and output paths
must be ones every node sees (a shared filesystem): a session task writes its MCAP file
where the driver asked, on whatever node it runs.

A job on Ray is the same job as a local one: it gets its :class:`infra.executors.Channel`
as an argument (the recorder's sessions run unchanged inside the task: the same drives, ids
and bytes). A task whose worker dies is retried by Ray from its start (a recording session
rewrites its ``.part``), and an actor is restarted, so a retried item gives the same bits.

Ray is imported inside the functions that use it: it takes seconds to import, and only
``--executor ray`` needs it.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Generator, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any, TypeVar, cast

from infra.executors import Channel, Executor, JobFn, ProgressFn, ProgressPump, name_job

if TYPE_CHECKING:
    from ray import ObjectRef
    from ray._private.worker import RemoteFunction3
    from ray.actor import ActorClass, ActorHandle
    from ray.util.queue import Queue

log = logging.getLogger(__name__)

J = TypeVar("J")
R = TypeVar("R")
T = TypeVar("T")

TASK_RETRIES = 3
"""Ray re-runs a task (or a call on an actor) whose worker process died this many times."""


def connect(address: str | None = None) -> dict[str, float]:
    """Start (``address`` None) or join a Ray cluster once per process; returns the
    cluster's resources. Raises a clear error if the address does not answer."""
    import ray  # lazy: heavy, and only --executor ray needs it

    if not ray.is_initialized():
        if address is not None:
            _probe(address)
        try:
            ray.init(
                address=address,
                num_cpus=(os.cpu_count() or 1) if address is None else None,
                include_dashboard=False,
                logging_level=logging.WARNING,
                log_to_driver=False,
                configure_logging=False,
            )
        except ConnectionError as e:
            raise ConnectionError(
                f"no Ray cluster answers at --ray-address {address}: {e}. Start one with "
                "`ray start --head` (and `ray start --address HEAD:6379` on the other nodes), "
                "or leave --ray-address out for a local Ray"
            ) from None
    return _resources()


def _resources() -> dict[str, float]:
    import ray  # lazy: heavy, and only --executor ray needs it

    resources: dict[str, float] = ray.cluster_resources()  # type: ignore[no-untyped-call]
    return dict(resources)


def _probe(address: str, timeout: float = 3.0) -> None:
    """Fail in seconds, not minutes, when nothing listens at ``HOST:PORT`` (Ray itself
    retries its connection for about two minutes). ``auto`` and ``ray://`` are left to
    Ray."""
    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
    except OSError as e:
        raise ConnectionError(
            f"no Ray cluster answers at --ray-address {address} ({e.strerror or e}). Start "
            "one with `ray start --head --port 6379` (and `ray start --address HEAD:6379` on "
            "the other nodes), or leave --ray-address out for a local Ray"
        ) from None


def cluster_cpus() -> int:
    """The CPUs of the cluster Ray is connected to (at least 1)."""
    return max(1, int(_resources().get("CPU", 1)))


def alive_nodes() -> int:
    """The nodes of the cluster Ray is connected to that are alive."""
    import ray  # lazy: heavy, and only --executor ray needs it

    nodes: list[dict[str, object]] = ray.nodes()  # type: ignore[no-untyped-call]
    return sum(1 for n in nodes if n.get("Alive"))


class _PolledFlag:
    """A stop flag held by a Ray actor, read at most every ``period`` seconds: the session
    loop asks once a step, and an actor call costs about a millisecond."""

    def __init__(self, actor: ActorHandle[_Flag], period: float = 0.5) -> None:
        self.actor, self.period = actor, period
        self._last, self._value = 0.0, False

    def is_set(self) -> bool:
        import ray  # lazy: heavy, and only --executor ray needs it

        now = time.monotonic()
        if not self._value and now - self._last > self.period:
            self._last = now
            self._value = bool(ray.get(self.actor.is_set.remote()))
        return self._value


class _Flag:
    """A Ray actor holding one boolean: the stop every task of a ``map`` polls."""

    def __init__(self) -> None:
        self.value = False

    def set(self) -> None:
        self.value = True

    def is_set(self) -> bool:
        return self.value


def _run_job(fn: JobFn[J, R], job: J, queue: Queue | None, flag: ActorHandle[_Flag]) -> R:
    """Inside a Ray worker: the job's channel (reports through the queue actor, stops on
    the flag actor), then the job itself."""
    report = partial(_put, queue) if queue is not None else None
    return fn(job, Channel(report, _PolledFlag(flag)))


def _put(queue: Queue, done: int, amount: int) -> None:
    queue.put((done, amount))


def _get(queue: Queue, empty: type[Exception], timeout: float) -> tuple[int, int] | None:
    try:
        item: tuple[int, int] = queue.get(timeout=timeout)
    except empty:
        return None
    return item


class RayCluster:
    """Ray at ``address`` (None: a local Ray), joined on first use; the Ray branch of
    :class:`infra.executors.Executor`."""

    def __init__(self, address: str | None = None) -> None:
        self.address = address
        self._flag: ActorHandle[_Flag] | None = None

    def request_stop(self) -> None:
        """Set the stop flag of the running ``map``'s tasks."""
        if self._flag is not None:
            self._flag.set.remote()

    def map(
        self,
        fn: JobFn[J, R],
        jobs: Sequence[J],
        on_result: Callable[[R], None] | None = None,
        *,
        on_progress: ProgressFn | None = None,
    ) -> list[R]:
        """One Ray task (one CPU) a job, results in job order; ``on_result`` once a job,
        in job order, as the results arrive; reports reach ``on_progress``."""
        import ray  # lazy: heavy, and only --executor ray needs it
        from ray.util.queue import Empty, Queue

        connect(self.address)
        queue: Queue | None = (
            Queue(actor_options={"num_cpus": 0}) if on_progress is not None else None
        )
        flag = self._flag = _handle(ray.remote(num_cpus=0)(_Flag).remote())
        remote: RemoteFunction3[R, JobFn[J, R], J, Queue | None, ActorHandle[_Flag]] = ray.remote(
            num_cpus=1, max_retries=TASK_RETRIES
        )(_run_job)
        fn_ref = ray.put(fn)
        refs = [remote.remote(fn_ref, job, queue, flag) for job in jobs]
        get = partial(_get, queue, Empty) if queue is not None else _no_reports
        try:
            with ProgressPump(get, on_progress):
                return _gather(refs, jobs, on_result)
        finally:
            if queue is not None:
                ray.kill(_handle(queue.actor))
            ray.kill(flag)
            self._flag = None

    def actor_map(
        self, actor: type, args: Sequence[object], items: Sequence[object], method: str, actors: int
    ) -> Generator[Any, None, None]:  # Any: ray's ActorPool.map is untyped
        """``actor(*args).method(item)`` for every item, in item order, on a pool of
        ``actors`` Ray actors (one CPU each, restarted if their process dies; the ``args``
        are shipped once); at most one item per actor is in flight, so results do not pile
        up."""
        import ray  # lazy: heavy, and only --executor ray needs it
        from ray.util import ActorPool

        connect(self.address)
        cls: ActorClass[object] = ray.remote(
            num_cpus=1, max_restarts=TASK_RETRIES, max_task_retries=TASK_RETRIES
        )(actor)
        refs = [ray.put(a) for a in args]
        handles = [_handle(cls.remote(*refs)) for _ in range(actors)]
        try:
            pool = ActorPool(handles)
            yield from pool.map(lambda a, v: getattr(a, method).remote(v), list(items))
        finally:
            for h in handles:
                ray.kill(h)


def _handle(actor: ActorHandle[T] | type[T]) -> ActorHandle[T]:
    """A new actor's handle: ray types it as ``ActorHandle[T] | type[T]``, so that its
    methods type-check as ``T``'s."""
    return cast("ActorHandle[T]", actor)


def _no_reports(timeout: float) -> None:
    time.sleep(timeout)


def _gather(
    refs: list[ObjectRef[R]], jobs: Sequence[object], on_result: Callable[[R], None] | None
) -> list[R]:
    """The tasks' results in job order, handing each to ``on_result`` once every earlier
    one has been handed on."""
    import ray  # lazy: heavy, and only --executor ray needs it

    index = {r: i for i, r in enumerate(refs)}
    done: dict[int, R] = {}
    given, pending = 0, list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for r in ready:
            try:
                done[index[r]] = ray.get(r)
            except Exception as e:
                name_job(e, index[r], jobs)
                raise
        while given in done:
            if on_result is not None:
                on_result(done[given])
            given += 1
    return [done[i] for i in range(len(refs))]


class RayExecutor(Executor):
    """An :class:`infra.executors.Executor` whose jobs all go to Ray at ``address``."""

    def __init__(self, address: str | None = None) -> None:
        super().__init__(1, RayCluster(address))


__all__ = [
    "TASK_RETRIES",
    "RayCluster",
    "RayExecutor",
    "alive_nodes",
    "cluster_cpus",
    "connect",
]
