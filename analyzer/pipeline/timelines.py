"""The timelines stage: the Rerun timelines of the first drives (:mod:`analyzer.timeline`),
made from the tables just written (the outcomes too, where they were branched); the others
are made when first asked for. They are a cache outside the manifest's hashes (not
byte-reproducible)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pyarrow.compute as pc
import pyarrow.parquet as pq

from analyzer import artefacts as art
from analyzer.manifest_schema import Tables as TablesModel
from analyzer.manifest_schema import Timelines as TimelinesModel
from analyzer.manifest_schema import TimelinesSection
from analyzer.pipeline.config import AnalyzeConfig
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.stage import Run, stage
from analyzer.pipeline.tables import Tables
from analyzer.timeline import write_all
from infra.jsontypes import JsonObject
from recorder.schema import score_label


@dataclass(frozen=True)
class Timelines:
    section: JsonObject


@stage("timelines")
def run(run: Run, data: Ingested, tables: Tables, analysis_id: str) -> Timelines:
    """The timelines of the drives ``--timelines`` names (the rest are made on demand)."""
    cfg, tmp = run.cfg, run.folder
    if cfg.timelines != "none":
        _write(cfg, tmp, data, tables.written, analysis_id)
    record = TimelinesModel(
        written=len(list((tmp / art.TIMELINES).glob("*.rrd"))),
        policy=str(cfg.timelines),
        on_demand=True,
        description=f"{art.TIMELINES}/<drive>.rrd, made from {art.STEPS} and "
        f"{art.SCENE} when asked; not in artefacts (not byte-reproducible)",
    )
    return Timelines(TimelinesSection(timelines=record).dump())


def _write(cfg: AnalyzeConfig, tmp: Path, data: Ingested, tables: TablesModel, aid: str) -> None:
    drives = pc.unique(data.ds.steps.column("drive")).to_pylist()
    if cfg.timelines != "all":
        drives = drives[: int(cfg.timelines)]
    if not drives:
        return
    # only these drives' rows, read back from what the tables stage wrote
    where = [("drive", "in", drives)] if cfg.timelines != "all" else None
    steps = pq.read_table(tmp / tables.steps, filters=where)
    scene = pq.read_table(tmp / tables.scene, filters=where) if tables.scene else None
    branched = {  # the outcomes stage's tables, where it ran
        name: pq.read_table(tmp / name) if (tmp / name).is_file() else None
        for name in (art.OUTCOMES, art.CRASHES)
    }
    write_all(
        steps,
        scene,
        data.features,
        data.actions,
        tmp / art.TIMELINES,
        aid,
        specs=data.spec.features,
        drives=drives,
        outcomes=branched[art.OUTCOMES],
        crashes=branched[art.CRASHES],
        scores=data.ds.score_fields,
        label=score_label(data.ds.outputs),
        vehicle_rows=data.spec.vehicle_rows,
    )
