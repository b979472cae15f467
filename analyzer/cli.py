"""``shapdrive analyze``: a thin wrapper over :func:`analyzer.analyze.analyze`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def cmd_analyze(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from analyzer.analyze import AnalyzeConfig, analyze
    from analyzer.distill import ForestConfig
    from analyzer.selection import SelectionRule

    cfg = AnalyzeConfig(
        inputs=tuple(Path(p) for p in args.inputs),
        out=Path(args.out),
        background=args.background,
        seed=args.seed,
        selection=SelectionRule(min_share=args.select_share),
        forest=ForestConfig(n_estimators=args.trees, max_depth=args.max_depth),
        closed_loop_episodes=args.episodes,
        workers=args.workers,
        overwrite=args.overwrite,
    )
    bars: dict[str, tqdm] = {}

    def progress(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(
                total=total,
                desc=stage,
                unit="state" if stage == "shap" else "episode",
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
    import json

    m = json.loads((out / "manifest.json").read_text())
    fid = m["fidelity"]
    print(f"analysis {m['analysis_id']} -> {out}")
    print(
        f"  {m['steps']} steps, {m['drives']} drives; baseline {m['baseline']['spec']}; "
        f"max |base + sum(phi) - Q| = {m['shap']['max_efficiency_residual']:.1e}"
    )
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
        "reference:d=..,ego_vx=..,ego_vy=..,front_vx=..,front_vy=..",
    )
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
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
    p.add_argument("--workers", type=int, default=2, help="threads/processes (default 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.set_defaults(func=cmd_analyze)
