"""What each action would have led to, as the service serves it: the outcomes stage's
three tables (``outcomes``, ``outcome_shap``, ``crashes``; :mod:`analyzer.pipeline.outcomes`),
read once through :class:`analyzer.artefacts.AnalysisFolder` and indexed by drive.

The tables are small next to the steps (the default branches only the crashed drives), so
they are held in memory like the steps, as Arrow columns with one ``[start, end)`` range
per drive, and a step's rows are found by bisection: ``POST /explain`` of a recorded step
reads no file. An analysis without outcomes (older, or ``--outcomes none``) serves empty
lists and nulls. Values are the Parquet's floats, unrounded.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from analyzer import artefacts as art
from analyzer.artefacts import AnalysisFolder
from analyzer.columns import (
    crash_shap_column,
    crash_shap_se_column,
    outcome_shap_column,
    outcome_shap_se_column,
)
from infra.jsontypes import JsonObject, JsonValue, as_int, as_str

BRANCH_FIELDS = tuple(name for name, _ in art.BRANCH_FIELDS)
"""What ``B(t, a)`` led to, per action, as ``outcomes.parquet`` holds it."""

CRASH_FIELDS = tuple(name for name, _ in art.CRASH_FIELDS)

if TYPE_CHECKING:
    import pyarrow as pa


class _ByDrive:
    """A table sorted (stably) by drive then step, with each drive's row range."""

    def __init__(self, table: pa.Table | None) -> None:
        if table is None or table.num_rows == 0:
            self.table, self.steps, self.ranges = None, np.zeros(0, np.int64), {}
            return
        self.table = table.sort_by([("drive", "ascending"), ("step", "ascending")])
        self.steps = self.table.column("step").to_numpy().astype(np.int64)
        drives = np.asarray(self.table.column("drive").to_pylist(), dtype=object)
        starts = np.concatenate([[0], np.flatnonzero(drives[1:] != drives[:-1]) + 1])
        ends = np.concatenate([starts[1:], [len(drives)]])
        self.ranges = {str(drives[a]): (int(a), int(b)) for a, b in zip(starts, ends, strict=True)}

    def rows(self, drive: str, step: int | None = None) -> tuple[int, int]:
        """``[start, end)`` of the drive's rows, or of one of its steps' (empty if none)."""
        a, b = self.ranges.get(drive, (0, 0))
        if step is None or a == b:
            return a, b
        lo = a + int(np.searchsorted(self.steps[a:b], step, side="left"))
        hi = a + int(np.searchsorted(self.steps[a:b], step, side="right"))
        return lo, hi

    def columns(self, a: int, b: int, names: Sequence[str]) -> dict[str, list[JsonValue]]:
        if self.table is None or a == b:
            return {n: [] for n in names}
        part = self.table.slice(a, b - a)
        return {n: part.column(n).to_pylist() for n in names}


