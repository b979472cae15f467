"""Driving quality of a policy over seeded episodes: the bar the DQN must meet.

Every policy gets the same episode seeds (:func:`recorder.seeding.episode_seeds`), so
differences come from the driver, not the traffic. Metrics are over the states after
each action (s_1 .. s_T), the states Eq. 4-5 reward.

Returns are reported under both reward variants: the reward does not change the
dynamics, so the same drive can be scored by Eq. 5 as published and by ``safe-gap``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from typing import Any

import numpy as np

from recorder.names import ACTIONS, REWARD_VARIANTS
from recorder.reward import RewardConfig, reward_terms, total_reward
from recorder.seeding import episode_seeds


@dataclass(frozen=True)
class EvalConfig:
    """How to evaluate. Not in the paper: it reports training curves only."""

    episodes: int = 100
    """Seeded episodes per policy."""
    seed: int = 0
    """Root seed; episode i gets ``episode_seeds(seed, episodes)[i]``."""
    workers: int = 2
    """Worker processes (this machine has 2 cores)."""
    env_config: Mapping[str, Any] = field(default_factory=dict)
    """Overrides of the ``car-following-v0`` config, e.g. ``{"action": {...}}``."""


@dataclass
class EpisodeStats:
    seed: int
    length: int
    crashed: bool
    returns: dict[str, float]
    speeds: list[float]
    gaps: list[float]
    headways: list[float]
    actions: list[int]
    crash_at_speed_floor: bool
    min_target_speed: float | None
    agree: int = 0
    """Steps whose action equals the argmax of the Q-values the policy reported."""
    judged: int = 0
    """Steps with both an action and Q-values (the denominator of agreement)."""


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def episode_stats(
    steps: list[Any], seed: int, sensor_range: float, floor: bool, min_target: float | None
) -> EpisodeStats:
    """Summarise one episode's steps (:class:`recorder.rollout.Step`)."""
    cfgs = {v: RewardConfig(variant=v) for v in REWARD_VARIANTS}
    returns = dict.fromkeys(REWARD_VARIANTS, 0.0)
    speeds, gaps, headways, actions = [], [], [], []
    for s in steps:
        d, v = float(s.next_state[0]), float(s.next_state[1])
        for name, cfg in cfgs.items():
            returns[name] += total_reward(reward_terms(d, v, s.crashed, cfg), cfg)
        speeds.append(v)
        if d < sensor_range:
            gaps.append(d)
            if v > 0.5:
                headways.append(d / v)
        if s.action is not None:
            actions.append(int(s.action))
    judged = [s for s in steps if s.action is not None and s.q is not None]
    agree = sum(int(s.action) == int(np.argmax(s.q)) for s in judged)
    crashed = bool(steps[-1].crashed)
    return EpisodeStats(
        seed,
        len(steps),
        crashed,
        returns,
        speeds,
        gaps,
        headways,
        actions,
        crashed and floor,
        min_target,
        agree,
        len(judged),
    )


PolicySpec = str | Callable[[], Any]
"""A policy name or DQN path (see :func:`recorder.policies.make_policy`), or a picklable
factory returning a policy (e.g. ``functools.partial`` of a module-level class)."""


def run_episodes(
    policy_spec: PolicySpec,
    seeds: Sequence[int],
    env_config: Mapping[str, Any],
    progress: Callable[[int], None] | None = None,
) -> list[EpisodeStats]:
    """Run ``policy_spec`` on each seed in this process."""
    import gymnasium as gym
    import torch

    import recorder  # noqa: F401  (registers the env)
    from recorder.names import ENV_ID
    from recorder.policies import make_policy
    from recorder.rollout import rollout

    torch.set_num_threads(1)
    env = gym.make(ENV_ID, config=dict(env_config))
    policy = make_policy(policy_spec) if isinstance(policy_spec, str) else policy_spec()
    base = env.unwrapped
    out = []
    for seed in seeds:
        steps = list(rollout(env, policy, seed))
        ego = base.vehicle
        speeds = getattr(ego, "target_speeds", None)
        floor = speeds is not None and float(ego.target_speed) <= float(speeds[0]) + 1e-9
        out.append(
            episode_stats(
                steps,
                seed,
                base.config["sensor_range"],
                floor,
                float(speeds[0]) if speeds is not None else None,
            )
        )
        if progress:
            progress(1)
    env.close()
    return out


