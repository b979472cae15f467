"""Driving quality of a policy over seeded episodes: the bar the DQN must meet.

Every policy gets the same episode seeds (:func:`infra.seeding.episode_seeds`), so
differences come from the driver, not the traffic. Metrics are over the states after
each action (s_1 .. s_T), the states Eq. 4-5 reward.

Returns are reported under the env's own reward and, where the env can rescore a drive
(car-following: the reward does not change the dynamics, so the same drive can be scored
by Eq. 5 as published and by ``safe-gap``), under each variant. Speeds and gaps are
measured on the road (:func:`recorder.road.ego_metrics`), so every highway-env env gets
them, whatever its observation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, TypedDict

import numpy as np

from infra.executors import Channel, Executor
from infra.jsontypes import JsonMapping, JsonObject, JsonValue
from infra.seeding import episode_seeds
from recorder.env_flags import ALLOW_CLASS_FLAG, ENV_CONFIG_FLAG, ENV_ID_FLAG, POLICY_CODE_FLAG
from recorder.rollout import Driver, Step, rollout
from recorder.scenario import make_env

if TYPE_CHECKING:  # lazy: the simulator (highway-env's classes are untyped)
    import gymnasium as gym
    from highway_env.envs.common.abstract import AbstractEnv

DEFAULT_ENV = "car-following-v0"


@dataclass(frozen=True)
class EvalConfig:
    """How to evaluate. Not in the paper: it reports training curves only."""

    episodes: int = 100
    """Seeded episodes per policy."""
    seed: int = 0
    """Root seed; episode i gets ``episode_seeds(seed, episodes)[i]``."""
    workers: int = 2
    """Worker processes (this machine has 2 cores)."""
    # not JsonMapping: infra.flags evaluates this hint, whose JsonValue must be named here
    env_config: Mapping[str, JsonValue] = field(default_factory=dict, metadata=ENV_CONFIG_FLAG)
    """Overrides of the env's config: a JSON object (e.g. ``{"lanes_count": 2}``, or
    ``{"action": {...}}``) or ``@file.json``."""
    env_id: str = field(default=DEFAULT_ENV, metadata=ENV_ID_FLAG)
    """The gymnasium env id (any registered highway-env env, or shapdrive's own)."""
    allow_class: tuple[str, ...] = field(default_factory=tuple, metadata=ALLOW_CLASS_FLAG)
    """Class paths the env config may name beyond highway-env's and shapdrive's vehicles
    and lanes (``--allow-class mypkg.MyVehicle``, repeatable); given here only, never read
    from a file."""
    policy_code: tuple[str, ...] = field(default_factory=tuple, metadata=POLICY_CODE_FLAG)
    """The code of a model's own feature extractor (:mod:`recorder.policy_code`)."""


@dataclass
class EpisodeStats:
    seed: int
    length: int
    crashed: bool
    returns: dict[str, float]
    """``own``: the env's reward; and the env's rescored variants, if it has any."""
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
    action_names: tuple[str, ...] = ()


def _percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def episode_stats(
    steps: list[Step],
    seed: int,
    floor: bool,
    min_target: float | None,
    rescore: Callable[..., dict[str, float]] | None = None,
    action_names: tuple[str, ...] = (),
) -> EpisodeStats:
    """Summarise one episode's steps (:class:`recorder.rollout.Step`): speeds and gaps
    after each action, headways ``gap / speed`` where the ego moves (> 0.5 m/s)."""
    returns = {"own": float(sum(s.reward for s in steps))}
    if rescore is not None:
        returns.update(rescore([s.next_state for s in steps], [s.crashed for s in steps]))
    speeds, gaps, headways, actions = [], [], [], []
    for s in steps:
        if s.speed is not None:
            speeds.append(s.speed)
        if s.gap is not None:
            gaps.append(s.gap)
            if s.speed is not None and s.speed > 0.5:
                headways.append(s.gap / s.speed)
        if s.action is not None:
            actions.append(int(s.action))
    judged = [
        (int(s.action), int(np.argmax(s.q)))
        for s in steps
        if s.action is not None and s.q is not None
    ]
    agree = sum(action == greedy for action, greedy in judged)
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
        action_names,
    )


PolicySpec = str | Callable[[], Driver]
"""A policy name or DQN path (see :func:`recorder.policies.make_policy`), or a picklable
factory returning a policy (e.g. ``functools.partial`` of a module-level class)."""


