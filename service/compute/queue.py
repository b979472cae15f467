"""The jobs waiting for a backend, batched: single-state jobs that arrive while a
computation runs are sent together as the next one, everything else runs in turn.

Batching cannot change an answer: the explainer is batch-invariant (tested).
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass
from typing import cast

from service.analysis import Analysis
from service.jobs import JOBS, Answer, StateJob

Waiter = asyncio.Future[Answer]
"""A request waiting for its answer: bytes, or a list of them for an ``items`` job."""

MAX_STATES = 64
"""Most single-state jobs in one computation."""

LIGHT = frozenset({"states", "recorded"})
"""Kinds whose arguments are a few states at most, small enough to wait in a busy
process' pipe: a send that fills the pipe would block the event loop until the process
reads (a batch of 1,000 states is more than the pipe holds)."""


@dataclass(eq=False)
class Job:
    """One computation and the requests waiting for it."""

    kind: str
    args: tuple[object, ...]
    """The job function's arguments after the analysis (:data:`service.jobs.JOBS`)."""
    futures: list[Waiter]
    lost: int = 0
    """Times a compute process died holding it."""

    def waited_for(self) -> bool:
        return not all(f.done() for f in self.futures)


class Queue:
    """Single-state jobs wait here; everything else runs in turn, one at a time."""

    def __init__(self) -> None:
        self.states: list[tuple[StateJob, Waiter]] = []
        self.others: list[Job] = []
        self.busy = False

    def add(self, kind: str, args: tuple[object, ...], fut: Waiter) -> None:
        if kind == "states":
            self.states.append((cast(StateJob, args[0]), fut))  # a states job's one argument
        else:
            self.others.append(Job(kind, args, [fut]))

    def pending(self) -> int:
        return len(self.states) + len(self.others)

    def next(self, share: float = 1.0, light: bool = False) -> Job | None:
        """The next job: the oldest other job, else the oldest ``share`` of the waiting
        single-state jobs (at least one, at most :data:`MAX_STATES`) as one batch. With
        ``light``, None rather than a job whose arguments are not :data:`LIGHT`."""
        if self.others:
            if light and self.others[0].kind not in LIGHT:
                return None
            return self.others.pop(0)
        if self.states:
            n = min(MAX_STATES, max(1, math.ceil(share * len(self.states))))
            take, self.states = self.states[:n], self.states[n:]
            return Job("states", ([job for job, _ in take],), [f for _, f in take])
        return None


def settle(job: Job, result: Answer | BaseException) -> None:
    """Give each waiter its answer (a batched ``states`` job has one per waiter), or the
    exception to all of them."""
    if isinstance(result, BaseException):
        for f in job.futures:
            if not f.done():
                f.set_exception(result)
        return
    values: list[Answer] = [result]
    if job.kind == "states" and isinstance(result, list):
        values = list(result)
    for f, v in zip(job.futures, values, strict=True):
        if not f.done():
            f.set_result(v)


def run_here(analysis: Analysis, job: Job) -> Answer | Exception:
    """The job computed in this process: its result, or the exception every waiter
    learns of."""
    try:
        return JOBS[job.kind](analysis, *job.args)
    except Exception as e:
        return e
    finally:
        analysis.trim()
