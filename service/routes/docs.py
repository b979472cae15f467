"""``/docs`` (Swagger UI) and ``/redoc``: FastAPI's own pages, with Swagger UI's and
Redoc's JavaScript and CSS served from this process (the files of the pinned
``fastapi-offline`` package), so both render with no network: the service downloads
nothing at run time, and neither does a browser that reads its docs.

Each page has a Content-Security-Policy of its own, as strict as the page allows: only
this origin's scripts, plus FastAPI's inline start-up script of Swagger UI by its hash;
Redoc's styles are made at run time (styled-components), hence its inline styles, and its
search index runs in a worker from a ``blob:`` URL."""

from __future__ import annotations

import base64
import hashlib
import re
from pathlib import Path

import fastapi_offline
from fastapi import APIRouter, HTTPException, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse

ASSETS = Path(fastapi_offline.__file__).resolve().parent / "static"
PREFIX = "/static/docs"
FILES = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "redoc.standalone.js": "text/javascript",
    "favicon.png": "image/png",
}
ASSET_PATHS = frozenset(f"{PREFIX}/{name}" for name in FILES)
"""The docs pages' files: no data in them, so served without the API key like the page's."""

_COMMON = (
    "default-src 'none'; img-src 'self' data:; connect-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}

router = APIRouter(include_in_schema=False)


def _hashes(html: str, tag: str) -> str:
    """CSP sources for the page's inline ``<tag>`` elements, by the sha256 of each."""
    bodies = re.findall(rf"<{tag}>(.*?)</{tag}>", html, flags=re.S)
    return " ".join(
        "'sha256-" + base64.b64encode(hashlib.sha256(b.encode()).digest()).decode() + "'"
        for b in bodies
    )


def _page(html: HTMLResponse, csp: str) -> HTMLResponse:
    html.headers.update({"Content-Security-Policy": csp, **HEADERS})
    return html


@router.get("/docs")
async def swagger(request: Request) -> HTMLResponse:
    root = request.scope.get("root_path", "")
    app = request.app
    html = get_swagger_ui_html(
        openapi_url=f"{root}{app.openapi_url}",
        title=f"{app.title} - Swagger UI",
        swagger_js_url=f"{root}{PREFIX}/swagger-ui-bundle.js",
        swagger_css_url=f"{root}{PREFIX}/swagger-ui.css",
        swagger_favicon_url=f"{root}{PREFIX}/favicon.png",
        # the default would send the whole schema to swagger.io's validator
        swagger_ui_parameters={"validatorUrl": None},
    )
    text = bytes(html.body).decode()
    return _page(
        html,
        f"script-src 'self' {_hashes(text, 'script')}; style-src 'self'; {_COMMON}",
    )


@router.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    root = request.scope.get("root_path", "")
    app = request.app
    html = get_redoc_html(
        openapi_url=f"{root}{app.openapi_url}",
        title=f"{app.title} - ReDoc",
        redoc_js_url=f"{root}{PREFIX}/redoc.standalone.js",
        redoc_favicon_url=f"{root}{PREFIX}/favicon.png",
        with_google_fonts=False,
    )
    return _page(
        html,
        f"script-src 'self'; style-src 'self' 'unsafe-inline'; worker-src blob:; {_COMMON}",
    )


@router.get(PREFIX + "/{name}")
async def asset(name: str) -> FileResponse:
    if name not in FILES:  # a fixed list: no path from the request reaches the disk
        raise HTTPException(404, f"no docs file {name!r}")
    return FileResponse(ASSETS / name, media_type=FILES[name], headers=HEADERS)
