"""The FastAPI app: built by :func:`create_app`, the analysis loaded in the lifespan."""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib.metadata import version

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from prometheus_client import CollectorRegistry

from analyzer.artefacts import AnalysisFileError, AnalysisFolder, Manifest
from analyzer.compare import compare
from infra.heap import freeze_loaded
from service.analysis import Analysis, AnalysisError
from service.answers import AnswerCache
from service.compute import Compute, InlineCompute, make_compute, single_threaded_blas
from service.middleware import (
    ApiKey,
    BodyLimit,
    ComputeCollector,
    Metrics,
    TrimPages,
    TrustedHost,
)
from service.routes import docs, drives, explain, meta, outcomes, page, summary
from service.schemas import ApiModels, build_models
from service.settings import Settings, get_settings

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None, analysis: Analysis | None = None) -> FastAPI:
    """The service. ``analysis`` may be given preloaded (tests, and ``shapdrive serve``,
    which loads it before binding the port); else the lifespan loads ``settings.analysis``
    and the app refuses to start if it is missing or altered.

    The request models (the state's fields, the action names) are built here from the
    analysis' manifest, so the OpenAPI schema is the analysis' own."""
    settings = settings or get_settings()
    settings.require_key_off_loopback()
    manifest, example_drive = _manifest(settings, analysis)
    models = build_models(manifest, example_drive)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        # the app built below, not the argument: FastAPI may hand its lifespan a wrapper
        async with _serving(app, settings):
            yield

    app = FastAPI(
        title="shapdrive",
        summary=f"Why did the DQN on {manifest.env_id} do this? Exact SHAP, a "
        "surrogate forest's rules and counterfactuals, for any state or recorded step.",
        version=version("shapdrive"),
        lifespan=lifespan,
        docs_url=None,  # served by routes.docs, without a CDN
        redoc_url=None,
    )
    _init_state(app, settings, analysis)
    app.add_exception_handler(RequestValidationError, _validation_error)
    _add_routes(app, models)
    _add_middleware(app, settings, models)
    return app


@asynccontextmanager
async def _serving(app: FastAPI, settings: Settings) -> AsyncIterator[None]:
    """The app's lifetime: the analysis loaded (unless given), the backend made and
    started, the comparison made; the backend closed at the end."""
    single_threaded_blas()  # the event loop computes too (hybrid, inline)
    state = app.state
    if state.analysis is None:
        state.analysis = Analysis(settings.analysis)
    analysis: Analysis = state.analysis
    if state.compute is None:
        state.compute = make_compute(
            settings.compute,
            analysis,
            analysis.folder,
            settings.compute_workers,
            settings.compute_timeout,
        )
    if settings.compare_with is not None and state.comparison is None:
        state.comparison = compare(analysis.folder, settings.compare_with)
    compute: Compute = state.compute
    await compute.start()
    freeze_loaded()  # no full collection walks the loaded analysis again
    log.info(
        "serving analysis %s from %s (compute: %s)",
        analysis.analysis_id,
        analysis.folder,
        settings.compute,
    )
    try:
        yield
    finally:
        await compute.close()


def _init_state(app: FastAPI, settings: Settings, analysis: Analysis | None) -> None:
    """What :mod:`service.deps` hands the routes: the settings, the analysis (None until
    the lifespan loads it), the backend, the comparison, the kept recorded answers and the
    metrics registry."""
    app.state.settings = settings
    app.state.answers = AnswerCache()
    app.state.analysis = analysis
    app.state.compute = None
    app.state.comparison = None
    if analysis is not None and settings.compute == "inline":
        app.state.compute = InlineCompute(analysis)  # usable without the lifespan (tests)
    app.state.registry = CollectorRegistry()
    app.state.registry.register(ComputeCollector(app))


def _add_routes(app: FastAPI, models: ApiModels) -> None:
    app.include_router(explain.make_router(models))
    for module in (drives, outcomes, meta, summary, page, docs):
        app.include_router(module.router)


def _add_middleware(app: FastAPI, settings: Settings, models: ApiModels) -> None:
    """Each added is outside the ones before it; innermost: every check below applies to
    the fast ``POST /explain``."""
    app.add_middleware(explain.FastExplain, options=explain.plain_options(models))
    app.add_middleware(TrimPages)
    if settings.api_key is not None:
        app.add_middleware(ApiKey, key=settings.api_key.get_secret_value())
    app.add_middleware(BodyLimit, limit=settings.max_body_bytes)
    if settings.cors_origins:
        # outside the key: it answers a preflight, which browsers send without the key, and
        # its headers reach every answer (a 401, a 413, the fast /explain)
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["*"],
        )
    app.add_middleware(TrustedHost, names=settings.trusted_names())
    app.add_middleware(Metrics, registry=app.state.registry)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    """422 with FastAPI's usual body, made JSON-safe: a NaN or inf input is echoed as text.
    Registered for :class:`RequestValidationError` alone."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else []

    def safe(v: object) -> object:
        if isinstance(v, float) and not math.isfinite(v):
            return repr(v)
        if isinstance(v, dict):
            return {k: safe(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [safe(x) for x in v]
        return v

    detail = [safe(jsonable_encoder(e, custom_encoder={float: lambda f: f})) for e in errors]
    return JSONResponse(status_code=422, content={"detail": detail})


def _manifest(settings: Settings, analysis: Analysis | None) -> tuple[Manifest, str | None]:
    """The manifest (and a drive id for the examples) of the analysis to serve."""
    if analysis is not None:
        return analysis.artefacts.manifest, analysis.catalogue.first_drive
    try:
        return AnalysisFolder(settings.analysis).manifest, None
    except AnalysisFileError as e:
        raise AnalysisError(str(e)) from None
