"""The scene game's cost a step (issue 38 item 7): which car mattered, by removing cars
from the world, on highway-fast-v0's Kinematics observation (5 rows x 5 features, 20 other
cars) with the shipped ``dqn_highway_fast.zip``, K = 8 players (2^8 = 256 coalitions), in
one run, three ways on the same decisions:

- **new** (:func:`analyzer.scene_game.play`): Kinematics rows computed once by highway-env's
  own code, each coalition's observation the nearest kept rows, one network batch;
- **swap** (:func:`analyzer.scene_game.swap_observations`, the path of every other
  observation type): the road's vehicle list swapped per coalition and the observation
  type's own ``observe()``, no copy;
- **naive** (the baseline): a ``copy.deepcopy`` of the env per coalition, the players
  outside it removed there, a full ``observe()`` there, then the same network batch.

All three must give the same values (``max_abs_diff`` against the naive ones, 0 expected:
the same float32 observations). The naive way runs on fewer decisions (it takes about a
second a step). The goals: naive / new >= 3 and new <= 30 ms a step (issue 38). The swap
path against the naive way is also timed on an occupancy grid and a lidar (observations
only: the model does not take them; ``other_observations``, no goal). A 4-frame image stack
is refused by the scene game so far, so its goal (1 s a step) is not measured. Ends with
one JSON line.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
from common.figures import Figures, Row

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "data" / "models" / "dqn_highway_fast.zip"
ENV = "highway-fast-v0"

OTHERS = {
    "OccupancyGrid": {"type": "OccupancyGrid"},
    "Lidar": {"type": "LidarObservation"},
}
"""Observation types timed on the swap path alone (no network: they do not fit the model)."""

GOALS: dict[str, dict[str, str | float]] = {
    "speedup": {
        "op": ">=",
        "value": 3,
        "on": "ratio",
        "what": "the scene game a step against a deepcopy and an observe per coalition (K = 8)",
    },
    "ms_per_step": {
        "op": "<=",
        "value": 30,
        "on": "measured",
        "what": "the scene game a step at K = 8 on highway-fast Kinematics [ms] (issue 38)",
    },
}
"""The goals in the JSON line, as bench/report.py reads them (the one place they are set)."""


def rows(f: Figures) -> list[Row]:
    """This script's rows in bench/report.py, from its JSON alone."""
    return [
        Row(
            "scene game a step (K = 8), new vs deepcopy per coalition",
            f.get("ms_per_step"),
            f.get("naive_ms_per_step"),
            f.get("speedup"),
            goal=f.goal("speedup"),
            unit="ms",
        ),
        Row(
            "scene game a step (K = 8), Kinematics",
            f.get("ms_per_step"),
            goal=f.goal("ms_per_step"),
            unit="ms",
        ),
        Row(
            "scene game a step (K = 8), new vs observe with the road swapped",
            f.get("ms_per_step"),
            f.get("swap_ms_per_step"),
            f.get("swap_speedup"),
            unit="ms",
        ),
        *(
            Row(
                f"scene game a step (K = 8), {kind}: road swapped vs deepcopy per coalition",
                f.get("other_observations", kind, "swap_ms_per_step"),
                f.get("other_observations", kind, "naive_ms_per_step"),
                f.get("other_observations", kind, "speedup"),
                unit="ms",
            )
            for kind in OTHERS
        ),
    ]


def naive(env: Any, cars: list[Any], outputs: Any) -> np.ndarray:
    """The baseline's ``(K, O)`` values: a deep copy and a full observation a coalition."""
    # lazy, as every project import here: bench/report.py loads this file for its rows
    from analyzer.scene_game import scene_values

    return scene_values(outputs(naive_observations(env, cars)).astype(np.float64))


def naive_observations(env: Any, cars: list[Any]) -> np.ndarray:
    """``(2^K, M)``: each coalition's observation in a deep copy of the env."""
    from analyzer.shapley import coalitions  # lazy: see naive

    road = env.unwrapped.road.vehicles
    where = [next(i for i, v in enumerate(road) if v is p) for p in cars]
    obs = []
    for mask in coalitions(len(cars)):
        twin = copy.deepcopy(env).unwrapped
        gone = {id(twin.road.vehicles[i]) for i, keep in zip(where, mask, strict=True) if not keep}
        twin.road.vehicles = [v for v in twin.road.vehicles if id(v) not in gone]
        obs.append(np.asarray(twin.observation_type.observe(), np.float32).reshape(-1))
    return np.stack(obs)


def flat(obs: Any) -> np.ndarray:
    return np.asarray(obs, np.float32).reshape(-1)


