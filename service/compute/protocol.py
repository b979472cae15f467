"""What the app asks of a compute backend, and how a backend says it cannot answer.

The three backends (:mod:`service.compute.inline`, :mod:`service.compute.process`,
:mod:`service.compute.hybrid`) share no base class: they share this protocol, which is
all the routes, the lifespan and the metrics use.
"""

from __future__ import annotations

from typing import Literal, Protocol, TypedDict, runtime_checkable

JobKind = Literal["states", "recorded", "batch"]
"""What a request asks for, by :data:`service.jobs.JOBS`' names: one what-if state (its
``StateJob``), a recorded step, or a whole batch."""


Mode = Literal["hybrid", "process", "inline"]
"""Where explanations are computed (:mod:`service.compute`)."""


class BackendHealth(TypedDict):
    """A backend's state, as ``GET /healthz`` (its ``compute``, the API's
    :class:`service.schemas.ComputeHealth`) and the metrics report it."""

    mode: Mode
    processes: int
    """Compute processes up now."""
    expected: int
    """Compute processes there should be (0 inline)."""
    restarts: int
    """Compute processes lost (died or hung) and replaced since the start."""


@runtime_checkable
class Compute(Protocol):
    """A compute backend: started and closed by the app's lifespan, asked for JSON bytes
    by the routes, and asked how it is by ``/healthz`` and ``/metrics``."""

    async def start(self) -> None:
        """Start what the backend needs (its processes); raise ComputeError if it cannot."""

    async def close(self) -> None:
        """Stop it; jobs still waiting fail with ComputeError."""

    def health(self) -> BackendHealth:
        """Its processes up, of those expected, and the losses so far."""

    async def submit(self, kind: JobKind, *args: object) -> bytes:
        """The JSON answer of job ``kind`` on ``args`` (:data:`service.jobs.JOBS`); raise
        ComputeError (or ComputeUnavailable, with ``retry_after``) when it cannot."""


class ComputeError(RuntimeError):
    """The computation failed; the message says why."""

    retry_after: int | None = None
    """Seconds after which a retry may succeed; None when it would not help."""


class ComputeUnavailable(ComputeError):
    """No compute process could finish the job; one may be running again after
    ``retry_after`` seconds (about the time a process takes to start)."""

    def __init__(self, message: str, retry_after: int) -> None:
        super().__init__(message)
        self.retry_after = retry_after
