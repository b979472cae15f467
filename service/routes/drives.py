"""``GET /drives`` and ``GET /drives/{id}``: the recorded drives of the analysis."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from infra.ids import _ID
from service.analysis import NotFound
from service.deps import AnalysisDep
from service.schemas import Drive, DriveScene, DriveSummary

router = APIRouter(tags=["drives"])
LOOPBACK = re.compile(r"^http://(127\.0\.0\.1|localhost):\d{1,5}$")
"""Origins of a web viewer on this machine: the only ones a timeline is shared with."""
DriveId = Path(pattern=_ID.pattern, max_length=128, description="a drive id from GET /drives")


@router.get("/drives", response_model=list[DriveSummary])
async def drives(
    analysis: AnalysisDep,
    response: Response,
    offset: Annotated[int, Query(ge=0, description="skip this many drives")] = 0,
    limit: Annotated[
        int | None, Query(ge=1, le=10_000, description="at most this many (default: all)")
    ] = None,
    collision: Annotated[
        bool | None, Query(description="only the drives that ended in a collision, or not")
    ] = None,
) -> list[DriveSummary]:
    """The drives sorted by id, with their outcome (collision, return); ``offset`` and
    ``limit`` page them, and the ``X-Total-Count`` header says how many there are."""
    total, rows = analysis.drives(offset, limit, collision)
    if offset == 0 and limit is None and collision is None:  # all: serialised at load
        return Response(  # type: ignore[return-value]
            analysis.overview.drives_json,
            media_type="application/json",
            headers={"X-Total-Count": str(total)},
        )
    response.headers["X-Total-Count"] = str(total)
    return rows  # type: ignore[return-value]


@router.get("/drives/{drive_id}", response_model=Drive)
async def drive(analysis: AnalysisDep, drive_id: str = DriveId) -> Drive:
    """Every step of a drive, with its actions, Q-values and SHAP values."""
    try:
        return analysis.drive(drive_id)  # type: ignore[return-value]
    except NotFound as e:
        raise HTTPException(404, str(e)) from None


@router.get("/drives/{drive_id}/scene", response_model=DriveScene)
async def scene(analysis: AnalysisDep, drive_id: str = DriveId) -> dict:
    """The vehicles of every step of a drive (the page's top-down view): each one's id for
    the whole drive and, where the recording names the vehicle in each observation row,
    its SHAP value for every action and for the chosen one (``value``), which the page
    colours it by."""
    try:
        return await run_in_threadpool(analysis.scene, drive_id)
    except NotFound as e:
        raise HTTPException(404, str(e)) from None


@router.get(
    "/drives/{drive_id}/timeline.rrd",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}},
)
async def timeline(
    analysis: AnalysisDep, request: Request, drive_id: str = DriveId
) -> FileResponse:
    """The drive's Rerun timeline: ``rerun http://127.0.0.1:8000/drives/<id>/timeline.rrd``.
    A drive without one gets it made from the analysis' Parquet first, and cached.

    A Rerun web viewer served from loopback (``rerun --serve-web``, the page's link) may
    fetch it across origins; no other origin may."""
    try:
        path = await run_in_threadpool(analysis.timeline, drive_id)
    except NotFound as e:
        raise HTTPException(404, str(e)) from None
    origin = request.headers.get("origin", "")
    headers = (
        {"Access-Control-Allow-Origin": origin, "Vary": "Origin"}
        if LOOPBACK.match(origin)
        else {"Vary": "Origin"}
    )
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename=f"{drive_id}.rrd",
        headers=headers,
    )
