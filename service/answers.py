"""Recorded steps' answers, kept as the bytes that were sent.

A recorded step's explanation with the analysis' own baseline and SE is fixed for the
analysis: the stored values, the forest's vote and rules, the counterfactuals. Made again
for each request it cost about 1 ms of a core (the 11 KB of JSON of a 25-feature network
only 16 us of it), and recorded steps at 16 connections had a p99 of 18 to 38 ms; kept,
6 to 8 ms (bench/explain_latency.py, the quickstart network). So the event loop keeps each
answer it sent, least recently used first out past a budget, and sends the same bytes.
"""

from __future__ import annotations

from collections import OrderedDict

ANSWER_BYTES = 32 << 20
"""Bytes of answers kept (as :data:`service.page_budget.TRIM_BYTES`, the other per-process
budget): about 2,500 steps of the 25-feature quickstart network (at most 13 KB each),
10,000 of the paper's 5-feature one."""

RecordedKey = tuple[int, str | None, bool]
"""(row, contrast action, counterfactual?) of a recorded step asked with the analysis'
baseline and SE: what its answer depends on."""


class AnswerCache:
    """Answers by key, least recently used first out once they hold over ``budget`` bytes."""

    def __init__(self, budget: int = ANSWER_BYTES) -> None:
        self.budget = budget
        """[bytes]"""
        self._kept: OrderedDict[RecordedKey, bytes] = OrderedDict()
        self.bytes = 0
        """[bytes] held now."""
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._kept)

    def get(self, key: RecordedKey) -> bytes | None:
        body = self._kept.get(key)
        if body is None:
            self.misses += 1
            return None
        self._kept.move_to_end(key)
        self.hits += 1
        return body

    def put(self, key: RecordedKey, body: bytes) -> None:
        """Keep ``body``; one larger than the whole budget is not kept."""
        if len(body) > self.budget:
            return
        old = self._kept.pop(key, None)
        if old is not None:
            self.bytes -= len(old)
        self._kept[key] = body
        self.bytes += len(body)
        while self.bytes > self.budget:
            _, gone = self._kept.popitem(last=False)
            self.bytes -= len(gone)
