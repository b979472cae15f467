"""Typed dependencies: what the routes take from the app, read in this one place.

:func:`service.main.create_app` and its lifespan keep them in ``app.state``; a route
declares ``analysis: AnalysisDep``, ``compute: ComputeDep``, ... and never reads
``app.state`` itself, so a test can swap any of them with
``app.dependency_overrides[get_...]``. (The fast path of ``POST /explain``,
:class:`service.routes.explain.FastExplain`, is middleware and has no dependencies: it
reads the same two, the analysis and the backend, from the app.)
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from prometheus_client import CollectorRegistry

from service.analysis import Analysis
from service.compute import BackendHealth, Compute
from service.settings import Settings


async def get_analysis(request: Request) -> Analysis:
    return request.app.state.analysis


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_compute(request: Request) -> Compute:
    """The backend; 503 before the lifespan has made one (an app used without it)."""
    compute = request.app.state.compute
    if compute is None:
        raise HTTPException(503, "the compute backend is not running")
    return compute


async def get_backend_health(request: Request) -> BackendHealth | None:
    """The backend's health; None when there is no backend yet."""
    compute = request.app.state.compute
    return None if compute is None else compute.health()


async def get_comparison(request: Request) -> dict[str, Any] | None:
    """``GET /compare``'s answer, made at start-up from ``--compare-with``; else None."""
    return request.app.state.comparison


async def get_registry(request: Request) -> CollectorRegistry:
    """The app's own Prometheus registry (one per app, so tests' apps do not mix)."""
    return request.app.state.registry


AnalysisDep = Annotated[Analysis, Depends(get_analysis)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
ComputeDep = Annotated[Compute, Depends(get_compute)]
BackendHealthDep = Annotated[BackendHealth | None, Depends(get_backend_health)]
ComparisonDep = Annotated[dict[str, Any] | None, Depends(get_comparison)]
RegistryDep = Annotated[CollectorRegistry, Depends(get_registry)]
