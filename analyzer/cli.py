"""``shapdrive analyze``: a thin wrapper over :func:`analyzer.pipeline.analyze`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from analyzer.artefacts import AnalysisFolder


PROGRESS_UNITS = {"shap": "state", "faithfulness": "step", "viper": "iteration"}


def cmd_analyze(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from analyzer.distill import ForestConfig
    from analyzer.pipeline import AnalyzeConfig, analyze
    from analyzer.selection import SelectionRule
    from analyzer.viper import ViperConfig
    from infra.storage import is_uri

    def place(text: str) -> Path | str:
        return text if is_uri(text) else Path(text)  # a Path would fold s3:// to s3:/

    cfg = AnalyzeConfig(
        inputs=tuple(place(p) for p in args.inputs),
        out=place(args.out),
        background=args.background,
        seed=args.seed,
        selection=SelectionRule(min_share=args.select_share),
        forest=ForestConfig(n_estimators=args.trees, max_depth=args.max_depth),
        closed_loop_episodes=args.episodes,
        viper=ViperConfig(
            enabled=args.viper,
            iterations=args.viper_iterations,
            rollouts=args.viper_rollouts,
            max_depth=args.viper_depth,
        ),
        workers=args.workers,
        overwrite=args.overwrite,
        shap=args.shap,
        groups=args.groups,
        shap_tolerance=args.shap_tolerance,
        shap_max_rounds=args.shap_rounds,
        executor=args.executor,
        ray_address=args.ray_address,
        timelines=args.timelines,
    )
    bars: dict[str, tqdm] = {}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(
                total=total,
                desc=stage,
                unit=PROGRESS_UNITS.get(stage, "episode"),
                dynamic_ncols=True,
                file=sys.stderr,
            )
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    try:
        out = analyze(cfg, progress=progress)
    finally:
        for bar in bars.values():
            bar.close()
    from analyzer.artefacts import AnalysisFolder

    m = AnalysisFolder(out).manifest.raw
    fid = m["fidelity"]
    print(f"analysis {m['analysis_id']} -> {out}")
    shap = m["shap"]
    print(
        f"  {m['steps']} steps, {m['drives']} drives; baseline {m['baseline']['spec']} "
        f"({m['baseline']['rows']} rows); SHAP {shap['method']}; "
        f"max |base + sum(phi) - Q| = {shap['max_efficiency_residual']:.1e}"
    )
    if shap.get("sampling"):
        smp = shap["sampling"]
        print(
            f"  sampled: largest standard error {smp['largest_se']:.2e} (tolerance "
            f"{smp['tolerance_abs']:.2e} = {smp['tolerance']:g} x Q range), "
            f"{smp['rounds_mean']:.1f} rounds a state, {smp['share_at_cap']:.0%} at the cap"
        )
        cal = smp.get("calibration") or {}
        if cal.get("checked"):
            w = cal["within_se"]
            print(
                f"  calibration ({cal['players']}, {cal['steps']} steps, {cal['cells']} values "
                f"against exact): {w['1']:.1%} / {w['2']:.1%} / {w['3']:.1%} within 1 / 2 / 3 "
                "SE (68.3% / 95.4% / 99.7% if calibrated)"
            )
    if shap.get("groups"):
        print(f"  groups: {', '.join(shap['groups'])}")
    print(f"  selected {m['selection']['selected']} (dropped {m['selection']['dropped']})")
    ol = fid["open_loop"]
    print(
        f"  forest open-loop accuracy {ol['accuracy']:.3f} on held-out drives "
        f"(all features: {ol['accuracy_all_features']:.3f})"
    )
    if "closed_loop" in fid:
        cl = fid["closed_loop"]
        print(
            f"  closed loop, {cl['episodes']} episodes: forest collisions "
            f"{cl['surrogate']['collision_rate']:.0%}, return {cl['surrogate']['mean_return']:.2f}"
            f"; DQN collisions {cl['dqn']['collision_rate']:.0%}, return "
            f"{cl['dqn']['mean_return']:.2f}; agreement {cl['agreement']:.3f}"
        )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze",
        help="exact SHAP, feature selection and a distilled random forest",
        description="Explain every recorded step with exact Shapley values of each action's "
        "Q-value, select the features that matter, distil the DQN into a random forest on "
        "them, measure its fidelity, and write Parquet, model files and figures to --out.",
    )
    p.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="MCAP files (.mcap, .mcap.part) or folders of them, all from one model",
    )
    p.add_argument("--out", required=True, help="analysis folder to create")
    p.add_argument(
        "--background",
        default="100",
        metavar="SPEC",
        help="N (random sample of N recorded states, default 100), kmeans:K, or "
        "reference:NAME=VALUE,... with every feature (e.g. for car-following-v0 "
        "reference:d=20,ego_vx=20,ego_vy=0,front_vx=20,front_vy=0)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument(
        "--shap",
        choices=("auto", "exact", "sampled", "groups"),
        default="auto",
        help="exact enumeration, sampled values with standard errors, or exact group values "
        "plus sampled ones; auto (default): exact while 2^M x background rows <= 2^14 x 100, "
        "else groups where the features form groups, else sampled",
    )
    p.add_argument(
        "--groups",
        metavar="NAME=F1+F2,...",
        help="groups of features as players (default: the recording's, e.g. Kinematics "
        "rows ego, v1, ...); features left out form the group 'other'",
    )
    p.add_argument(
        "--shap-tolerance",
        type=float,
        default=0.01,
        metavar="X",
        help="sampling stops at a largest standard error of X times the range of Q (0.01)",
    )
    p.add_argument(
        "--shap-rounds",
        type=int,
        default=64,
        metavar="N",
        help="the cap: at most N sampling rounds a state, 2 B (M-1) evaluations each (64)",
    )
    p.add_argument(
        "--select-share",
        type=float,
        default=0.05,
        metavar="X",
        help="keep features holding at least this share of the total mean |SHAP| (default 0.05)",
    )
    p.add_argument("--trees", type=int, default=100, help="forest size (default 100)")
    p.add_argument("--max-depth", type=int, default=8, help="tree depth (default 8)")
    p.add_argument(
        "--episodes",
        type=int,
        default=100,
        help="closed-loop episodes for the forest and the DQN (default 100; 0 skips)",
    )
    p.add_argument(
        "--viper",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="extract one decision tree by Q-DAgger (VIPER), wherever the closed loop runs "
        "(default on; --no-viper skips it)",
    )
    p.add_argument("--viper-iterations", type=int, default=5, help="DAgger iterations (5)")
    p.add_argument("--viper-rollouts", type=int, default=8, help="episodes per iteration (8)")
    p.add_argument("--viper-depth", type=int, default=6, help="the tree's depth at most (6)")
    p.add_argument("--workers", type=int, default=2, help="threads/processes (default 2)")
    from recorder.cli import add_executor_args

    add_executor_args(p)
    p.add_argument(
        "--timelines",
        type=_timelines_arg,
        default=10,
        metavar="all|none|N",
        help="write the Rerun timelines of the first N drives (default 10), all or none; "
        "the others are made when first asked for (`shapdrive timeline`, `view`, the service)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.set_defaults(func=cmd_analyze)


def _timelines_arg(text: str) -> str | int:
    from analyzer.pipeline.config import timelines_policy

    try:
        return timelines_policy(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _drives(a: AnalysisFolder, wanted: list[str] | None) -> list[str]:
    """The drives named (each checked), or all of them, in the steps table's order."""
    from analyzer.artefacts import UnknownDrive
    from infra.ids import validate_id

    known = a.drives()
    for d in wanted or []:
        validate_id(d, "--drive")
        if d not in known:
            raise UnknownDrive(
                f"unknown drive {d!r}; the analysis has {len(known)} drives, e.g. {known[:3]}"
            )
    return list(wanted) if wanted else known