def other(kind: str, steps: int, players: int, seed: int) -> dict[str, Any]:
    """The swap path against the naive way on another observation type (observations
    only), on ``steps`` decisions of an IDLE drive."""
    import gymnasium as gym  # lazy: see naive
    import highway_env  # noqa: F401  (registers highway-fast-v0)

    from analyzer import scene_game as sg
    from recorder.scene import VehicleIds

    env = gym.make(ENV, config={"duration": steps + 5, "observation": OTHERS[kind]})
    env.reset(seed=seed)
    base, ids = env.unwrapped, VehicleIds()
    t_swap, t_naive, same = [], [], True
    for _ in range(steps):
        env.step(1)
        ids.name_all(base)
        cars = sg.players(base, ids, players)
        t0 = time.perf_counter()
        got = sg.swap_observations(base, cars)
        t_swap.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        want = naive_observations(env, cars)
        t_naive.append(time.perf_counter() - t0)
        same = same and bool(np.array_equal(got, want))
    env.close()
    swap_ms, naive_ms = 1e3 * float(np.median(t_swap)), 1e3 * float(np.median(t_naive))
    return {
        "swap_ms_per_step": round(swap_ms, 1),
        "naive_ms_per_step": round(naive_ms, 1),
        "speedup": round(naive_ms / swap_ms, 2),
        "same_observations": same,
    }


def measure(steps: int, naive_steps: int, players: int, seed: int) -> dict[str, Any]:
    """The three ways on the same decisions of one seeded greedy drive."""
    # lazy: see naive
    from analyzer import scene_game as sg
    from recorder.qnet import load_qnet
    from recorder.scenario import make_env
    from recorder.scene import VehicleIds

    policy = load_qnet(MODEL).policy
    env = make_env(ENV, {"duration": steps + 5})
    obs, _ = env.reset(seed=seed)
    base, ids = env.unwrapped, VehicleIds()
    t_new, t_swap, t_naive, worst, k_seen = [], [], [], 0.0, []
    for t in range(steps):
        ids.name_all(base)
        t0 = time.perf_counter()
        s = sg.play(base, ids, players, policy.explained, t)
        t_new.append(time.perf_counter() - t0)
        assert s is not None
        k_seen.append(len(s.vehicles))
        cars = sg.players(base, ids, players)
        t0 = time.perf_counter()
        swapped = sg.scene_values(
            policy.explained(sg.swap_observations(base, cars)).astype(np.float64)
        )
        t_swap.append(time.perf_counter() - t0)
        worst = max(worst, float(np.max(np.abs(swapped - s.values))))
        if t < naive_steps:
            t0 = time.perf_counter()
            slow = naive(env, cars, policy.explained)
            t_naive.append(time.perf_counter() - t0)
            worst = max(worst, float(np.max(np.abs(slow - s.values))))
        action = int(np.argmax(policy.scores.outputs(flat(obs))))
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    env.close()
    new_ms = 1e3 * float(np.median(t_new))
    swap_ms = 1e3 * float(np.median(t_swap))
    naive_ms = 1e3 * float(np.median(t_naive))
    return {
        "env": ENV,
        "players": players,
        "players_seen": sorted(set(k_seen)),
        "steps": len(t_new),
        "naive_steps": len(t_naive),
        "ms_per_step": round(new_ms, 2),
        "swap_ms_per_step": round(swap_ms, 2),
        "naive_ms_per_step": round(naive_ms, 1),
        "speedup": round(naive_ms / new_ms, 1),
        "swap_speedup": round(swap_ms / new_ms, 2),
        "naive_vs_swap": round(naive_ms / swap_ms, 2),
        "max_abs_diff": worst,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=20, help="decisions timed (medians)")
    ap.add_argument("--naive-steps", type=int, default=4, help="of them, timed the naive way")
    ap.add_argument("--players", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--other-steps", type=int, default=2, help="decisions for each other type")
    args = ap.parse_args()
    m = measure(args.steps, args.naive_steps, args.players, args.seed)
    m["other_observations"] = {
        kind: other(kind, args.other_steps, args.players, args.seed) for kind in OTHERS
    }
    print("| way | ms a step | vs new |")
    print("| --- | --- | --- |")
    print(f"| new (rows once) | {m['ms_per_step']} | 1 |")
    print(f"| swap (observe, road swapped) | {m['swap_ms_per_step']} | {m['swap_speedup']}x |")
    print(f"| naive (deepcopy per coalition) | {m['naive_ms_per_step']} | {m['speedup']}x |")
    for kind, o in m["other_observations"].items():
        print(
            f"| {kind}: swap {o['swap_ms_per_step']} vs naive {o['naive_ms_per_step']} "
            f"| {o['speedup']}x | same: {o['same_observations']} |"
        )
    print(
        f"K = {m['players']} ({m['players_seen']} seen), {m['steps']} steps "
        f"({m['naive_steps']} naive); goals: speedup >= 3, <= 30 ms a step; "
        f"max |new - others| = {m['max_abs_diff']:.3g}"
    )
    print(json.dumps({"bench": "scene_speed", "cpus": os.cpu_count(), **m, "goals": GOALS}))


if __name__ == "__main__":
    main()
