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

from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from analyzer.colors import action_colors

SERIES = ("return_to_go", "crashed", "min_gap")
"""The columns of ``outcomes.parquet`` logged per action."""

MARKS = {"critical": ((20, 20, 20), "diamond"), "crash": ((220, 0, 0), "cross")}
"""The markers' colour and shape on the return-to-go plot."""


def of_drive(table: pa.Table | None, drive: str) -> pa.Table | None:
    """``table``'s rows of ``drive``, by step where it has steps; None if it has none."""
    import pyarrow.compute as pc

    if table is None or table.num_rows == 0:
        return None
    rows = table.filter(pc.equal(table.column("drive"), drive))
    if rows.num_rows == 0:
        return None
    return rows.sort_by("step") if "step" in rows.column_names else rows


def send_outcomes(
    rec: Any,
    branched: pa.Table | None,
    crash: pa.Table | None,
    actions: Sequence[str],
    step: np.ndarray,
    t: np.ndarray,
) -> None:
    """Log a drive's branches (``outcomes.parquet`` rows, or None where it has none) and
    its crash (its ``crashes.parquet`` row, or None) into ``rec``; ``step`` and ``t`` are
    the drive's recorded steps and times, to place the branched steps in sim time."""
    import rerun as rr

    t_of = dict(zip(step.tolist(), t.tolist(), strict=True))

    def index(at: Sequence[int]) -> list[Any]:
        return [
            rr.TimeColumn("step", sequence=at),
            rr.TimeColumn("sim_time", duration=[t_of.get(s, 0.0) for s in at]),
        ]

    colors = action_colors(actions)
    cols = {}
    if branched is not None:
        cols = {c: branched.column(c).to_pylist() for c in branched.column_names}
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
    if crash is None:
        return
    c = {k: crash.column(k)[0].as_py() for k in crash.column_names}
    recorded = {
        int(s): a
        for s, a, r in zip(
            cols.get("step", []), cols.get("action", []), cols.get("recorded", []), strict=True
        )
        if r
    }
    critical, crashed = c["critical_step"], int(c["crash_step"])
    for name, at in (("critical", critical), ("crash", crashed)):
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
