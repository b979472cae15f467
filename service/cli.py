"""``shapdrive serve``: the explanation service on one analysis."""

from __future__ import annotations

import argparse
import errno
import json
import shlex
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from infra.flags import CommandParser, flag

if TYPE_CHECKING:
    from fastapi import FastAPI

    from service.settings import Settings


@dataclass(frozen=True)
class ServiceOptions:
    """How ``serve`` and ``demo`` run the service. The defaults are
    :class:`service.settings.Settings`' (a test holds them equal)."""

    host: str = "127.0.0.1"
    """Bind address; anything but loopback needs an API key."""
    port: int = 8000
    """TCP port to serve on."""
    api_key: str | None = None
    """Required off loopback (header X-API-Key or Authorization: Bearer); or set
    SHAPDRIVE_API_KEY."""
    cors_origin: tuple[str, ...] | None = field(
        default=None, metadata=flag(repeat=True, metavar="ORIGIN")
    )
    """Allow this origin by CORS (repeatable); default: CORS off."""
    trusted_host: tuple[str, ...] | None = field(
        default=None, metadata=flag(repeat=True, metavar="NAME")
    )
    """Answer requests whose Host header is NAME (repeatable), besides 127.0.0.1,
    localhost, [::1] and the --host address; or set SHAPDRIVE_TRUSTED_HOSTS."""
    log_level: str = "warning"
    """uvicorn's log level (critical, error, warning, info, debug, trace)."""


@dataclass(frozen=True)
class ServeOptions:
    """``shapdrive serve``'s flags, beside :class:`ServiceOptions`."""

    analysis: Path
    """The analysis folder (``shapdrive analyze``)."""
    compare_with: Path | None = field(default=None, metadata=flag(metavar="DIR"))
    """A second analysis, for GET /compare."""


@dataclass(frozen=True)
class DemoOptions:
    """``shapdrive demo``'s flags, beside :class:`ServiceOptions`."""

    out: Path = Path("out/demo")
    """Output folder: drives/ and analysis/ go in it."""
    episodes: int = 100
    """Episodes per policy, in the evaluation and in the analysis' closed loop."""
    drives: int = 40
    """Drives of the paper model to record."""
    no_serve: bool = False
    """Stop after the analysis."""


