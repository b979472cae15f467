"""Typed dependencies: what the routes take from the app, read in this one place.

:func:`service.main.create_app` and its lifespan keep them in ``app.state``; a route
declares ``analysis: AnalysisDep``, ``compute: ComputeDep``, ... and never reads
``app.state`` itself, so a test can swap any of them with
``app.dependency_overrides[get_...]``. A route takes the part of the analysis it reads:
its artefacts, its drive catalogue, its explanations or its overview. (The fast path of
``POST /explain``, :class:`service.routes.explain.FastExplain`, is middleware and has no
dependencies: it reads the same, the analysis and the backend, from the app.)
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request
from prometheus_client import CollectorRegistry

from infra.jsontypes import JsonObject
from service.analysis import Analysis
from service.answers import AnswerCache
from service.artefacts import Artefacts
from service.catalogue import DriveCatalogue
from service.compute import BackendHealth, Compute
from service.settings import Settings
from service.summary import Overview


def _analysis(request: Request) -> Analysis:
    analysis: Analysis = request.app.state.analysis
    return analysis


async def get_artefacts(request: Request) -> Artefacts:
    return _analysis(request).artefacts


async def get_catalogue(request: Request) -> DriveCatalogue:
    return _analysis(request).catalogue


async def get_overview(request: Request) -> Overview:
    return _analysis(request).overview


async def get_app_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_compute(request: Request) -> Compute:
    """The backend; 503 before the lifespan has made one (an app used without it)."""
    compute: Compute | None = request.app.state.compute
    if compute is None:
        raise HTTPException(503, "the compute backend is not running")
    return compute


async def get_backend_health(request: Request) -> BackendHealth | None:
    """The backend's health; None when there is no backend yet."""
    compute: Compute | None = request.app.state.compute
    return None if compute is None else compute.health()


async def get_comparison(request: Request) -> JsonObject | None:
    """``GET /compare``'s answer, made at start-up from ``--compare-with``; else None."""
    comparison: JsonObject | None = request.app.state.comparison
    return comparison


async def get_answers(request: Request) -> AnswerCache:
    """The recorded steps' answers the event loop keeps (:mod:`service.answers`)."""
    answers: AnswerCache = request.app.state.answers
    return answers


async def get_registry(request: Request) -> CollectorRegistry:
    """The app's own Prometheus registry (one per app, so tests' apps do not mix)."""
    registry: CollectorRegistry = request.app.state.registry
    return registry


ArtefactsDep = Annotated[Artefacts, Depends(get_artefacts)]
CatalogueDep = Annotated[DriveCatalogue, Depends(get_catalogue)]
OverviewDep = Annotated[Overview, Depends(get_overview)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
ComputeDep = Annotated[Compute, Depends(get_compute)]
BackendHealthDep = Annotated[BackendHealth | None, Depends(get_backend_health)]
ComparisonDep = Annotated[JsonObject | None, Depends(get_comparison)]
RegistryDep = Annotated[CollectorRegistry, Depends(get_registry)]
AnswersDep = Annotated[AnswerCache, Depends(get_answers)]
