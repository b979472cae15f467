"""``shapdrive analyze``: the stages in order, and nothing else.

Each line of :func:`build` is one stage (its module says what it does and writes); a stage
reads the results of earlier ones and never of later ones. The folder is built under a
temporary name beside ``--out`` and renamed when complete, so an interrupted run leaves
nothing that looks complete; the same inputs and seed give the same ``steps.parquet``,
byte for byte. To add a stage: one module with a ``@stage`` function, one line here
(docs: "Adding a stage").
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from analyzer import artefacts as art
from analyzer.pipeline import (
    closed_loop,
    distill,
    faithfulness,
    fidelity,
    figures,
    ingest,
    manifest,
    outcome_importance,
    outcomes,
    scene_shap,
    selection,
    shap,
    tables,
    timelines,
    value_shap,
    vehicles,
    viper,
)
from analyzer.pipeline.config import AnalyzeConfig
from analyzer.pipeline.stage import Progress, Run
from infra import storage
from infra.files import DiskFullError, atomic_dir, is_full


def build(run: Run) -> None:
    """Every stage, in order, into ``run.folder``; the manifest last."""
    data = ingest.run(run)
    aid = manifest.analysis_id(run.cfg, data)
    values = shap.run(run, data)
    value_shap.run(run, data, values)
    outcomes.run(run, data, values)
    importance = outcome_importance.run(run, data, values)
    chosen = selection.run(run, data, values)
    forest = distill.run(run, data, chosen)
    driven = closed_loop.run(run, data, chosen, forest)
    faith = faithfulness.run(run, data, values, forest)
    tree = viper.run(run, data, chosen, forest, driven)
    fidelity.run(run, forest, driven, tree)
    written = tables.run(run, data, values, chosen, forest)
    cars = vehicles.run(run, data, values, written)
    scene_shap.run(run, data, cars)
    timelines.run(run, data, written, aid)
    figures.run(run, data, values, chosen, forest, faith, importance)
    manifest.write(run, aid)


def analyze(cfg: AnalyzeConfig, progress: Progress | None = None) -> Path | str:
    """Run the whole analysis; returns the analysis folder (the URI, for a URI ``out``).

    ``progress(stage, done, total)`` reports long stages (``shap``, ``closed loop``,
    ``faithfulness``, ``viper``)."""
    if storage.is_uri(cfg.out):
        return _to_uri(cfg, progress)
    return _local(cfg, Path(cfg.out), progress)


def _local(cfg: AnalyzeConfig, out: Path, progress: Progress | None) -> Path:
    with _clear_when_full(out), atomic_dir(out, overwrite=cfg.overwrite) as folder:
        build(Run(cfg, folder, progress, _ray(cfg, folder)))
    return out


def _to_uri(cfg: AnalyzeConfig, progress: Progress | None) -> str:
    """Build the folder on local disk, then upload it with ``manifest.json`` last, so an
    interrupted upload leaves a folder every reader refuses as incomplete."""
    uri = str(cfg.out)
    if storage.exists(uri) and not cfg.overwrite:
        raise FileExistsError(f"{uri} exists; choose another --out or pass --overwrite")
    with tempfile.TemporaryDirectory(prefix="shapdrive-out-") as d:
        local = _local(replace(cfg, overwrite=False), Path(d) / "analysis", progress)
        storage.upload_folder(local, uri, last=art.MANIFEST, replace=cfg.overwrite)
    return uri


def _ray(cfg: AnalyzeConfig, folder: Path):  # type: ignore[no-untyped-def]
    """The Ray executor for ``--executor ray``, else None."""
    if cfg.executor != "ray":
        return None
    from analyzer.cluster import RayRunner

    ray = RayRunner(cfg.ray_address)
    if (
        ray.nodes > 1
        and cfg.closed_loop_episodes > 0
        and folder.parent.name.startswith("shapdrive-out-")
    ):
        raise ValueError(
            f"the analysis is being built in {folder.parent}, on this machine's temporary "
            "disk, which the closed-loop tasks on the cluster's other nodes cannot read: "
            "give --out a path every node sees (or --episodes 0)"
        )
    return ray


@contextlib.contextmanager
def _clear_when_full(out: Path) -> Iterator[None]:
    """A full disk (or quota, or file-size limit) as one clear error; nothing is left."""
    try:
        yield
    except OSError as e:
        if is_full(e):
            raise DiskFullError(
                f"the analysis could not be written to {out.parent}: {e.strerror or e} "
                "(the disk, a quota or a file-size limit is full). Nothing was left behind; "
                "free some space, or give --out a folder on another disk, and run it again",
                e.errno,
            ) from e
        raise