def bind(host: str, port: int) -> socket.socket:
    """The service's socket, bound now, so that a busy port fails before any work is done
    (``demo`` binds it before its pipeline) and nothing else takes the port meanwhile.
    It listens only once uvicorn serves on it: until then a connection is refused, not
    left waiting."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as e:
        raise OSError(f"cannot bind {host}: {e.strerror}") from None
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn does
    try:
        sock.bind(addr)
    except OSError as e:
        sock.close()
        if e.errno == errno.EADDRINUSE:
            raise OSError(f"port {port} on {host} is in use; pass --port N") from None
        raise OSError(f"cannot bind {host}:{port}: {e.strerror}") from None
    return sock


def curl_hint(url: str, body: str, key: bool) -> str:
    """A ``curl`` command to paste: the API key, if any, comes from the environment, in
    double quotes so that the shell expands it (and the key is never printed)."""
    auth = ' -H "X-API-Key: $SHAPDRIVE_API_KEY"' if key else ""
    cmd = f"curl -s {url}/explain -H 'content-type: application/json'{auth} -d {shlex.quote(body)}"
    return cmd + ("  # the key from $SHAPDRIVE_API_KEY" if key else "")


def _settings(args: argparse.Namespace) -> Settings:
    """The service's settings: the flags given, and ``SHAPDRIVE_*`` variables (read by
    :class:`service.settings.Settings`, nowhere else) for the rest. A flag wins over its
    variable; an empty ``--api-key`` counts as not given."""
    from service.settings import Settings  # lazy: pydantic-settings, not for --help

    flags = {
        "analysis": args.analysis,
        "host": args.host,
        "port": args.port,
        "api_key": args.api_key or None,
        "cors_origins": args.cors_origin or None,
        "trusted_hosts": args.trusted_host or None,
        "compare_with": getattr(args, "compare_with", None),  # serve has it, demo not
    }
    settings = Settings(**{k: v for k, v in flags.items() if v is not None})
    settings.require_key_off_loopback()
    return settings


def _run(app: FastAPI, sock: socket.socket, log_level: str, started: Callable[[], None]) -> None:
    """uvicorn on ``sock``; ``started`` runs once the lifespan is up and the socket
    listens, so whatever it prints is true when it is read."""
    import uvicorn  # lazy: the CLI starts without the server

    class Server(uvicorn.Server):
        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets)
            if self.started:
                started()

    host, port = sock.getsockname()[:2]
    config = uvicorn.Config(app, host=host, port=port, log_level=log_level, workers=1)
    Server(config).run(sockets=[sock])


def cmd_serve(args: argparse.Namespace, sock: socket.socket | None = None) -> int:
    # lazy: FastAPI and the analyzer load only for the command that serves
    from service.analysis import Analysis
    from service.main import create_app

    settings = _settings(args)
    sock = sock or bind(args.host, args.port)
    try:
        analysis = Analysis(settings.analysis)  # fail fast, before serving
        app = create_app(settings, analysis)
    except BaseException:
        sock.close()
        raise
    host = f"[{args.host}]" if ":" in args.host else args.host
    url = f"http://{host}:{args.port}"
    example = {f: round(v, 4) for f, v in analysis.artefacts.manifest.example.items()}
    hint = curl_hint(url, json.dumps({"state": example}), settings.api_key is not None)

    def started() -> None:
        print(
            f"serving analysis {analysis.analysis_id} ({analysis.folder}) at {url}  "
            f"(docs: {url}/docs; Ctrl-C stops)"
        )
        print(f"try: {hint}", flush=True)

    _run(app, sock, args.log_level, started)
    return 0


def register(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "serve",
        help="serve /explain for an analysis (FastAPI)",
        description="Serve explanations of any state or recorded step of an "
        "analysis over HTTP. Binds 127.0.0.1 unless told otherwise; any other "
        "address needs an API key.",
        flags=lambda: (ServeOptions, ServiceOptions),
    )
    p.set_defaults(func=cmd_serve)


def cmd_demo(args: argparse.Namespace) -> int:
    """The whole pipeline on the shipped defaults: evaluate, record, analyze, serve."""
    root = Path(__file__).resolve().parents[1]
    models = root / "data" / "models"
    out = Path(args.out)
    paper, safe = models / "dqn_paper.zip", models / "dqn_safe_gap.zip"
    for m in (paper, safe):
        if not m.is_file():
            raise FileNotFoundError(f"the shipped model {m} is missing; run `make models`")
    sock = None
    if not args.no_serve:  # what would stop the service fails now, not after the pipeline
        args.analysis = str(out / "analysis")
        _settings(args)
        sock = bind(args.host, args.port)
    try:
        return _demo(args, paper, safe, sock)
    finally:
        if sock is not None:
            sock.close()  # uvicorn has closed it already, unless the pipeline failed


def _demo(args: argparse.Namespace, paper: Path, safe: Path, sock: socket.socket | None) -> int:
    """The pipeline, then the service on ``sock`` (None: ``--no-serve``)."""
    # lazy: the pipeline and the recorder load only for the command that runs them
    from analyzer.pipeline import AnalyzeConfig, analyze
    from analyzer.report import print_summary, stage_bars
    from infra.progress import bar
    from recorder.evaluate import EvalConfig, evaluate_policy, markdown_table, summarise
    from recorder.record import RecordConfig, record

    out = Path(args.out)

    print(f"1/3 evaluate: the shipped models against IDM, {args.episodes} seeded episodes each")
    cfg = EvalConfig(episodes=args.episodes, seed=0, workers=2)
    results = {}
    for spec in (str(paper), str(safe), "idm"):
        name = Path(spec).stem if spec.endswith(".zip") else spec
        with bar(cfg.episodes, f"evaluate {name}", "episode") as b:
            results[name] = summarise(evaluate_policy(spec, cfg, progress=b.update))
    print(markdown_table(results))

    drives = out / "drives"
    print(f"2/3 record: {args.drives} drives of {paper.name} -> {drives}")
    with bar(args.drives, "record", "drive") as b:
        sessions = record(
            RecordConfig(
                model=paper, out=drives, drives=args.drives, seed=0, workers=2, overwrite=True
            ),
            progress=lambda d, n: b.update(d),
        )
    for s in sessions:
        print(f"  {s.path}: {s.drives} drives, {s.steps} steps")

    analysis = out / "analysis"
    print(f"3/3 analyze -> {analysis}")
    with stage_bars() as progress:
        analyze(
            AnalyzeConfig(
                inputs=(drives,),
                out=analysis,
                seed=0,
                overwrite=True,
                closed_loop_episodes=args.episodes,
            ),
            progress=progress,
        )
    print_summary(analysis)
    print(f"  figures: {analysis / 'figures'}")
    if args.no_serve:
        print(f"done; serve it with: shapdrive serve --analysis {analysis}")
        return 0
    return cmd_serve(args, sock)


def register_demo(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "demo",
        help="evaluate, record, analyze and serve, on the shipped models",
        description="The main job on the shipped defaults: evaluate the shipped "
        "models, record drives of the paper model, analyze them, then serve "
        "the analysis until Ctrl-C.",
        flags=lambda: (DemoOptions, ServiceOptions),
    )
    p.set_defaults(func=cmd_demo)
