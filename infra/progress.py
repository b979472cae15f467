"""The command line's progress bars (tqdm, on stderr, so that stdout stays the result).

Library code reports progress through callbacks and logs; only the CLI draws bars, all of
them made here. tqdm is imported on first use, so that ``--help`` stays instant.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tqdm import tqdm


def bar(total: int, desc: str, unit: str) -> tqdm:
    """One bar of ``total`` ``unit``; a context manager that closes it."""
    from tqdm import tqdm  # lazy: start-up time (--help)

    return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, file=sys.stderr)


class StageBars:
    """``progress(stage, done, total)`` for a run of stages: a bar for each stage, made at
    its first report and closed when it reaches its total; the rest close with the run
    (``with StageBars(...) as progress:``), also when it fails."""

    def __init__(self, units: Mapping[str, str], default_unit: str) -> None:
        self.units = dict(units)
        """The unit of each stage's count, e.g. ``{"shap": "state"}``."""
        self.default_unit = default_unit
        self.bars: dict[str, tqdm] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        b = self.bars.get(stage)
        if b is None:
            b = self.bars[stage] = bar(total, stage, self.units.get(stage, self.default_unit))
        b.update(done - b.n)
        if done >= total:
            b.close()

    def close(self) -> None:
        for b in self.bars.values():
            b.close()

    def __enter__(self) -> StageBars:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
