"""``POST /explain`` and ``POST /explain/batch``.

The event loop validates and returns bytes; the numbers come from :mod:`service.jobs`,
on the compute backend (see :mod:`service.compute`). The routes are made per app
(:func:`make_router`) from the analysis' request models; no ``from __future__ import
annotations`` here, since FastAPI reads the endpoints' annotations as objects."""

from collections.abc import Awaitable, Callable
from functools import partial
from types import SimpleNamespace

import orjson
from fastapi import APIRouter, HTTPException, Response
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel

from infra.ids import _ID
from service.answers import AnswerCache
from service.artefacts import Artefacts
from service.asgi import ASGIApp, Message, Receive, Scope, Send
from service.catalogue import DriveCatalogue, NotFound
from service.compute import Compute, ComputeError, JobKind
from service.deps import AnswersDep, ArtefactsDep, CatalogueDep, ComputeDep, SettingsDep
from service.schemas import ApiModels, BatchBody, BatchResponse, ExplainBody, Explanation

JSON = "application/json"
_EXPLAIN_ROUTE = SimpleNamespace(path="/explain")


def _g(v: float | None, none: str) -> str:
    return none if v is None else f"{v:g}"


def _inside(v: float, lo: float | None, hi: float | None) -> bool:
    return (lo is None or lo <= v) and (hi is None or v <= hi)


def _values(
    states: list[BaseModel], models: ApiModels, artefacts: Artefacts, loc: tuple[str, ...]
) -> list[list[float]]:
    """States in feature order; 422 naming the field for a value outside its range."""
    rows = [models.values(s) for s in states]
    errors: list[dict[str, object]] = []
    for i, row in enumerate(rows):
        for f, v in zip(models.features, row, strict=True):
            lo, hi = artefacts.ranges[f]
            if not _inside(v, lo, hi):
                where = (*loc, i, f) if loc[-1] == "states" else (*loc, f)
                errors.append(
                    {
                        "type": "out_of_range",
                        "loc": where,
                        "input": v,
                        "msg": f"{f} = {v:g} is outside its range "
                        f"[{_g(lo, '-inf')}, {_g(hi, 'inf')}]",
                    }
                )
                if len(errors) >= 20:
                    raise RequestValidationError(errors)
    if errors:
        raise RequestValidationError(errors)
    return rows


def _baseline(
    req: ExplainBody | BatchBody, models: ApiModels, artefacts: Artefacts
) -> tuple[float, ...] | None:
    """A reference baseline's state in feature order; None for the analysis' own."""
    state = models.reference(req.baseline)
    if state is None:
        return None
    return tuple(_values([state], models, artefacts, ("body", "baseline", "reference"))[0])


async def _submit(compute: Compute, kind: JobKind, *args: object) -> bytes:
    try:
        return await compute.submit(kind, *args)
    except ComputeError as e:
        raise HTTPException(503, str(e), headers=_retry_after(e)) from None


async def recorded_answer(
    answers: AnswerCache,
    submit: Callable[..., Awaitable[bytes]],
    row: int,
    baseline: object,
    contrast: str | None,
    counterfactual: bool,
    target_se: float | None,
) -> bytes:
    """A recorded step's answer: with the analysis' baseline and SE, the bytes sent last
    time if they are kept (:mod:`service.answers`), else ``submit``'s, kept."""
    if baseline is not None or target_se is not None:
        return await submit("recorded", row, baseline, contrast, counterfactual, target_se)
    key = (row, contrast, counterfactual)
    body = answers.get(key)
    if body is None:
        body = await submit("recorded", row, None, contrast, counterfactual, None)
        answers.put(key, body)
    return body


def _retry_after(e: ComputeError) -> dict[str, str] | None:
    """``Retry-After`` when a compute process is being replaced: a retry then succeeds."""
    return None if e.retry_after is None else {"Retry-After": str(e.retry_after)}


