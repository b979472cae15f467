"""The ``process`` backend: explanations computed in child processes, fed over pipes
that the event loop watches (and the base of the ``hybrid`` backend).

A compute process that dies (killed, out of memory, a crash in native code) is replaced.
Its job is computed once more, by another process or, in ``hybrid``, by the event loop:
a job is a pure function of the analysis and its arguments, so the second attempt gives
the answer the first would have. A job lost twice, or one waiting when no process can be
started, fails with :class:`ComputeUnavailable`, which the routes answer with 503 and
``Retry-After``. Every process has its own pipe and at most ``depth`` jobs in flight,
which it answers in order, echoing each job's sequence number, so a reply can only
settle the job it answers. A process that computes one job longer than ``job_timeout``
is taken for hung (a deadlock, a stopped process) and handled as one that died; every
job it held is computed again.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import logging
import math
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import cast

import scipy.linalg  # noqa: F401  (loads the BLAS that single_threaded_blas limits)
from threadpoolctl import threadpool_limits

from infra.heap import freeze_loaded
from service.analysis import Analysis
from service.compute.protocol import BackendHealth, ComputeError, ComputeUnavailable, Mode
from service.compute.queue import Job, Queue, settle
from service.jobs import JOBS

log = logging.getLogger(__name__)


def _child(conn: Connection, folder: str) -> None:
    """The compute process: load the analysis, then answer jobs until told to stop. It
    never imports torch (about 195 MB resident): the networks are numpy
    (:mod:`recorder.qnet`), and ``tests/service/test_backends.py`` checks it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent stops us on Ctrl-C
    try:
        analysis = Analysis(folder, verify=False)  # the parent verified the files
        single_threaded_blas()
    except Exception as e:
        conn.send(("failed", f"{type(e).__name__}: {e}"))
        return
    freeze_loaded()  # no full collection walks the loaded analysis again
    conn.send(("ready", analysis.analysis_id))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        if msg is None:
            return
        seq, kind, args = msg
        try:
            conn.send((seq, "ok", JOBS[kind](analysis, *args)))
        except Exception as e:
            conn.send((seq, "error", f"{type(e).__name__}: {e}"))
        analysis.trim()  # the store's pages beyond a budget, given back


class _Worker:
    """One compute process, its slot, and the jobs sent to it, oldest first (the one it
    is computing, then those waiting in its pipe)."""

    def __init__(self, slot: int, proc: BaseProcess, conn: Connection) -> None:
        self.slot, self.proc, self.conn = slot, proc, conn
        self.inflight: collections.deque[tuple[int, Job]] = collections.deque()
        self.watchdog: asyncio.TimerHandle | None = None
        """Fires if the oldest job takes longer than the backend's ``job_timeout``."""

    def stop_watch(self) -> None:
        if self.watchdog is not None:
            self.watchdog.cancel()
            self.watchdog = None

    def done(self) -> tuple[int, Job]:
        """The oldest job, now answered."""
        self.stop_watch()
        return self.inflight.popleft()

    def lost(self) -> list[tuple[int, Job]]:
        """Every job sent, now lost with the process."""
        self.stop_watch()
        held, self.inflight = list(self.inflight), collections.deque()
        return held


def _watch(
    loop: asyncio.AbstractEventLoop, conn: Connection, callback: Callable[..., None], *args: object
) -> None:
    """Call ``callback(*args)`` when ``conn`` has a message, and keep ``conn`` blocking.

    uvloop's ``add_reader`` makes the socket non-blocking, and a ``Connection`` cannot
    read a message in parts: a reply larger than the socket's buffer then fails halfway
    with ``BlockingIOError`` (measured under load: a healthy process taken for dead).
    Once the first bytes are there, the rest follows at once, so a blocking read is brief.
    """
    loop.add_reader(conn.fileno(), callback, *args)
    os.set_blocking(conn.fileno(), True)


def _stop(proc: BaseProcess, conn: Connection) -> None:
    if proc.is_alive():
        proc.kill()
    proc.join(timeout=5)
    conn.close()


