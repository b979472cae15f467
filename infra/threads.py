"""Threads for the explainers: one BLAS thread while they compute, and a map over tasks on
our own threads. Imports nothing of the project."""

from __future__ import annotations

import contextlib
import functools
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import TYPE_CHECKING, ParamSpec, TypeVar

if TYPE_CHECKING:
    from threadpoolctl import LibController, ThreadpoolController, _ThreadpoolLimiter

P = ParamSpec("P")
R = TypeVar("R")
T = TypeVar("T")


@lru_cache(maxsize=1)
def _blas_controller() -> ThreadpoolController:
    """threadpoolctl's controller, made once (finding the libraries costs about 2 ms), after
    scipy's BLAS is loaded: numba's ``np.dot`` in the exact kernel calls scipy's OpenBLAS,
    numpy's GEMMs numpy's own, and the controller only sees libraries loaded before it."""
    # lazy: scipy takes a second to import, and only the explainers need the controller
    import scipy.linalg  # noqa: F401
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


_blas_lock = threading.Lock()
_blas_users = 0
_blas_limiter: _ThreadpoolLimiter | None = None


@lru_cache(maxsize=1)
def _blas_libs() -> tuple[LibController, ...]:
    """The BLAS libraries the controller found, whose thread counts a ctypes call reads."""
    return tuple(c for c in _blas_controller().lib_controllers if c.user_api == "blas")


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Every BLAS library on one thread while any explainer computes, whatever the
    process' settings (``OMP_NUM_THREADS``, threadpoolctl): OpenBLAS's 2-thread GEMM is not
    the same bits as its 1-thread one on every CPU (AMD EPYC, measured), so the kernels'
    GEMMs always run on one, and parallelism comes from our own threads over states,
    rounds and coalitions. Counted: concurrent explainers share one limit, and the
    process' own settings come back when the last one leaves. Where every BLAS already
    runs on one thread (the service's processes), nothing is set or restored: reading the
    counts costs about 1 µs, threadpoolctl's limit and restore 50 to 90 µs, 9% of one
    state's 0.65 ms explanation (measured on the sample's analysis)."""
    global _blas_users, _blas_limiter
    with _blas_lock:
        if _blas_users == 0 and any(lib.get_num_threads() != 1 for lib in _blas_libs()):
            _blas_limiter = _blas_controller().limit(limits=1, user_api="blas")
        _blas_users += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users -= 1
            if _blas_users == 0 and _blas_limiter is not None:
                _blas_limiter.restore_original_limits()
                _blas_limiter = None


def on_one_blas_thread(method: Callable[P, R]) -> Callable[P, R]:
    """A method whose whole body runs under :func:`one_blas_thread`."""

    @functools.wraps(method)
    def wrapped(*args: P.args, **kwargs: P.kwargs) -> R:
        with one_blas_thread():
            return method(*args, **kwargs)

    return wrapped


@contextlib.contextmanager
def run_tasks(fn: Callable[[T], R], tasks: Sequence[T], workers: int) -> Iterator[Iterator[R]]:
    """``map(fn, tasks)`` on one BLAS thread (:func:`one_blas_thread`), on ``workers``
    threads (the kernels release the GIL) when there is more than one task; results in
    task order."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(one_blas_thread())
        if workers > 1 and len(tasks) > 1:
            pool = stack.enter_context(ThreadPoolExecutor(workers))
            yield pool.map(fn, tasks)
        else:
            yield map(fn, tasks)
