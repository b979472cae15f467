"""``GET /``: the what-if page, static files committed in ``service/static`` (no build
step, no CDN), served with a restrictive Content-Security-Policy."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

STATIC = Path(__file__).resolve().parents[1] / "static"

CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
"""Only this origin's script, styles and API: no inline code, no third party, no framing."""

HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}

FILES = {
    "app.js": "text/javascript",
    "summary.js": "text/javascript",
    "app.css": "text/css",
    "favicon.svg": "image/svg+xml",
}

router = APIRouter(tags=["page"])


@router.get("/", include_in_schema=False)
async def index() -> FileResponse:
    """Scrub a recorded drive, or move the features and see why: built from ``/model``."""
    return FileResponse(STATIC / "index.html", media_type="text/html", headers=HEADERS)


@router.get("/favicon.ico", include_in_schema=False)
async def favicon() -> FileResponse:
    """The icon, for clients that ask for it without reading the page's ``<link>``."""
    return await static("favicon.svg")


@router.get("/static/{name}", include_in_schema=False)
async def static(name: str) -> FileResponse:
    if name not in FILES:  # a fixed list: no path from the request reaches the disk
        raise HTTPException(404, f"no static file {name!r}")
    return FileResponse(STATIC / name, media_type=FILES[name], headers=HEADERS)
