"""``shapdrive serve``: the explanation service on one analysis."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.analysis import Analysis
    from service.main import create_app
    from service.settings import Settings

    key = args.api_key or os.environ.get("SHAPDRIVE_API_KEY")
    settings = Settings(
        analysis=Path(args.analysis),
        host=args.host,
        port=args.port,
        api_key=key,
        cors_origins=args.cors_origin or [],
    )
    settings.require_key_off_loopback()
    analysis = Analysis(settings.analysis)  # fail fast, before binding the port
    app = create_app(settings, analysis)
    url = f"http://{args.host}:{args.port}"
    body = json.dumps(
        {"state": {"d": 11.56, "ego_vx": 20.0, "ego_vy": 0.0, "front_vx": 21.17, "front_vy": 0.0}}
    )
    auth = " -H 'X-API-Key: $SHAPDRIVE_API_KEY'" if key else ""
    print(
        f"serving analysis {analysis.analysis_id} ({analysis.folder}) at {url}  "
        f"(docs: {url}/docs; Ctrl-C stops)"
    )
    print(
        f"try: curl -s {url}/explain -H 'content-type: application/json'{auth} -d '{body}'",
        flush=True,
    )
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level, workers=1)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="serve /explain for an analysis (FastAPI)",
        description="Serve explanations of any state or recorded step of an "
        "analysis over HTTP. Binds 127.0.0.1 unless told otherwise; any other "
        "address needs an API key.",
    )
    p.add_argument("--analysis", required=True, help="analysis folder (shapdrive analyze)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    p.add_argument("--api-key", help="required off loopback; or set SHAPDRIVE_API_KEY")
    p.add_argument(
        "--cors-origin",
        action="append",
        metavar="ORIGIN",
        help="allow this origin by CORS (default: CORS off); repeatable",
    )
    p.add_argument("--log-level", default="warning", help="uvicorn log level")
    p.set_defaults(func=cmd_serve)
