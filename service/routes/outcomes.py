"""``GET /crashes`` and ``GET /drives/{id}/outcomes``: what each action would have led to,
from the analysis' replayed drives (the outcomes stage, issue 23). An analysis without
outcomes answers with an empty list and empty drives, not an error."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response

from infra.jsontypes import JsonObject
from service import summary
from service.catalogue import NotFound
from service.deps import CatalogueDep
from service.routes.drives import DriveCursor, DriveId, DriveLimit, page_headers
from service.schemas import Crash, DriveOutcomes

router = APIRouter(tags=["outcomes"])


@router.get("/crashes", response_model=list[Crash])
async def crashes(
    catalogue: CatalogueDep,
    response: Response,
    limit: DriveLimit = summary.DRIVES_PAGE,
    cursor: DriveCursor = None,
) -> list[JsonObject]:
    """A page of the crashed drives, by id (1000 unless asked, at most 10,000): each one's
    crash step, its critical step (the last at which another action avoids the crash), the
    action chosen there, the avoiding actions and whether the drive replayed exactly.
    ``X-Total-Count`` says how many there are, ``X-Next-Cursor`` where the next page starts."""
    total, rows, nxt = catalogue.outcomes.crashes_page(cursor, limit)
    page_headers(response, total, nxt)
    return rows


@router.get("/drives/{drive_id}/outcomes", response_model=DriveOutcomes)
async def drive_outcomes(catalogue: CatalogueDep, drive_id: str = DriveId) -> JsonObject:
    """The drive's branch outcomes per step and action (``B(t, a)``: action a at step t,
    then the greedy DQN), and its outcome Shapley values per step."""
    try:
        return catalogue.drive_outcomes(drive_id)
    except NotFound as e:
        raise HTTPException(404, str(e)) from None
