"""The recorded drives and their steps, as the step store (:mod:`analyzer.step_store`)
maps them: ``GET /drives/{id}`` and its scene, outcomes and timeline, and the row of a
recorded step for ``POST /explain``.

The arrays are read-only views of the memory-mapped store, shared by every process
through the page cache; a recorded step is found by binary search in its drive's rows,
and a process gives the pages it mapped back past a budget (:meth:`DriveCatalogue.trim`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from analyzer.artefacts import recorded_ranges
from analyzer.step_store import DriveIndex, StepStore, open_store
from analyzer.timeline import ensure_timeline
from infra.ids import validate_id
from infra.jsontypes import JsonObject
from service.artefacts import AnalysisError, Artefacts
from service.outcomes import Outcomes
from service.page_budget import PageBudget
from service.scene import drive_scene

if TYPE_CHECKING:
    import pyarrow as pa

STEPS_PAGE = 1000
"""Steps a ``GET /drives/{id}`` (or ``/scene``) page holds unless asked for fewer or more."""
MAX_STEPS_PAGE = 10_000
"""The most steps one ``GET /drives/{id}`` (or ``/scene``) page holds."""


class NotFound(LookupError):
    """An unknown drive or step."""


@dataclass(frozen=True)
class DriveCatalogue:
    """The drives of one analysis and every recorded step's values."""

    artefacts: Artefacts
    mapped: StepStore
    outcomes: Outcomes
    recorded_ranges: dict[str, tuple[float, float]]
    """Each feature's (min, max) over the recorded steps [unit]."""
    pages: PageBudget
    """The store's mapped pages of this process (:meth:`trim`)."""

    @property
    def steps(self) -> pa.Table:
        """The steps table (pyarrow, one chunk a column), row-aligned with the arrays."""
        return self.mapped.table

    @property
    def x(self) -> np.ndarray:
        """(n, M) the recorded states."""
        return self.mapped.x

    @property
    def q(self) -> np.ndarray:
        """(n, A) the recorded action scores."""
        return self.mapped.q

    @property
    def phi(self) -> np.ndarray:
        """(n, A, M) the analyzer's SHAP values [score]."""
        return self.mapped.phi

    @property
    def se(self) -> np.ndarray | None:
        """(n, A, M) the sampled values' standard errors [score], None where exact."""
        return self.mapped.se

    @property
    def group_phi(self) -> np.ndarray | None:
        """(n, A, G) the groups' values [score], None without groups."""
        return self.mapped.group_phi

    @property
    def drive_rows(self) -> DriveIndex:
        """Each drive's rows, a range (the rows of a drive are contiguous)."""
        return self.mapped.drive_rows

    @property
    def first_drive(self) -> str | None:
        return self.mapped.drive_rows.first()

    @property
    def constant(self) -> dict[str, float]:
        """Features that never vary in the recording, and their one value."""
        return {f: lo for f, (lo, hi) in self.recorded_ranges.items() if lo == hi}

    def trim(self) -> bool:
        """Give back this process' mapped pages of the step store past the budget
        (:class:`service.page_budget.PageBudget`): called after each request and job, it
        bounds the resident set at any number of steps; whether it gave them back."""
        return self.pages.trim()

    def known(self, drive: str) -> None:
        """:class:`NotFound` unless ``drive`` is a valid id of a recorded drive."""
        validate_id(drive, "drive")
        if drive not in self.drive_rows:
            raise NotFound(f"unknown drive {drive!r}; GET /drives lists them")

    def recorded(self, drive: str, step: int) -> int:
        """The row of a recorded step; :class:`NotFound` if there is none."""
        validate_id(drive, "drive")
        row = self.mapped.find(drive, step)  # one search; which one missed: only on a miss
        if row is not None:
            return row
        self.known(drive)
        raise NotFound(
            f"drive {drive!r} has no step {step} (it has "
            f"{len(self.drive_rows[drive])} steps, from 0)"
        )

    def drive_and_step(self, row: int) -> tuple[str, int]:
        col = self.steps.column
        return col("drive")[row].as_py(), int(col("step")[row].as_py())

    def recorded_context(self, row: int) -> JsonObject:
        """What the recording says of row ``row``: time [s], action, reward, split."""
        col = self.steps.column
        return {
            "t": float(col("t")[row].as_py()),
            "action": col("action")[row].as_py(),
            "greedy": bool(col("greedy")[row].as_py()),
            "reward": float(col("reward")[row].as_py()),
            "collision": bool(col("collision")[row].as_py()),
            "split": col("split")[row].as_py(),
        }

    def drive_page(
        self, drive: str, cursor: int | None, limit: int
    ) -> tuple[Sequence[int], int | None]:
        """The rows of a page of drive ``drive``'s steps: ``limit`` of them from the first
        whose step is ``cursor`` or after it, and the step the next page starts at (None
        on the last)."""
        self.known(drive)
        rows = self.drive_rows[drive]
        first = 0
        if cursor is not None:
            steps = self.steps.column("step")
            lo, hi = rows[0], rows[-1] + 1  # the rows of a drive are contiguous
            first = int(np.searchsorted(steps.slice(lo, hi - lo).to_numpy(), cursor))
        page = rows[first : first + limit]
        more = first + limit < len(rows)
        nxt = int(self.steps.column("step")[rows[first + limit]].as_py()) if more else None
        return page, nxt

    def drive(self, drive: str, cursor: int | None = None, limit: int = STEPS_PAGE) -> JsonObject:
        """A page of the drive's steps (:meth:`drive_page`), with ``next_cursor``."""
        rows, nxt = self.drive_page(drive, cursor, limit)
        return {
            "id": drive,
            "base_values": dict(
                zip(self.artefacts.actions, self.artefacts.base.tolist(), strict=True)
            ),
            "total_steps": len(self.drive_rows[drive]),
            "steps": [self._step(r) for r in rows],
            "next_cursor": nxt,
        }

    def _step(self, r: int) -> JsonObject:
        """One step of a ``GET /drives/{id}`` page."""
        col = self.steps.column
        features, actions = self.artefacts.features, self.artefacts.actions
        scores = dict(zip(actions, self.q[r].tolist(), strict=True))
        return {
            "step": int(col("step")[r].as_py()),
            "t": float(col("t")[r].as_py()),
            "state": dict(zip(features, self.x[r].tolist(), strict=True)),
            "action": col("action")[r].as_py(),
            "scores": scores,
            "q_values": scores if self.artefacts.score_kind == "q" else None,
            "shap": {
                a: dict(zip(features, self.phi[r, k].tolist(), strict=True))
                for k, a in enumerate(actions)
            },
            "surrogate_action": col("surrogate_action")[r].as_py(),
            "reward": float(col("reward")[r].as_py()),
            "collision": bool(col("collision")[r].as_py()),
        }

    def scene(self, drive: str, cursor: int | None = None, limit: int = STEPS_PAGE) -> JsonObject:
        """The drive's vehicles at every step (``scene.parquet``), for the page's top-down
        view: ``steps[k]`` lists step k's boxes [m, rad], with each car's values where the
        recording names the vehicle in each row (:mod:`service.scene`). Empty where the env
        had no road. A page of ``limit`` steps from step ``cursor``; ``next_cursor`` starts
        the next."""
        self.known(drive)
        a = self.artefacts
        rows = a.manifest.vehicle_rows if a.vehicles_table else ()
        n = len(self.drive_rows[drive])
        return drive_scene(a.store, drive, n, a.actions, rows, cursor or 0, limit)

    def drive_outcomes(self, drive: str) -> JsonObject:
        """``GET /drives/{id}/outcomes``: the drive's crash (if it crashed), and at each
        branched step what every action would have led to and the outcome Shapley values;
        empty for a drive that was not branched."""
        self.known(drive)
        return {
            "id": drive,
            "players": list(self.outcomes.players),
            "crash": self.outcomes.crash(drive),
            "steps": list(self.outcomes.drive(drive)),
        }

    def step_outcomes(self, row: int) -> JsonObject | None:
        """The branch outcomes of a recorded row, or None if its step was not branched."""
        return self.outcomes.step(*self.drive_and_step(row))

    def timeline(self, drive: str) -> Path:
        """The drive's ``.rrd``, made from the Parquet if it is missing
        (:func:`analyzer.timeline.ensure_timeline`: cached, written atomically). The id is
        checked before any path is formed, and the path must stay inside the folder. This
        blocks for as long as the timeline takes to write: call it from a thread."""
        self.known(drive)
        return ensure_timeline(self.artefacts.store, drive)


def load_catalogue(artefacts: Artefacts) -> DriveCatalogue:
    """The analysis' step store, built (or rebuilt) first if need be, and its outcomes."""
    try:
        s = open_store(artefacts.store)
    except ValueError as e:
        raise AnalysisError(str(e)) from None
    m = artefacts.manifest
    ranges = m.recorded_ranges or recorded_ranges(artefacts.features, s.x)
    return DriveCatalogue(artefacts, s, Outcomes.load(artefacts.store), ranges, PageBudget(s))
