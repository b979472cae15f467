"""``shapdrive analyze``, ``why``, ``timeline``, ``view`` and ``compare``: thin wrappers over
:func:`analyzer.pipeline.analyze` and the analysis folder. ``analyze``'s flags are
:class:`analyzer.pipeline.config.AnalyzeConfig`'s fields (:mod:`infra.flags`)."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import quote

from infra.flags import CommandParser, flag, from_args
from infra.ids import validate_id
from infra.progress import bar

if TYPE_CHECKING:
    from analyzer.artefacts import AnalysisFolder


def cmd_analyze(args: argparse.Namespace) -> int:
    # imported when the command runs, so that the CLI starts fast
    from analyzer.pipeline import AnalyzeConfig, analyze
    from analyzer.report import print_summary, stage_bars

    cfg = from_args(AnalyzeConfig, args)
    with stage_bars() as progress:
        out = analyze(cfg, progress=progress)
    print_summary(out)
    return 0


def _analyze_flags() -> tuple[type, ...]:
    from analyzer.pipeline.config import AnalyzeConfig  # imported when flags are made

    return (AnalyzeConfig,)


def register(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "analyze",
        help="exact SHAP, feature selection and a distilled random forest",
        description="Explain every recorded step with exact Shapley values of each action's "
        "Q-value, select the features that matter, distil the DQN into a random forest on "
        "them, measure its fidelity, and write Parquet, model files and figures to --out.",
        flags=_analyze_flags,
    )
    p.set_defaults(func=cmd_analyze)
    register_why(sub)


@dataclass(frozen=True)
class WhyOptions:
    """``shapdrive why``."""

    analysis: str = field(metadata=flag(positional=True, metavar="DIR"))
    """Analysis folder."""
    drive: str
    """The drive whose crash to explain (an id of the analysis, e.g. 4e58ccbf-0-0032)."""
    top: int = 3
    """How many reasons of each kind to give (SHAP of the chosen action, outcome values)."""
    raw_rule: bool = False
    """Print each rule's raw path too: its tests in the tree's order, before merging."""


def cmd_why(args: argparse.Namespace) -> int:
    # imported when the command runs, so that the CLI starts fast
    from analyzer.artefacts import AnalysisFolder
    from analyzer.why import crash_story

    opts = from_args(WhyOptions, args)
    story = crash_story(AnalysisFolder(Path(opts.analysis)), opts.drive, opts.top, opts.raw_rule)
    print(story.text, file=sys.stdout if story.status == 0 else sys.stderr)
    return story.status


def register_why(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "why",
        help="tell a crashed drive's story: the decision that caused it, and why",
        description="In plain words, from an analysis folder: where the drive crashed, the "
        "critical decision (the last step at which another action avoids the crash), what "
        "each action there would have led to, the SHAP reasons of the action chosen, and "
        "what seeing each feature did to the outcome, and the surrogates' rules there, each "
        "feature's tests merged into one interval. Exit status 2 when the folder cannot "
        "tell it (no outcomes, or a drive that did not replay).",
        flags=lambda: (WhyOptions,),
    )
    p.set_defaults(func=cmd_why)


def _drives(a: AnalysisFolder, wanted: list[str] | None) -> list[str]:
    """The drives named (each checked), or all of them, in the steps table's order."""
    # imported when the command runs, so that the CLI starts fast
    from analyzer.artefacts import UnknownDrive

    known = a.drives()
    for d in wanted or []:
        validate_id(d, "--drive")
        if d not in known:
            raise UnknownDrive(
                f"unknown drive {d!r}; the analysis has {len(known)} drives, e.g. {known[:3]}"
            )
    return list(wanted) if wanted else known


def cmd_timeline(args: argparse.Namespace) -> int:
    # imported when the command runs, so that the CLI starts fast
    from analyzer.artefacts import AnalysisFolder
    from analyzer.timeline import ensure_timeline, find_timeline, make_timeline

    a = AnalysisFolder(Path(args.analysis))
    drives = _drives(a, args.drive)
    out = Path(args.out) if args.out else None
    written, path = 0, None
    with bar(len(drives), "timelines", "drive") as b:
        for d in drives:
            if out is None:
                written += args.overwrite or find_timeline(a, d) is None
                path = ensure_timeline(a, d, overwrite=args.overwrite)
            else:
                path = out / f"{d}.rrd"
                if args.overwrite or not path.is_file():
                    make_timeline(a, d, path)
                    written += 1
            b.update()
    where = out if out is not None else (path.parent if path else a.path("timelines"))
    print(
        f"{len(drives)} timeline(s) in {where} ({written} written, {len(drives) - written} "
        "already there)" + (f", e.g. {path}" if path else "")
    )
    return 0


def timeline_path(folder: Path, drive: str | None) -> Path:
    """The drive's ``.rrd``, made on first use; the first drive if none is named."""
    # imported when the command runs, so that the CLI starts fast
    from analyzer.artefacts import AnalysisFolder
    from analyzer.timeline import ensure_timeline

    a = AnalysisFolder(folder)
    (drive,) = _drives(a, [drive] if drive else None)[:1]
    return ensure_timeline(a, drive)


