"""Stage 3, selection: the features D* that hold enough of the mean |phi| (Sec. IV-B); the
paper keeps d, ego_vx and front_vx."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analyzer.manifest_schema import Selection, SelectionSection
from analyzer.pipeline.ingest import Ingested
from analyzer.pipeline.shap import Shap
from analyzer.pipeline.stage import Run, stage
from analyzer.selection import select
from infra.jsontypes import JsonObject


@dataclass(frozen=True)
class Selected:
    importance: np.ndarray
    """``(A, M)``: mean |phi| over all steps."""
    selection: Selection
    idx: list[int]
    """The selected features' indexes, in feature order."""
    section: JsonObject

    @property
    def features(self) -> list[str]:
        return list(self.selection.selected)


@stage("selection")
def run(run: Run, data: Ingested, shap: Shap) -> Selected:
    imp = shap.importance
    typed = Selection.model_validate(select(imp, data.features, run.cfg.selection))
    section = SelectionSection(
        importance={
            a: dict(zip(data.features, imp[k].tolist(), strict=True))
            for k, a in enumerate(data.actions)
        },
        selection=typed,
    )
    return Selected(imp, typed, [data.features.index(f) for f in typed.selected], section.dump())
