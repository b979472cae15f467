"""Typed dependencies: the loaded analysis and the settings."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.analysis import Analysis
from service.settings import Settings


async def get_analysis(request: Request) -> Analysis:
    return request.app.state.analysis


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


AnalysisDep = Annotated[Analysis, Depends(get_analysis)]
SettingsDep = Annotated[Settings, Depends(get_app_settings)]
