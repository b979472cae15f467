"""Which car mattered: the SHAP values of the observation's rows, put on the vehicles that
filled them.

A feature group is one observation row (highway-env's Kinematics ``ego``, ``v1``, ...;
car-following's ``ego`` and ``leader``; cut-in's ``front``, ``left``, ...), and each
recorded step names the vehicle in each row (``vehicle_<row>``, schema version 4). The
exact Shapley value of a group (the groups as players, 2^G coalitions) is then the value
of that vehicle for the step: the values of all rows add up to the explained output minus
the base (efficiency), the ego's own row included. An empty row (no vehicle seen) keeps
its value with a null vehicle, so that the sum still holds.

Pure functions over Arrow tables; the stage (:mod:`analyzer.pipeline.vehicles`) writes
``vehicles.parquet`` and the manifest's summary, the timelines and the service colour the
cars with :func:`car_values`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from analyzer.columns import group_shap_column, shap_column, vehicle_column
from infra.jsontypes import JsonObject

SCHEMA = pa.schema(
    [
        ("drive", pa.string()),
        ("step", pa.uint32()),
        ("row", pa.string()),
        ("vehicle", pa.string()),
        ("action", pa.string()),
        ("value", pa.float64()),
        ("se", pa.float64()),
    ]
)
"""``vehicles.parquet``: one row per (step, action, observation row), step-major.
``vehicle`` is null where no vehicle filled the row; ``se`` is null where the value is
exact (group values are enumerated: always, so far)."""

LANE_HALF_WIDTH = 2.0
"""[m]: a car whose centre is further across the road from the ego's is in another lane
(highway-env's lanes are 4 m wide)."""

CLASSES = ("leader", "adjacent", "behind", "ahead")
CLASS_TEXT = (
    "the most influential other car (largest |value| among the rows a car fills, the ego's "
    "own row left out) at each step, for each action: 'leader' the scene's leader (nearest "
    "ahead in the ego's lane, within the sensor range); 'behind' a car whose centre is "
    "behind the ego's, in any lane; 'adjacent' a car in another lane (centres more than "
    f"{LANE_HALF_WIDTH:g} m apart across the road), level or ahead; 'ahead' one further "
    "ahead in the ego's lane than the leader. Shares of the steps with such a car."
)


def long_table(batch: pa.Table, actions: Sequence[str], rows: Sequence[str]) -> pa.Table:
    """``vehicles.parquet``'s rows for a batch of ``steps.parquet`` (its ``drive``, ``step``,
    ``group_shap_<action>_<row>`` and ``vehicle_<row>`` columns)."""
    n, a, g = batch.num_rows, len(actions), len(rows)
    values = np.stack(
        [
            np.column_stack([batch.column(group_shap_column(act, r)).to_numpy() for r in rows])
            for act in actions
        ],
        axis=1,
    ).astype(np.float64)  # (n, A, G)
    step_of = np.repeat(np.arange(n), a * g)
    row_of = np.tile(np.arange(g), n * a)
    ids = pa.concat_arrays(
        [batch.column(vehicle_column(r)).combine_chunks().cast(pa.string()) for r in rows]
    )
    return pa.table(
        {
            "drive": pc.take(batch.column("drive"), pa.array(step_of)),
            "step": pc.take(batch.column("step"), pa.array(step_of)).cast(pa.uint32()),
            "row": pc.take(pa.array(list(rows), pa.string()), pa.array(row_of)),
            "vehicle": pc.take(ids, pa.array(row_of * n + step_of)),
            "action": pc.take(
                pa.array(list(actions), pa.string()),
                pa.array(np.tile(np.repeat(np.arange(a), g), n)),
            ),
            "value": pa.array(values.reshape(-1)),
            "se": pa.nulls(n * a * g, pa.float64()),
        },
        schema=SCHEMA,
    )


def efficiency_residual(
    batch: pa.Table, actions: Sequence[str], rows: Sequence[str], features: Sequence[str]
) -> float:
    """Largest ``|sum over rows of the row values - sum over features of SHAP|`` in a batch
    of ``steps.parquet``: both sides equal the output minus the base."""
    worst = 0.0
    for act in actions:
        rows_sum = sum(batch.column(group_shap_column(act, r)).to_numpy() for r in rows)
        feat_sum = sum(batch.column(shap_column(act, f)).to_numpy() for f in features)
        if len(batch):
            worst = max(worst, float(np.max(np.abs(np.asarray(rows_sum) - feat_sum))))
    return worst


def most_influential(
    batch: pa.Table, actions: Sequence[str], rows: Sequence[str], ego_row: str | None
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """For each action, the ``(step index in batch, vehicle id)`` of the other car with the
    largest |value| at each step where a row other than ``ego_row`` holds a car."""
    others = [r for r in rows if r != ego_row]
    if not others:
        return {a: (np.zeros(0, np.int64), np.zeros(0, object)) for a in actions}
    ids = np.column_stack(
        [batch.column(vehicle_column(r)).to_numpy(zero_copy_only=False) for r in others]
    )
    present = ids != None  # noqa: E711 (object array of str | None)
    out = {}
    for act in actions:
        v = np.column_stack(
            [np.abs(batch.column(group_shap_column(act, r)).to_numpy()) for r in others]
        )
        v = np.where(present, v, -1.0)
        best = np.argmax(v, axis=1)
        has = present.any(axis=1)
        idx = np.flatnonzero(has)
        out[act] = (idx, ids[idx, best[idx]])
    return out


def classify(
    drive: np.ndarray, step: np.ndarray, vehicle: np.ndarray, scene: pa.Table
) -> np.ndarray:
    """The class (:data:`CLASSES`) of each ``(drive, step, vehicle)`` relative to the ego,
    from ``scene.parquet``'s rows (``role``, ``x``, ``y``); '' where the scene lacks it."""
    if len(drive) == 0:
        return np.zeros(0, dtype=object)
    keys = pa.table(
        {
            "drive": pa.array(drive.tolist(), pa.string()),
            "step": pa.array(step.astype(np.int64)),
            "vehicle": pa.array(vehicle.tolist(), pa.string()),
            "k": pa.array(np.arange(len(drive))),
        }
    )
    sc = scene.select(["drive", "step", "vehicle", "role", "x", "y"]).set_column(
        1, "step", pc.cast(scene.column("step"), pa.int64())
    )
    ego = sc.filter(pc.equal(sc.column("role"), "ego")).select(["drive", "step", "x", "y"])
    ego = ego.rename_columns(["drive", "step", "ego_x", "ego_y"])
    j = keys.join(sc, ["drive", "step", "vehicle"]).join(ego, ["drive", "step"]).sort_by("k")
    out = np.full(len(drive), "", dtype=object)
    if j.num_rows == 0:
        return out
    k = j.column("k").to_numpy()
    role = np.asarray(j.column("role").to_pylist(), dtype=object)
    dx = j.column("x").to_numpy() - j.column("ego_x").to_numpy()
    dy = j.column("y").to_numpy() - j.column("ego_y").to_numpy()
    cls = np.where(
        role == "leader",
        "leader",
        np.where(dx < 0, "behind", np.where(np.abs(dy) > LANE_HALF_WIDTH, "adjacent", "ahead")),
    )
    out[k] = cls
    return out


def car_values(steps: pa.Table, rows: Sequence[str]) -> dict[tuple[int, str], float]:
    """``{(step, vehicle): value}`` of one drive's cars for the action chosen at each step
    (``steps.parquet``'s ``action``), from its group and vehicle columns."""
    step = steps.column("step").to_numpy().astype(np.int64)
    chosen = np.asarray(steps.column("action").to_pylist(), dtype=object)
    out: dict[tuple[int, str], float] = {}
    for act in np.unique(chosen).tolist():
        at = np.flatnonzero(chosen == act)
        for r in rows:
            col = group_shap_column(act, r)
            if col not in steps.column_names:
                continue
            vals = steps.column(col).to_numpy()[at]
            ids = steps.column(vehicle_column(r)).to_numpy(zero_copy_only=False)[at]
            for s, vid, val in zip(step[at].tolist(), ids.tolist(), vals.tolist(), strict=True):
                if vid is not None:
                    out[(s, vid)] = out.get((s, vid), 0.0) + val
    return out


def has_vehicle_values(columns: Sequence[str], actions: Sequence[str], rows: Sequence[str]) -> bool:
    """Whether a steps table can put values on cars: it names the vehicle in each row and
    holds the rows' group values."""
    names = set(columns)
    return bool(rows) and all(
        vehicle_column(r) in names and all(group_shap_column(a, r) in names for a in actions)
        for r in rows
    )


def summary(counts: Mapping[str, Mapping[str, int]]) -> dict[str, JsonObject]:
    """The manifest's ``most_influential``: per action, the steps with another car and the
    share of each class."""
    out: dict[str, JsonObject] = {}
    for act, c in counts.items():
        total = sum(c.get(k, 0) for k in CLASSES)
        out[act] = {
            "steps": total,
            **{k: (c.get(k, 0) / total if total else 0.0) for k in CLASSES},
            "counts": {k: int(c.get(k, 0)) for k in CLASSES},
        }
    return out