def make_router(models: ApiModels) -> APIRouter:
    """The explain routes, typed with one analysis' request models: the endpoints are
    written against :class:`service.schemas.ExplainBody` and ``BatchBody``, and their
    ``req`` annotation is then set to the analysis' own model, which FastAPI validates
    the body with and names in the OpenAPI schema."""
    router = APIRouter(tags=["explain"])

    async def explain(
        req: ExplainBody,
        artefacts: ArtefactsDep,
        catalogue: CatalogueDep,
        compute: ComputeDep,
        answers: AnswersDep,
    ) -> Response:
        """Why the DQN chose its action here: Q-values, SHAP of every action's Q (exact, or
        sampled with standard errors to the analysis' tolerance or `target_se`), the
        surrogate forest's vote and rule, a contrast and counterfactuals, with provenance."""
        baseline = _baseline(req, models, artefacts)
        if req.state is not None:
            x = _values([req.state], models, artefacts, ("body", "state"))[0]
            job = (x, baseline, req.contrast, req.counterfactual, req.target_se)
            body = await _submit(compute, "states", job)
        else:
            assert req.drive is not None and req.step is not None  # the model's validator
            try:
                row = catalogue.recorded(req.drive, req.step)
            except NotFound as e:
                raise HTTPException(404, str(e)) from None
            options = (baseline, req.contrast, req.counterfactual, req.target_se)
            body = await recorded_answer(answers, partial(_submit, compute), row, *options)
        return Response(body, media_type=JSON)

    async def explain_batch(
        req: BatchBody, artefacts: ArtefactsDep, settings: SettingsDep, compute: ComputeDep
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
        x = _values(req.states, models, artefacts, ("body", "states"))
        body = await _submit(
            compute,
            "batch",
            x,
            _baseline(req, models, artefacts),
            req.contrast,
            req.counterfactual,
            req.target_se,
        )
        return Response(body, media_type=JSON)

    explain.__annotations__["req"] = models.ExplainRequest
    explain_batch.__annotations__["req"] = models.BatchRequest
    router.post("/explain", response_model=Explanation)(explain)
    router.post("/explain/batch", response_model=BatchResponse)(explain_batch)
    return router


Options = tuple[object, str | None, bool, float | None]
"""(baseline, contrast, counterfactual, target SE) of an explain job."""


def plain_options(models: ApiModels) -> Options:
    """(baseline, contrast, counterfactual, target SE) of a body that gives only ``state``
    (or a recorded step): the route's defaults, taken from its model."""
    fields = models.ExplainRequest.model_fields
    return (
        fields["baseline"].default,
        fields["contrast"].default,
        bool(fields["counterfactual"].default),
        fields["target_se"].default,
    )


def plain_state(body: bytes, artefacts: Artefacts) -> list[float] | None:
    """The state of a body that is exactly ``{"state": {<every feature>: number}}`` with
    every value finite and in range, in feature order; None for anything else.

    This is the common what-if request. Everything it does not accept goes to the FastAPI
    route, whose validation then answers with the usual messages, so the fast path can
    only ever accept what the route accepts (tested, byte for byte).
    """
    try:
        doc = orjson.loads(body)
    except orjson.JSONDecodeError:
        return None
    if type(doc) is not dict or len(doc) != 1:
        return None
    state = doc.get("state")
    if type(state) is not dict or state.keys() != artefacts.feature_set:
        return None
    x = []
    for f in artefacts.features:
        v = state[f]
        if type(v) is not float and type(v) is not int:  # bool is neither
            return None
        v = float(v)
        lo, hi = artefacts.ranges[f]
        if not (v == v and _inside(v, lo, hi)):  # NaN fails too
            return None
        x.append(v)
    return x


def plain_recorded(body: bytes, catalogue: DriveCatalogue) -> int | None:
    """The row of a body that is exactly ``{"drive": <id>, "step": <int >= 0>}`` naming a
    recorded step; None for anything else (an unknown step too: the route answers it with
    its 404). As :func:`plain_state`, it accepts only what the route accepts."""
    try:
        doc = orjson.loads(body)
    except orjson.JSONDecodeError:
        return None
    if type(doc) is not dict or doc.keys() != {"drive", "step"}:
        return None
    drive, step = doc["drive"], doc["step"]
    if type(drive) is not str or type(step) is not int or step < 0 or not _ID.fullmatch(drive):
        return None
    try:
        return catalogue.recorded(drive, step)
    except (NotFound, ValueError, OverflowError):
        return None


class FastExplain:
    """``POST /explain`` of a plain what-if state, or a plain recorded step, without
    FastAPI's per-request machinery
    (routing, dependency injection, pydantic, the response class), which measured on the
    ASGI app alone is most of the event loop's time a request. It sits inside the
    metrics, size-limit and API-key middleware, so those apply as to every request, and it
    computes the same job as :func:`explain`; any other body is replayed to the route.
    """

    def __init__(self, app: ASGIApp, options: Options) -> None:
        self.app = app
        self.options = options

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] != "/explain" or scope["method"] != "POST":
            return await self.app(scope, receive, send)
        if not _json_content(scope):
            return await self.app(scope, receive, send)
        messages = []
        body = b""
        while True:
            msg = await receive()
            messages.append(msg)
            if msg["type"] != "http.request":
                break
            body += msg.get("body", b"")
            if not msg.get("more_body", False):
                break
        state = scope["app"].state
        whole = messages[-1]["type"] == "http.request"
        x = plain_state(body, state.analysis.artefacts) if whole else None
        row = plain_recorded(body, state.analysis.catalogue) if whole and x is None else None
        if x is None and row is None:

            async def replay() -> Message:
                return messages.pop(0) if messages else await receive()

            return await self.app(scope, replay, send)
        scope["route"] = _EXPLAIN_ROUTE  # the metrics label it as the route would be
        status, extra = 200, []
        try:
            if x is not None:
                out = await state.compute.submit("states", (x, *self.options))
            else:
                assert row is not None  # x is None here
                out = await recorded_answer(state.answers, state.compute.submit, row, *self.options)
        except ComputeError as e:
            status, out = 503, orjson.dumps({"detail": str(e)})
            extra = [(k.lower().encode(), v.encode()) for k, v in (_retry_after(e) or {}).items()]
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-length", str(len(out)).encode()),
                    (b"content-type", b"application/json"),
                    *extra,
                ],
            }
        )
        await send({"type": "http.response.body", "body": out})


def _json_content(scope: Scope) -> bool:
    for name, value in scope["headers"]:
        if name == b"content-type":
            return bool(value.split(b";", 1)[0].strip().lower() == b"application/json")
    return False