def _chunk_worker(args: tuple[PolicySpec, list[int], dict]) -> list[EpisodeStats]:
    return run_episodes(*args)


def evaluate_policy(
    policy_spec: PolicySpec, cfg: EvalConfig, progress: Callable[[int], None] | None = None
) -> list[EpisodeStats]:
    """All episodes of one policy, in seed order, on ``cfg.workers`` processes."""
    seeds = episode_seeds(cfg.seed, cfg.episodes)
    if cfg.workers <= 1 or cfg.episodes < 4:
        return run_episodes(policy_spec, seeds, cfg.env_config, progress)
    n = cfg.workers
    chunks = [seeds[i::n] for i in range(n)]
    # Small chunks keep the bar moving; results are re-ordered by seed below.
    small = [c[j : j + 5] for c in chunks for j in range(0, len(c), 5)]
    results: dict[int, EpisodeStats] = {}
    with ProcessPoolExecutor(n, mp_context=get_context("forkserver")) as pool:
        for stats in pool.map(
            _chunk_worker, [(policy_spec, c, dict(cfg.env_config)) for c in small]
        ):
            for s in stats:
                results[s.seed] = s
            if progress:
                progress(len(stats))
    return [results[s] for s in seeds]


def summarise(episodes: Sequence[EpisodeStats]) -> dict[str, Any]:
    """The evaluation figures of one policy (JSON-ready)."""
    speeds = [v for e in episodes for v in e.speeds]
    gaps = [g for e in episodes for g in e.gaps]
    thw = [h for e in episodes for h in e.headways]
    acts = [a for e in episodes for a in e.actions]
    n = len(episodes)
    crashes = sum(e.crashed for e in episodes)
    out: dict[str, Any] = {
        "episodes": n,
        "mean_return": {
            k: float(np.mean([e.returns[k] for e in episodes])) for k in REWARD_VARIANTS
        },
        "collisions": crashes,
        "collision_rate": crashes / n,
        "crashes_at_speed_floor": sum(e.crash_at_speed_floor for e in episodes),
        "mean_length": float(np.mean([e.length for e in episodes])),
        "mean_speed": float(np.mean(speeds)),
        "gap_p5": _percentile(gaps, 5),
        "gap_median": _percentile(gaps, 50),
        "thw_p5": _percentile(thw, 5),
        "thw_median": _percentile(thw, 50),
        "action_share": (
            {a: acts.count(i) / len(acts) for i, a in enumerate(ACTIONS)} if acts else None
        ),
        "crash_seeds": [e.seed for e in episodes if e.crashed],
        "agreement": (
            sum(e.agree for e in episodes) / sum(e.judged for e in episodes)
            if sum(e.judged for e in episodes)
            else None
        ),
    }
    return out


def markdown_table(results: Mapping[str, Mapping[str, Any]]) -> str:
    """One row per policy."""

    def f(x: Any, nd: int = 2) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"

    head = (
        "| policy | return (paper) | return (safe-gap) | collisions | mean speed m/s "
        "| gap p5 / median m | THW p5 / median s | Slower / Idle / Faster |"
    )
    rows = [head, "|" + " --- |" * 8]
    for name, r in results.items():
        share = r["action_share"]
        acts = " / ".join(f"{share[a]:.0%}" for a in ACTIONS) if share else "n/a"
        ret = r["mean_return"]
        crashes = f"{r['collisions']}/{r['episodes']} ({r['collision_rate']:.0%})"
        gap = f"{f(r['gap_p5'], 1)} / {f(r['gap_median'], 1)}"
        thw = f"{f(r['thw_p5'])} / {f(r['thw_median'])}"
        rows.append(
            f"| {name} | {f(ret['paper'])} | {f(ret['safe-gap'])} | {crashes} "
            f"| {f(r['mean_speed'])} | {gap} | {thw} | {acts} |"
        )
    return "\n".join(rows)


def to_json(cfg: EvalConfig, results: Mapping[str, Mapping[str, Any]]) -> str:
    return json.dumps({"config": asdict(cfg), "policies": results}, indent=2, sort_keys=True)
