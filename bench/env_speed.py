"""Raw car-following-v0 steps/s with 1 and with 2 worker processes, and their ratio.

Each worker steps its own env with seeded random actions for a fixed number of policy
steps; the figure is total steps over wall time. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from common.figures import Figures, Row, div

GOALS: dict[str, dict[str, str | float]] = {}
"""No goal: it gives the env's own speed. Empty, so that every bench's JSON has its goals."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone (old runs re-render)."""
    one, two = f.get("steps_per_s_1"), f.get("steps_per_s_2")
    ratio = f.get("ratio_2_vs_1")
    return [
        Row(
            "env steps/s, 2 workers vs 1",
            two,
            one,
            ratio if ratio is not None else div(two, one),
            unit="steps/s",
        )
    ]


def _worker(args: tuple[int, int]) -> int:
    import gymnasium as gym
    import numpy as np

    from recorder.envs import register_envs
    from recorder.envs.car_following import ENV_ID

    register_envs()
    steps, seed = args
    env = gym.make(ENV_ID)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(3)))
        if term or trunc:
            env.reset(seed=int(rng.integers(2**31)))
    return steps


def measure(workers: int, steps: int) -> float:
    ctx = get_context("forkserver")
    with ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        list(pool.map(_worker, [(20, 100 + i) for i in range(workers)]))  # warm up imports
        t0 = time.perf_counter()
        total = sum(pool.map(_worker, [(steps, i) for i in range(workers)]))
        return total / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=1500, help="policy steps per worker")
    args = ap.parse_args()
    one = measure(1, args.steps)
    two = measure(2, args.steps)
    print(f"1 worker : {one:8.1f} steps/s")
    print(f"2 workers: {two:8.1f} steps/s   ratio {two / one:.2f}x")
    print(
        json.dumps(
            {
                "bench": "env_speed",
                "steps_per_worker": args.steps,
                "cpus": os.cpu_count(),
                "steps_per_s_1": round(one, 1),
                "steps_per_s_2": round(two, 1),
                "ratio_2_vs_1": round(two / one, 3),
                "goals": GOALS,
            }
        )
    )


if __name__ == "__main__":
    main()
