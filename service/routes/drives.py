"""``GET /drives`` and ``GET /drives/{id}``: the recorded drives of the analysis."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Path

from recorder.ids import _ID
from service.analysis import NotFound
from service.deps import AnalysisDep
from service.schemas import Drive, DriveSummary

router = APIRouter(tags=["drives"])
DriveId = Path(pattern=_ID.pattern, max_length=128, description="a drive id from GET /drives")


@router.get("/drives", response_model=list[DriveSummary])
async def drives(analysis: AnalysisDep) -> list[DriveSummary]:
    return analysis.drives()  # type: ignore[return-value]


@router.get("/drives/{drive_id}", response_model=Drive)
async def drive(analysis: AnalysisDep, drive_id: str = DriveId) -> Drive:
    """Every step of a drive, with its actions, Q-values and SHAP values."""
    try:
        return analysis.drive(drive_id)  # type: ignore[return-value]
    except NotFound as e:
        raise HTTPException(404, str(e)) from None
