"""``manifest.json``: the sections of the stages that ran, merged once, with what belongs to
the whole analysis (its id, version, seed, flags, warnings, timings, package versions and
the sha256 of every file written, which the service checks before it serves a byte)."""

from __future__ import annotations

from analyzer import artefacts as art
from analyzer.manifest_schema import Manifest
from analyzer.pipeline.config import AnalyzeConfig
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.stage import Run
from infra.jsontypes import JsonObject
from infra.versions import ANALYSIS, package_versions
from recorder.qnet import sha256_file


def analysis_id(cfg: AnalyzeConfig, data: Ingested) -> str:
    """The analysis' id: the model, the inputs' bytes and the settings that change a result
    (:meth:`AnalyzeConfig.id_settings`)."""
    return art.analysis_id(
        data.ds.model_sha256, [s.sha256 for s in data.ds.sources], cfg.id_settings()
    )


def build(run: Run, aid: str) -> JsonObject:
    """Merge the stages' sections (a key owned by two stages is a bug, and raises) and add
    the analysis' own keys; the artefacts' hashes come last, over every file written. The
    whole is validated by :class:`~analyzer.manifest_schema.Manifest` (a key outside it,
    or of the wrong type, raises ``pydantic.ValidationError``) and written as it dumps."""
    merged: JsonObject = {}
    for section in run.sections:
        clash = merged.keys() & section.keys()
        if clash:
            raise RuntimeError(f"two stages wrote the manifest keys {sorted(clash)}")
        merged.update(section)
    whole = {
        "analysis_version": art.ANALYSIS_VERSION,
        "analysis_id": aid,
        "seed": run.cfg.seed,
        "flags": run.cfg.flags(),
        **merged,
        "warnings": run.warnings,
        "timings": {k: round(v, 3) for k, v in run.timings.items()},
        "package_versions": package_versions(ANALYSIS),
        "artefacts": artefact_hashes(run),
    }
    return Manifest.model_validate(whole).dump()


def write(run: Run, aid: str) -> None:
    """Written last: a folder without its manifest is refused by every reader."""
    art.write_json(build(run, aid), run.folder / art.MANIFEST)


def artefact_hashes(run: Run) -> dict[str, str]:
    """sha256 of every file written so far, by path relative to the folder, but for the
    timelines: a cache outside the hashed set (:data:`analyzer.artefacts.UNHASHED`)."""
    folder = run.folder
    return {
        name: sha256_file(p)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and art.hashed(name := p.relative_to(folder).as_posix())
    }
