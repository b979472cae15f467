"""``GET /drives`` and ``GET /drives/{id}``: the recorded drives of the analysis."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from infra.ids import ID_PATTERN
from infra.jsontypes import JsonObject
from service import summary
from service.catalogue import MAX_STEPS_PAGE, STEPS_PAGE, NotFound
from service.deps import CatalogueDep, OverviewDep
from service.schemas import Drive, DriveScene, DriveSummary

router = APIRouter(tags=["drives"])
LOOPBACK = re.compile(r"http://(127\.0\.0\.1|localhost):\d{1,5}")
"""Origins of a web viewer on this machine: the only ones a timeline is shared with."""
DriveId = Path(pattern=ID_PATTERN, max_length=128, description="a drive id from GET /drives")


DriveCursor = Annotated[
    str | None,
    Query(
        max_length=128,
        pattern=ID_PATTERN,
        description="start at this drive id or the first after it (X-Next-Cursor)",
    ),
]
DriveLimit = Annotated[
    int,
    Query(ge=1, le=summary.MAX_DRIVES_PAGE, description="at most this many drives a page"),
]


def page_headers(response: Response, total: int, nxt: str | None) -> None:
    """How many there are (``X-Total-Count``) and where the next page starts
    (``X-Next-Cursor``, absent on the last page)."""
    response.headers["X-Total-Count"] = str(total)
    if nxt is not None:
        response.headers["X-Next-Cursor"] = nxt


Limit = Annotated[
    int,
    Query(ge=1, le=MAX_STEPS_PAGE, description="at most this many steps a page"),
]
StepCursor = Annotated[
    int | None,
    Query(ge=0, description="start at this step (a page's next_cursor); default: the first"),
]


@router.get("/drives", response_model=list[DriveSummary])
async def drives(
    overview: OverviewDep,
    response: Response,
    offset: Annotated[int, Query(ge=0, description="skip this many drives")] = 0,
    limit: DriveLimit = summary.DRIVES_PAGE,
    collision: Annotated[
        bool | None, Query(description="only the drives that ended in a collision, or not")
    ] = None,
    cursor: DriveCursor = None,
) -> list[JsonObject]:
    """A page of the drives sorted by id, with their outcome (collision, return):
    ``limit`` of them (1000 unless asked, at most 10,000) from ``cursor``, skipping
    ``offset``. The ``X-Total-Count`` header says how many there are, and
    ``X-Next-Cursor`` (absent on the last page) where the next page starts."""
    total, rows, nxt = overview.page(offset, limit, collision, cursor)
    page_headers(response, total, nxt)
    return rows


@router.get("/drives/{drive_id}", response_model=Drive)
async def drive(
    catalogue: CatalogueDep,
    drive_id: str = DriveId,
    cursor: StepCursor = None,
    limit: Limit = STEPS_PAGE,
) -> JsonObject:
    """A page of a drive's steps (1000 unless asked, at most 10,000), with their actions,
    scores and SHAP values; ``next_cursor`` starts the next page."""
    try:
        return catalogue.drive(drive_id, cursor, limit)
    except NotFound as e:
        raise HTTPException(404, str(e)) from None


@router.get("/drives/{drive_id}/scene", response_model=DriveScene)
async def scene(
    catalogue: CatalogueDep,
    drive_id: str = DriveId,
    cursor: StepCursor = None,
    limit: Limit = STEPS_PAGE,
) -> JsonObject:
    """The vehicles of a page of a drive's steps (the page's top-down view): each one's id
    for the whole drive and, where the recording names the vehicle in each observation
    row, its SHAP value for every action and for the chosen one (``value``), which the
    page colours it by. ``next_cursor`` starts the next page."""
    try:
        return await run_in_threadpool(catalogue.scene, drive_id, cursor, limit)
    except NotFound as e:
        raise HTTPException(404, str(e)) from None


@router.get(
    "/drives/{drive_id}/timeline.rrd",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}},
)
async def timeline(
    catalogue: CatalogueDep, request: Request, drive_id: str = DriveId
) -> FileResponse:
    """The drive's Rerun timeline: ``rerun http://127.0.0.1:8000/drives/<id>/timeline.rrd``.
    A drive without one gets it made from the analysis' Parquet first, and cached.

    A Rerun web viewer served from loopback (``rerun --serve-web``, the page's link) may
    fetch it across origins; no other origin may."""
    try:
        path = await run_in_threadpool(catalogue.timeline, drive_id)
    except NotFound as e:
        raise HTTPException(404, str(e)) from None
    origin = request.headers.get("origin", "")
    headers = (
        {"Access-Control-Allow-Origin": origin, "Vary": "Origin"}
        if LOOPBACK.fullmatch(origin)
        else {"Vary": "Origin"}
    )
    return FileResponse(
        path,
        media_type="application/octet-stream",
        filename=f"{drive_id}.rrd",
        headers=headers,
    )
