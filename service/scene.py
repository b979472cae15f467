"""``GET /drives/{id}/scene``: a drive's vehicles at every step, each with its id for the
whole drive and, where the recording names the vehicle in each observation row (schema
version 4), the row it fills and its values (the row's exact group value, for every action).

The page colours each car by ``value``, its value for the action chosen at that step, on a
diverging scale of ``[-scale, +scale]`` for the whole drive (``scale`` the largest
|value| of the drive's cars): the same as the Rerun timeline's.
"""

from __future__ import annotations

from collections.abc import Sequence

from analyzer.artefacts import AnalysisFolder
from analyzer.columns import group_shap_column, vehicle_column
from infra.jsontypes import JsonObject, JsonValue

SCENE_FIELDS = ("vehicle", "role", "x", "y", "heading", "length", "width", "speed")
"""A vehicle box of ``scene.parquet`` [m, rad, m/s], as ``GET /drives/{id}/scene`` gives it."""

NO_IDS = (
    "this recording names no vehicle per observation row (recorded before schema version 4, "
    "or its observation does not list vehicles): the cars carry no values; record again "
    "for them"
)


def drive_scene(
    store: AnalysisFolder,
    drive: str,
    steps: int,
    actions: Sequence[str],
    rows: Sequence[str],
    first: int = 0,
    limit: int | None = None,
) -> JsonObject:
    """The scene of ``drive`` (``steps`` steps, numbered from 0) from step ``first``, at
    most ``limit`` steps of it (``steps[k]`` is step ``first + k``), its cars' values where
    it has them; ``scale`` is the whole drive's, so that pages share one colour scale."""
    first = max(0, min(int(first), steps))
    end = steps if limit is None else min(steps, first + int(limit))
    page = [("drive", "=", drive), ("step", ">=", first), ("step", "<", end)]
    table = store.read_scene(filters=page)
    by_step: list[list[JsonObject]] = [[] for _ in range(end - first)]
    if table is not None:
        cols = {c: table.column(c).to_pylist() for c in SCENE_FIELDS}
        for i, step in enumerate(table.column("step").to_pylist()):
            if first <= int(step) < end:
                by_step[int(step) - first].append({k: cols[k][i] for k in SCENE_FIELDS})
    out: JsonObject = {
        "id": drive,
        "first_step": first,
        "total_steps": steps,
        "next_cursor": end if end < steps else None,
        "steps": [list[JsonValue](boxes) for boxes in by_step],  # the same boxes
        "values": False,
        "scale": None,
    }
    if not rows:
        out["note"] = NO_IDS
        return out
    names = ["step", "action"]
    names += [vehicle_column(r) for r in rows]
    names += [group_shap_column(a, r) for a in actions for r in rows]
    t = store.read_steps(columns=names, filters=[("drive", "=", drive)])
    c = {n: t.column(n).to_pylist() for n in names}
    scale = 0.0
    for i, step in enumerate(c["step"]):
        if not 0 <= int(step) < steps:
            continue
        chosen = c["action"][i]
        if not first <= int(step) < end:  # another page's: only its scale
            for r in rows:
                if c[vehicle_column(r)][i] is not None:
                    scale = max(scale, abs(c[group_shap_column(chosen, r)][i]))
            continue
        filled = {}
        for r in rows:
            vid = c[vehicle_column(r)][i]
            if vid is not None:
                filled[vid] = (r, {a: c[group_shap_column(a, r)][i] for a in actions})
        for box in by_step[int(step) - first]:
            row, values = filled.get(box["vehicle"], (None, None))
            box["row"] = row
            box["values"] = values
            box["value"] = None if values is None else values[chosen]
            if values is not None:
                scale = max(scale, abs(values[chosen]))
    out.update(values=True, scale=scale)
    return out
