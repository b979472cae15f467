"""``GET /model``, ``GET /healthz``, ``GET /metrics``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import AnalysisDep
from service.schemas import Health

router = APIRouter(tags=["meta"])


@router.get("/model")
async def model(analysis: AnalysisDep) -> dict[str, Any]:
    """The manifest's summary: features, selection, importance, fidelity."""
    return analysis.summary()


@router.get("/compare")
async def compare(request: Request) -> dict[str, Any]:
    """How this analysis differs from the one given with ``--compare-with``: importance,
    selection, fidelity, the forests' thresholds and decision regions, driving."""
    result = request.app.state.comparison
    if result is None:
        raise HTTPException(
            404, "no second analysis loaded; start the service with --compare-with ANALYSIS_B"
        )
    return result


@router.get("/healthz", response_model=Health)
async def healthz(analysis: AnalysisDep) -> Health:
    return {"status": "ok", "analysis_id": analysis.analysis_id}  # type: ignore[return-value]


@router.get("/metrics", response_class=Response)
async def metrics(request: Request) -> Response:
    """Prometheus text format."""
    return Response(generate_latest(request.app.state.registry), media_type=CONTENT_TYPE_LATEST)
