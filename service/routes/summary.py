"""``GET /summary`` and ``GET /dependence/{feature}``: the whole analysis, for the page's
Analysis view. Both answer from what :mod:`service.summary` made when the analysis
loaded: their size and time do not grow with the steps."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query

from infra.jsontypes import JsonObject, as_object, as_str
from service import summary
from service.deps import ArtefactsDep, CatalogueDep, OverviewDep
from service.summary_schemas import AnalysisSummary, Dependence

router = APIRouter(tags=["summary"])


@router.get("/summary", response_model=AnalysisSummary)
async def analysis_summary(overview: OverviewDep) -> JsonObject:
    """Mean |SHAP| per feature and action, the interaction matrices, the surrogates'
    fidelity (open and closed loop), the faithfulness curves and the drives' outcomes."""
    return overview.summary


@router.get(
    "/dependence/{feature}",
    response_model=Dependence,
    responses={404: {"description": "unknown feature"}, 422: {"description": "unknown action"}},
)
async def dependence(
    artefacts: ArtefactsDep,
    catalogue: CatalogueDep,
    overview: OverviewDep,
    feature: Annotated[str, Path(max_length=200, description="a feature of GET /summary")],
    action: Annotated[
        str | None,
        Query(max_length=200, description="whose score; default: the one Fig. 5 explains"),
    ] = None,
    points: Annotated[
        int, Query(ge=1, le=summary.MAX_POINTS, description="at most this many points")
    ] = summary.DEFAULT_POINTS,
) -> JsonObject:
    """Feature ``feature``'s SHAP value for ``action``'s score against its value at the
    steps the analysis' dependence figure draws, with the value of the feature it
    interacts with most (the colour)."""
    if feature not in artefacts.feature_set:
        raise HTTPException(
            404, f"unknown feature {feature!r}; the features are {list(artefacts.features)}"
        )
    dependence = as_object(overview.summary["dependence"], "summary dependence")
    action = action or as_str(dependence["default_action"], "default_action")
    if action not in artefacts.actions:
        raise HTTPException(
            422, f"unknown action {action!r}; the actions are {list(artefacts.actions)}"
        )
    return summary.dependence(artefacts, catalogue, overview, feature, action, points)
