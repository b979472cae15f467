"""Writing a Rerun timeline: a 10k-step drive, with its scene, against the goal of 1 s.
Baseline in the same run: the same data logged step by step with ``rec.log`` (the way
``send_columns`` replaces), on the first 500 steps, scaled. Ends with one JSON line."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from common.figures import Figures, Row, num

from analyzer.columns import q_column as q_field
from analyzer.columns import shap_column
from recorder.envs.car_following import ACTIONS, FEATURES

GOALS: dict[str, dict[str, str | float]] = {
    "seconds": {
        "op": "<=",
        "value": 1.0,
        "on": "measured",
        "what": "writing the Rerun timeline of a 10k-step drive with its scene, best of 3",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone (old runs re-render)."""
    return [
        Row(
            f"Rerun timeline of {num(f.get('steps'))} steps with send_columns vs per-step "
            "rec.log (scaled; ratio = speed-up)",
            f.get("seconds"),
            f.get("per_step_seconds_scaled"),
            f.get("ratio_vs_per_step"),
            f.goal("seconds"),
            unit="s",
        )
    ]


def notes(d: dict[str, Any]) -> list[str]:
    """A line under the table: the timeline's size."""
    return [f"File size: {d['bytes'] / 1e6:.1f} MB."] if "bytes" in d else []


def synthetic(n: int, seed: int = 0) -> tuple[pa.Table, pa.Table]:
    rng = np.random.default_rng(seed)
    cols: dict[str, object] = {
        "drive": ["bench-drive"] * n,
        "step": np.arange(n, dtype=np.uint32),
        "t": np.arange(n, dtype=np.float64),
    }
    for f in FEATURES:
        cols[f] = rng.uniform(0, 30, n).astype(np.float32)
    for a in ACTIONS:
        cols[q_field(a)] = rng.normal(size=n).astype(np.float32)
    act = rng.integers(0, 3, n)
    cols["action"] = [ACTIONS[i] for i in act]
    for a in ACTIONS:
        for f in FEATURES:
            cols[shap_column(a, f)] = rng.normal(size=n)
    sur = np.where(rng.random(n) < 0.05, (act + 1) % 3, act)
    cols["surrogate_action"] = [ACTIONS[i] for i in sur]
    steps = pa.table(cols)
    rows = {
        "drive": [],
        "step": [],
        "vehicle": [],
        "role": [],
        "x": [],
        "y": [],
        "heading": [],
        "length": [],
        "width": [],
        "speed": [],
    }
    for i in range(n):
        for k, (v, r) in enumerate((("ego", "ego"), ("leader", "leader"), ("other_0", "other"))):
            rows["drive"].append("bench-drive")
            rows["step"].append(i)
            rows["vehicle"].append(v)
            rows["role"].append(r)
            rows["x"].append(20.0 * i + 15.0 * k)
            rows["y"].append(0.0)
            rows["heading"].append(0.0)
            rows["length"].append(5.0)
            rows["width"].append(2.0)
            rows["speed"].append(20.0)
    return steps, pa.table(rows)


def per_step_baseline(steps: pa.Table, path: Path, n: int) -> float:
    import rerun as rr

    rec = rr.RecordingStream("bench", recording_id="baseline")
    rec.save(path)
    d = steps.slice(0, n).to_pandas()
    t0 = time.perf_counter()
    for _, row in d.iterrows():
        rec.set_time("step", sequence=int(row.step))
        rec.set_time("sim_time", duration=float(row.t))
        for f in FEATURES:
            rec.log(f"features/{f}", rr.Scalars(float(row[f])))
        for a in ACTIONS:
            rec.log(f"q/{a}", rr.Scalars(float(row[q_field(a)])))
            rec.log(f"shap/{a}", rr.BarChart([row[shap_column(a, f)] for f in FEATURES]))
        rec.log("log", rr.TextLog(str(row.action)))
    rec.flush()
    return time.perf_counter() - t0


def main() -> None:
    from analyzer.timeline import write_timeline

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--baseline-steps", type=int, default=500)
    args = ap.parse_args()
    steps, scene = synthetic(args.steps)
    with tempfile.TemporaryDirectory() as tmp:
        write_timeline(
            steps.slice(0, 50),
            scene.slice(0, 150),
            "bench-drive",
            FEATURES,
            ACTIONS,
            Path(tmp) / "warm.rrd",
            "warm",
        )  # imports, first-call setup
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            out = write_timeline(
                steps, scene, "bench-drive", FEATURES, ACTIONS, Path(tmp) / "bench.rrd", "bench"
            )
            best = min(best, time.perf_counter() - t0)
        size = out.stat().st_size
        base = per_step_baseline(steps, Path(tmp) / "base.rrd", args.baseline_steps)
    scaled = base * args.steps / args.baseline_steps
    print(f"send_columns : {best:6.3f} s for {args.steps} steps ({size / 1e6:.1f} MB)")
    print(
        f"per-step log : {scaled:6.3f} s scaled from {args.baseline_steps} steps "
        f"({base:.3f} s), ratio {scaled / best:.0f}x"
    )
    print(
        json.dumps(
            {
                "bench": "timeline_speed",
                "cpus": os.cpu_count(),
                "steps": args.steps,
                "seconds": round(best, 3),
                "bytes": size,
                "per_step_seconds_scaled": round(scaled, 2),
                "ratio_vs_per_step": round(scaled / best, 1),
                "goals": GOALS,
            }
        )
    )


if __name__ == "__main__":
    main()
