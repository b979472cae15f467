"""Ray as the executor: one place that starts or joins Ray, tasks with a channel back
(:class:`RayExecutor`), and a plain ordered task map.

``connect(None)`` starts a local Ray on this machine's cores; ``connect("HOST:PORT")``
(or ``"auto"``) joins a cluster made with ``ray start --head`` / ``ray start --address``.
Every node needs shapdrive installed in the same Python, and the input and output paths
must be ones every node sees (a shared filesystem): a session task writes its MCAP file
where the driver asked, on whatever node it runs.

A task on Ray is the same task as a local one: it gets its :class:`infra.executors.Channel`
as an argument (the recorder's sessions run unchanged inside the task: the same drives, ids
and bytes). A task whose worker dies is retried by Ray from its start (a recording session
rewrites its ``.part``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from infra.executors import Channel

log = logging.getLogger(__name__)

TASK_RETRIES = 3
"""Ray re-runs a task (or a call on an actor) whose worker process died this many times."""


def connect(address: str | None = None) -> dict[str, float]:
    """Start (``address`` None) or join a Ray cluster once per process; returns the
    cluster's resources. Raises a clear error if the address does not answer."""
    import ray

    if not ray.is_initialized():
        kw: dict[str, Any] = {
            "include_dashboard": False,
            "logging_level": logging.WARNING,
            "log_to_driver": False,
            "configure_logging": False,
        }
        if address is None:
            kw["num_cpus"] = os.cpu_count() or 1
        else:
            _probe(address)
            kw["address"] = address
        try:
            ray.init(**kw)
        except ConnectionError as e:
            raise ConnectionError(
                f"no Ray cluster answers at --ray-address {address}: {e}. Start one with "
                "`ray start --head` (and `ray start --address HEAD:6379` on the other nodes), "
                "or leave --ray-address out for a local Ray"
            ) from None
    return dict(ray.cluster_resources())


def _probe(address: str, timeout: float = 3.0) -> None:
    """Fail in seconds, not minutes, when nothing listens at ``HOST:PORT`` (Ray itself
    retries its connection for about two minutes). ``auto`` and ``ray://`` are left to
    Ray."""
    import socket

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
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))


class _PolledFlag:
    """A stop flag held by a Ray actor, read at most every ``period`` seconds: the session
    loop asks once a step, and an actor call costs about a millisecond."""

    def __init__(self, actor: Any, period: float = 0.5) -> None:
        self.actor, self.period = actor, period
        self._last, self._value = 0.0, False

    def is_set(self) -> bool:
        import ray

        now = time.monotonic()
        if not self._value and now - self._last > self.period:
            self._last = now
            self._value = bool(ray.get(self.actor.is_set.remote()))
        return self._value


def _flag_actor() -> Any:
    import ray

    @ray.remote(num_cpus=0)
    class Flag:
        def __init__(self) -> None:
            self.value = False

        def set(self) -> None:
            self.value = True

        def is_set(self) -> bool:
            return self.value

    return Flag.remote()


def _run_session(fn: Callable[[Any, Channel], Any], task: Any, queue: Any, flag: Any) -> Any:
    """Inside a Ray worker: the task's channel (reports through the queue actor, stops on
    the flag actor), then the task itself."""
    report = (lambda done, amount: queue.put((done, amount))) if queue is not None else None
    return fn(task, Channel(report, _PolledFlag(flag)))


class RayExecutor:
    """Tasks on Ray, one Ray task each (an :class:`infra.executors.Executor`).

    Each task takes one CPU; results are yielded in the order the tasks were given, so a
    Ray recording lists its files like a local one.
    """

    def __init__(self, address: str | None = None) -> None:
        self.address = address
        self._flag: Any = None

    def request_stop(self) -> None:
        if self._flag is not None:
            self._flag.set.remote()

    def map(
        self,
        fn: Callable[[Any, Channel], Any],
        tasks: Sequence[Any],
        on_progress: Callable[[int, int], None] | None = None,
    ) -> Iterator[Any]:
        import ray
        from ray.util.queue import Empty, Queue

        connect(self.address)
        queue = Queue(actor_options={"num_cpus": 0})
        self._flag = _flag_actor()
        remote = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_run_session)
        refs = [remote.remote(fn, t, queue, self._flag) for t in tasks]
        done = threading.Event()

        def pump() -> None:
            while True:
                try:
                    item = queue.get(timeout=0.1)
                except Empty:
                    if done.is_set():
                        return
                    continue
                if on_progress:
                    on_progress(*item)

        pumper = threading.Thread(target=pump, daemon=True)
        pumper.start()
        try:
            results = ray.get(refs)
        finally:
            done.set()
            pumper.join()
            ray.kill(queue.actor)
            ray.kill(self._flag)
            self._flag = None
        return iter(results)


def _call(fn: Callable[[Any], Any], item: Any) -> Any:
    return fn(item)


def task_map(
    fn: Callable[..., Any],
    items: Sequence[Any],
    *,
    num_cpus: float = 1,
    on_result: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``[fn(item) for item in items]`` as Ray tasks, in order, retried on a worker's death;
    ``on_result`` is called as each finishes (in any order)."""
    import ray

    remote = ray.remote(num_cpus=num_cpus, max_retries=TASK_RETRIES)(_call)
    fn_ref = ray.put(fn)
    refs = [remote.remote(fn_ref, item) for item in items]
    index = {r: i for i, r in enumerate(refs)}
    out: list[Any] = [None] * len(refs)
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for r in ready:
            out[index[r]] = ray.get(r)
            if on_result:
                on_result(out[index[r]])
    return out


__all__ = ["RayExecutor", "cluster_cpus", "connect", "task_map"]