class ProcessCompute:
    """Computes in child processes, fed over pipes that the event loop watches.

    With ``workers`` processes, a new batch goes to whichever is idle, so the compute can
    use both cores when the event loop leaves one free.
    """

    needs_process = True
    """Jobs cannot run without a compute process (the hybrid backend's loop can)."""
    process_share = 1.0
    """The share of the waiting single-state jobs that a process takes as one job."""
    depth = 1
    """Jobs a process may hold at once: the one it computes, and the rest waiting in its
    pipe (only :data:`~service.compute.queue.LIGHT` ones). With two, it starts the next
    the moment it has answered, without waiting for the event loop to read the answer."""

    def __init__(
        self,
        folder: Path,
        workers: int = 2,
        start_timeout: float = 300.0,
        job_timeout: float = 300.0,
    ) -> None:
        self.folder = Path(folder)
        self.n_workers = max(1, workers)
        self.start_timeout = start_timeout
        self.job_timeout = job_timeout
        """Seconds one job may take in a process before the process is taken for hung."""
        self.retry_after = 1
        """Seconds the processes took to start, rounded up: the ``Retry-After`` of a 503."""
        self._q = Queue()
        self._workers: list[_Worker] = []
        self._respawns: dict[int, asyncio.Task[None]] = {}
        self._seq = itertools.count()
        self._running = False
        self._retry_at = 0.0
        self.restarts = 0
        """Compute processes lost (died or hung) since the service started."""
        self._ctx = mp.get_context("spawn")  # a fresh interpreter: no inherited locks

    def _launch(self, slot: int) -> tuple[BaseProcess, Connection]:
        conn, child = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_child,
            args=(child, str(self.folder)),
            name=f"shapdrive-compute-{slot}",
            daemon=True,
        )
        proc.start()
        child.close()
        return proc, conn

    async def _ready(self, slot: int, proc: BaseProcess, conn: Connection) -> _Worker:
        """The launched process once it has loaded the analysis; killed if it does not."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()

        def readable() -> None:
            loop.remove_reader(conn.fileno())
            try:
                fut.set_result(conn.recv())
            except Exception as e:
                fut.set_exception(e)

        _watch(loop, conn, readable)
        try:
            status, detail = await asyncio.wait_for(fut, self.start_timeout)
            if status != "ready":
                raise ComputeError(f"the compute process could not load the analysis: {detail}")
        except BaseException as e:
            with contextlib.suppress(OSError, ValueError):
                loop.remove_reader(conn.fileno())
            _stop(proc, conn)
            if isinstance(e, TimeoutError):  # before OSError, of which it is one
                raise ComputeError(
                    f"the compute process did not load the analysis in {self.start_timeout:g} s"
                ) from None
            if isinstance(e, EOFError | OSError):
                raise ComputeError(
                    f"the compute process exited while loading the analysis "
                    f"(exit code {proc.exitcode})"
                ) from None
            raise
        return _Worker(slot, proc, conn)

    def _add(self, w: _Worker) -> None:
        self._workers.append(w)
        _watch(asyncio.get_running_loop(), w.conn, self._on_reply, w)

    async def start(self) -> None:
        self._running = True
        t0 = time.monotonic()
        launched = [(slot, *self._launch(slot)) for slot in range(self.n_workers)]
        ready = await asyncio.gather(
            *(self._ready(*one) for one in launched), return_exceptions=True
        )
        failed = [r for r in ready if isinstance(r, BaseException)]
        if failed:
            self._running = False
            for w in ready:
                if isinstance(w, _Worker):
                    _stop(w.proc, w.conn)
            raise failed[0]
        for w in ready:
            if isinstance(w, _Worker):  # every one, past the check above
                self._add(w)
        self.retry_after = max(1, math.ceil(time.monotonic() - t0))
        log.info("%d compute processes ready", len(self._workers))

    async def close(self) -> None:
        self._running = False
        for task in self._respawns.values():
            task.cancel()
        await asyncio.gather(*self._respawns.values(), return_exceptions=True)
        loop = asyncio.get_running_loop()
        for w in self._workers:
            try:
                loop.remove_reader(w.conn.fileno())
                w.conn.send(None)
            except (OSError, ValueError):
                pass
        error = ComputeError("the service is shutting down")
        for w in self._workers:
            w.proc.join(timeout=5)
            if w.proc.is_alive():
                w.proc.kill()
            w.conn.close()
            for _, held in w.lost():
                settle(held, error)
        self._workers = []
        self._fail_queue(error)

    mode: Mode = "process"

    def health(self) -> BackendHealth:
        """The compute processes up, of those expected, and the losses so far."""
        return {
            "mode": self.mode,
            "processes": len(self._workers),
            "expected": self.n_workers,
            "restarts": self.restarts,
        }

    def _unavailable(self, why: str) -> ComputeUnavailable:
        now = asyncio.get_running_loop().time()
        return ComputeUnavailable(why, max(self.retry_after, math.ceil(self._retry_at - now)))

    def _revive(self) -> None:
        """Start replacements again for slots whose last start failed, at most once every
        ``retry_after`` seconds, and only when a request needs them (no restart loop for
        an analysis that cannot load)."""
        if not self._running or asyncio.get_running_loop().time() < self._retry_at:
            return
        taken = {w.slot for w in self._workers} | set(self._respawns)
        for slot in range(self.n_workers):
            if slot not in taken:
                self._respawn(slot, None)

    async def submit(self, kind: str, *args: object) -> bytes:
        if not self._running:
            raise ComputeError("the compute process is not running")
        self._revive()
        if not self._workers and not self._respawns:
            raise self._unavailable("no compute process is running; it could not be restarted")
        fut = asyncio.get_running_loop().create_future()
        self._q.add(kind, args, fut)
        self._dispatch()
        return cast(bytes, await fut)

    def _kick(self) -> None:
        """Give queued jobs to whatever can compute them now."""
        self._dispatch()

    def _dispatch(self) -> None:
        for w in list(self._workers):
            while w in self._workers and len(w.inflight) < self.depth:
                # behind a job, only one that cannot fill the pipe
                job = self._q.next(self.process_share, light=bool(w.inflight))
                if job is None:
                    break
                seq = next(self._seq)
                try:
                    w.conn.send((seq, job.kind, job.args))
                except (OSError, ValueError):
                    self._q.others.insert(0, job)  # never computed: the next process takes it
                    self._lost(w, "its pipe is closed")
                    break
                w.inflight.append((seq, job))
                if len(w.inflight) == 1:
                    self._watch_oldest(w)

    def _watch_oldest(self, w: _Worker) -> None:
        """The watchdog on the oldest job, from now: the process starts it once it has
        answered the one before."""
        seq = w.inflight[0][0]
        w.watchdog = asyncio.get_running_loop().call_later(self.job_timeout, self._overdue, w, seq)

    def _overdue(self, w: _Worker, seq: int) -> None:
        if w in self._workers and w.inflight and w.inflight[0][0] == seq:
            self._lost(w, f"it held one job for over {self.job_timeout:g} s (hung)")

    def _on_reply(self, w: _Worker) -> None:
        try:
            seq, status, payload = w.conn.recv()
        except (EOFError, OSError):
            self._lost(w, "it exited")
            return
        except Exception as e:  # a reply that cannot be read cannot be trusted either
            self._lost(w, f"its reply could not be read ({type(e).__name__}: {e})")
            return
        if not w.inflight or w.inflight[0][0] != seq:
            self._lost(w, f"it answered job {seq}, which it was not computing")
            return
        job = w.done()[1]
        if w.inflight:
            self._watch_oldest(w)
        settle(job, payload if status == "ok" else ComputeError(payload))
        self._dispatch()

    def _lost(self, w: _Worker, why: str) -> None:
        """A process that is gone, or cannot be trusted: stop it, recompute its job once
        (or fail it, if this is its second loss), and start a replacement."""
        loop = asyncio.get_running_loop()
        with contextlib.suppress(OSError, ValueError):
            loop.remove_reader(w.conn.fileno())
        self._workers.remove(w)
        self.restarts += 1
        if w.proc.is_alive():
            w.proc.kill()
        w.conn.close()
        held = [job for _, job in w.lost() if job.waited_for()]
        again = []
        for job in held:
            job.lost += 1
            if job.lost > 1:
                settle(
                    job,
                    self._unavailable("two compute processes were lost computing this request"),
                )
            else:
                again.append(job)
        self._q.others[:0] = again  # first, in the order they were sent
        if not held:
            what = "it held no job"
        elif len(again) == len(held):
            what = "recomputing its job" if len(held) == 1 else f"recomputing {len(held)} jobs"
        elif again:
            what = f"recomputing {len(again)} of its {len(held)} jobs, failing those lost twice"
        else:
            what = "failing its job, lost twice"
        log.warning(
            "compute process %s (pid %s) lost: %s; %s, starting a replacement",
            w.proc.name,
            w.proc.pid,
            why,
            what,
        )
        if self._running:
            self._respawn(w.slot, w.proc)
        loop.call_soon(self._kick)

    def _respawn(self, slot: int, old: BaseProcess | None) -> None:
        if slot not in self._respawns:
            task = asyncio.get_running_loop().create_task(self._replace(slot, old))
            self._respawns[slot] = task

    async def _replace(self, slot: int, old: BaseProcess | None) -> None:
        loop = asyncio.get_running_loop()
        try:
            if old is not None:  # reap it, for its exit code
                await loop.run_in_executor(None, old.join, 5)
            w = await self._ready(slot, *self._launch(slot))
        except Exception as e:  # ComputeError, or OSError from starting a process
            log.error("compute process %d could not be restarted: %s", slot, e)
            self._retry_at = loop.time() + self.retry_after
            others = [s for s in self._respawns if s != slot]
            if self.needs_process and not self._workers and not others:
                self._fail_queue(
                    self._unavailable(f"the compute process could not be restarted: {e}")
                )
            return
        finally:
            self._respawns.pop(slot, None)
        if not self._running:
            _stop(w.proc, w.conn)
            return
        self._add(w)
        log.warning(
            "compute process %s restarted as pid %s (the one before exited with code %s)",
            w.proc.name,
            w.proc.pid,
            None if old is None else old.exitcode,
        )
        self._kick()

    def _fail_queue(self, error: Exception) -> None:
        while (job := self._q.next()) is not None:
            settle(job, error)


def single_threaded_blas() -> None:
    """One BLAS thread in a compute process: the exact SHAP kernel calls BLAS on one
    coalition at a time, too little work to share, and a second thread per process would
    only take the other core from the event loop. (The BLAS must be loaded for the limit
    to reach it, hence the import of :mod:`scipy.linalg` above.)"""
    threadpool_limits(1, user_api="blas")
