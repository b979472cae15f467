"""The tables stage: ``steps.parquet`` (the recording's columns, every SHAP column, the
base values and the forest's action, joined batch by batch), ``background.parquet``,
``importance.parquet`` and ``scene.parquet``; their layout is :mod:`analyzer.artefacts`'."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analyzer import artefacts as art
from analyzer import columns, table_io
from analyzer.manifest_schema import Selection, TablesSection
from analyzer.manifest_schema import Tables as TablesModel
from analyzer.pipeline.distill import Distilled
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.selection import Selected
from analyzer.pipeline.shap import Shap
from analyzer.pipeline.stage import Run, stage
from infra.jsontypes import JsonObject
from recorder.schema import output_fields


@dataclass(frozen=True)
class Tables:
    written: TablesModel
    """What each table is called in the folder (a file, or a folder of parts)."""
    section: JsonObject


@stage("write")
def run(run: Run, data: Ingested, shap: Shap, sel: Selected, forest: Distilled) -> Tables:
    """``steps`` (joined batch by batch from the recording, the SHAP parts and the forest),
    ``background``, ``importance`` and ``scene``; the interactions were written by the SHAP
    stage."""
    tmp = run.folder
    features, actions = data.features, data.actions
    sink = art.TableSink(tmp, art.STEPS, len(data.x))
    for i, (a, b) in enumerate(shap.batches):
        part = shap.parts / art.part_name(i)
        sink.write(_steps_table(data, pq.read_table(part), forest, shap.base, a, b))
        part.unlink()
    sink.close()
    shap.parts.rmdir()
    bg = shap.background
    bg_table = pa.table(
        {**{f: bg.states[:, i] for i, f in enumerate(features)}, "weight": bg.weights}
    )
    art.write_parquet(bg_table, tmp / art.BACKGROUND)
    art.write_parquet(
        _importance_table(sel.importance, features, actions, sel.selection),
        tmp / art.IMPORTANCE,
    )
    scene = data.ds.scene
    scene_table = None
    if scene is not None and scene.num_rows:
        scene_sink = art.TableSink(tmp, art.SCENE, scene.num_rows)
        for start in range(0, scene.num_rows, table_io.ROW_GROUP_ROWS):
            scene_sink.write(scene.slice(start, table_io.ROW_GROUP_ROWS).drop_columns(["log_time"]))
        scene_sink.close()
        scene_table = scene_sink.relative
    written = TablesModel(
        steps=sink.relative,
        interactions=shap.interactions_table,
        scene=scene_table,
        row_group_rows=table_io.ROW_GROUP_ROWS,
        part_rows=table_io.PART_ROWS,
    )
    return Tables(written, TablesSection(tables=written).dump())


def _steps_table(
    data: Ingested, shap_part: pa.Table, forest: Distilled, base: np.ndarray, a: int, b: int
) -> pa.Table:
    """Rows ``[a, b)`` of ``steps``: the recording's columns, the batch's SHAP columns, the
    base values and the forest's action."""
    s = data.ds.steps.slice(a, b - a)
    features, actions = data.features, data.actions
    cols: dict[str, object] = {
        "drive": s.column("drive"),
        "step": s.column("step"),
        "t": s.column("t"),
    }
    for f in features:
        cols[f] = s.column(f)
    for name in output_fields(data.ds.outputs):
        cols[name] = s.column(name)
    chosen = s.column("action").to_numpy()
    names = np.asarray(actions)
    cols["action"] = pa.array(names[chosen])
    cols["greedy"] = s.column("greedy")
    cols["reward"] = s.column("reward")
    cols["collision"] = s.column("collision")
    for row in data.spec.vehicle_rows:  # which car fills each row (null: none)
        cols[columns.vehicle_column(row)] = s.column(columns.vehicle_column(row))
    for name in shap_part.column_names:
        cols[name] = shap_part.column(name)
    for k, act in enumerate(actions):
        cols[columns.base_column(act)] = pa.array(np.full(b - a, base[k]))
    pred = forest.pred[a:b]
    cols["surrogate_action"] = pa.array(names[pred])
    cols["surrogate_agrees"] = pa.array(pred == chosen)
    cols["split"] = pa.array(np.where(forest.test[a:b], "test", "train"))
    return pa.table(cols)


def _importance_table(
    imp: np.ndarray,
    features: tuple[str, ...],
    actions: tuple[str, ...],
    selection: Selection,
) -> pa.Table:
    rows: dict[str, list[str | float | bool]] = {
        "action": [],
        "feature": [],
        "mean_abs_shap": [],
        "share_of_action": [],
        "share_total": [],
        "selected": [],
    }
    for k, a in enumerate(actions):
        total = imp[k].sum()
        for j, f in enumerate(features):
            rows["action"].append(a)
            rows["feature"].append(f)
            rows["mean_abs_shap"].append(float(imp[k, j]))
            rows["share_of_action"].append(float(imp[k, j] / total) if total > 0 else 0.0)
            rows["share_total"].append(selection.share[f])
            rows["selected"].append(f in selection.selected)
    return pa.table(rows)
