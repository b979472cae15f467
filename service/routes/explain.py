"""``POST /explain`` and ``POST /explain/batch``.

The event loop validates and returns bytes; the numbers come from :mod:`service.jobs`,
on the compute backend (see :mod:`service.compute`)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.exceptions import RequestValidationError

from recorder.names import FEATURES
from service.analysis import Analysis, NotFound
from service.compute import ComputeError
from service.deps import AnalysisDep, SettingsDep
from service.schemas import BatchRequest, BatchResponse, ExplainRequest, Explanation, Reference

router = APIRouter(tags=["explain"])
JSON = "application/json"


def _values(states: list[Any], analysis: Analysis, loc: tuple) -> list[list[float]]:
    """States in FEATURES order; 422 naming the field for a value outside its range."""
    rows = [[getattr(s, f) for f in FEATURES] for s in states]
    errors = []
    for i, row in enumerate(rows):
        for f, v in zip(FEATURES, row, strict=True):
            lo, hi = analysis.ranges[f]
            if not lo <= v <= hi:
                where = (*loc, i, f) if loc[-1] == "states" else (*loc, f)
                errors.append(
                    {
                        "type": "out_of_range",
                        "loc": where,
                        "input": v,
                        "msg": f"{f} = {v:g} is outside its physical range [{lo:g}, {hi:g}]",
                    }
                )
                if len(errors) >= 20:
                    raise RequestValidationError(errors)
    if errors:
        raise RequestValidationError(errors)
    return rows


def _baseline(req: ExplainRequest | BatchRequest, analysis: Analysis) -> tuple | None:
    if isinstance(req.baseline, Reference):
        return tuple(
            _values([req.baseline.reference], analysis, ("body", "baseline", "reference"))[0]
        )
    return None


async def _submit(request: Request, kind: str, *args: Any) -> bytes:
    try:
        return await request.app.state.compute.submit(kind, *args)
    except ComputeError as e:
        raise HTTPException(503, str(e)) from None


@router.post("/explain", response_model=Explanation)
async def explain(req: ExplainRequest, analysis: AnalysisDep, request: Request) -> Response:
    """Why the DQN chose its action here: Q-values, exact SHAP of every action's Q, the
    surrogate forest's vote and rule, a contrast and counterfactuals, with provenance."""
    baseline = _baseline(req, analysis)
    if req.state is not None:
        x = _values([req.state], analysis, ("body", "state"))[0]
        body = await _submit(request, "states", (x, baseline, req.contrast, req.counterfactual))
    else:
        try:
            row = analysis.recorded(req.drive, req.step)
        except NotFound as e:
            raise HTTPException(404, str(e)) from None
        body = await _submit(request, "recorded", row, baseline, req.contrast, req.counterfactual)
    return Response(body, media_type=JSON)


@router.post("/explain/batch", response_model=BatchResponse)
async def explain_batch(
    req: BatchRequest, analysis: AnalysisDep, settings: SettingsDep, request: Request
) -> Response:
    """Many what-if states in one call (counterfactuals off unless asked for)."""
    if len(req.states) > settings.batch_cap:
        raise HTTPException(
            413,
            f"{len(req.states)} states is over the cap of "
            f"{settings.batch_cap} per call; split the batch",
        )
    if not req.states:
        return Response(b'{"explanations":[]}', media_type=JSON)
    x = _values(req.states, analysis, ("body", "states"))
    body = await _submit(
        request, "batch", x, _baseline(req, analysis), req.contrast, req.counterfactual
    )
    return Response(body, media_type=JSON)