def _number(v: JsonValue) -> JsonValue:
    """A JSON-safe number: a non-finite float (never written, but possible) is null."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _drive(crash: JsonObject) -> str:
    return as_str(crash["drive"], "crash drive")


class Outcomes:
    """An analysis' branch outcomes, outcome Shapley values and crashes, by drive."""

    def __init__(
        self,
        actions: Sequence[str],
        players: Sequence[str],
        outcomes: pa.Table | None,
        shapley: pa.Table | None,
        crashes: pa.Table | None,
    ) -> None:
        self.actions = tuple(actions)
        self.branches = _ByDrive(outcomes)
        self.shapley = _ByDrive(shapley)
        names = set(shapley.column_names) if shapley is not None else set()
        self.players = tuple(p for p in players if outcome_shap_column(p) in names)
        self.sampled = bool(self.players) and outcome_shap_se_column(self.players[0]) in names
        self.seen = {"action_seeing_none", "action_seeing_all"} <= names
        self._crashes: list[JsonObject] = []
        if crashes is not None:
            cols = {c: crashes.column(c).to_pylist() for c in CRASH_FIELDS}
            self._crashes = [{c: cols[c][i] for c in CRASH_FIELDS} for i in range(crashes.num_rows)]
            self._crashes.sort(key=_drive)
        self._crash_of = {_drive(c): c for c in self._crashes}

    @classmethod
    def load(cls, store: AnalysisFolder) -> Outcomes:
        m = store.manifest
        return cls(
            m.actions,
            m.outcome_players,
            store.read_outcomes(),
            store.read_outcome_shap(),
            store.read_crashes(),
        )

    @property
    def present(self) -> bool:
        """Whether the analysis branched any step."""
        return bool(self.branches.ranges)

    def crashes(self) -> list[JsonObject]:
        """Every crashed drive (``crashes.parquet``), by drive id."""
        return list(self._crashes)

    def crashes_page(
        self, cursor: str | None, limit: int
    ) -> tuple[int, list[JsonObject], str | None]:
        """How many crashed drives there are, ``limit`` of them from the first whose id is
        ``cursor`` or after it, and the id the next page starts at (None on the last)."""
        start = 0
        if cursor is not None:
            start = bisect.bisect_left(self._crashes, cursor, key=_drive)
        page = self._crashes[start : start + limit]
        more = start + limit < len(self._crashes)
        return len(self._crashes), page, _drive(self._crashes[start + limit]) if more else None

    def crash(self, drive: str) -> JsonObject | None:
        return self._crash_of.get(drive)

    def step(self, drive: str, step: int) -> JsonObject | None:
        """One branched step: ``{step, branches: {action: {...}}, shapley}``; None if the
        step was not branched."""
        a, b = self.branches.rows(drive, step)
        if a == b:
            return None
        return self._steps(drive, a, b)[0]

    def drive(self, drive: str) -> list[JsonObject]:
        """Every branched step of a drive, in step order (empty if none was)."""
        a, b = self.branches.rows(drive)
        return self._steps(drive, a, b) if a < b else []

    def _steps(self, drive: str, a: int, b: int) -> list[JsonObject]:
        cols = self.branches.columns(a, b, ("step", "action", *BRANCH_FIELDS))
        by_step: dict[int, JsonObject] = {}
        for i, (t, action) in enumerate(zip(cols["step"], cols["action"], strict=True)):
            row: JsonObject = {f: _number(cols[f][i]) for f in BRANCH_FIELDS}
            by_step.setdefault(as_int(t, "outcomes step"), {})[
                as_str(action, "outcomes action")
            ] = row
        first, last = min(by_step), max(by_step)
        sa, sb = self.shapley.rows(drive)
        lo = sa + int(np.searchsorted(self.shapley.steps[sa:sb], first, side="left"))
        hi = sa + int(np.searchsorted(self.shapley.steps[sa:sb], last, side="right"))
        shapley = self._shapley(lo, hi)
        order = {a: k for k, a in enumerate(self.actions)}
        return [
            {
                "step": t,
                "branches": dict(sorted(branches.items(), key=lambda kv: order.get(kv[0], 0))),
                "shapley": shapley.get(t),
            }
            for t, branches in sorted(by_step.items())
        ]

    def _shapley(self, a: int, b: int) -> dict[int, JsonObject]:
        """The outcome Shapley rows ``[a, b)`` of the shapley table, by step."""
        if a == b or not self.players:
            return {}
        ps = self.players
        names = ["step", *map(outcome_shap_column, ps), *map(crash_shap_column, ps)]
        if self.sampled:
            names += [*map(outcome_shap_se_column, ps), *map(crash_shap_se_column, ps)]
        if self.seen:
            names += ["action_seeing_none", "action_seeing_all"]
        cols = self.shapley.columns(a, b, names)

        def by_player(column: Callable[[str], str], i: int) -> JsonObject:
            return {p: _number(cols[column(p)][i]) for p in ps}

        out = {}
        for i, t in enumerate(cols["step"]):
            out[as_int(t, "outcome_shap step")] = {
                "outcome_shap": by_player(outcome_shap_column, i),
                "crash_shap": by_player(crash_shap_column, i),
                "outcome_shap_se": by_player(outcome_shap_se_column, i) if self.sampled else None,
                "crash_shap_se": by_player(crash_shap_se_column, i) if self.sampled else None,
                "action_seeing_none": cols["action_seeing_none"][i] if self.seen else None,
                "action_seeing_all": cols["action_seeing_all"][i] if self.seen else None,
            }
        return out
