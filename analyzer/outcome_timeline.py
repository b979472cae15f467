"""What each action would have led to, on a drive's Rerun timeline (:mod:`analyzer.timeline`):
the outcomes stage's branches ``B(t, a)`` as series over the branched steps, and the
crash's critical decision as markers and text, on the same ``step`` and ``sim_time`` axes
as the Q-values.

Entities: ``outcomes/return_to_go/<Action>``, ``outcomes/crashed/<Action>`` (1 = the
branch crashes) and ``outcomes/min_gap/<Action>`` (where the scenario has a leader);
``outcomes/return_to_go/critical`` and ``.../crash``, points on the recorded action's
return-to-go at the critical step and the crash; ``outcomes/critical``, their text.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Literal, TypeAlias

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from analyzer.colors import action_colors

if TYPE_CHECKING:
    import rerun as rr  # slow to import: at run time only where a timeline is drawn

SERIES = ("return_to_go", "crashed", "min_gap")
"""The columns of ``outcomes.parquet`` logged per action."""

MARKS: dict[str, tuple[tuple[int, int, int], Literal["diamond", "cross"]]] = {
    "critical": ((20, 20, 20), "diamond"),
    "crash": ((220, 0, 0), "cross"),
}
"""The markers' colour and shape on the return-to-go plot."""


def of_drive(table: pa.Table | None, drive: str) -> pa.Table | None:
    """``table``'s rows of ``drive``, by step where it has steps; None if it has none."""
    if table is None or table.num_rows == 0:
        return None
    rows = table.filter(pc.equal(table.column("drive"), drive))
    if rows.num_rows == 0:
        return None
    return rows.sort_by("step") if "step" in rows.column_names else rows


Index: TypeAlias = "Callable[[Sequence[int]], list[rr.TimeColumn]]"
"""The ``step`` and ``sim_time`` index columns of some recorded steps."""


def _indexer(step: np.ndarray, t: np.ndarray) -> Index:
    """An :data:`Index` over the drive's recorded ``step`` and ``t`` [s] (0 s for a step
    the drive did not record)."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    t_of = dict(zip(step.tolist(), t.tolist(), strict=True))

    def index(at: Sequence[int]) -> list[rr.TimeColumn]:
        return [
            rr.TimeColumn("step", sequence=at),
            rr.TimeColumn("sim_time", duration=[t_of.get(s, 0.0) for s in at]),
        ]

    return index


# Any: pyarrow's to_pylist and as_py, untyped (pyarrow has no py.typed)
Columns: TypeAlias = dict[str, list[Any]]
"""An outcomes table's columns as Python lists (its values typed by the table's schema)."""
Row: TypeAlias = dict[str, Any]
"""A crashes table's row as Python values, by column."""


def _send_branches(
    rec: rr.RecordingStream, cols: Columns, actions: Sequence[str], index: Index
) -> dict[tuple[int, str], float]:
    """Each action's :data:`SERIES` over its branched steps; returns the return-to-go by
    (step, action), where the crash's markers sit."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    colors = action_colors(actions)
    rtg: dict[tuple[int, str], float] = {}
    for a in actions:
        rows = [i for i, x in enumerate(cols.get("action", [])) if x == a]
        for what in SERIES:
            kept = [i for i in rows if cols[what][i] is not None]
            if not kept:
                continue
            at = [int(cols["step"][i]) for i in kept]
            values = [float(cols[what][i]) for i in kept]
            if what == "return_to_go":
                rtg.update({(s, a): v for s, v in zip(at, values, strict=True)})
            entity = f"outcomes/{what}/{a}"
            style = (
                rr.SeriesPoints(colors=[colors[a]], names=[a], markers=["circle"])
                if what == "crashed"
                else rr.SeriesLines(colors=[colors[a]], names=[a])
            )
            rec.log(entity, style, static=True)
            rec.send_columns(entity, indexes=index(at), columns=rr.Scalars.columns(scalars=values))
    return rtg


def _send_marks(
    rec: rr.RecordingStream,
    c: Row,
    cols: Columns,
    rtg: dict[tuple[int, str], float],
    index: Index,
) -> None:
    """The critical step's and the crash's markers on the recorded action's return-to-go,
    where that step was branched."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    recorded = {
        int(s): a
        for s, a, r in zip(
            cols.get("step", []), cols.get("action", []), cols.get("recorded", []), strict=True
        )
        if r
    }
    for name, at in (("critical", c["critical_step"]), ("crash", int(c["crash_step"]))):
        value = None if at is None else rtg.get((int(at), recorded.get(int(at), "")))
        if value is None:  # not branched there (the drive did not replay)
            continue
        color, marker = MARKS[name]
        entity = f"outcomes/return_to_go/{name}"
        rec.log(
            entity,
            rr.SeriesPoints(colors=[color], names=[name], markers=[marker], marker_sizes=[8.0]),
            static=True,
        )
        rec.send_columns(
            entity, indexes=index([int(at)]), columns=rr.Scalars.columns(scalars=[value])
        )


def _send_crash_text(rec: rr.RecordingStream, c: Row, index: Index) -> None:
    """``outcomes/critical``: the critical decision (a warning) and the crash (an error)."""
    import rerun as rr  # slow to import: only where a timeline is drawn

    critical, crashed = c["critical_step"], int(c["crash_step"])
    text, levels, at = [], [], []
    if critical is not None:
        at.append(int(critical))
        text.append(
            f"critical decision: {c['chosen_action']} here leads to the crash after step "
            f"{crashed}; {', '.join(c['avoiding_actions'])} would avoid it"
        )
        levels.append("WARN")
    at.append(crashed)
    if c["replay_status"] != "exact":
        why = f"; no outcomes (replay: {c['replay_status']})"
    elif critical is None:
        why = "; no single other action at any step avoids it"
    else:
        why = ""
    text.append(f"crash after this step{why}")
    levels.append("ERROR")
    rec.send_columns(
        "outcomes/critical", indexes=index(at), columns=rr.TextLog.columns(text=text, level=levels)
    )


def send_outcomes(
    rec: rr.RecordingStream,
    branched: pa.Table | None,
    crash: pa.Table | None,
    actions: Sequence[str],
    step: np.ndarray,
    t: np.ndarray,
) -> None:
    """Log a drive's branches (``outcomes.parquet`` rows, or None where it has none) and
    its crash (its ``crashes.parquet`` row, or None) into ``rec``; ``step`` and ``t`` are
    the drive's recorded steps and times, to place the branched steps in sim time."""
    index = _indexer(step, t)
    cols: Columns = {}
    if branched is not None:
        cols = {c: branched.column(c).to_pylist() for c in branched.column_names}
    rtg = _send_branches(rec, cols, actions, index)
    if crash is None:
        return
    c = {k: crash.column(k)[0].as_py() for k in crash.column_names}
    _send_marks(rec, c, cols, rtg, index)
    _send_crash_text(rec, c, index)
