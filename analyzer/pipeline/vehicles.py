"""The vehicles stage: ``vehicles.parquet``, every observation row's exact group value put
on the vehicle that filled it (:mod:`analyzer.vehicles`), and the manifest's ``vehicles``:
the efficiency check and, for each action, how often the most influential other car was
the leader, a car in an adjacent lane, behind or further ahead.

It reads back ``steps.parquet`` (written by the tables stage) in row groups, so memory
stays bounded whatever the number of steps. Skipped, with one line, where the recording
names no vehicle per row (before schema version 4, or an observation that does not list
vehicles) or the analysis explained other groups than the rows (``--groups``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from analyzer import artefacts as art
from analyzer import table_io
from analyzer import vehicles as veh
from analyzer.columns import group_shap_column, shap_column, vehicle_column
from analyzer.manifest_schema import Vehicles as VehiclesModel
from analyzer.manifest_schema import VehiclesSection
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.shap import Shap
from analyzer.pipeline.stage import Run, stage
from analyzer.pipeline.tables import Tables
from infra.jsontypes import JsonObject


@dataclass(frozen=True)
class Vehicles:
    section: JsonObject


def _batches(path: Path, columns: list[str]) -> Iterator[pa.Table]:
    files = sorted(path.glob("part-*.parquet")) if path.is_dir() else [path]
    for f in files:
        for b in pq.ParquetFile(f).iter_batches(
            batch_size=table_io.ROW_GROUP_ROWS, columns=columns
        ):
            yield pa.Table.from_batches([b])


def skip_reason(data: Ingested, values: Shap) -> str | None:
    """Why the analysis has no per-vehicle values, or None."""
    rows = data.spec.vehicle_rows
    if not rows:
        return (
            "vehicles: the recording names no vehicle per observation row (recorded before "
            "schema version 4, or by an observation that does not list vehicles): "
            f"{art.VEHICLES} and the cars' colours are skipped; record again for them"
        )
    if sorted(values.groups) != sorted(rows):
        return (
            f"vehicles: the analysis explained the groups {sorted(values.groups)}, not the "
            f"observation rows {sorted(rows)}: {art.VEHICLES} is skipped (drop --groups)"
        )
    return None


@stage("vehicles")
def run(run: Run, data: Ingested, values: Shap, tables: Tables) -> Vehicles:
    reason = skip_reason(data, values)
    if reason is not None:
        run.warn(reason)
        return Vehicles(VehiclesSection(vehicles=VehiclesModel(table=None, skipped=reason)).dump())
    rows, actions, features = data.spec.vehicle_rows, data.actions, data.features
    ego_row = "ego" if "ego" in rows else None
    cols = [
        "drive",
        "step",
        *(vehicle_column(r) for r in rows),
        *(group_shap_column(a, r) for a in actions for r in rows),
        *(shap_column(a, f) for a in actions for f in features),
    ]
    n = len(data.x)
    sink = art.TableSink(run.folder, art.VEHICLES, n * len(actions) * len(rows))
    residual = 0.0
    counts: dict[str, Counter[str]] = {a: Counter() for a in actions}
    scene = data.ds.scene if data.ds.scene is not None and data.ds.scene.num_rows else None
    for batch in _batches(run.folder / tables.written.steps, cols):
        sink.write(veh.long_table(batch, actions, rows))
        residual = max(residual, veh.efficiency_residual(batch, actions, rows, features))
        if scene is None:
            continue
        drive = np.asarray(batch.column("drive").to_pylist(), dtype=object)
        step = batch.column("step").to_numpy()
        # the batch's drives' rows only: one join per action stays the batch's size
        here = scene.filter(
            pc.is_in(scene.column("drive"), value_set=pc.unique(batch.column("drive")))
        )
        for act, (idx, vid) in veh.most_influential(batch, actions, rows, ego_row).items():
            cls = veh.classify(drive[idx], step[idx], vid, here)
            counts[act].update(c for c in cls.tolist() if c)
    sink.close()
    record = VehiclesModel(
        table=sink.relative,
        rows=list(rows),
        description="the exact Shapley value of each observation row (the groups as "
        "players), put on the vehicle that filled it (null: none); the rows' values add "
        "up to the explained output minus the base",
        max_efficiency_residual=residual,
    )
    if scene is not None:
        record.most_influential = veh.summary(counts)
        record.classes = list(veh.CLASSES)
        record.most_influential_description = veh.CLASS_TEXT
    return Vehicles(VehiclesSection(vehicles=record).dump())