def _run_viewer(cmd: list[str]) -> int:
    """Run the viewer in its own process group, and stop the whole group (the ``rerun``
    script and the binary it starts) when this process is interrupted or terminated."""
    proc = subprocess.Popen(cmd, start_new_session=True)
    old = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        return proc.wait()
    except KeyboardInterrupt:
        return 130
    finally:
        signal.signal(signal.SIGTERM, old)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)


def free_port() -> int:
    """A TCP port nothing listens on now, on loopback."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The web viewer's address with the recording preselected (its ``?url=`` form, which
    loads the data on open instead of showing the welcome page)."""
    return f"http://127.0.0.1:{web_port}/?url=" + quote(
        f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe=""
    )


def serve_web_command(web_port: int, grpc_port: int, *files: Path) -> list[str]:
    """``rerun --serve-web`` on loopback: the web viewer on ``web_port``, its data on
    ``grpc_port``, with ``files`` loaded (none: an empty viewer that ``?url=`` fills)."""
    rerun = Path(sys.executable).with_name("rerun")
    return [
        str(rerun),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
        *map(str, files),
    ]


def cmd_view(args: argparse.Namespace) -> int:
    path = timeline_path(Path(args.analysis), args.drive)
    rerun = Path(sys.executable).with_name("rerun")
    if args.save:
        shutil.copyfile(path, args.save)
        print(f"saved {args.save}; open it with: rerun {args.save}")
        return 0
    if args.web:
        grpc = free_port()  # a second viewer must not collide with the first on 9876
        url = web_viewer_url(args.port, grpc)
        print(
            f"serving {path.name} in Rerun's web viewer (loopback only; Ctrl-C stops).\n"
            f"open: {url}",
            flush=True,
        )
        return _run_viewer(serve_web_command(args.port, grpc, path))
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print(
            f"shapdrive view: no display here (DISPLAY and WAYLAND_DISPLAY are unset), so the "
            f"Rerun viewer cannot open. Use --web to serve the web viewer on loopback, or "
            f"--save PATH to copy the recording ({path}) and open it elsewhere.",
            file=sys.stderr,
        )
        return 2
    print(f"opening {path} in the Rerun viewer")
    return subprocess.call([str(rerun), str(path)])


@dataclass(frozen=True)
class TimelineOptions:
    """``shapdrive timeline``."""

    analysis: str = field(metadata=flag(positional=True, metavar="DIR"))
    """Analysis folder."""
    drive: tuple[str, ...] | None = field(default=None, metadata=flag(repeat=True))
    """Drive id (repeatable; default: all)."""
    out: str | None = None
    """Folder for the .rrd files (default DIR/timelines)."""
    overwrite: bool = False
    """Rewrite timelines that already exist."""


@dataclass(frozen=True)
class ViewOptions:
    """``shapdrive view``."""

    analysis: str = field(metadata=flag(positional=True, metavar="DIR"))
    """Analysis folder."""
    drive: str | None = None
    """Drive id (default: the first)."""
    web: bool = False
    """Serve the web viewer on 127.0.0.1."""
    port: int = 9090
    """The web viewer's port."""
    save: str | None = field(default=None, metadata=flag(metavar="PATH"))
    """Write the .rrd to PATH instead of viewing."""


def register_timelines(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "timeline",
        help="write the missing Rerun timelines (.rrd) of an analysis' drives",
        description="Write DIR/timelines/<drive>.rrd where it is missing: the scene, "
        "features, Q-values, action and SHAP of every step on one timeline. Timelines are "
        "a cache outside the manifest's hashes, so the analysis stays servable. If DIR is "
        "not writable they go to $XDG_CACHE_HOME/shapdrive/timelines/<analysis_id>/.",
        flags=lambda: (TimelineOptions,),
    )
    p.set_defaults(func=cmd_timeline)

    p = sub.add_parser(
        "view",
        help="open a drive's timeline in the Rerun viewer",
        description="Spawn the Rerun viewer on a drive of an analysis; with no "
        "display, use --web (Rerun's web viewer on loopback) or --save.",
        flags=lambda: (ViewOptions,),
    )
    p.set_defaults(func=cmd_view)


def cmd_compare(args: argparse.Namespace) -> int:
    # imported when the command runs, so that the CLI starts fast
    from analyzer.compare import write_report

    report = write_report(args.a, args.b, args.out)
    print(f"comparison -> {report}")
    return 0


@dataclass(frozen=True)
class CompareOptions:
    """``shapdrive compare``."""

    a: str = field(metadata=flag(positional=True, metavar="ANALYSIS_A"))
    """The first analysis folder (e.g. the paper reward's)."""
    b: str = field(metadata=flag(positional=True, metavar="ANALYSIS_B"))
    """The second analysis folder, compared with the first."""
    out: str
    """Report folder."""


def register_compare(sub: argparse._SubParsersAction[CommandParser]) -> None:
    p = sub.add_parser(
        "compare",
        help="compare two analyses (e.g. two rewards' DQNs)",
        description="What changes in the policy's reasoning between two "
        "analyses: importance, selection, fidelity, the forests' rules and "
        "decision regions, and the driving outcomes. Writes Markdown, JSON and "
        "figures to --out.",
        flags=lambda: (CompareOptions,),
    )
    p.set_defaults(func=cmd_compare)
