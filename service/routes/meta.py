"""``GET /model``, ``GET /healthz``, ``GET /metrics``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import AnalysisDep
from service.schemas import Health

router = APIRouter(tags=["meta"])


@router.get("/model")
async def model(analysis: AnalysisDep) -> dict[str, Any]:
    """The manifest's summary: features, selection, importance, fidelity."""
    return analysis.summary()


@router.get("/healthz", response_model=Health)
async def healthz(analysis: AnalysisDep) -> Health:
    return {"status": "ok", "analysis_id": analysis.analysis_id}  # type: ignore[return-value]


@router.get("/metrics", response_class=Response)
async def metrics(request: Request) -> Response:
    """Prometheus text format."""
    return Response(generate_latest(request.app.state.registry), media_type=CONTENT_TYPE_LATEST)
