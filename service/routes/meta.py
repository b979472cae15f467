"""``GET /model``, ``GET /healthz``, ``GET /metrics``."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.deps import ArtefactsDep, BackendHealthDep, ComparisonDep, OverviewDep, RegistryDep
from service.schemas import ComputeHealth, Health

router = APIRouter(tags=["meta"])


@router.get("/model")
async def model(overview: OverviewDep) -> dict[str, Any]:  # Any: FastAPI's response model
    """The manifest's summary: features, selection, importance, fidelity."""
    return overview.model


@router.get("/compare")
async def compare(result: ComparisonDep) -> dict[str, Any]:  # Any: as /model
    """How this analysis differs from the one given with ``--compare-with``: importance,
    selection, fidelity, the forests' thresholds and decision regions, driving."""
    if result is None:
        raise HTTPException(
            404, "no second analysis loaded; start the service with --compare-with ANALYSIS_B"
        )
    return result


@router.get("/healthz", response_model=Health, responses={503: {"model": Health}})
async def healthz(artefacts: ArtefactsDep, compute: BackendHealthDep) -> Health | JSONResponse:
    """Alive, with the compute processes' state: 503 when no request could be computed
    (process mode with every process down), so a load balancer sends traffic elsewhere."""
    status: Literal["ok", "degraded", "unavailable"] = "ok"
    if compute is not None and compute["processes"] < compute["expected"]:
        down = compute["processes"] == 0 and compute["mode"] == "process"
        status = "unavailable" if down else "degraded"
    health = None if compute is None else ComputeHealth(**compute)
    body = Health(status=status, analysis_id=artefacts.analysis_id, compute=health)
    if status == "unavailable":
        return JSONResponse(body.model_dump(), status_code=503)
    return body


@router.get("/metrics", response_class=Response)
async def metrics(registry: RegistryDep) -> Response:
    """Prometheus text format."""
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
