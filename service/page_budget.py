"""How much of the step store a process keeps mapped (:class:`PageBudget`).

A fault maps a page's whole folio. The store is read a page at a time (``MADV_RANDOM``,
its written pages dropped from the cache: :mod:`analyzer.step_store`), but pages that
another reader cached in large folios map about 1.4 MB a random row touched, so a
long-running service that answers random rows would come to count much of the store in
each process' resident set. After each request and job the process looks at its resident
file-backed pages and, past a budget, gives the store's back to the page cache
(:meth:`analyzer.step_store.StepStore.release`).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from analyzer.step_store import StepStore

TRIM_BYTES = 32 << 20
"""Mapped pages of the step store a process keeps before they are given back (a
/dependence answer of 5,000 points at 10M steps mapped about 1.4 GB in one go). The
budget is what a process at 10M steps holds beyond one at 100k: at 64 MB it was 48 of a
10M compute process' 316 MB (1.19x the 100k one's), once torch no longer filled it."""
TRIM_EVERY = 4
"""Calls of :meth:`PageBudget.trim` per look at the process' resident pages."""
_PAGE = os.sysconf("SC_PAGE_SIZE")


def shared_bytes() -> int:
    """This process' resident file-backed (and shared) pages [bytes], from statm."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[2]) * _PAGE
    except (OSError, IndexError, ValueError):  # not Linux: nothing to measure
        return 0


class PageBudget:
    """The store's mapped pages of this process, held to :attr:`budget` above the level
    after loading; ``store`` None (the Parquet path) keeps nothing to give back."""

    def __init__(self, store: StepStore | None) -> None:
        self.store = store
        if store is not None:
            store.release()  # what loading read of the store (the summary's rows)
        self.level = shared_bytes()
        self.budget = TRIM_BYTES
        """[bytes]"""
        self.calls = 0
        self.trimmed = 0
        """Times the pages were given back."""

    def trim(self) -> bool:
        """Every :data:`TRIM_EVERY` th call, read ``/proc/self/statm`` (about 20 µs) and give
        the store's pages back if they are past the budget; whether it gave them back."""
        if self.store is None:
            return False
        self.calls += 1
        if self.calls % TRIM_EVERY or shared_bytes() - self.level < self.budget:
            return False
        self.store.release()
        self.level = shared_bytes()  # what stays is the process' own: the next level
        self.trimmed += 1
        return True
