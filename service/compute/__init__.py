"""Where explanations are computed: on the event loop (``inline``), in compute processes
(``process``), or both (``hybrid``, the default for ``shapdrive serve``).

Processes, not threads: a compute thread beside the event loop was measured to run far
below its standalone speed, because the Q-network's forward pass, the forest and the JSON
around the kernel take the GIL that the event loop holds while it parses HTTP. A process
has its own interpreter, so HTTP work and numerical work use the two cores without
waiting for each other (the service's figures are in BENCHMARKS.md).

Every backend batches (:mod:`service.compute.queue`): single-state jobs that arrive while
a computation runs are sent together as the next one, and an idle service starts at
once. Each is a :class:`Compute` (:mod:`service.compute.protocol`), the one interface the
app uses; :func:`make_compute` picks it by the settings' ``compute``. What happens when a
compute process dies is in :mod:`service.compute.process`.
"""

from __future__ import annotations

from pathlib import Path

from service.analysis import Analysis
from service.compute.hybrid import SPLIT_BATCH, HybridCompute
from service.compute.inline import InlineCompute
from service.compute.process import ProcessCompute, single_threaded_blas
from service.compute.protocol import (
    BackendHealth,
    Compute,
    ComputeError,
    ComputeUnavailable,
    JobKind,
)
from service.compute.queue import MAX_STATES

__all__ = [
    "MAX_STATES",
    "SPLIT_BATCH",
    "BackendHealth",
    "Compute",
    "ComputeError",
    "ComputeUnavailable",
    "HybridCompute",
    "InlineCompute",
    "JobKind",
    "ProcessCompute",
    "make_compute",
    "single_threaded_blas",
]


def make_compute(
    mode: str,
    analysis: Analysis,
    folder: Path,
    workers: int = 2,
    job_timeout: float = 300.0,
) -> Compute:
    """The backend for ``mode``; ``workers`` is the number of compute processes of the
    ``process`` backend (``hybrid`` has one, beside the event loop); ``job_timeout`` the
    seconds after which a process holding one job is taken for hung."""
    if mode == "inline":
        return InlineCompute(analysis)
    if mode == "hybrid":
        return HybridCompute(analysis, folder, job_timeout)
    if mode == "process":
        return ProcessCompute(folder, workers, job_timeout=job_timeout)
    raise ValueError(f"unknown compute mode {mode!r}; use 'hybrid', 'process' or 'inline'")
