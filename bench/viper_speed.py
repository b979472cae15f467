"""VIPER's wait (issue 37): the VIPER stage of the sample's default analysis, as it drives
now against as it drove before (``analyzer.pipeline.viper.APART``: each tree of the depth
sweep its own episodes, Q-DAgger's episodes one after another in the main process), on the
same input in one run, and both against the closed loop of the same analysis.

Ingest, SHAP, selection, the forest and the closed loop run once (``closed_loop_s``: the
forest's and the DQN's 100 episodes each on the run's 2 workers); then the VIPER stage runs
twice from the same results, into two folders, the baseline first. Its artefacts must be
the same bits both ways (``same_bits``: ``fidelity.json``'s ``viper`` section, the saved
tree, flattened and as skops).

- ``viper_vs_closed_loop``: ``viper_s / closed_loop_s`` now (fit and sweep together, the
  stage's whole time). Goal <= 2.
- ``speedup``: the baseline's ``viper_s`` over the new one's.

One timing each (the baseline takes minutes); this VM's clock is noisy, so the ratio of
the two VIPER runs, minutes apart, is the figure to read. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from common.figures import Figures, Row

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"

GOALS: dict[str, dict[str, str | float]] = {
    "viper_vs_closed_loop": {
        "op": "<=",
        "value": 2,
        "on": "measured",
        "what": "the VIPER stage's seconds over the closed loop's, same analysis (issue 37)",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone."""
    return [
        Row(
            "VIPER stage (fit + depth sweep), now vs before",
            f.get("viper_s"),
            f.get("baseline", "viper_s"),
            f.get("speedup"),
            unit="s",
        ),
        Row(
            "VIPER stage / closed loop, same analysis",
            f.get("viper_vs_closed_loop"),
            f.get("baseline", "viper_vs_closed_loop"),
            goal=f.goal("viper_vs_closed_loop"),
            unit="x",
        ),
    ]


def _bits(folder: Path, summary: dict[str, Any]) -> dict[str, Any]:
    """What must not change: the ``viper`` section and the saved tree's files (the skops
    file as the tree it loads to: its zip holds the time it was written)."""
    # lazy, as every project import here: bench/report.py loads this file for its rows
    from analyzer import artefacts as art
    from analyzer.forest import load_tree_skops

    return {
        "summary": json.dumps(summary, sort_keys=True, default=str),
        "npz": (folder / art.SURROGATE_VIPER_TREE).read_bytes(),
        "skops": load_tree_skops(folder / art.SURROGATE_VIPER),
    }


def measure(episodes: int, seed: int) -> dict[str, Any]:
    """The closed loop once, then the VIPER stage both ways from its results."""
    # lazy: see _bits
    from analyzer.pipeline import closed_loop, distill, ingest, selection, shap, viper
    from analyzer.pipeline.config import AnalyzeConfig
    from analyzer.pipeline.stage import Run

    with tempfile.TemporaryDirectory(prefix="viper-speed-") as d:
        cfg = AnalyzeConfig(
            inputs=(SAMPLE,), out=Path(d) / "out", seed=seed, closed_loop_episodes=episodes
        )
        first = Run(cfg, Path(d) / "shared")
        first.folder.mkdir()
        data = ingest.run(first)
        chosen = selection.run(first, data, shap.run(first, data))
        forest = distill.run(first, data, chosen)
        driven = closed_loop.run(first, data, chosen, forest)
        closed_s = first.timings["closed_loop_s"]
        got: dict[str, dict[str, Any]] = {}
        for name, engine in (("baseline", viper.APART), ("new", viper.Engine())):
            run = Run(cfg, Path(d) / name)
            run.folder.mkdir()
            result = viper.run(run, data, chosen, forest, driven, engine)
            assert result is not None
            t = run.timings
            got[name] = {
                "viper_s": round(t["viper_s"], 2),
                "viper_depth_sweep_s": round(t["viper_depth_sweep_s"], 2),
                "viper_vs_closed_loop": round(t["viper_s"] / closed_s, 3),
                "bits": _bits(run.folder, result.summary),
            }
            print(
                f"{name:8s}: viper_s {t['viper_s']:7.1f}  viper_depth_sweep_s "
                f"{t['viper_depth_sweep_s']:7.1f}  / closed_loop_s {closed_s:.1f} = "
                f"{t['viper_s'] / closed_s:.2f}"
            )
    from analyzer.viper import same_tree  # lazy: see _bits

    base, new = got["baseline"], got["new"]
    a, b = base["bits"], new["bits"]
    same = {k: bool(a[k] == b[k]) for k in ("summary", "npz")}
    same["skops"] = same_tree(a["skops"], b["skops"])
    for g in got.values():
        del g["bits"]
    return {
        "episodes": episodes,
        "closed_loop_s": round(closed_s, 2),
        **new,
        "speedup": round(base["viper_s"] / new["viper_s"], 3),
        "same_bits": same,
        "baseline": base,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=100, help="closed-loop episodes a driver")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    m = measure(args.episodes, args.seed)
    print(
        f"VIPER {m['baseline']['viper_s']} s -> {m['viper_s']} s ({m['speedup']}x); "
        f"{m['viper_vs_closed_loop']}x the closed loop's {m['closed_loop_s']} s (goal <= 2); "
        f"same bits: {m['same_bits']}"
    )
    print(json.dumps({"bench": "viper_speed", "cpus": os.cpu_count(), **m, "goals": GOALS}))


if __name__ == "__main__":
    main()