def cmd_timeline(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from analyzer.artefacts import AnalysisFolder
    from analyzer.timeline import ensure_timeline, find_timeline, make_timeline

    a = AnalysisFolder(Path(args.analysis))
    drives = _drives(a, args.drive)
    out = Path(args.out) if args.out else None
    written, path = 0, None
    for d in tqdm(drives, desc="timelines", unit="drive", file=sys.stderr):
        if out is None:
            written += args.overwrite or find_timeline(a, d) is None
            path = ensure_timeline(a, d, overwrite=args.overwrite)
        else:
            path = out / f"{d}.rrd"
            if args.overwrite or not path.is_file():
                make_timeline(a, d, path)
                written += 1
    where = out if out is not None else (path.parent if path else a.path("timelines"))
    print(
        f"{len(drives)} timeline(s) in {where} ({written} written, {len(drives) - written} "
        "already there)" + (f", e.g. {path}" if path else "")
    )
    return 0


def timeline_path(folder: Path, drive: str | None) -> Path:
    """The drive's ``.rrd``, made on first use; the first drive if none is named."""
    from analyzer.artefacts import AnalysisFolder
    from analyzer.timeline import ensure_timeline

    a = AnalysisFolder(folder)
    (drive,) = _drives(a, [drive] if drive else None)[:1]
    return ensure_timeline(a, drive)


def _run_viewer(cmd: list[str]) -> int:
    """Run the viewer in its own process group, and stop the whole group (the ``rerun``
    script and the binary it starts) when this process is interrupted or terminated."""
    import os
    import signal
    import subprocess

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
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The web viewer's address with the recording preselected (its ``?url=`` form, which
    loads the data on open instead of showing the welcome page)."""
    from urllib.parse import quote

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
    import os
    import shutil
    import subprocess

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


def register_timelines(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "timeline",
        help="write the missing Rerun timelines (.rrd) of an analysis' drives",
        description="Write DIR/timelines/<drive>.rrd where it is missing: the scene, "
        "features, Q-values, action and SHAP of every step on one timeline. Timelines are "
        "a cache outside the manifest's hashes, so the analysis stays servable. If DIR is "
        "not writable they go to $XDG_CACHE_HOME/shapdrive/timelines/<analysis_id>/.",
    )
    p.add_argument("analysis", metavar="DIR", help="analysis folder")
    p.add_argument("--drive", action="append", help="drive id (repeatable; default: all)")
    p.add_argument("--out", help="folder for the .rrd files (default DIR/timelines)")
    p.add_argument("--overwrite", action="store_true", help="rewrite timelines that already exist")
    p.set_defaults(func=cmd_timeline)

    p = sub.add_parser(
        "view",
        help="open a drive's timeline in the Rerun viewer",
        description="Spawn the Rerun viewer on a drive of an analysis; with no "
        "display, use --web (Rerun's web viewer on loopback) or --save.",
    )
    p.add_argument("analysis", metavar="DIR", help="analysis folder")
    p.add_argument("--drive", help="drive id (default: the first)")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1")
    p.add_argument("--port", type=int, default=9090, help="web viewer port (default 9090)")
    p.add_argument("--save", metavar="PATH", help="write the .rrd to PATH instead of viewing")
    p.set_defaults(func=cmd_view)


def cmd_compare(args: argparse.Namespace) -> int:
    from analyzer.compare import write_report

    report = write_report(args.a, args.b, args.out)
    print(f"comparison -> {report}")
    return 0


def register_compare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare",
        help="compare two analyses (e.g. two rewards' DQNs)",
        description="What changes in the policy's reasoning between two "
        "analyses: importance, selection, fidelity, the forests' rules and "
        "decision regions, and the driving outcomes. Writes Markdown, JSON and "
        "figures to --out.",
    )
    p.add_argument("a", metavar="ANALYSIS_A")
    p.add_argument("b", metavar="ANALYSIS_B")
    p.add_argument("--out", required=True, help="report folder")
    p.set_defaults(func=cmd_compare)
