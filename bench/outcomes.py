"""Outcomes by replay (issue 23): what branching costs, against the simulator alone.

- ``branch_vs_bare``: env steps per second of branches (``analyzer.replay``: a
  ``copy.deepcopy`` of the replayed env at each decision, then the greedy DQN to the end)
  against the same env stepped by the same greedy DQN without copies, both on one core
  on car-following-v0 with the sample's config. Goal >= 0.8: the cost must be the
  simulator, not the copying.
- ``analysis_with_vs_without``: the wall time of ``shapdrive analyze`` of the shipped
  sample with ``--outcomes crashes`` (the default) against ``--outcomes none``, the same
  run otherwise: ``--episodes 0 --timelines none``, the quick first look, where the
  outcomes are the largest share (a default analysis spends minutes more on its closed
  loop and VIPER, the same with or without them). Goal <= 1.3.

Every timing is the best of ``--repeat`` runs. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
from common.figures import Figures, Row
from common.procs import shapdrive_exe

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "drives" / "sample.mcap"
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"

QUICK = ("--episodes", "0", "--timelines", "none")
"""The analysis timed: the first look (no closed loop, no VIPER, no timelines up front)."""

GOALS: dict[str, dict[str, str | float]] = {
    "branch_vs_bare": {
        "op": ">=",
        "value": 0.8,
        "on": "ratio",
        "what": "branch env steps/s against bare env steps/s, one core (issue 23)",
    },
    "analysis_with_vs_without": {
        "op": "<=",
        "value": 1.3,
        "on": "ratio",
        "what": "the sample's analysis with --outcomes crashes against --outcomes none (issue 23)",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone."""
    return [
        Row(
            "branch env steps/s (deepcopy + greedy DQN) vs bare env steps/s, one core",
            f.get("branch_steps_per_s"),
            f.get("bare_steps_per_s"),
            f.get("branch_vs_bare"),
            goal=f.goal("branch_vs_bare"),
            unit="steps/s",
        ),
        Row(
            "the sample's analysis (--episodes 0), --outcomes crashes vs none",
            f.get("analysis_with_s"),
            f.get("analysis_without_s"),
            f.get("analysis_with_vs_without"),
            goal=f.goal("analysis_with_vs_without"),
            unit="s",
        ),
    ]


def _records(drives: int):  # type: ignore[no-untyped-def]
    from analyzer.ingest import load
    from analyzer.pipeline.outcomes import drive_records

    ds = load([SAMPLE])
    return ds, list(drive_records(ds, ds.states()).values())[:drives]


def branch_figures(drives: int, repeat: int) -> dict:
    import torch

    from analyzer.replay import replay
    from recorder.qnet import load_qnet
    from recorder.scenario import make_env

    torch.set_num_threads(1)
    ds, records = _records(drives)
    qnet = load_qnet(MODEL).qnet

    def greedy(obs: np.ndarray) -> int:
        return int(np.argmax(qnet.outputs(obs)))

    env = make_env(ds.spec.env_id, ds.env_config)
    branch_t, branch_steps = float("inf"), 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        n = 0
        for rec in records:
            r = replay(env, rec, greedy, 0.5, range(len(rec.actions)))
            assert r.exact, r.status
            n += sum(b.length for bs in r.branches.values() for b in bs) + len(rec.actions)
        branch_t, branch_steps = min(branch_t, time.perf_counter() - t0), n
    bare_t = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        done = 0
        seed = 1000
        while done < branch_steps:
            obs, _ = env.reset(seed=seed)
            seed += 1
            over = False
            while not over and done < branch_steps:
                obs, _, term, trunc, _ = env.step(greedy(np.asarray(obs).reshape(-1)))
                over, done = term or trunc, done + 1
        bare_t = min(bare_t, time.perf_counter() - t0)
    branch_rate, bare_rate = branch_steps / branch_t, branch_steps / bare_t
    return {
        "drives_branched": len(records),
        "branch_env_steps": branch_steps,
        "branch_steps_per_s": round(branch_rate, 1),
        "bare_steps_per_s": round(bare_rate, 1),
        "branch_vs_bare": round(branch_rate / bare_rate, 3),
    }


def analysis_figures(repeat: int) -> dict:
    times = {}
    with tempfile.TemporaryDirectory() as d:
        for policy in ("none", "crashes"):
            best = float("inf")
            for i in range(repeat):
                out = Path(d) / f"{policy}-{i}"
                cmd = [shapdrive_exe(), "analyze", str(SAMPLE), "--out", str(out), *QUICK]
                t0 = time.perf_counter()
                subprocess.run([*cmd, "--outcomes", policy], check=True, capture_output=True)
                best = min(best, time.perf_counter() - t0)
            times[policy] = best
    return {
        "analysis_without_s": round(times["none"], 2),
        "analysis_with_s": round(times["crashes"], 2),
        "analysis_with_vs_without": round(times["crashes"] / times["none"], 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--drives", type=int, default=2, help="sample drives branched at every step")
    ap.add_argument("--repeat", type=int, default=2, help="runs each timing is the best of")
    args = ap.parse_args()
    b = branch_figures(args.drives, args.repeat)
    print(
        f"branches: {b['branch_steps_per_s']} env steps/s ({b['branch_env_steps']} steps), "
        f"bare env: {b['bare_steps_per_s']} steps/s: {b['branch_vs_bare']}x"
    )
    a = analysis_figures(args.repeat)
    print(
        f"the sample's analysis: {a['analysis_with_s']} s with --outcomes crashes, "
        f"{a['analysis_without_s']} s without: {a['analysis_with_vs_without']}x"
    )
    print(json.dumps({"bench": "outcomes", "cpus": os.cpu_count(), **b, **a, "goals": GOALS}))


if __name__ == "__main__":
    main()