def run_episodes(
    policy_spec: PolicySpec,
    seeds: Sequence[int],
    env_config: JsonMapping,
    progress: Callable[[int], None] | None = None,
    env_id: str = DEFAULT_ENV,
    allow_classes: Sequence[str] = (),
    policy_code: Sequence[str] = (),
) -> list[EpisodeStats]:
    """Run ``policy_spec`` on each seed in this process; ``allow_classes``: see
    :func:`recorder.scenario.make_env`; ``policy_code``: :mod:`recorder.policy_code`."""
    # lazy: recorder.qnet compiles with numba, seconds the CLI's start-up would pay
    from recorder.policies import env_action_names, make_policy

    env = make_env(env_id, env_config, allow_classes=allow_classes)
    policy = (
        make_policy(policy_spec, policy_code) if isinstance(policy_spec, str) else policy_spec()
    )
    base: AbstractEnv = env.unwrapped
    names = env_action_names(env)
    rescore = getattr(base, "rescore", None)
    out = []
    for seed in seeds:
        steps = list(rollout(env, policy, seed))
        out.append(episode_stats(steps, seed, *speed_floor(env), rescore, names))
        if progress:
            progress(1)
    env.close()
    return out


def speed_floor(env: gym.Env[np.ndarray, int]) -> tuple[bool, float | None]:
    """Where an episode ended: whether the ego's target speed is at its lowest target
    speed (it slowed to the floor), and that lowest speed [m/s] (None: no targets)."""
    base: AbstractEnv = env.unwrapped
    ego = base.vehicle if hasattr(base, "vehicle") else None
    speeds = getattr(ego, "target_speeds", None)
    lowest = float(speeds[0]) if speeds is not None else None
    floor = ego is not None and lowest is not None and float(ego.target_speed) <= lowest + 1e-9
    return floor, lowest


ChunkJob = tuple[PolicySpec, list[int], JsonObject, str, tuple[str, ...], tuple[str, ...]]
"""One job of an evaluation: the policy, its seeds, the env config, env id, allowed
classes and the policy's code."""

CHUNK = 5
"""Episodes a job when the episodes are spread: small jobs balance the workers."""


def _chunk_worker(job: ChunkJob, channel: Channel) -> list[EpisodeStats]:
    """One job's episodes, in whatever process runs it; a report each episode."""
    spec, seeds, config, env_id, allow, code = job
    return run_episodes(
        spec,
        seeds,
        config,
        progress=lambda k: channel.progress(k, k),
        env_id=env_id,
        allow_classes=allow,
        policy_code=code,
    )


def _chunks(seeds: Sequence[int], ways: int) -> list[list[int]]:
    """``seeds`` dealt over ``ways`` workers and cut into jobs of :data:`CHUNK` episodes,
    so that no worker waits on another's long share."""
    dealt = [list(seeds[i::ways]) for i in range(ways)]
    return [c[j : j + CHUNK] for c in dealt for j in range(0, len(c), CHUNK)]


def evaluate_policy(
    policy_spec: PolicySpec,
    cfg: EvalConfig,
    progress: Callable[[int], None] | None = None,
    executor: Executor | None = None,
) -> list[EpisodeStats]:
    """All episodes of one policy, in seed order, on ``executor`` (default: ``cfg.workers``
    local processes; :meth:`infra.executors.Executor.map` picks Ray, a pool or this
    process). ``progress(1)`` each episode. An episode depends only on its seed, so the
    split does not change the results."""
    seeds = episode_seeds(cfg.seed, cfg.episodes)
    remote = executor is not None and executor.ray is not None
    spread = remote or (cfg.workers > 1 and cfg.episodes >= 4)
    jobs: list[ChunkJob] = [
        (policy_spec, c, dict(cfg.env_config), cfg.env_id, cfg.allow_class, cfg.policy_code)
        for c in (_chunks(seeds, max(1, cfg.workers)) if spread else [list(seeds)])
    ]
    if len(jobs) > 1:  # refuse a bad id or config here, not in every job
        make_env(cfg.env_id, cfg.env_config, allow_classes=cfg.allow_class).close()
    report = (lambda done, amount: progress(done)) if progress else None
    chunks = (executor or Executor(cfg.workers)).map(_chunk_worker, jobs, on_progress=report)
    by_seed = {s.seed: s for stats in chunks for s in stats}
    return [by_seed[s] for s in seeds]


