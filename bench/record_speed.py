"""Recording throughput: recorded steps/s against bare stepping of the same policy, and
2 workers against 1, all in one run. Ends with one JSON line.

Goals (issue 3): recorded / bare >= 0.95; 2 workers / 1 worker >= 1.7x. The worker
pool is warmed up before timing, so the figures are steady-state throughput; the pool's
one-off start-up is reported separately.

This VM's wall clock is noisy (runs of a few seconds vary by 10-20%), so variants
alternate over several rounds and the best of each is kept. Recorded and bare both run
in this process, so their ratio is also given in CPU time, which steal does not touch.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from common.figures import Figures, Row, num

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "data" / "models" / "dqn_paper.zip"
GOALS: dict[str, dict[str, str | float]] = {
    "ratio_recorded_vs_bare": {
        "op": ">=",
        "value": 0.95,
        "on": "ratio",
        "what": "recording's steps/s against bare stepping of the same policy, 1 worker (issue 3)",
    },
    "ratio_2_workers_vs_1": {
        "op": ">=",
        "value": 1.7,
        "on": "ratio",
        "what": "recording's steps/s with 2 workers against 1 (issue 3)",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone (old runs re-render)."""
    bare, r1, r2 = (
        f.get("bare_steps_per_s"),
        f.get("recorded_steps_per_s_1"),
        f.get("recorded_steps_per_s_2"),
    )
    return [
        Row(
            "recorded vs bare stepping, same policy (wall time)",
            r1,
            bare,
            f.get("ratio_recorded_vs_bare"),
            f.goal("ratio_recorded_vs_bare"),
            unit="steps/s",
        ),
        Row(
            "recorded vs bare stepping (CPU time of the process; steal does not touch it)",
            None,
            baseline_label="bare stepping, CPU time",
            ratio=f.get("ratio_recorded_vs_bare_cpu"),
            measured_text="recorded, CPU time",
        ),
        Row(
            "recording, 2 workers vs 1",
            r2,
            r1,
            f.get("ratio_2_workers_vs_1"),
            f.goal("ratio_2_workers_vs_1"),
            unit="steps/s",
        ),
    ]


def notes(d: dict[str, Any]) -> list[str]:
    """A line under the table: how the figures were taken, and the file they made."""
    return [
        f"Best of {num(d.get('rounds'))} alternating rounds of {num(d.get('steps'))} steps; "
        f"pool start-up {num(d.get('pool_startup_s'))} s (not timed); "
        f"{num(d.get('bytes_per_step'))} bytes/step on disk."
    ]


def bare(drives: int, seed: int) -> tuple[int, float]:
    import gymnasium as gym
    import torch

    from infra.seeding import episode_seeds
    from recorder.envs import register_envs
    from recorder.envs.car_following import ENV_ID
    from recorder.policies import ModelPolicy
    from recorder.qnet import load_qnet
    from recorder.rollout import rollout

    torch.set_num_threads(1)
    register_envs()
    env = gym.make(ENV_ID, config=load_qnet(MODEL).meta["env_config"])
    policy = ModelPolicy(MODEL)
    t0, c0 = time.perf_counter(), time.process_time()
    steps = sum(1 for s in episode_seeds(seed, drives) for _ in rollout(env, policy, s))
    return steps, time.perf_counter() - t0, time.process_time() - c0


def recorded(drives: int, seed: int, workers: int, out: Path) -> tuple[int, float, float, float]:
    from recorder.record import LocalExecutor, RecordConfig, record

    t_start = time.perf_counter()
    with LocalExecutor(workers) as ex:
        record(
            RecordConfig(
                model=MODEL, out=out / "warm", drives=workers, seed=seed + 1, workers=workers
            ),
            executor=ex,
        )
        startup = time.perf_counter() - t_start
        t0, c0 = time.perf_counter(), time.process_time()
        results = record(
            RecordConfig(
                model=MODEL, out=out / f"w{workers}", drives=drives, seed=seed, workers=workers
            ),
            executor=ex,
        )
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return sum(r.steps for r in results), dt, startup, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--drives", type=int, default=60, help="drives per timed run")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds; best is kept")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    best = {"bare": float("inf"), "w1": float("inf"), "w2": float("inf")}
    cpu = {"bare": float("inf"), "w1": float("inf")}
    steps: dict[str, int] = {}
    startup = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):  # alternate, so that machine noise hits every variant
            n, t, c = bare(args.drives, args.seed)
            steps["bare"], best["bare"], cpu["bare"] = n, min(best["bare"], t), min(cpu["bare"], c)
            for w in (1, 2):
                n, t, s0, c = recorded(args.drives, args.seed, w, Path(tmp) / f"r{r}")
                steps[f"w{w}"], best[f"w{w}"] = n, min(best[f"w{w}"], t)
                if w == 1:
                    cpu["w1"] = min(cpu["w1"], c)
                else:
                    startup = max(startup, s0)
        size = sum(p.stat().st_size for p in (Path(tmp) / "r0" / "w1").glob("*.mcap"))
    assert len(set(steps.values())) == 1, steps
    n = steps["bare"]
    sps_bare, sps1, sps2 = (n / best[k] for k in ("bare", "w1", "w2"))
    print(f"bare stepping      : {sps_bare:8.1f} steps/s ({n} steps, best of {args.rounds})")
    cpu_ratio = cpu["bare"] / cpu["w1"]
    print(
        f"recorded, 1 worker : {sps1:8.1f} steps/s   ratio vs bare {sps1 / sps_bare:.3f} "
        f"(wall), {cpu_ratio:.3f} (CPU time)"
    )
    print(
        f"recorded, 2 workers: {sps2:8.1f} steps/s   ratio vs 1 worker {sps2 / sps1:.2f}x"
        f"   (pool start-up {startup:.1f} s, not timed)"
    )
    print(f"file size          : {size / n:.0f} bytes/step incl. the model attachment")
    print(
        json.dumps(
            {
                "bench": "record_speed",
                "steps": n,
                "rounds": args.rounds,
                "cpus": os.cpu_count(),
                "bare_steps_per_s": round(sps_bare, 1),
                "recorded_steps_per_s_1": round(sps1, 1),
                "recorded_steps_per_s_2": round(sps2, 1),
                "ratio_recorded_vs_bare": round(sps1 / sps_bare, 3),
                "ratio_recorded_vs_bare_cpu": round(cpu_ratio, 3),
                "ratio_2_workers_vs_1": round(sps2 / sps1, 3),
                "pool_startup_s": round(startup, 2),
                "bytes_per_step": round(size / n, 1),
                "goals": GOALS,
            }
        )
    )


if __name__ == "__main__":
    main()