class Summary(TypedDict):
    """One policy's evaluation figures (:func:`summarise`): lengths in steps, speeds [m/s],
    gaps [m], time headways (THW) [s]; None where no episode measured it."""

    episodes: int
    mean_return: float
    mean_return_by_reward: dict[str, float] | None
    collisions: int
    collision_rate: float
    crashes_at_speed_floor: int
    mean_length: float
    mean_speed: float | None
    gap_p5: float | None
    gap_median: float | None
    thw_p5: float | None
    thw_median: float | None
    action_share: dict[str, float] | None
    crash_seeds: list[int]
    agreement: float | None


def summarise(episodes: Sequence[EpisodeStats]) -> Summary:
    """The evaluation figures of one policy (JSON-ready).

    ``mean_return`` is under the env's own reward; ``mean_return_by_reward`` under each
    variant the env can rescore a drive by (car-following's ``paper`` and ``safe-gap``).
    """
    speeds = [v for e in episodes for v in e.speeds]
    gaps = [g for e in episodes for g in e.gaps]
    thw = [h for e in episodes for h in e.headways]
    acts = [a for e in episodes for a in e.actions]
    names = episodes[0].action_names if episodes else ()
    n = len(episodes)
    crashes = sum(e.crashed for e in episodes)
    variants = [k for k in episodes[0].returns if k != "own"] if episodes else []
    judged = sum(e.judged for e in episodes)
    return {
        "episodes": n,
        "mean_return": float(np.mean([e.returns["own"] for e in episodes])),
        "mean_return_by_reward": (
            {k: float(np.mean([e.returns[k] for e in episodes])) for k in variants}
            if variants
            else None
        ),
        "collisions": crashes,
        "collision_rate": crashes / n,
        "crashes_at_speed_floor": sum(e.crash_at_speed_floor for e in episodes),
        "mean_length": float(np.mean([e.length for e in episodes])),
        "mean_speed": float(np.mean(speeds)) if speeds else None,
        "gap_p5": _percentile(gaps, 5),
        "gap_median": _percentile(gaps, 50),
        "thw_p5": _percentile(thw, 5),
        "thw_median": _percentile(thw, 50),
        "action_share": (
            {a: acts.count(i) / len(acts) for i, a in enumerate(names)} if acts else None
        ),
        "crash_seeds": [e.seed for e in episodes if e.crashed],
        "agreement": sum(e.agree for e in episodes) / judged if judged else None,
    }


def markdown_table(results: Mapping[str, Summary]) -> str:
    """One row per policy: the env's return, then one column per rescored variant."""

    def f(x: float | None, nd: int = 2) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"

    variants: list[str] = []
    actions: list[str] = []
    for r in results.values():
        for v in r.get("mean_return_by_reward") or {}:
            if v not in variants:
                variants.append(v)
        for a in r.get("action_share") or {}:
            if a not in actions:
                actions.append(a)
    head = (
        "| policy | return | "
        + "".join(f"return ({v}) | " for v in variants)
        + "collisions | mean speed m/s | gap p5 / median m | THW p5 / median s | "
        + (" / ".join(actions) if actions else "actions")
        + " |"
    )
    rows = [head, "|" + " --- |" * (7 + len(variants))]
    for name, r in results.items():
        share = r["action_share"]
        acts = " / ".join(f"{share.get(a, 0.0):.0%}" for a in actions) if share else "n/a"
        by = r.get("mean_return_by_reward") or {}
        crashes = f"{r['collisions']}/{r['episodes']} ({r['collision_rate']:.0%})"
        gap = f"{f(r['gap_p5'], 1)} / {f(r['gap_median'], 1)}"
        thw = f"{f(r['thw_p5'])} / {f(r['thw_median'])}"
        rows.append(
            f"| {name} | {f(r['mean_return'])} | "
            + "".join(f"{f(by.get(v))} | " for v in variants)
            + f"{crashes} | {f(r['mean_speed'])} | {gap} | {thw} | {acts} |"
        )
    return "\n".join(rows)


def config_record(cfg: EvalConfig) -> JsonObject:
    """``cfg`` as the files record it: without ``allow_class``, which computes nothing and
    is never read back from a file."""
    return {k: v for k, v in asdict(cfg).items() if k != "allow_class"}


def to_json(cfg: EvalConfig, results: Mapping[str, Summary]) -> str:
    return json.dumps({"config": config_record(cfg), "policies": results}, indent=2, sort_keys=True)
